"""The image pipeline in a process of its own, for live runs.

Live, the 1 kHz control loop and the per-frame pipeline (imaging, registration: about a millisecond of Python and
OpenCV per frame) would share one interpreter lock, so each delays the other. ProcessMosaicker keeps the Mosaicker's
interface but runs it in a worker process: the acquisition thread copies the raw frame into shared memory, sends a
short message and waits on a pipe (holding no lock) for the estimate, which the worker sends as soon as it has
registered the frame; then (at finish_insert(), once the servo has the estimate) for an inserted frame's processed
working image, which it inserts into the engine's own copy of the mosaic (what scans keep and export). The worker
keeps its own mosaic too, for relocalising after a gap. On a VirtualClock the engine uses the in-process Mosaicker, so
runs stay deterministic.
"""

from __future__ import annotations

import multiprocessing as mp
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from typing import Literal

import numpy as np

from engine.child_process import StopMessage, stop_worker
from engine.imaging import ImagingPipeline
from engine.json_types import JsonDict
from engine.mosaic import Mosaic
from engine.mosaicker import FrameEstimate, Mosaicker, MosaickerConfig
from engine.ports import Frame

_REPLY_TIMEOUT_S = 5.0

_FrameMessage = tuple[Literal["frame"], int, float, float, str, tuple[int, ...], tuple[float, float] | None, bool]
"""A frame in shared memory: seq, t_acq_s, um_per_px, dtype, shape, commanded shift, insert."""
_ToWorker = _FrameMessage | tuple[Literal["new_mosaic"]] | StopMessage
_FromWorker = Literal["ready"] | FrameEstimate | str | np.ndarray | None
"""ready once; then per frame its estimate (or the error as a string), then its working image (None if not inserted)."""


class VisionProcessError(RuntimeError):
    """The image pipeline's worker process failed or stopped answering."""


class ProcessMosaicker:
    """A Mosaicker whose work happens in a worker process; see the module docstring."""

    def __init__(
        self,
        pipeline: ImagingPipeline,
        background: np.ndarray,
        um_per_camera_px: float,
        config: MosaickerConfig | None = None,
    ) -> None:
        self.config = config or MosaickerConfig()
        self._mask = pipeline.mask
        self.um_per_px = pipeline.um_per_working_px(um_per_camera_px)
        self.mosaic = self._fresh_mosaic()
        self._awaiting_image: FrameEstimate | None = None
        shape = pipeline.calibration.image_shape
        self._frame_memory = shared_memory.SharedMemory(create=True, size=int(np.prod(shape)) * 2)
        self._shape = shape
        context = mp.get_context("spawn")
        self._connection: Connection[_ToWorker, _FromWorker]
        self._connection, child_end = context.Pipe()
        self._process = context.Process(
            target=_worker_main,
            name="endoscan-vision",
            daemon=True,
            args=(
                background,
                um_per_camera_px,
                self.config.model_dump(mode="json"),
                self._frame_memory.name,
                child_end,
            ),
        )
        self._process.start()
        if not self._connection.poll(30.0) or self._connection.recv() != "ready":
            self.close()
            raise VisionProcessError("the image pipeline's worker process did not start")

    def _fresh_mosaic(self) -> Mosaic:
        return Mosaic(self.um_per_px, tile_px=self.config.tile_px, mode=self.config.insert_mode)

    def new_mosaic(self) -> Mosaic:
        self.finish_insert()
        self._connection.send(("new_mosaic",))
        self.mosaic = self._fresh_mosaic()
        return self.mosaic

    def add(
        self,
        frame: Frame,
        commanded_shift_um: tuple[float, float] | None = None,
        insert: bool = True,
        *,
        defer_insert: bool = False,
    ) -> FrameEstimate:
        self.finish_insert()
        pixels = frame.pixels
        view = np.ndarray(pixels.shape, dtype=pixels.dtype, buffer=self._frame_memory.buf)
        view[...] = pixels
        shift = None if commanded_shift_um is None else (float(commanded_shift_um[0]), float(commanded_shift_um[1]))
        self._connection.send(
            ("frame", frame.seq, frame.t_acq_s, frame.um_per_px, pixels.dtype.str, pixels.shape, shift, insert)
        )
        estimate = self._reply()
        if isinstance(estimate, str):
            raise VisionProcessError(estimate)
        if not isinstance(estimate, FrameEstimate):
            raise VisionProcessError(f"the image pipeline sent {type(estimate).__name__} for a frame's estimate")
        self._awaiting_image = estimate
        if not defer_insert:
            self.finish_insert()
        return estimate

    def finish_insert(self) -> bool:
        """Take the worker's working image of the last frame (sent after its estimate) into this mosaic, if it was
        inserted there; whether it was."""
        estimate, self._awaiting_image = self._awaiting_image, None
        if estimate is None:
            return False
        image = self._reply()
        if image is None:
            return False
        if not isinstance(image, np.ndarray):
            raise VisionProcessError(f"the image pipeline sent {type(image).__name__} for a frame's working image")
        self.mosaic.insert(image, self._mask, estimate.position_um, seq=estimate.seq)
        return True

    def _reply(self) -> _FromWorker:
        if not self._connection.poll(_REPLY_TIMEOUT_S):
            raise VisionProcessError(f"the image pipeline did not answer within {_REPLY_TIMEOUT_S:g} s")
        return self._connection.recv()

    def close(self) -> None:
        stop_worker(self._process, self._connection)
        self._frame_memory.close()
        self._frame_memory.unlink()


def _worker_main(
    background: np.ndarray,
    um_per_camera_px: float,
    config_data: JsonDict,
    frame_memory_name: str,
    connection: Connection[_FromWorker, _ToWorker],
) -> None:
    """The worker: the same pipeline and Mosaicker the engine would run in-process."""
    import cv2

    from engine.bundle_calibration import calibrate_bundle

    cv2.setNumThreads(1)
    pipeline = ImagingPipeline(calibrate_bundle(background), background=background)
    mosaicker = Mosaicker(pipeline, um_per_camera_px, MosaickerConfig.model_validate(config_data))
    memory = shared_memory.SharedMemory(name=frame_memory_name)
    connection.send("ready")
    try:
        while True:
            message = connection.recv()
            if message[0] == "stop":
                break
            if message[0] == "new_mosaic":
                mosaicker.new_mosaic()
                continue
            _, seq, t_acq_s, um_per_px, dtype, shape, shift, insert = message
            pixels = np.ndarray(shape, dtype=np.dtype(dtype), buffer=memory.buf).copy()
            try:
                estimate = mosaicker.add(Frame(seq, t_acq_s, pixels, um_per_px), shift, insert, defer_insert=True)
            except Exception as error:  # reported to the engine, which faults with it
                connection.send(f"image pipeline: {error}")
                continue
            connection.send(estimate)  # first: the servo waits for it, not for the mosaic
            connection.send(mosaicker.last_processed if mosaicker.finish_insert() else None)
    except (EOFError, OSError):
        pass
    finally:
        memory.close()
