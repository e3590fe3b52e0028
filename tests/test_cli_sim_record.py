"""`endoscan sim record`: raw frames as a camera delivers them, a darkfield, and the ground truth for them."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile

from endoscan.sim_recording import read_truth

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "endoscan.cli", *args], capture_output=True, text=True, cwd=REPO, timeout=300
    )


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rec")
    result = _run(
        "sim",
        "record",
        "--pattern",
        "spiral",
        "--diameter-um",
        "300",
        "--speed-um-s",
        "1000",
        "--phantom",
        "fibres",
        "--seed",
        "5",
        "--out",
        str(out),
    )
    assert result.returncode == 0, result.stderr
    return out


def test_the_recording_holds_frames_background_truth_and_meta(recording: Path):
    meta = json.loads((recording / "meta.json").read_text())
    assert meta["probe"] == "gastroflex_uhd" and meta["fps"] == 120.0 and meta["seed"] == 5
    assert meta["um_per_px"] == pytest.approx(0.4) and meta["phi_deg"] == 12.0 and meta["phantom"] == "fibres"
    with tifffile.TiffFile(recording / "frames.tif") as tif:
        pages = len(tif.pages)
        first = tif.pages[0].asarray()
    assert first.shape == (640, 640) and first.dtype == np.uint8
    # 120 fps over the plan's duration.
    assert pages == pytest.approx(meta["duration_s"] * 120, abs=2)
    background = tifffile.imread(recording / "background.tif")
    assert background.shape == first.shape
    # The darkfield shows the bundle's own glow only: dimmer than a frame on tissue, but not black.
    assert 0 < background.mean() < first.mean()
    seq, xy_um = read_truth(recording / "truth.csv")
    assert len(seq) == pages and np.array_equal(seq, np.arange(pages))
    # Origin at the scan start; the open-loop 300 um spiral, shrunk by the tissue's drag, ends 110-150 um out.
    assert np.hypot(*xy_um[0]) < 10.0
    assert 110.0 < np.hypot(*xy_um[-1]) < 150.0
    # Constant speed along the path: about 1000 um/s less the drag, i.e. 6-9 um between frames.
    steps = np.linalg.norm(np.diff(xy_um, axis=0), axis=1)
    assert 6.0 < float(np.median(steps)) < 9.0


def test_the_same_seed_records_the_same_frames(recording: Path, tmp_path: Path):
    result = _run(
        "sim",
        "record",
        "--pattern",
        "spiral",
        "--diameter-um",
        "300",
        "--speed-um-s",
        "1000",
        "--phantom",
        "fibres",
        "--seed",
        "5",
        "--out",
        str(tmp_path),
    )
    assert result.returncode == 0, result.stderr
    again = tifffile.imread(tmp_path / "frames.tif", key=range(0, 20))
    first = tifffile.imread(recording / "frames.tif", key=range(0, 20))
    assert np.array_equal(again, first)


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (("--diameter-um", "4000"), "leaves the linear workspace"),
        (("--diameter-um", "500", "--speed-um-s", "-3"), "speed_um_s"),
        (("--diameter-um", "500", "--phantom", "/nonexistent/image.png", "--um-per-px", "1"), "image.png"),
    ],
)
def test_an_invalid_request_is_one_line_and_exit_2(tmp_path: Path, args: tuple[str, ...], expected: str):
    result = _run("sim", "record", "--pattern", "spiral", *args, "--out", str(tmp_path / "out"))
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0]
    assert not (tmp_path / "out" / "frames.tif").exists()
