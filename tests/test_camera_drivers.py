"""The non-simulated cameras: replay of recordings (real-time and as fast as possible), an OpenCV capture device
(a generated video file standing in for a UVC device), GenICam availability errors and the camera configuration."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from pydantic import ValidationError

from drivers.cameras.config import CameraConfig, CameraKind, make_camera
from drivers.cameras.errors import CameraUnavailableError
from drivers.cameras.genicam import GenICamCamera
from drivers.cameras.opencv_camera import OpenCvCamera
from drivers.cameras.replay import ReplayCamera
from drivers.recorded_frames import RecordingError
from engine.clock import RealClock, VirtualClock
from engine.ports import Frame
from waiting import wait_until

FRAME_PX = 64
UM_PER_PX = 0.4
VIDEO_FPS = 100.0
VIDEO_FRAMES = 20
# OpenCV's BGR->grey weights; MJPG compression moves a flat frame's grey level by a few counts at most.
GREY_WEIGHTS_BGR = np.array([0.114, 0.587, 0.299])
MJPG_GREY_TOLERANCE = 4.0


def synthetic_frames(count: int, dtype: type = np.uint16) -> list[np.ndarray]:
    """Frames that differ in every pixel, so a delivered frame identifies its index unambiguously."""
    rows, cols = np.mgrid[0:FRAME_PX, 0:FRAME_PX]
    return [((rows * 3 + cols + k * 37) % 251).astype(dtype) for k in range(count)]


@pytest.fixture()
def tiff_recording(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    """A `sim record`-style recording: frames.tif with meta.json (fps 100) beside it."""
    frames = synthetic_frames(8)
    path = tmp_path / "frames.tif"
    with tifffile.TiffWriter(path) as tif:
        for pixels in frames:
            tif.write(pixels, contiguous=True, photometric="minisblack")
    (tmp_path / "meta.json").write_text(json.dumps({"fps": 100.0, "um_per_px": UM_PER_PX}))
    return path, frames


@pytest.fixture()
def png_folder(tmp_path: Path) -> tuple[Path, list[np.ndarray]]:
    frames = synthetic_frames(5, np.uint8)
    folder = tmp_path / "pngs"
    folder.mkdir()
    for k, pixels in enumerate(frames):
        cv2.imwrite(str(folder / f"frame_{k:03d}.png"), pixels)
    return folder, frames


@pytest.fixture()
def colour_video(tmp_path: Path) -> tuple[Path, list[float]]:
    """A small MJPG .avi of flat colour frames; returns the path and each frame's expected grey level."""
    path = tmp_path / "device.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), VIDEO_FPS, (FRAME_PX, FRAME_PX))
    greys = []
    for k in range(VIDEO_FRAMES):
        bgr = np.array([(k * 11) % 256, (40 + k * 9) % 256, (200 - k * 7) % 256], dtype=np.uint8)
        writer.write(np.broadcast_to(bgr, (FRAME_PX, FRAME_PX, 3)).copy())
        greys.append(float(GREY_WEIGHTS_BGR @ bgr))
    writer.release()
    return path, greys


# ---------------------------------------------------------------------------------------------------- replay


def test_replay_delivers_each_frame_when_due_at_the_recorded_rate(tiff_recording) -> None:
    path, frames = tiff_recording
    clock = VirtualClock(start_s=5.0)
    camera = ReplayCamera(path, UM_PER_PX)
    assert camera.fps == 100.0  # from meta.json
    assert camera.grab(clock.now_s()) is None  # the first grab starts the timing: frame 0 is not exposed yet
    clock.advance(0.009)
    assert camera.grab(clock.now_s()) is None
    clock.advance(0.001)
    first = camera.grab(clock.now_s())
    assert first is not None and first.seq == 0
    assert first.t_acq_s == pytest.approx(5.005)
    assert first.um_per_px == UM_PER_PX
    assert first.pixels.dtype == np.uint16
    np.testing.assert_array_equal(first.pixels, frames[0])
    assert camera.grab(clock.now_s()) is None  # nothing new until the next frame period ends
    for k in (1, 2):
        clock.advance(0.01)
        frame = camera.grab(clock.now_s())
        assert frame is not None and frame.seq == k
        assert frame.t_acq_s == pytest.approx(5.0 + (k + 0.5) / 100.0)
        np.testing.assert_array_equal(frame.pixels, frames[k])
    assert camera.dropped == 0


def test_replay_drops_the_frames_a_slow_caller_missed(tiff_recording) -> None:
    path, frames = tiff_recording
    clock = VirtualClock()
    camera = ReplayCamera(path, UM_PER_PX)
    camera.grab(clock.now_s())
    clock.advance(0.0455)  # frames 0..3 are complete; the caller took none of them
    frame = camera.grab(clock.now_s())
    assert frame is not None and frame.seq == 3
    assert frame.t_acq_s == pytest.approx(0.035)
    np.testing.assert_array_equal(frame.pixels, frames[3])
    assert camera.dropped == 3
    clock.advance(0.0201)  # frames 4 and 5 complete: 4 is dropped
    assert camera.grab(clock.now_s()).seq == 5
    assert camera.dropped == 4


def test_replay_ends_with_the_last_frame_then_none(tiff_recording) -> None:
    path, frames = tiff_recording
    clock = VirtualClock()
    camera = ReplayCamera(path, UM_PER_PX)
    camera.grab(clock.now_s())
    clock.advance(10.0)  # long past the recording's 80 ms
    last = camera.grab(clock.now_s())
    assert last is not None and last.seq == len(frames) - 1
    np.testing.assert_array_equal(last.pixels, frames[-1])
    assert camera.dropped == len(frames) - 1
    assert not camera.finished
    clock.advance(0.01)
    assert camera.grab(clock.now_s()) is None
    assert camera.finished
    assert camera.grab(clock.now_s() + 1.0) is None


def test_replay_as_fast_as_possible_hands_out_every_frame_in_turn(png_folder) -> None:
    folder, frames = png_folder
    camera = ReplayCamera(folder, UM_PER_PX, fps=50.0, realtime=False)
    delivered = [camera.grab(2.0) for _ in frames]  # the same time every call: fast replay ignores it
    assert [frame.seq for frame in delivered] == list(range(len(frames)))
    assert [frame.t_acq_s for frame in delivered] == pytest.approx([2.0 + (k + 0.5) / 50.0 for k in range(5)])
    for frame, pixels in zip(delivered, frames):
        assert frame.pixels.dtype == np.uint8
        np.testing.assert_array_equal(frame.pixels, pixels)
    assert camera.grab(2.0) is None
    assert camera.finished
    assert camera.dropped == 0


def test_replay_of_a_video_runs_at_the_video_rate(colour_video) -> None:
    path, greys = colour_video
    clock = VirtualClock()
    camera = ReplayCamera(path, UM_PER_PX)
    assert camera.fps == VIDEO_FPS
    camera.grab(clock.now_s())
    clock.advance(0.05)  # five frame periods at 100 fps
    frame = camera.grab(clock.now_s())
    assert frame.seq == 4 and frame.pixels.ndim == 2
    assert abs(float(frame.pixels.mean()) - greys[4]) < MJPG_GREY_TOLERANCE


def test_replay_without_a_frame_rate_is_refused_naming_the_recording(png_folder) -> None:
    folder, _ = png_folder
    with pytest.raises(RecordingError, match=r"pngs: no frame rate .*give fps"):
        ReplayCamera(folder, UM_PER_PX)


# ---------------------------------------------------------------------------------------------------- OpenCV


def test_opencv_camera_delivers_newest_grey_frames_once_with_device_timestamps(colour_video) -> None:
    path, greys = colour_video
    clock = RealClock()
    camera = OpenCvCamera(str(path), UM_PER_PX, clock)
    frames: list[Frame] = []
    grabbed_at_s: list[float] = []
    try:
        assert camera.fps == VIDEO_FPS
        deadline_s = clock.now_s() + 10.0
        while not camera.finished and clock.now_s() < deadline_s:
            frame = camera.grab(clock.now_s())
            if frame is None:
                time.sleep(0.001)  # the next poll, as the acquisition loop paces it: every frame is collected
            else:
                frames.append(frame)
                grabbed_at_s.append(clock.now_s())
    finally:
        camera.close()
    assert camera.finished
    assert len(frames) >= 2
    seqs = [frame.seq for frame in frames]
    assert seqs == sorted(set(seqs)) and seqs[-1] == VIDEO_FRAMES - 1
    # The file plays at its rate, as a device would: a frame is never handed out before its time.
    assert grabbed_at_s[-1] - grabbed_at_s[0] >= (seqs[-1] - seqs[0]) / VIDEO_FPS - 1e-3
    for frame in frames:
        assert frame.pixels.shape == (FRAME_PX, FRAME_PX) and frame.pixels.dtype == np.uint8
        assert abs(float(frame.pixels.mean()) - greys[frame.seq]) < MJPG_GREY_TOLERANCE
    # The file's own timestamps, mapped onto the clock at the first frame: exactly one period per frame.
    t0_s = frames[0].t_acq_s - frames[0].seq / VIDEO_FPS
    assert [frame.t_acq_s - t0_s for frame in frames] == pytest.approx([seq / VIDEO_FPS for seq in seqs], abs=1e-6)


def test_opencv_camera_that_cannot_open_names_the_device(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_device.avi"
    with pytest.raises(CameraUnavailableError) as error:
        OpenCvCamera(str(missing), UM_PER_PX, RealClock())
    assert str(error.value) == f"camera '{missing}': cannot be opened by OpenCV"
    with pytest.raises(CameraUnavailableError, match=r"^camera 97: cannot be opened by OpenCV$"):
        OpenCvCamera(97, UM_PER_PX, RealClock())


# ---------------------------------------------------------------------------------------------------- GenICam


def test_genicam_without_its_producer_file_says_which_file(tmp_path: Path) -> None:
    cti = tmp_path / "FLIR_GenTL.cti"
    with pytest.raises(CameraUnavailableError) as error:
        GenICamCamera(cti, UM_PER_PX, RealClock())
    assert str(error.value) == f"GenICam camera: producer file {cti} not found"


def test_genicam_without_harvesters_says_how_to_install_it(tmp_path: Path) -> None:
    cti = tmp_path / "FLIR_GenTL.cti"
    cti.write_bytes(b"\0")
    with pytest.raises(CameraUnavailableError) as error:
        GenICamCamera(cti, UM_PER_PX, RealClock())
    message = str(error.value)
    assert "\n" not in message
    assert message == "GenICam camera: the harvesters package is not installed (pip install 'endoscan[genicam]')"


# ---------------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("data", "field", "message"),
    [
        ({"kind": "replay"}, None, "path is required for camera kind 'replay'"),
        ({"kind": "opencv", "device": 0, "cti_file": "x.cti"}, None, "cti_file does not apply to camera kind 'opencv'"),
        ({"kind": "webcam"}, "kind", "Input should be"),
        ({"kind": "replay", "path": "f.tif", "fsp": 120}, "fsp", "Extra inputs are not permitted"),
        ({"kind": "genicam", "cti_file": "x.cti", "fps": 0}, "fps", "greater than 0"),
        ({"kind": "replay", "path": "f.tif", "um_per_px": -0.4}, "um_per_px", "greater than 0"),
    ],
)
def test_camera_config_errors_name_the_field(data: dict, field: str | None, message: str) -> None:
    with pytest.raises(ValidationError) as error:
        CameraConfig.model_validate(data)
    first = error.value.errors()[0]
    assert first["loc"] == ((field,) if field else ())
    assert message in first["msg"]


def test_make_camera_builds_the_configured_replay_and_opencv_cameras(tiff_recording, colour_video) -> None:
    path, frames = tiff_recording
    replay = make_camera(CameraConfig(kind=CameraKind.REPLAY, path=path, realtime=False), VirtualClock(), 0.75)
    first = replay.grab(0.0)
    assert isinstance(replay, ReplayCamera) and replay.fps == 100.0
    assert first.um_per_px == 0.75  # no um_per_px configured: the probe's scale
    np.testing.assert_array_equal(first.pixels, frames[0])
    video_path, _ = colour_video
    opencv = make_camera(CameraConfig(kind="opencv", device=str(video_path), um_per_px=0.5), RealClock(), 0.75)
    try:
        assert isinstance(opencv, OpenCvCamera) and opencv.fps == VIDEO_FPS
        frame = wait_until(lambda: opencv.grab(0.0), 5.0, "the video's first frame")
        assert frame.um_per_px == 0.5
    finally:
        opencv.close()
    with pytest.raises(ValueError, match="simulated instrument"):
        make_camera(CameraConfig(), VirtualClock(), 0.75)
