"""The console server's WebSocket streams against a real `endoscan serve` (tests/server_harness.py): state and
events, telemetry at 30 Hz or more, live frames and mosaic tiles (the tiles a client receives are the mosaic), a
client joining late gets the mosaic so far, malformed messages are answered without ending the stream, a slow
client is told what it lost, and a stalled client does not change the engine's control-loop timing."""

from __future__ import annotations

import base64
import io
import json
import os
import socket
import time

import cv2
import numpy as np
import pytest
import tifffile
from websockets.exceptions import ConnectionClosedError
from websockets.sync.client import connect

from server.messages import unpack
from server_harness import ENGINE_FAILURES, alice, command, scan_completed, server_calibration_dir, state, token_server

__all__ = ["alice", "server_calibration_dir", "token_server"]


def receive_for(websocket, duration_s: float) -> list:
    """Every message received within duration_s."""
    messages = []
    deadline = time.monotonic() + duration_s
    while (remaining := deadline - time.monotonic()) > 0:
        try:
            messages.append(websocket.recv(timeout=remaining))
        except TimeoutError:
            break
    return messages


def json_messages(messages: list) -> list[dict]:
    return [json.loads(message) for message in messages if isinstance(message, str)]


def binary_messages(messages: list) -> list[tuple[dict, bytes]]:
    return [unpack(message) for message in messages if isinstance(message, bytes)]


def test_state_channel_says_hello_then_streams_lease_changes_events_and_state(token_server, alice):
    alice.post("/api/lease/release")
    with connect(token_server.ws_url("state", "eve")) as websocket:
        hello = json.loads(websocket.recv(timeout=10))
        assert hello["type"] == "hello" and hello["session"]["user"]["role"] == "observer"
        assert hello["state"]["state"]["current"] == "ready" and hello["lease"]["holder"] is None
        command(alice, "/api/lease/take")
        command(alice, "/api/instrument/home")
        messages = json_messages(receive_for(websocket, 3.0))
    kinds = [message["type"] for message in messages]
    assert {
        "type": "lease",
        "lease": {"holder": "alice", "role": "surgeon", "since_s": messages[kinds.index("lease")]["lease"]["since_s"]},
    } in messages
    events = [message["event"] for message in messages if message["type"] == "event"]
    assert any(
        event["code"] == "command.accepted"
        and event["details"]["command"] == "home"
        and event["details"]["source"] == "alice (surgeon)"
        for event in events
    )
    assert any(
        event["code"] == "state.changed"
        and (event["details"]["from_state"], event["details"]["to_state"]) == ("ready", "homing")
        for event in events
    )
    states = [message["state"] for message in messages if message["type"] == "state"]
    assert states and states[-1]["timing"]["ticks_run"] > 0


def test_telemetry_streams_at_30_hz_or_more(token_server):
    with connect(token_server.ws_url("telemetry", "eve")) as websocket:
        samples = [m for m in json_messages(receive_for(websocket, 3.0)) if m["type"] == "telemetry"]
    span_s = samples[-1]["t_s"] - samples[0]["t_s"]
    assert (len(samples) - 1) / span_s >= 30.0
    sample = samples[-1]
    assert {
        "planned_um",
        "commanded_um",
        "measured_um",
        "estimated_um",
        "servo_error_um",
        "registration_quality",
        "frame_rate_hz",
        "loop",
        "state",
        "laser",
    } <= set(sample)


@pytest.mark.parametrize("channel", ["telemetry", "images", "state"])
def test_malformed_client_messages_are_answered_and_the_stream_goes_on(token_server, channel):
    with connect(token_server.ws_url(channel, "eve")) as websocket:
        for bad in (
            "not json",
            json.dumps(["a list"]),
            json.dumps({"type": "bogus"}),
            json.dumps({"type": "subscribe", "frame_hz": "fast"}),
            b"\x00binary",
        ):
            websocket.send(bad)
        websocket.send(json.dumps({"type": "ping"}))
        messages = receive_for(websocket, 3.0)
        errors = [m for m in json_messages(messages) if m["type"] == "error"]
        assert len(errors) == 5
        assert "not JSON" in errors[0]["reason"] and "bogus" in errors[2]["reason"]
        assert "frame_hz" in errors[3]["reason"]
        assert {"type": "pong"} in json_messages(messages)
        # The stream carries on after the errors (the state channel sends its snapshot once a second when idle).
        after = receive_for(websocket, 2.5)
    wanted = {
        "telemetry": lambda m: isinstance(m, str) and '"telemetry"' in m,
        "images": lambda m: isinstance(m, bytes),
        "state": lambda m: isinstance(m, str) and '"state"' in m,
    }[channel]
    assert any(wanted(message) for message in after)


@pytest.mark.parametrize(
    ("query", "error", "close_code"),
    [("", "unauthenticated", 4401), ("?ticket=forged", "unauthenticated", 4401), ("?token=x", "token_in_url", 4400)],
)
def test_a_websocket_without_a_valid_ticket_is_closed_with_the_reason(token_server, query, error, close_code):
    with connect(token_server.ws_url("telemetry") + query) as websocket:
        message = json.loads(websocket.recv(timeout=10))
        assert message["error"] == error, message
        with pytest.raises(ConnectionClosedError):
            websocket.recv(timeout=10)
        assert websocket.close_code == close_code


def test_live_frames_come_as_jpeg_no_closer_than_the_client_asked_for(token_server):
    """Decimation: at 5 Hz, consecutive frames are at least a fifth of a second apart (less one source period of
    slack); how many frames the engine gets on a loaded machine is its business."""
    with connect(token_server.ws_url("images", "eve")) as websocket:
        websocket.send(json.dumps({"type": "subscribe", "frame_hz": 5, "tiles": False}))
        receive_for(websocket, 0.5)
        frames = [
            (header, jpeg) for header, jpeg in binary_messages(receive_for(websocket, 3.0)) if header["kind"] == "frame"
        ]
        websocket.send(json.dumps({"type": "subscribe", "frame_hz": 0}))
        receive_for(websocket, 0.5)
        after_off = [header for header, _ in binary_messages(receive_for(websocket, 1.0)) if header["kind"] == "frame"]
    gaps_s = np.diff([header["t_acq_s"] for header, _ in frames])
    assert len(frames) >= 5 and gaps_s.min() >= 0.2 - 1.0 / 120.0
    assert after_off == []
    # Each frame says when the server took it (engine time), after its acquisition: the client's own lag.
    assert all(0.0 <= header["t_server_s"] - header["t_acq_s"] < 5.0 for header, _ in frames)
    header, jpeg = frames[-1]
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert image.shape == (header["height"], header["width"]) == (640, 640)


def _mosaic_from_tiles(
    tiles: list[tuple[dict, bytes]], origin_um: tuple[float, float], shape: tuple[int, int]
) -> np.ndarray:
    """The region of the canvas that the exported mosaic covers, painted from the newest version of each tile."""
    newest = {(header["tx"], header["ty"]): (header, jpeg) for header, jpeg in tiles}
    header = next(iter(newest.values()))[0]
    tile_px, um_per_px = header["tile_px"], header["um_per_px"]
    gx0, gy0 = round(origin_um[0] / um_per_px), round(origin_um[1] / um_per_px)
    canvas = np.zeros(shape, np.uint8)
    for (tx, ty), (_, jpeg) in newest.items():
        tile = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        x0, y0 = tx * tile_px - gx0, ty * tile_px - gy0
        xs, ys = slice(max(x0, 0), min(x0 + tile_px, shape[1])), slice(max(y0, 0), min(y0 + tile_px, shape[0]))
        if xs.start < xs.stop and ys.start < ys.stop:
            canvas[ys, xs] = tile[ys.start - y0 : ys.stop - y0, xs.start - x0 : xs.stop - x0]
    return canvas


def test_tiles_stream_the_mosaic_and_a_client_joining_late_gets_all_of_it(token_server, alice):
    plan = {"pattern": "spiral", "diameter_um": 700.0, "speed_um_s": 1000.0}
    with connect(token_server.ws_url("images", "eve"), max_queue=None) as live:
        live.send(json.dumps({"type": "subscribe", "frame_hz": 0}))
        scan = scan_completed(alice, plan)
        received_live = binary_messages(receive_for(live, 1.5))
    scan_id = scan["scan_id"]
    tiff = tifffile.TiffFile(io.BytesIO(alice.get(f"/api/scans/{scan_id}/mosaic.ome.tif").content))
    plane = tiff.ome_metadata.split("<Plane ", 1)[1]
    origin_um = tuple(float(plane.split(f'Position{axis}="', 1)[1].split('"', 1)[0]) for axis in "XY")
    exported = cv2.imdecode(
        np.frombuffer(alice.get(f"/api/scans/{scan_id}/mosaic.png").content, np.uint8), cv2.IMREAD_GRAYSCALE
    )

    with connect(token_server.ws_url("images", "bot"), max_queue=None) as late:
        late.send(json.dumps({"type": "subscribe", "frame_hz": 0}))
        received_late = binary_messages(receive_for(late, 2.0))

    for received in (received_live, received_late):
        resets = [header for header, _ in received if header["kind"] == "mosaic_reset"]
        assert resets and resets[-1]["scan_id"] == scan_id
        tiles = [
            (header, jpeg) for header, jpeg in received if header["kind"] == "tile" and header["scan_id"] == scan_id
        ]
        painted = _mosaic_from_tiles(tiles, origin_um, exported.shape)
        imaged = exported > 0
        difference = np.abs(painted.astype(int) - exported.astype(int))[imaged]
        assert imaged.mean() > 0.5 and np.median(difference) <= 3 and np.mean(difference) < 8
    print("engine failures retried:", ENGINE_FAILURES)


def _small_buffer_socket(port: int) -> socket.socket:
    """A TCP connection with a small receive buffer (set before connecting, so the window stays small): a client
    on a poor link, whose backlog reaches the server after a few frames instead of megabytes."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    return sock


def test_a_slow_client_loses_old_images_and_is_told(token_server):
    sock = _small_buffer_socket(token_server.port)
    with connect(token_server.ws_url("images", "eve"), sock=sock, max_queue=1) as websocket:
        websocket.send(json.dumps({"type": "subscribe", "frame_hz": 30}))
        notices = []
        deadline = time.monotonic() + 15.0
        while not notices and time.monotonic() < deadline:
            time.sleep(0.3)  # the slow client: it reads a message now and then while the frames queue up
            message = websocket.recv(timeout=5.0)
            if isinstance(message, str) and json.loads(message)["type"] == "dropped":
                notices.append(json.loads(message))
    assert notices and notices[0]["frames"] > 0


def _stalled_websocket(port: int, path: str) -> socket.socket:
    """A client that completes the WebSocket handshake and then never reads: a tablet gone to sleep."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    response = b""
    while b"\r\n\r\n" not in response:
        response += sock.recv(1)
    assert response.startswith(b"HTTP/1.1 101"), response
    return sock


def _lateness_window(client, since: dict | None = None) -> dict:
    """The control loop's lateness over its statistics window (the last 10 000 ticks, 10 s), and the fraction of
    ticks missed since the `since` window."""
    timing = state(client)["timing"]
    window = {key: timing[key] for key in ("lateness_p50_us", "lateness_p99_us", "ticks_run", "ticks_missed")}
    if since is not None:
        run, missed = window["ticks_run"] - since["ticks_run"], window["ticks_missed"] - since["ticks_missed"]
        window["missed_fraction"] = missed / (run + missed)
    return window


def test_a_stalled_client_does_not_change_the_control_loop_timing(token_server):
    window_s = 10.5
    with token_server.client("eve") as eve:
        with connect(token_server.ws_url("telemetry", "bot")) as watcher:
            start = _lateness_window(eve)
            time.sleep(window_s)  # a whole statistics window without the stalled clients, for comparison
            before = _lateness_window(eve, start)
            stalled = [
                _stalled_websocket(token_server.port, token_server.ws_path(channel, "eve"))
                for channel in ("images", "telemetry", "state")
            ]
            try:
                receive_for(watcher, 0.2)
                started = time.monotonic()
                samples = []
                while time.monotonic() - started < window_s:
                    samples += [m for m in json_messages(receive_for(watcher, 0.5)) if m["type"] == "telemetry"]
                during = _lateness_window(eve, before)
            finally:
                for sock in stalled:
                    sock.close()
    print(f"lateness before {before}, with stalled clients {during}")
    assert during["lateness_p99_us"] <= 3.0 * before["lateness_p99_us"] + 500.0
    assert during["missed_fraction"] <= max(2.0 * before["missed_fraction"], before["missed_fraction"] + 0.1)
    # Another client was served all along, at the full rate.
    assert (len(samples) - 1) / (samples[-1]["t_s"] - samples[0]["t_s"]) >= 30.0
