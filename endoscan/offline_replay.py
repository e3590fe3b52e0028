"""Offline replay: mosaic a recorded sequence with exactly the pipeline the live engine uses.

The bundle is calibrated from the background frame when one is given (the darkfield shows the bundle's own
autofluorescence), otherwise from the temporal mean of the first frames. The camera scale comes from the recording's
meta.json when it has one (as `endoscan sim record` writes), else from the probe's FoV spread over the bundle found.
"""

from __future__ import annotations

import csv
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import cv2

from drivers.recorded_frames import RecordedFrames, RecordingError, read_image
from engine.bundle_calibration import calibrate_bundle
from engine.config import ProbeProfile
from engine.global_positioning import GlobalPositioningConfig
from engine.imaging import ImagingPipeline
from engine.mosaic_export import write_ome_tiff, write_png
from engine.mosaicker import FrameEstimate, Mosaicker, MosaickerConfig
from engine.ports import Frame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReplaySummary:
    frames: int
    rejected: int
    elapsed_s: float
    fps: float
    um_per_px: float
    mosaic_size_um: tuple[float, float]
    refined: bool
    overlap_constraints: int
    max_refinement_um: float

    def to_dict(self) -> dict:
        return {
            "frames": self.frames,
            "rejected": self.rejected,
            "elapsed_s": round(self.elapsed_s, 4),
            "fps": round(self.fps, 1),
            "um_per_px": self.um_per_px,
            "mosaic_size_um": [round(v, 1) for v in self.mosaic_size_um],
            "refined": self.refined,
            "overlap_constraints": self.overlap_constraints,
            "max_refinement_um": round(self.max_refinement_um, 2),
        }


def recording_um_per_px(frames_path: Path) -> float | None:
    """The camera scale stated in a recording's meta.json, if it has one."""
    folder = frames_path if frames_path.is_dir() else frames_path.parent
    meta_path = folder / "meta.json"
    if not meta_path.is_file():
        return None
    value = json.loads(meta_path.read_text()).get("um_per_px")
    return float(value) if value is not None else None


def replay(
    frames_path: Path,
    out_dir: Path,
    probe: ProbeProfile,
    background_path: Path | None = None,
    um_per_camera_px: float | None = None,
    config: MosaickerConfig | None = None,
    refine: bool = True,
) -> ReplaySummary:
    """Mosaic a recording and write mosaic.ome.tif, mosaic.png, positions.csv and summary.json into out_dir.

    refine: the track's pose graph is solved in full at the end and the exported mosaic is composed from the refined
    keyframe positions (positions.csv gives both the refined and the live position of every frame); without it, the
    live mosaic and positions are written, and no overlap registration runs while replaying.
    """
    if not refine:
        config = (config or MosaickerConfig()).model_copy(
            update={"global_positioning": GlobalPositioningConfig(enabled=False)}
        )
    recording = RecordedFrames(frames_path)
    if background_path is not None and not background_path.is_file():
        raise RecordingError(f"{background_path}: no such background image")
    background = read_image(background_path) if background_path is not None else None
    calibration = calibrate_bundle(background if background is not None else recording.mean_image())
    pipeline = ImagingPipeline(calibration, background=background)
    scale = um_per_camera_px or recording_um_per_px(frames_path) or probe.fov_um / calibration.diameter_px
    cv2.setNumThreads(1)
    mosaicker = Mosaicker(pipeline, scale, config)
    estimates: list[FrameEstimate] = []
    period_s = 1.0 / probe.fps
    elapsed_s = 0.0
    for seq, pixels in enumerate(recording):
        frame = Frame(seq=seq, t_acq_s=seq * period_s, pixels=pixels, um_per_px=scale)
        started = time.perf_counter()
        estimates.append(mosaicker.add(frame))
        elapsed_s += time.perf_counter() - started
    started = time.perf_counter()
    report = mosaicker.refine()
    elapsed_s += time.perf_counter() - started
    refined = mosaicker.refined_positions_um()
    mosaic = mosaicker.keyframe_mosaic() or mosaicker.mosaic
    out_dir.mkdir(parents=True, exist_ok=True)
    _write_positions(out_dir / "positions.csv", estimates, refined)
    write_ome_tiff(out_dir / "mosaic.ome.tif", mosaic)
    write_png(out_dir / "mosaic.png", mosaic)
    bounds = mosaic.bounds_um() or (0.0, 0.0, 0.0, 0.0)
    positioning = mosaicker.global_positioning
    summary = ReplaySummary(
        frames=len(estimates),
        rejected=mosaicker.rejected,
        elapsed_s=elapsed_s,
        fps=len(estimates) / elapsed_s if elapsed_s > 0 else 0.0,
        um_per_px=mosaicker.um_per_px,
        mosaic_size_um=(bounds[2] - bounds[0], bounds[3] - bounds[1]),
        refined=report is not None,
        overlap_constraints=0 if positioning is None else positioning.overlap_constraints,
        max_refinement_um=0.0 if report is None else report.max_correction_um,
    )
    (out_dir / "summary.json").write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    log.info("replayed %d frames (%d rejected) at %.0f fps", summary.frames, summary.rejected, summary.fps)
    return summary


def _write_positions(path: Path, estimates: list[FrameEstimate], refined_um: dict[int, tuple[float, float]]) -> None:
    """x_um, y_um: the refined position (the live one where there is none); live_x_um, live_y_um: as estimated live."""
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["seq", "x_um", "y_um", "quality", "accepted", "reason", "live_x_um", "live_y_um"])
        for estimate in estimates:
            quality = "" if estimate.quality is None else f"{estimate.quality:.4f}"
            reason = "" if estimate.reason is None else estimate.reason.value
            x_um, y_um = refined_um.get(estimate.seq, estimate.position_um)
            writer.writerow(
                [
                    estimate.seq,
                    f"{x_um:.4f}",
                    f"{y_um:.4f}",
                    quality,
                    int(estimate.accepted),
                    reason,
                    f"{estimate.position_um[0]:.4f}",
                    f"{estimate.position_um[1]:.4f}",
                ]
            )
