"""`endoscan plan`: figures of a valid plan, one-line refusals (exit 2) of invalid ones."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from endoscan.cli import main

REPO_ROOT = Path(__file__).resolve().parents[1]


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(["plan", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_json_figures_of_a_spiral(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = _run(capsys, "spiral", "--diameter-um", "1100", "--speed-um-s", "1000", "--json")
    assert code == 0 and err == ""
    figures = json.loads(out)
    assert figures["pattern"] == "spiral"
    assert 5.5 < figures["duration_s"] < 6.5
    assert figures["pitch_um"] == pytest.approx(160.0) and figures["fov_um"] == 240.0
    assert figures["points"] == pytest.approx(figures["duration_s"] * 1000, abs=2)
    assert figures["overlap"]["turn_to_turn"] == pytest.approx(1 / 3)


def test_probe_and_pitch_options_reach_the_plan(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(
        capsys, "raster", "--width-um", "2000", "--height-um", "1200", "--probe", "endocytoscope", "--json"
    )
    assert code == 0
    figures = json.loads(out)
    assert figures["fov_um"] == 600.0 and figures["pitch_um"] == pytest.approx(400.0)
    code, out, _ = _run(capsys, "raster", "--width-um", "2000", "--height-um", "1200", "--pitch-um", "100", "--json")
    assert code == 0 and json.loads(out)["pitch_um"] == 100.0


def test_readable_table_without_json(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = _run(capsys, "linear", "--length-um", "1500", "--angle-deg", "90", "--centre-x-um", "200")
    assert code == 0
    rows = dict(re.split(r"\s{2,}", line, maxsplit=1) for line in out.splitlines())
    assert rows["pattern"] == "linear" and rows["points"] == "1501"
    assert rows["duration"] == "1.50 s at 1000 um/s" and rows["length"] == "1.50 mm"
    assert rows["pitch"] == "-" and rows["overlap turn-to-turn"] == "-"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (("spiral",), "invalid plan: diameter_um: required for a spiral plan"),
        (
            ("spiral", "--diameter-um", "800", "--length-um", "300"),
            "invalid plan: length_um: does not apply to a spiral",
        ),
        (("linear", "--length-um", "1000", "--speed-um-s", "-3"), "invalid plan: speed_um_s: Input should be greater"),
        (
            ("linear", "--length-um", "4000"),
            "invalid plan: point 0 (t=0.000 s, x=-2000.0 um, y=0.0 um) leaves the linear workspace: |x| <= 1850 um",
        ),
        (("spiral", "--diameter-um", "800", "--probe", "nonesuch"), "--probe: unknown probe 'nonesuch'"),
    ],
)
def test_invalid_plans_exit_2_with_one_line(capsys: pytest.CaptureFixture[str], argv, message) -> None:
    code, out, err = _run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith(f"endoscan plan: {message}") and err.count("\n") == 1


def test_a_missing_config_file_is_named(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    missing = tmp_path / "absent.toml"
    code, _, err = _run(capsys, "spiral", "--diameter-um", "800", "--config", str(missing))
    assert code == 2 and err == f"endoscan plan: {missing}: file not found\n"


def test_the_module_entry_point_refuses_without_a_traceback() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "endoscan.cli", "plan", "spiral", "--diameter-um", "3900"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.startswith("endoscan plan: invalid plan: point ")
    assert result.stderr.endswith("leaves the linear workspace: |y| <= 1850 um\n")
