"""A GenICam camera (USB3 Vision / GigE Vision, such as the instrument's Point Grey Flea3) through harvesters.

harvesters is an optional extra (`pip install 'endoscan[genicam]'`) and talks to the camera through the vendor's
GenTL producer (a .cti file), so both are looked for only when a GenICam camera is asked for, and a missing one is a
one-line CameraUnavailableError rather than an import failure at start-up.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from drivers.cameras.errors import CameraUnavailableError
from engine.clock import Clock
from engine.ports import Frame

log = logging.getLogger(__name__)


def _harvester_class() -> Any:
    """harvesters' Harvester class, imported on first use (an optional extra); Any, as harvesters is untyped."""
    try:
        from harvesters.core import Harvester
    except ImportError:
        raise CameraUnavailableError(
            "GenICam camera: the harvesters package is not installed (pip install 'endoscan[genicam]')"
        ) from None
    return Harvester


class GenICamCamera:
    """The newest frame of the first camera the GenTL producer finds, stamped on the engine clock.

    The stream runs in GenTL's NewestOnly buffer mode, so the transport layer itself drops the frames the engine did
    not take in time and grab() never returns a stale one; seq counts the frames handed out. The device timestamp is
    mapped onto the engine clock at the first frame.
    """

    def __init__(self, cti_file: Path | str, um_per_px: float, clock: Clock, fps: float | None = None) -> None:
        if um_per_px <= 0:
            raise ValueError(f"um_per_px must be positive, got {um_per_px}")
        cti_path = Path(cti_file)
        if not cti_path.is_file():
            raise CameraUnavailableError(f"GenICam camera: producer file {cti_path} not found")
        harvester_class = _harvester_class()
        self._harvester = harvester_class()
        self._harvester.add_file(str(cti_path))
        self._harvester.update()
        if not self._harvester.device_info_list:
            self._harvester.reset()
            raise CameraUnavailableError(f"GenICam camera: producer {cti_path} finds no camera")
        self._acquirer = self._harvester.create(0)
        node_map = self._acquirer.remote_device.node_map
        if fps is not None:
            node_map.AcquisitionFrameRateEnable.value = True
            node_map.AcquisitionFrameRate.value = fps
        self._fps = float(node_map.AcquisitionFrameRate.value)
        self._acquirer.data_streams[0].node_map.StreamBufferHandlingMode.value = "NewestOnly"
        self._um_per_px = um_per_px
        self._clock = clock
        self._offset_s: float | None = None
        self._next_seq = 0
        self._acquirer.start()
        log.info("GenICam camera %s started at %.1f fps", self._harvester.device_info_list[0], self._fps)

    @property
    def fps(self) -> float:
        return self._fps

    def grab(self, t_s: float) -> Frame | None:
        buffer = self._acquirer.try_fetch(timeout=0.0)
        if buffer is None:
            return None
        with buffer:
            component = buffer.payload.components[0]
            pixels = np.array(component.data, copy=True).reshape(component.height, component.width)
            device_s = buffer.timestamp_ns * 1e-9
        if self._offset_s is None:
            self._offset_s = self._clock.now_s() - device_s
        seq = self._next_seq
        self._next_seq += 1
        return Frame(seq=seq, t_acq_s=device_s + self._offset_s, pixels=pixels, um_per_px=self._um_per_px)

    def close(self) -> None:
        """Stop acquisition and release the camera and the producer."""
        self._acquirer.stop()
        self._acquirer.destroy()
        self._harvester.reset()
