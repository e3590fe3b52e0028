"""What a scan leaves behind: its plan, status, the control loop's samples, every frame's estimate, and its mosaic.

The control loop appends one sample per tick (planned, commanded, estimated and measured tip positions, drive
frame, um); the acquisition side appends one estimate per frame. Appends are single list appends, cheap enough for
the 1 kHz path and safe across the two threads (each list has a single writer).
"""

from __future__ import annotations

import csv
import itertools
import math
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path

import numpy as np

from engine.json_types import JsonDict
from engine.mosaic import Mosaic
from engine.mosaicker import FrameEstimate
from engine.position_filter import EstimateSource, PositionEstimate
from engine.trajectory import PlanFigures, ScanPlan

_scan_ids = itertools.count(1)


def number_scans_from(first_id: int) -> None:
    """Give the next scan the id first_id (and count on from there), once at start-up before any scan: a console
    that keeps its scans across restarts (in a database) numbers them in one sequence, so an id names one scan."""
    global _scan_ids
    if first_id < 1:
        raise ValueError(f"scan ids start at 1, got {first_id}")
    _scan_ids = itertools.count(first_id)


class ScanStatus(str, Enum):
    approaching = "approaching"
    running = "running"
    paused = "paused"
    completed = "completed"
    stopped = "stopped"
    aborted = "aborted"
    faulted = "faulted"
    interrupted = "interrupted"


@dataclass(frozen=True)
class ScanSummary:
    """A scan's outcome at one time: its plan and figures, how many frames it took and rejected, how long it ran
    (None until it has ended), the tissue area its mosaic covers, and how much of it the camera tracked: the
    fraction of the fused estimates (one per frame) and of the scan's time (between those estimates) whose source was
    the camera ("vision" or "fused", not "kinematics"); None before the first estimate. frame_rate_hz: the frames
    the scan received per second of its running time (None until it has ended); slowest_speed_factor: the lowest
    fraction of the planned speed the scan was slowed to for want of frames (engine.scan_pacing; 1: as planned)."""

    scan_id: int
    status: ScanStatus
    plan: ScanPlan
    figures: PlanFigures
    frames: int
    rejected_frames: int
    duration_s: float | None
    mosaic_coverage_mm2: float
    tracked_visually_fraction: float | None
    tracked_visually_time_fraction: float | None
    frame_rate_hz: float | None = None
    slowest_speed_factor: float = 1.0

    def as_dict(self) -> JsonDict:
        """The JSON document of the summary (scan results, the console's status), keys as the field names."""
        return {
            "scan_id": self.scan_id,
            "status": self.status.value,
            "plan": self.plan.model_dump(mode="json"),
            "figures": self.figures.to_dict(),
            "frames": self.frames,
            "rejected_frames": self.rejected_frames,
            "duration_s": self.duration_s,
            "mosaic_coverage_mm2": self.mosaic_coverage_mm2,
            "tracked_visually_fraction": self.tracked_visually_fraction,
            "tracked_visually_time_fraction": self.tracked_visually_time_fraction,
            "frame_rate_hz": self.frame_rate_hz,
            "slowest_speed_factor": self.slowest_speed_factor,
        }


@dataclass
class ScanRecord:
    plan: ScanPlan
    figures: PlanFigures
    mosaic: Mosaic
    scan_id: int = field(default_factory=lambda: next(_scan_ids))
    status: ScanStatus = ScanStatus.approaching
    t_started_s: float | None = None
    t_ended_s: float | None = None
    origin_drive_um: tuple[float, float] | None = None
    samples: list[tuple[float, float, float, float, float, float, float, float, float]] = field(default_factory=list)
    estimates: list[FrameEstimate] = field(default_factory=list)
    position: PositionEstimate | None = None
    """The newest fused estimate (engine.position_filter), None before the scan's first registration."""
    slowest_speed_factor: float = 1.0
    """The lowest fraction of the planned speed the scan was played at for want of camera frames."""
    _position_counts: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    """Fused estimates in all, those from the camera, time covered in all (s), time from the camera (s)."""

    def add_position(self, position: PositionEstimate) -> None:
        """The fused estimate of a new frame (one writer: the acquisition)."""
        visual = position.source is not EstimateSource.kinematics
        counts = self._position_counts
        counts[0] += 1
        counts[1] += visual
        if self.position is not None:
            dt_s = max(position.t_s - self.position.t_s, 0.0)
            counts[2] += dt_s
            counts[3] += dt_s * visual
        self.position = position

    def tracked_visually(self) -> tuple[float | None, float | None]:
        """(fraction of the fused estimates, fraction of the time) whose source was the camera."""
        total, visual, time_s, visual_s = self._position_counts
        return (
            None if total == 0 else visual / total,
            None if time_s <= 0 else visual_s / time_s,
        )

    @property
    def finished(self) -> bool:
        return self.status not in (ScanStatus.approaching, ScanStatus.running, ScanStatus.paused)

    def sample_array(self) -> np.ndarray:
        """(N, 9): t_s, planned x/y, commanded x/y, estimated x/y, measured x/y (drive frame, absolute um)."""
        return np.array(self.samples, dtype=float).reshape(-1, 9)

    def summary(self) -> ScanSummary:
        rejected = sum(1 for e in self.estimates if not e.accepted)
        duration = None
        if self.t_started_s is not None and self.t_ended_s is not None:
            duration = self.t_ended_s - self.t_started_s
        frames_fraction, time_fraction = self.tracked_visually()
        return ScanSummary(
            scan_id=self.scan_id,
            status=self.status,
            plan=self.plan,
            figures=self.figures,
            frames=len(self.estimates),
            rejected_frames=rejected,
            duration_s=duration,
            mosaic_coverage_mm2=self.mosaic.coverage_mm2,
            tracked_visually_fraction=frames_fraction,
            tracked_visually_time_fraction=time_fraction,
            frame_rate_hz=None if not duration else len(self.estimates) / duration,
            slowest_speed_factor=self.slowest_speed_factor,
        )


TRAJECTORY_COLUMNS = (
    "t_s",
    "planned_x_um",
    "planned_y_um",
    "commanded_x_um",
    "commanded_y_um",
    "estimated_x_um",
    "estimated_y_um",
    "measured_x_um",
    "measured_y_um",
)


def write_trajectory_csv(path: Path, record: ScanRecord, extra: dict[str, np.ndarray] | None = None) -> None:
    """The scan's samples relative to the scan start (origin = the first sample of each kind), drive frame.

    extra: more columns of the same length (for instance the simulation's ground truth, which only tools add).
    """
    data = record.sample_array()
    if data.shape[0] == 0:
        raise ValueError(f"scan {record.scan_id} has no samples to write")
    relative = data.copy()
    for column in range(1, 9):
        finite = np.flatnonzero(np.isfinite(data[:, column]))
        if finite.size:
            relative[:, column] -= data[finite[0], column]
    relative[:, 0] -= data[0, 0]
    columns = list(TRAJECTORY_COLUMNS)
    arrays = [relative[:, i] for i in range(9)]
    for name, values in (extra or {}).items():
        if len(values) != data.shape[0]:
            raise ValueError(f"column {name} has {len(values)} values for {data.shape[0]} samples")
        columns.append(name)
        arrays.append(np.asarray(values, dtype=float))
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(columns)
        for row in zip(*arrays):
            writer.writerow(["" if not math.isfinite(v) else f"{v:.4f}" for v in row])
