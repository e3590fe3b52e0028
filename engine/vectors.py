"""Small conversions of the engine's 2-vectors for records, events and telemetry."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def pair(vector: np.ndarray | Sequence[float]) -> tuple[float, float]:
    """A 2-vector as a pair of plain floats (JSON-ready, and detached from the array it came from)."""
    return float(vector[0]), float(vector[1])
