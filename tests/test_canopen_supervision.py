"""How the master judges its cyclic requests and names the bus's error frames."""

from __future__ import annotations

import can

from drivers.canopen.bus_errors import describe_error_frame
from drivers.canopen.cyclic_requests import CyclicRequest


def test_a_request_counts_as_missed_only_when_the_next_is_sent_without_an_answer_in_between() -> None:
    request = CyclicRequest()
    assert request.judge_and_renew(0.0) == 0  # the first request: nothing to judge yet
    request.answered = True
    assert request.judge_and_renew(0.1) == 0
    # A supervisor 0.9 s late: the request of 0.1 s was answered long ago, so nothing is missed.
    request.answered = True
    assert request.judge_and_renew(1.0) == 0
    assert [request.judge_and_renew(t_s) for t_s in (1.1, 1.2, 1.3)] == [1, 2, 3]
    assert request.first_missed_s == 1.0
    request.answered = True
    assert request.judge_and_renew(1.4) == 0 and request.first_missed_s is None
    request.clear()
    assert request.judge_and_renew(2.0) == 0


def test_error_frames_are_named_by_their_socketcan_error_classes() -> None:
    assert describe_error_frame(can.Message(arbitration_id=0x040, is_error_frame=True)) == "bus off"
    assert describe_error_frame(can.Message(arbitration_id=0x024, is_error_frame=True)) == (
        "controller problem, no acknowledge"
    )
    assert describe_error_frame(can.Message(arbitration_id=0x000, is_error_frame=True)) == "error frame 0x0"
