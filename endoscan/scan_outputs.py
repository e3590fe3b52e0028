"""What a headless scan writes: the mosaic (OME-TIFF and PNG), the trajectory with the simulator's true path, the
events and the summary, with the simulation's error metrics (how the probe's true path compares with the plan)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from endoscan.session import InstrumentSession
from engine.mosaic_export import write_ome_tiff, write_png
from engine.scan_record import ScanRecord, write_trajectory_csv


def scan_metrics(record: ScanRecord, truth_um: np.ndarray, fov_um: float) -> dict:
    """Simulation error metrics of one scan: how the probe's true path over the tissue compares with the plan."""
    data = record.sample_array()
    if data.shape[0] == 0 or truth_um.shape[0] == 0:
        return {}
    n = min(data.shape[0], truth_um.shape[0])
    planned = data[:n, 1:3] - data[0, 1:3]
    true = truth_um[:n] - truth_um[0]
    error = np.linalg.norm(true - planned, axis=1)
    estimated = data[:n, 5:7]
    finite = np.isfinite(estimated).all(axis=1)
    est_error = None
    if finite.any():
        first = int(np.flatnonzero(finite)[0])
        est_rel = estimated[finite] - estimated[first]
        est_error = float(np.sqrt(np.mean(np.sum((est_rel - (true[finite] - true[first])) ** 2, axis=1))))
    bounds = record.mosaic.bounds_um() if record.mosaic is not None else None
    return {
        "rms_true_minus_planned_um": float(np.sqrt(np.mean(error**2))),
        "max_true_minus_planned_um": float(error.max()),
        "planned_diameter_um": float(2.0 * np.max(np.linalg.norm(planned, axis=1))),
        "true_diameter_um": float(2.0 * np.max(np.linalg.norm(true, axis=1))),
        "rms_estimate_error_um": est_error,
        "mosaic_extent_um": None if bounds is None else [bounds[2] - bounds[0], bounds[3] - bounds[1]],
        "fov_um": fov_um,
    }


def write_scan_outputs(
    session: InstrumentSession, record: ScanRecord, truth_um: np.ndarray, out_dir: Path, prefix: str = ""
) -> dict:
    """mosaic.ome.tif, mosaic.png, trajectory.csv (with true_*), and the scan's summary dict."""
    out_dir.mkdir(parents=True, exist_ok=True)
    # The mosaic composed from the refined keyframe positions where the engine has them, else the live one.
    mosaic = session.engine.refined_mosaic(record) or record.mosaic
    if mosaic is not None and mosaic.bounds_um() is not None:
        write_ome_tiff(out_dir / f"{prefix}mosaic.ome.tif", mosaic)
        write_png(out_dir / f"{prefix}mosaic.png", mosaic)
    samples = record.sample_array()
    if samples.shape[0] == 0:
        return record.summary().as_dict()
    n = samples.shape[0]
    truth = truth_um[:n]
    if truth.shape[0] < n:
        truth = np.vstack([truth, np.full((n - truth.shape[0], 2), math.nan)])
    relative_truth = truth - truth[0]
    write_trajectory_csv(
        out_dir / f"{prefix}trajectory.csv",
        record,
        extra={"true_x_um": relative_truth[:, 0], "true_y_um": relative_truth[:, 1]},
    )
    summary = record.summary().as_dict()
    summary["control_loop"] = session.engine.loop_stats.snapshot().as_dict()
    summary["simulation"] = scan_metrics(record, truth_um, session.engine.config.active_probe.fov_um)
    return summary


def write_events(session: InstrumentSession, out_dir: Path) -> None:
    """The session's whole event log, events.jsonl."""
    session.engine.events.to_jsonl(out_dir / "events.jsonl")


def write_summary(out_dir: Path, summary: dict) -> None:
    """summary.json (numpy scalars and arrays written as JSON numbers and lists)."""
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")


def _json_default(value: object) -> object:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
