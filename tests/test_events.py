"""The event log: gap-free order under concurrency, filters, JSON Lines, listeners that cannot hurt the engine."""

from __future__ import annotations

import io
import json
import math
import threading

import pytest

from engine.clock import VirtualClock
from engine.events import SCAN_END_CODES, Event, EventCode, EventKind, EventLog, scan_end_code


@pytest.fixture
def clock() -> VirtualClock:
    return VirtualClock(start_s=10.0)


def test_append_stamps_seq_time_and_copies_details(clock: VirtualClock) -> None:
    log = EventLog(clock)
    target = [100.0, -50.0]
    first = log.append(EventCode.session_started, "console started", version="1", target_um=target)
    clock.advance(0.25)
    second = log.append(EventCode.scan_started, "scan started", scan_id="s1", speed_um_s=1000.0)
    target.append(3.0)

    assert (first.seq, first.t_s, second.seq, second.t_s) == (1, 10.0, 2, 10.25)
    assert first.details["target_um"] == [100.0, -50.0]
    assert log.last_seq == 2 and len(log) == 2
    with pytest.raises(TypeError):
        first.details["version"] = "2"  # type: ignore[index]
    assert second.kind is EventKind.scan
    assert second.as_dict() == {
        "seq": 2,
        "t_s": 10.25,
        "kind": "scan",
        "code": "scan.started",
        "message": "scan started",
        "details": {"scan_id": "s1", "speed_um_s": 1000.0},
    }


@pytest.mark.parametrize(
    "details, key",
    [
        ({"frame": object()}, "frame"),
        ({"distance_um": math.nan}, "distance_um"),
        ({"ok": 1, "limit": math.inf}, "limit"),
    ],
)
def test_details_that_are_not_json_are_refused_naming_the_key(clock: VirtualClock, details: dict, key: str) -> None:
    log = EventLog(clock)
    with pytest.raises(ValueError, match=f"event detail '{key}' is not JSON-able"):
        log.append(EventCode.fault_reported, "reading", **details)
    assert len(log) == 0 and log.last_seq == 0


def test_message_must_be_one_line_and_code_an_event_code(clock: VirtualClock) -> None:
    log = EventLog(clock)
    with pytest.raises(ValueError, match="one line"):
        log.append(EventCode.session_started, "two\nlines")
    with pytest.raises(ValueError, match="EventCode"):
        log.append("session.started", "not a code")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="EventCode"):
        log.append(EventKind.info, "a kind is not a code")  # type: ignore[arg-type]
    assert log.last_seq == 0


def test_concurrent_appends_from_four_threads_are_gap_free_and_ordered(clock: VirtualClock) -> None:
    log = EventLog(clock)
    delivered: list[int] = []
    log.subscribe(lambda event: delivered.append(event.seq))
    per_thread = 2500
    start = threading.Barrier(4)

    def writer(thread_index: int) -> None:
        start.wait()
        for i in range(per_thread):
            log.append(EventCode.state_changed, "tick", thread=thread_index, i=i)

    threads = [threading.Thread(target=writer, args=(index,)) for index in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()

    events = log.events()
    assert [event.seq for event in events] == list(range(1, 4 * per_thread + 1))
    assert delivered == list(range(1, 4 * per_thread + 1))
    for thread_index in range(4):
        own = [event.details["i"] for event in events if event.details["thread"] == thread_index]
        assert own == list(range(per_thread))


def test_time_never_decreases_along_seq_while_the_clock_advances(clock: VirtualClock) -> None:
    log = EventLog(clock)

    def writer() -> None:
        for _ in range(500):
            clock.advance(0.001)
            log.append(EventCode.state_changed, "tick")

    threads = [threading.Thread(target=writer) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    times = [event.t_s for event in log.events()]
    assert len(times) == 2000
    assert all(later >= earlier for earlier, later in zip(times, times[1:]))


def test_filters_by_seq_kind_time_and_scan(clock: VirtualClock) -> None:
    log = EventLog(clock)
    log.append(EventCode.command_accepted, "start_scan accepted", scan_id="a")
    clock.advance(1.0)
    log.append(EventCode.scan_started, "scan started", scan_id="a")
    clock.advance(1.0)
    log.append(EventCode.laser_armed, "laser armed")
    clock.advance(1.0)
    log.append(EventCode.scan_started, "scan started", scan_id="b")

    assert [event.seq for event in log.events(since_seq=2)] == [3, 4]
    assert [event.seq for event in log.events(since_seq=4)] == []
    assert [event.seq for event in log.events(kinds=[EventKind.scan])] == [2, 4]
    assert [event.seq for event in log.events(t_from_s=11.0, t_to_s=12.0)] == [2, 3]
    assert [event.seq for event in log.events(scan_id="a")] == [1, 2]
    assert [event.seq for event in log.events(since_seq=1, kinds={EventKind.scan}, scan_id="a")] == [2]
    assert [event.seq for event in log.events(codes=[EventCode.laser_armed, EventCode.command_accepted])] == [1, 3]
    assert [event.seq for event in log.events(codes=[EventCode.scan_started], scan_id="b")] == [4]


def test_to_jsonl_writes_one_parseable_event_per_line(clock: VirtualClock, tmp_path) -> None:
    log = EventLog(clock)
    log.append(EventCode.state_changed, "idle -> homing", from_state="idle", to_state="homing")
    clock.advance(0.5)
    log.append(EventCode.fault_entered, "fault in homing: axis 1 following error", cause="axis 1 following error")

    path = tmp_path / "events.jsonl"
    assert log.to_jsonl(path) == 2
    from_path = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
    stream = io.StringIO()
    assert log.to_jsonl(stream) == 2
    from_stream = [json.loads(line) for line in stream.getvalue().splitlines()]

    assert from_path == from_stream == [event.as_dict() for event in log.events()]
    assert from_path[1] == {
        "seq": 2,
        "t_s": 10.5,
        "kind": "fault",
        "code": "fault.entered",
        "message": "fault in homing: axis 1 following error",
        "details": {"cause": "axis 1 following error"},
    }


def test_a_failing_listener_is_counted_and_never_reaches_the_engine(clock: VirtualClock) -> None:
    log = EventLog(clock)
    received: list[Event] = []

    def broken(event: Event) -> None:
        raise OSError("disk full")

    log.subscribe(broken)
    log.subscribe(received.append)
    event = log.append(EventCode.session_started, "still recorded")
    assert received == [event]
    assert log.listener_failures == 1
    assert log.events() == [event]


def test_a_listener_cannot_append_to_its_own_log(clock: VirtualClock) -> None:
    log = EventLog(clock)
    later_listener: list[int] = []
    log.subscribe(lambda event: log.append(EventCode.session_started, f"echo of {event.seq}"))
    log.subscribe(lambda event: later_listener.append(event.seq))
    log.append(EventCode.session_started, "original")
    assert [event.message for event in log.events()] == ["original"]
    assert later_listener == [1]
    assert log.listener_failures == 1


def test_unsubscribe_stops_delivery(clock: VirtualClock) -> None:
    log = EventLog(clock)
    received: list[int] = []
    unsubscribe = log.subscribe(lambda event: received.append(event.seq))
    log.append(EventCode.session_started, "one")
    unsubscribe()
    log.append(EventCode.session_started, "two")
    assert received == [1]


def test_bounded_log_keeps_the_newest_and_counts_the_dropped(clock: VirtualClock) -> None:
    log = EventLog(clock, max_events=10)
    delivered: list[int] = []
    log.subscribe(lambda event: delivered.append(event.seq))
    for i in range(25):
        log.append(EventCode.state_changed, "tick", i=i)
    assert [event.seq for event in log.events()] == list(range(16, 26))
    assert log.dropped_count == 15
    assert [event.seq for event in log.events(since_seq=20)] == [21, 22, 23, 24, 25]
    assert delivered == list(range(1, 26))
    with pytest.raises(ValueError, match="max_events"):
        EventLog(clock, max_events=0)


def test_every_code_is_dotted_unique_and_of_one_kind() -> None:
    values = [code.value for code in EventCode]
    assert len(set(values)) == len(values)
    assert all("." in value and value == value.lower() for value in values)
    assert all(isinstance(code.kind, EventKind) for code in EventCode)
    assert EventCode("laser.pulse") is EventCode.laser_pulse and EventCode.laser_pulse.kind is EventKind.laser


def test_an_ended_scan_has_the_code_of_its_status() -> None:
    assert {scan_end_code(status) for status in ("completed", "stopped", "aborted", "faulted")} == SCAN_END_CODES
    assert all(code.kind is EventKind.scan for code in SCAN_END_CODES)
    for status in ("running", "started", "interrupted"):
        with pytest.raises(ValueError):
            scan_end_code(status)
