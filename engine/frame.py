"""The unit of data a camera delivers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera frame with the metadata every consumer needs.

    pixels: 2-D (rows, columns) uint8 or uint16 as the camera delivers it, row 0 at the top (image y down).
    t_acq_s: acquisition time (middle of the exposure) on the instrument's clock.
    um_per_px: size on the tissue of one camera pixel.
    """

    seq: int
    t_acq_s: float
    pixels: np.ndarray
    um_per_px: float
