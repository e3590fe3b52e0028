"""Benchmark: issue 12's figures per texture of the corpus (tests/texture_corpus.py), in one run.

Run from the repository root: python tests/bench/bench_texture_corpus.py [--textures ihc,grass] [--runs N]
    [--out DIR] [--no-servo-scans]

Per texture, on the paper's scan (a 1.1 mm spiral at 1000 um/s, 120 fps, no tissue deformation):

* replay: one open-loop recording, mosaicked by endoscan's pipeline and by PyFibreBundle's (the paper's method), the
  same frames in memory, one core, alternating, the fastest of --runs runs each (bench_mosaicking.py's pipelines,
  imported from there); drift (max error / path length), max error against the truth, frames/s, frames rejected
  and their reasons.
* servo: `endoscan scan`'s procedure (endoscan.procedures: the session prepared, then run_scan; endoscan.scan_outputs'
  scan_metrics, the figures `scan` writes in summary.json), open loop then with the visual servo, on the static
  specimen and with the stage moving randomly +-100 um at 1.25 mm/s: RMS of the true path minus the planned one.
  phi is calibrated once, on the cells phantom, and loaded by every session (see calibrate_phi). A procedure that
  refuses is reported with its reason.

Recordings go to --out (reused on later runs if present) or to a temporary folder.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from bench_mosaicking import (  # the mosaicking benchmark's pipelines; it pins numpy to one thread as it loads
    SPEED_UM_S,
    SPIRAL_DIAMETER_UM,
    Track,
    load_recording,
    pybundle_axes,
    run_endoscan,
    run_pybundle,
    use_one_core,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the corpus and the recording helpers

from endoscan.procedures import open_session, prepare, run_scan  # noqa: E402
from endoscan.scan_outputs import scan_metrics  # noqa: E402
from endoscan.session import SessionError, build_session  # noqa: E402
from engine.bundle_calibration import calibrate_bundle  # noqa: E402
from engine.events import EventCode  # noqa: E402
from engine.probe_calibration import ProbeCalibrationError  # noqa: E402
from engine.trajectory import parse_plan  # noqa: E402
from sim_recordings import drift_of_estimates, sim_config  # noqa: E402
from texture_corpus import Texture, corpus  # noqa: E402

STAGE_SPEED_UM_S = 1250.0
STAGE_RANGE_UM = 100.0
SEED = 3


@dataclass
class ReplayFigures:
    fps: float
    drift_percent: float
    max_error_um: float
    positioned: int


def replay_figures(texture: Texture, folder: Path, runs: int, warmup: int) -> tuple[dict[str, ReplayFigures], str]:
    """endoscan's and PyFibreBundle's replay of the texture's recording; and endoscan's rejection reasons."""
    if not (folder / "meta.json").is_file():
        texture.record(folder, diameter_um=SPIRAL_DIAMETER_UM, speed_um_s=SPEED_UM_S, seed=SEED)
    frames, background, meta = load_recording(folder)
    um_per_camera_px = float(meta["um_per_px"])
    spacing_px = calibrate_bundle(background).core_spacing_px
    to_probe = pybundle_axes()
    runs_of: dict[str, list[Track]] = {"endoscan": [], "PyFibreBundle": []}
    for _ in range(runs):
        runs_of["endoscan"].append(run_endoscan(frames, background, um_per_camera_px, float(meta["fps"])))
        runs_of["PyFibreBundle"].append(
            run_pybundle(frames, background, spacing_px, um_per_camera_px, 2.0 * SPIRAL_DIAMETER_UM + 600.0, to_probe)
        )
    figures = {}
    for name, tracks in runs_of.items():
        best = max(tracks, key=lambda t: t.warm_fps(warmup))
        drift = drift_of_estimates(folder, best.seqs, best.xy_um)
        figures[name] = ReplayFigures(
            best.warm_fps(warmup), 100.0 * drift["max_drift_fraction"], drift["max_error_um"], len(best.seqs)
        )
    reasons = sorted(runs_of["endoscan"][0].rejected.items(), key=lambda item: -item[1])
    rejected = ", ".join(f"{reason} {count}" for reason, count in reasons) or "none"
    return figures, rejected


def calibrate_phi(calibration_dir: Path) -> None:
    """The probe's phi calibration, made once on the cells phantom and saved for every texture's sessions to load.

    phi is the probe's rotation in the scanner, not a property of the tissue; the corpus images (1.0-1.5 mm) are
    narrower than the calibration's 800 um scans from the centre plus a field of view, which would run off them.
    """
    open_session(sim_config(phantom="cells", seed=SEED, deformation=False), calibration_dir=calibration_dir).close()


def servo_figures(texture: Texture, phantom: Path, stage: bool, calibration_dir: Path) -> tuple[str, str]:
    """RMS true minus planned (um), open loop and servo, as `endoscan scan` reports it; or the refusal."""
    moving = {"disturbance_speed_um_s": STAGE_SPEED_UM_S, "disturbance_range_um": STAGE_RANGE_UM} if stage else {}
    config = sim_config(phantom=str(phantom), seed=SEED, deformation=False, image_um_per_px=texture.um_per_px, **moving)
    session = build_session(config, realtime=False, calibration_dir=calibration_dir)
    results = []
    try:
        try:
            prepare(session)  # what open_session does, with the session kept open to read why it refused
        except (SessionError, ProbeCalibrationError) as error:
            refusals = session.engine.events.events(codes=[EventCode.phi_rejected])
            reason = f"refused: {refusals[-1].message if refusals else error}"
            return reason, reason
        for servo in (False, True):
            plan = parse_plan(
                {"pattern": "spiral", "diameter_um": SPIRAL_DIAMETER_UM, "speed_um_s": SPEED_UM_S, "servo": servo}
            )
            try:
                record, truth = run_scan(session, plan)
            except SessionError as error:
                results.append(f"refused: {error}")
                continue
            metrics = scan_metrics(record, truth, config.active_probe.fov_um)
            results.append(f"{metrics['rms_true_minus_planned_um']:.1f}")
    finally:
        session.close()
    return results[0], results[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--textures", help="comma-separated corpus names (default: all)")
    parser.add_argument("--runs", type=int, default=3, help="replay runs of each pipeline; the fastest counts")
    parser.add_argument("--warmup", type=int, default=20, help="frames left out of the timing")
    parser.add_argument("--out", type=Path, help="folder for the recordings: reused if present, else recorded into")
    parser.add_argument("--no-servo-scans", action="store_true", help="replay figures only")
    args = parser.parse_args()

    textures = corpus()
    if args.textures:
        wanted = args.textures.split(",")
        textures = tuple(t for t in textures if t.name in wanted)
        missing = set(wanted) - {t.name for t in textures}
        if missing:
            parser.error(f"not in the corpus: {sorted(missing)}")
    use_one_core()
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        base = args.out or Path(scratch)
        for texture in textures:
            print(f"{texture.name}: recording / replaying ...", file=sys.stderr, flush=True)
            folder = base / texture.name
            replays, rejected = replay_figures(texture, folder, args.runs, args.warmup)
            servo = ("-", "-"), ("-", "-")
            if not args.no_servo_scans:
                print(f"{texture.name}: servo scans ...", file=sys.stderr, flush=True)
                phantom = folder / "phantom" / f"{texture.name}.png"
                calibration_dir = base / "calibration"
                if not calibration_dir.is_dir():
                    calibrate_phi(calibration_dir)
                servo = tuple(servo_figures(texture, phantom, stage, calibration_dir) for stage in (False, True))
            rows.append((texture, replays, rejected, servo))

    print(
        f"\n{SPIRAL_DIAMETER_UM:.0f} um spiral at {SPEED_UM_S:.0f} um/s, no tissue deformation, seed {SEED}; replay "
        f"on one thread, fastest of {args.runs} runs (warm from frame {args.warmup}); servo RMS = true minus planned"
    )
    header = (
        f"{'texture':<14}{'um/px':>6}{'endoscan':>10}{'':>9}{'':>9}{'PyFibreBundle':>15}{'':>9}{'':>9}"
        f"{'static RMS um':>16}{'':>8}{'stage RMS um':>15}{'':>8}"
    )
    units = (
        f"{'':<14}{'':>6}{'drift %':>10}{'max um':>9}{'frames/s':>9}{'drift %':>15}{'max um':>9}{'frames/s':>9}"
        f"{'open':>16}{'servo':>8}{'open':>15}{'servo':>8}"
    )
    print(header)
    print(units)
    print("-" * len(header))
    refusals = []
    for texture, replays, _, ((static_open, static_servo), (stage_open, stage_servo)) in rows:
        ours, theirs = replays["endoscan"], replays["PyFibreBundle"]
        cells = []
        for value in (static_open, static_servo, stage_open, stage_servo):
            if value.startswith("refused"):
                refusals.append(f"{texture.name}: {value}")
                value = "refused"
            cells.append(value)
        print(
            f"{texture.name:<14}{texture.um_per_px:>6.1f}{ours.drift_percent:>10.3f}{ours.max_error_um:>9.1f}"
            f"{ours.fps:>9.0f}{theirs.drift_percent:>15.3f}{theirs.max_error_um:>9.1f}{theirs.fps:>9.0f}"
            f"{cells[0]:>16}{cells[1]:>8}{cells[2]:>15}{cells[3]:>8}"
        )
    print("\nendoscan's rejected frames (of 719) by reason:")
    for texture, replays, rejected, _ in rows:
        print(f"  {texture.name:<14}positioned {replays['endoscan'].positioned}; rejected: {rejected}")
    for line in dict.fromkeys(refusals):
        print(f"  {line}")
    print(
        "aims (issue 12): drift < 0.2 % and max error < 20 um where the texture registers; servo no worse than open "
        "loop when static, and at most 30 um and 3x better than open loop with the stage moving"
    )


if __name__ == "__main__":
    main()
