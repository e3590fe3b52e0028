"""How the probe's images sit in the drive frame: the rotation phi and scale L of engine.servo.ImageToDrive, per probe.

phi changes every time the probe is loaded into the scanner (it can turn in the tube), so it is measured at the start
of each session; L, drive um per mosaic um, is a property of the probe and stays close to 1 when the mosaic is in um.
The paper measured phi by repeating linear x scans and adjusting phi by hand until the scan lay along the mosaic's x
axis. Here it is fitted instead: each repeat gives pairs (commanded drive displacement, mosaic displacement) from the
start of the scan, and the least-squares rotation and scale between them (2-D Procrustes / Umeyama without the
translation, closed form with complex numbers) give phi and L, the residual, and the spread of phi between repeats
as a confidence figure. Scans along y
may be added: the fit uses every pair. Calibrate on a rigid target (the grid phantom, lens tissue): on deforming
tissue the drag shortens every scan and would enter L.

Calibrations are saved as JSON (never pickle), one file per calibration, and the newest file for a probe in the
calibration directory is the one loaded at start-up (find_probe_calibration).
"""

from __future__ import annotations

import json
import logging
import math
import re
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike
from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, ValidationError

from engine.bundle_calibration import BundleCalibration, BundleCalibrationError
from engine.config import validation_error_line
from engine.json_files import read_json_document
from engine.servo import ImageToDrive

logger = logging.getLogger(__name__)

CALIBRATION_FORMAT = "endoscan.probe_calibration"
CALIBRATION_FORMAT_VERSION = 1

_PROBE_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")
_MIN_MOTION_UM = 1.0
_MAX_SCALE = 100.0


class ProbeCalibrationError(ValueError):
    """A fit that cannot be made, or a calibration file that cannot be used; the message names the problem."""


@dataclass(frozen=True, slots=True)
class ProbeCalibrationFit:
    """The fitted mapping and how well the data support it.

    residual_um: RMS distance (drive um) between each commanded displacement and the fitted mapping of the measured
    one; repeat_spread_deg: sample standard deviation of phi fitted to each repeat on its own (None with a single
    repeat); samples and repeats: how much data went in.
    """

    phi_deg: float
    scale: float
    residual_um: float
    repeat_spread_deg: float | None
    samples: int
    repeats: int

    def image_to_drive(self) -> ImageToDrive:
        return ImageToDrive(self.scale, math.radians(self.phi_deg))


def _pairs(values: ArrayLike, name: str) -> np.ndarray:
    array = np.asarray(values, dtype=float)
    if array.ndim != 2 or array.shape[1] != 2:
        raise ProbeCalibrationError(f"{name} must have shape (N, 2), got {array.shape}")
    if not np.isfinite(array).all():
        raise ProbeCalibrationError(f"{name} contains NaN or infinite values")
    return array


def _similarity(drive: np.ndarray, image: np.ndarray, what: str) -> complex:
    """a = L exp(-i phi) of drive = a * image, fitted as image = drive / a by least squares through the origin.

    The commanded drive displacement is exact and the mosaic's carries the registration noise, so the noisy side is
    the one regressed (the other way round would bias L by the noise).
    """
    d = drive[:, 0] + 1j * drive[:, 1]
    z = image[:, 0] + 1j * image[:, 1]
    motion = float(np.sum(np.abs(d) ** 2))
    if motion < _MIN_MOTION_UM**2:
        raise ProbeCalibrationError(f"{what}: the commanded drive displacements do not move: nothing to fit")
    b = complex(np.sum(np.conj(d) * z)) / motion
    if abs(b) < 1.0 / _MAX_SCALE:
        raise ProbeCalibrationError(
            f"{what}: the mosaic displacements stay (nearly) zero: the mosaic did not follow the scan"
        )
    return 1.0 / b


def fit_image_to_drive(
    drive_um: ArrayLike, image_um: ArrayLike, repeat: ArrayLike | None = None
) -> ProbeCalibrationFit:
    """Fit phi and L of ImageToDrive to pairs of commanded drive and measured mosaic displacements (N, 2), in um.

    Both are displacements from the start of the scan each pair belongs to. repeat (N,) labels that scan, when each
    contributes several pairs along its path: every repeat then gets an offset of its own, fitted away, because the
    mosaic's position at the scan start carries registration error too (1 um of it on an 800 um scan would tilt that
    repeat's phi by about 0.1 deg), and the spread of phi between repeats is reported. Without repeat the pairs are
    taken as displacements from one exact origin (the end points of out-and-back legs, say) and fitted through it.
    """
    drive = _pairs(drive_um, "drive_um")
    image = _pairs(image_um, "image_um")
    if drive.shape != image.shape:
        raise ProbeCalibrationError(f"drive_um and image_um must pair up, got {drive.shape} and {image.shape}")
    labels = np.zeros(len(drive), dtype=int) if repeat is None else np.asarray(repeat)
    if labels.shape != (len(drive),):
        raise ProbeCalibrationError(f"repeat must label each of the {len(drive)} pairs, got shape {labels.shape}")
    repeats = np.unique(labels).tolist()
    if repeat is not None:
        drive, image = drive.copy(), image.copy()
        for r in repeats:
            group = labels == r
            if group.sum() < 2:
                raise ProbeCalibrationError(f"repeat {r!r} has {int(group.sum())} pair; a repeat needs at least 2")
            drive[group] -= drive[group].mean(axis=0)
            image[group] -= image[group].mean(axis=0)
    a = _similarity(drive, image, "all pairs")
    mapping = ImageToDrive(abs(a), -math.atan2(a.imag, a.real))
    residual_um = float(np.sqrt(np.mean(np.sum((mapping.to_drive(image) - drive) ** 2, axis=1))))
    spread_deg = None
    if len(repeats) > 1:
        phis_rad = [
            -np.angle(_similarity(drive[labels == r], image[labels == r], f"repeat {r!r}") / a) for r in repeats
        ]
        spread_deg = float(np.degrees(np.std(phis_rad, ddof=1)))
    return ProbeCalibrationFit(
        phi_deg=math.degrees(mapping.phi_rad),
        scale=mapping.scale,
        residual_um=residual_um,
        repeat_spread_deg=spread_deg,
        samples=len(drive),
        repeats=len(repeats),
    )


# --- the saved calibration ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ProbeCalibration:
    """What is known about one probe in the scanner, as saved and loaded at start-up.

    phi_deg and scale are the mapping in use (normally the fit's). background_file names the darkfield background
    image recorded with it (relative paths are relative to the calibration file's directory); bundle is the bundle
    geometry measured with it; fit holds the fit's figures when the mapping came from one.
    """

    probe: str
    created_utc: datetime
    phi_deg: float
    scale: float
    background_file: str | None = None
    bundle: BundleCalibration | None = None
    fit: ProbeCalibrationFit | None = None

    def __post_init__(self) -> None:
        if not _PROBE_NAME.match(self.probe):
            raise ProbeCalibrationError(f"probe must be a name of letters, digits, '_', '.' or '-', got {self.probe!r}")
        if self.created_utc.tzinfo is None:
            raise ProbeCalibrationError("created_utc must carry a time zone (UTC)")
        object.__setattr__(self, "created_utc", self.created_utc.astimezone(UTC))
        if not (math.isfinite(self.phi_deg) and -180.0 <= self.phi_deg <= 180.0):
            raise ProbeCalibrationError(f"phi_deg must be within -180..180, got {self.phi_deg!r}")
        if not (math.isfinite(self.scale) and 0.0 < self.scale <= _MAX_SCALE):
            raise ProbeCalibrationError(f"scale must be within (0, {_MAX_SCALE:g}], got {self.scale!r}")

    @classmethod
    def from_fit(
        cls,
        probe: str,
        fit: ProbeCalibrationFit,
        created_utc: datetime | None = None,
        background_file: str | None = None,
        bundle: BundleCalibration | None = None,
    ) -> ProbeCalibration:
        return cls(
            probe=probe,
            created_utc=created_utc or datetime.now(UTC),
            phi_deg=fit.phi_deg,
            scale=fit.scale,
            background_file=background_file,
            bundle=bundle,
            fit=fit,
        )

    def image_to_drive(self) -> ImageToDrive:
        return ImageToDrive(self.scale, math.radians(self.phi_deg))

    @property
    def file_name(self) -> str:
        """probe_YYYYmmddTHHMMSSZ.json: sorts by date, one file per calibration."""
        return f"{self.probe}_{self.created_utc:%Y%m%dT%H%M%SZ}.json"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class _BundleDocument(_Strict):
    center_x_px: float = Field(allow_inf_nan=False)
    center_y_px: float = Field(allow_inf_nan=False)
    radius_px: float = Field(gt=0, allow_inf_nan=False)
    core_spacing_px: float = Field(gt=0, allow_inf_nan=False)
    image_rows: int = Field(gt=0)
    image_cols: int = Field(gt=0)
    edge_fit_rms_px: float = Field(ge=0, allow_inf_nan=False)


class _FitDocument(_Strict):
    phi_deg: float = Field(ge=-180, le=180)
    scale: float = Field(gt=0, le=_MAX_SCALE)
    residual_um: float = Field(ge=0, allow_inf_nan=False)
    repeat_spread_deg: float | None = Field(ge=0, allow_inf_nan=False)
    samples: int = Field(ge=2)
    repeats: int = Field(ge=1)


class _CalibrationDocument(_Strict):
    """The JSON document, checked strictly: a misspelt or missing key is an error, not a silent default."""

    format: Literal["endoscan.probe_calibration"]
    format_version: Literal[1]
    probe: str = Field(pattern=_PROBE_NAME.pattern)
    created_utc: AwareDatetime
    phi_deg: float = Field(ge=-180, le=180)
    scale: float = Field(gt=0, le=_MAX_SCALE)
    background_file: str | None
    bundle: _BundleDocument | None
    fit: _FitDocument | None


def save_probe_calibration(calibration: ProbeCalibration, path: Path | str) -> Path:
    """Write the calibration as JSON to path, or into path / calibration.file_name when path is a directory.

    Format (version 1), one object; lengths in um or camera px as named, x = column, y = row:
        {"format": "endoscan.probe_calibration", "format_version": 1, "probe": str,
         "created_utc": "YYYY-mm-ddTHH:MM:SSZ", "phi_deg": float, "scale": float, "background_file": str | null,
         "bundle": {"center_x_px", "center_y_px", "radius_px", "core_spacing_px", "image_rows", "image_cols",
                    "edge_fit_rms_px"} | null,
         "fit": {"phi_deg", "scale", "residual_um", "repeat_spread_deg" (float | null), "samples", "repeats"} | null}
    Returns the file written.
    """
    target = Path(path)
    if target.is_dir():
        target = target / calibration.file_name
    bundle = calibration.bundle
    document = {
        "format": CALIBRATION_FORMAT,
        "format_version": CALIBRATION_FORMAT_VERSION,
        "probe": calibration.probe,
        "created_utc": calibration.created_utc.isoformat().replace("+00:00", "Z"),
        "phi_deg": calibration.phi_deg,
        "scale": calibration.scale,
        "background_file": calibration.background_file,
        "bundle": None
        if bundle is None
        else {
            "center_x_px": bundle.center_px[0],
            "center_y_px": bundle.center_px[1],
            "radius_px": bundle.radius_px,
            "core_spacing_px": bundle.core_spacing_px,
            "image_rows": bundle.image_shape[0],
            "image_cols": bundle.image_shape[1],
            "edge_fit_rms_px": bundle.edge_fit_rms_px,
        },
        "fit": None
        if calibration.fit is None
        else {
            "phi_deg": calibration.fit.phi_deg,
            "scale": calibration.fit.scale,
            "residual_um": calibration.fit.residual_um,
            "repeat_spread_deg": calibration.fit.repeat_spread_deg,
            "samples": calibration.fit.samples,
            "repeats": calibration.fit.repeats,
        },
    }
    target.write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    return target


def _parse(source: Path, text: str, data: object) -> ProbeCalibration:
    if not isinstance(data, dict):
        raise ProbeCalibrationError(f"{source}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != CALIBRATION_FORMAT:
        raise ProbeCalibrationError(f"{source}: format: expected {CALIBRATION_FORMAT!r}, got {data.get('format')!r}")
    if data.get("format_version") != CALIBRATION_FORMAT_VERSION:
        raise ProbeCalibrationError(
            f"{source}: format_version: expected {CALIBRATION_FORMAT_VERSION}, got {data.get('format_version')!r}"
        )
    try:
        document = _CalibrationDocument.model_validate_json(text)
    except ValidationError as error:
        raise ProbeCalibrationError(f"{source}: {validation_error_line(error)}") from None
    try:
        bundle = (
            None
            if document.bundle is None
            else BundleCalibration(
                center_px=(document.bundle.center_x_px, document.bundle.center_y_px),
                radius_px=document.bundle.radius_px,
                core_spacing_px=document.bundle.core_spacing_px,
                image_shape=(document.bundle.image_rows, document.bundle.image_cols),
                edge_fit_rms_px=document.bundle.edge_fit_rms_px,
            )
        )
    except BundleCalibrationError as error:
        raise ProbeCalibrationError(f"{source}: bundle: {error}") from None
    fit = None if document.fit is None else ProbeCalibrationFit(**document.fit.model_dump())
    return ProbeCalibration(
        probe=document.probe,
        created_utc=document.created_utc,
        phi_deg=document.phi_deg,
        scale=document.scale,
        background_file=document.background_file,
        bundle=bundle,
        fit=fit,
    )


def load_probe_calibration(path: Path | str) -> ProbeCalibration:
    """Read a file written by save_probe_calibration; any problem raises ProbeCalibrationError naming file and key."""
    source = Path(path)
    text, data = read_json_document(source, ProbeCalibrationError)
    return _parse(source, text, data)


def find_probe_calibration(directory: Path | str, probe: str) -> ProbeCalibration:
    """The newest calibration (by created_utc) of probe among the *.json files in directory.

    JSON documents of other formats (bundle calibrations, plans) are passed over; a file that is not JSON, or that
    claims to be a probe calibration and is malformed, is an error naming it: a broken calibration should be seen,
    not silently replaced by an older one.
    """
    folder = Path(directory)
    if not folder.is_dir():
        raise ProbeCalibrationError(f"{folder}: calibration directory not found")
    found: list[ProbeCalibration] = []
    for source in sorted(folder.glob("*.json")):
        text, data = read_json_document(source, ProbeCalibrationError)
        if not (isinstance(data, dict) and data.get("format") == CALIBRATION_FORMAT):
            logger.debug("%s: not a probe calibration, passed over", source)
            continue
        calibration = _parse(source, text, data)
        if calibration.probe == probe:
            found.append(calibration)
    if not found:
        raise ProbeCalibrationError(f"{folder}: no calibration for probe {probe!r}")
    return max(found, key=lambda calibration: calibration.created_utc)
