"""Helpers for the engine tests: simulated sessions, devices that fail on demand, and ground-truth frame mapping.

The engine tests drive a real Engine on the simulated instrument (endoscan.procedures) on a VirtualClock. The devices
the engine holds are replaced, where a test needs it, by thin wrappers with the same interfaces: one records every
analog output write, one raises (fake_devices.DeviceFailure) when told to. The engine cannot tell them from the
simulated devices. Tests where the simulated instrument is not the point use fake_devices alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from endoscan.configuration import EndoscanConfig, parse_config
from endoscan.session import InstrumentSession
from engine.instrument_state import Decision, InstrumentState
from engine.ports import AnalogOut, Camera, Frame
from engine.scan_record import ScanRecord
from engine.trajectory import ScanPlan, parse_plan
from fake_devices import DeviceFailure
from sim_recordings import image_to_drive

S = InstrumentState


def with_fields(config: EndoscanConfig, section: str, **fields: Any) -> EndoscanConfig:
    """A copy of config with some fields of one top-level section replaced, validated like a loaded file."""
    data = config.model_dump(mode="json")
    data[section].update(fields)
    return parse_config(data, source="test")


def spiral(diameter_um: float, servo: bool = True, speed_um_s: float = 1000.0, **fields: float) -> ScanPlan:
    return parse_plan(
        {"pattern": "spiral", "diameter_um": diameter_um, "speed_um_s": speed_um_s, "servo": servo, **fields}
    )


@dataclass
class RecordingAnalogOut:
    """An AnalogOut that passes every write to the real one and keeps (t_s, v1, v2); can be told to raise."""

    inner: AnalogOut
    writes: list[tuple[float, float, float]] = field(default_factory=list)
    fail_with: str | None = None

    def write_v(self, v1_v: float, v2_v: float, t_s: float) -> None:
        if self.fail_with is not None:
            raise DeviceFailure(self.fail_with)
        self.inner.write_v(v1_v, v2_v, t_s)
        self.writes.append((t_s, v1_v, v2_v))

    def writes_after(self, t_s: float) -> np.ndarray:
        data = np.array(self.writes, dtype=float).reshape(-1, 3)
        return data[data[:, 0] > t_s]


@dataclass
class FailingCamera:
    """A Camera that passes frames through until told to raise, or to withhold them (withholding: no frame at all,
    as from a computer too busy to hand them over; the first grab after is the camera's newest)."""

    inner: Camera
    fail_with: str | None = None
    withholding: bool = False

    @property
    def fps(self) -> float:
        return self.inner.fps

    def grab(self, t_s: float) -> Frame | None:
        if self.fail_with is not None:
            raise DeviceFailure(self.fail_with)
        frame = self.inner.grab(t_s)
        return None if self.withholding else frame


def recover(session: InstrumentSession) -> None:
    """Bring a session back to ready from wherever a previous test left it (fault, e-stop, a scan, armed)."""
    engine = session.engine
    current = engine.state.current
    if current in (S.fault, S.estop):
        session.require(engine.reset(source="test"), "reset")
    if engine.state.current is S.idle:
        session.require(engine.power_on(source="test"), "power on")
    elif engine.state.current in (S.scanning, S.paused, S.moving_to_target):
        session.require(engine.abort_scan(source="test"), "abort")
    elif engine.state.current is S.laser_armed:
        session.require(engine.disarm_laser(source="test"), "disarm")
    session.wait(session.ready, 15.0, "recover to ready")


def run_until_running(session: InstrumentSession, plan: ScanPlan) -> ScanRecord:
    """Start a scan and let it get past its approach: the scan is running when this returns."""
    decision, record = session.engine.start_scan(plan, source="test")
    session.require(decision, "scan")
    assert record is not None
    session.wait(lambda: record.status.value == "running", 10.0, "scan approach")
    return record


def snapshot(session: InstrumentSession) -> tuple[InstrumentState, InstrumentState, int | None, str | None, int]:
    """What a refused command must leave unchanged: state, desired state, the current scan, its status, scans."""
    engine = session.engine
    scan = engine.current_scan
    return (
        engine.state.current,
        engine.state.desired,
        None if scan is None else scan.scan_id,
        None if scan is None else scan.status.value,
        len(engine.scans),
    )


def assert_refused_naming_state(decision: Decision, state: InstrumentState) -> None:
    assert not decision.accepted, decision
    assert decision.reason is not None and state.value in decision.reason, decision.reason


# -------------------------------------------------------------------------------------------- frames and truth


def truth_at(record: ScanRecord, truth_um: np.ndarray, t_s: float) -> np.ndarray:
    """The true probe-on-tissue position at t_s, interpolated in run_scan's truth (one row per control sample)."""
    times = record.sample_array()[: truth_um.shape[0], 0]
    return np.array([np.interp(t_s, times, truth_um[:, 0]), np.interp(t_s, times, truth_um[:, 1])])


def mosaic_to_tissue(record: ScanRecord, truth_um: np.ndarray, phi_deg: float):
    """The map from the session's mosaic frame to the tissue's material frame (um), anchored at the scan's first
    accepted frame: that frame's estimate and the probe's true tissue position at its time are the same point,
    and the mosaic is rotated from the tissue axes by the optics' phi (tissue = R(phi) mosaic, the drive frame's
    relation, since the tissue frame shares the drive axes). The mosaic's um are the probe's optical um."""
    first = next(e for e in record.estimates if e.accepted)
    anchor_mosaic = np.asarray(first.position_um)
    anchor_tissue = truth_at(record, truth_um, first.t_s)

    def to_tissue(point_mosaic_um: np.ndarray) -> np.ndarray:
        relative = np.asarray(point_mosaic_um, dtype=float) - anchor_mosaic
        return anchor_tissue + image_to_drive(relative[None, :], phi_deg)[0]

    return to_tissue


def darkest_blob_centre_um(record: ScanRecord, near_um: np.ndarray, radius_um: float, blob_um: float) -> np.ndarray:
    """Centre (mosaic frame, um) of the darkest blob of about blob_um across within radius_um of near_um.

    The mosaic region is smoothed with a disc the size of the spot (a matched filter for a dark disc on bright
    tissue, blind to the cells' smaller dark nuclei), the minimum is taken, then refined as the intensity-weighted
    centroid of the pixels darker than the midpoint between that minimum and the region's median.
    """
    x, y = float(near_um[0]), float(near_um[1])
    image, origin_um, um_per_px = record.mosaic.render((x - radius_um, y - radius_um, x + radius_um, y + radius_um))
    valid = np.isfinite(image)
    filled = np.where(valid, image, np.nanmedian(image)).astype(np.float32)
    kernel_px = max(3, int(round(blob_um / um_per_px)) | 1)
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kernel_px, kernel_px)).astype(np.float32)
    disc /= disc.sum()
    smooth = cv2.filter2D(filled, -1, disc, borderType=cv2.BORDER_REPLICATE)
    smooth[~valid] = np.inf
    row, col = np.unravel_index(int(np.argmin(smooth)), smooth.shape)
    level = 0.5 * (float(smooth[row, col]) + float(np.median(filled[valid])))
    dark = valid & (smooth < level)
    count, labels = cv2.connectedComponents(dark.astype(np.uint8))
    blob = labels == labels[row, col]
    weights = (level - smooth[blob]).astype(float)
    rows, cols = np.nonzero(blob)
    centre_px = np.array([np.average(cols, weights=weights), np.average(rows, weights=weights)])
    return np.asarray(origin_um) + centre_px * um_per_px


def covered_diameter_um(points_um: np.ndarray) -> float:
    """Diameter of a path about its first point: twice the largest distance from it (spirals start at the centre)."""
    relative = points_um - points_um[0]
    return float(2.0 * np.max(np.hypot(relative[:, 0], relative[:, 1])))
