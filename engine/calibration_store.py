"""A directory of probe calibrations: the newest of a probe is loaded at start-up, a new one saved when made.

Each calibration is a JSON file (engine.probe_calibration: phi, the fit, the bundle) named by probe and date, with
the darkfield background beside it as a TIFF when it was captured, so a session can skip both the darkfield and the
phi scans. The engine only installs what is loaded here; this module does the file I/O.
"""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import tifffile

from engine.bundle_calibration import BundleCalibration
from engine.probe_calibration import ProbeCalibration, find_probe_calibration, save_probe_calibration


class CalibrationStore:
    """The calibrations of one probe in one directory (created on the first save)."""

    def __init__(self, directory: Path, probe: str) -> None:
        self.directory = directory
        self.probe = probe

    def load_newest(self) -> tuple[ProbeCalibration, np.ndarray | None] | None:
        """The newest calibration of the probe and its background (None if it has none), or None if there is none."""
        directory = self.directory
        if not directory.is_dir() or not any(directory.glob(f"{self.probe}_*.json")):
            return None
        calibration = find_probe_calibration(directory, self.probe)
        background = None
        if calibration.background_file is not None:
            background = tifffile.imread(directory / calibration.background_file)
        return calibration, background

    def save(
        self, calibration: ProbeCalibration, background: np.ndarray | None, bundle: BundleCalibration | None
    ) -> tuple[ProbeCalibration, Path]:
        """Save calibration, stamped now, with the bundle and (when given) the background beside it; returns the
        calibration as saved and its file."""
        directory = self.directory
        directory.mkdir(parents=True, exist_ok=True)
        created = datetime.now(UTC)
        background_file = None
        if background is not None:
            background_file = f"{self.probe}_{created:%Y%m%dT%H%M%SZ}_background.tif"
            tifffile.imwrite(directory / background_file, background, photometric="minisblack")
        saved = replace(calibration, created_utc=created, background_file=background_file, bundle=bundle)
        return saved, save_probe_calibration(saved, directory)
