"""Helpers for tests that mosaic simulated recordings and compare the result with the simulator's ground truth."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from endoscan.sim_recording import read_truth, record_open_loop
from engine.config import InstrumentConfig, load_config, parse_config
from engine.trajectory import build_trajectory, check_workspace, parse_plan


def sim_config(phantom: str = "cells", seed: int = 3, deformation: bool = True, **tissue: float) -> InstrumentConfig:
    data = load_config().model_dump(mode="json")
    data["simulation"]["seed"] = seed
    data["simulation"]["tissue"].update({"phantom": phantom, "deformation": deformation, **tissue})
    return parse_config(data, source="test")


def record_spiral(out_dir: Path, diameter_um: float = 1100.0, speed_um_s: float = 1000.0, **config_kwargs) -> Path:
    config = sim_config(**config_kwargs)
    trajectory = build_trajectory(parse_plan({"pattern": "spiral", "diameter_um": diameter_um,
                                              "speed_um_s": speed_um_s}), config)
    check_workspace(trajectory, config.workspace)
    record_open_loop(config, trajectory, out_dir)
    return out_dir


def read_positions(path: Path) -> dict[str, np.ndarray]:
    with open(path, newline="") as file:
        rows = list(csv.DictReader(file))
    return {
        "seq": np.array([int(r["seq"]) for r in rows]),
        "xy_um": np.array([[float(r["x_um"]), float(r["y_um"])] for r in rows]),
        "accepted": np.array([r["accepted"] == "1" for r in rows]),
        "reason": np.array([r["reason"] for r in rows]),
    }


def image_to_drive(xy_image_um: np.ndarray, phi_deg: float) -> np.ndarray:
    """The paper's image-to-drive rotation R(phi) = [[cos, sin], [-sin, cos]] applied to (N, 2) positions."""
    phi = math.radians(phi_deg)
    rotation = np.array([[math.cos(phi), math.sin(phi)], [-math.sin(phi), math.cos(phi)]])
    return xy_image_um @ rotation.T


def drift_against_truth(recording: Path, positions_csv: Path) -> dict[str, float]:
    """Position error of the replayed estimates against ground truth (drive frame, both from the first frame)."""
    meta = json.loads((recording / "meta.json").read_text())
    truth_seq, truth_um = read_truth(recording / "truth.csv")
    estimates = read_positions(positions_csv)
    truth_by_seq = dict(zip(truth_seq.tolist(), truth_um))
    accepted = estimates["accepted"]
    seqs = estimates["seq"][accepted]
    est_drive = image_to_drive(estimates["xy_um"][accepted], meta["phi_deg"])
    true = np.array([truth_by_seq[s] for s in seqs])
    error = (est_drive - est_drive[0]) - (true - true[0])
    path_length_um = float(np.sum(np.linalg.norm(np.diff(true, axis=0), axis=1)))
    error_um = np.linalg.norm(error, axis=1)
    return {
        "path_length_um": path_length_um,
        "max_error_um": float(error_um.max()),
        "end_error_um": float(error_um[-1]),
        "max_drift_fraction": float(error_um.max() / path_length_um),
    }
