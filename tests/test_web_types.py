"""The web console reads the names the server writes: its JavaScript is type-checked (TypeScript's checker over
JSDoc, `// @ts-check` in every file) against declarations generated from the server's OpenAPI schema, and the
checked-in declarations are those the schema generates now."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from endoscan.openapi_types import OUTPUT_PATH, openapi_schema, typescript

WEB_DIR = Path(__file__).resolve().parents[1] / "web"
TSC = WEB_DIR / "node_modules" / ".bin" / "tsc"
INSTALL_TIMEOUT_S = 300
CHECK_TIMEOUT_S = 300


def test_the_checked_in_declarations_are_generated_from_the_schema():
    assert OUTPUT_PATH.read_text(encoding="utf-8") == typescript(openapi_schema()), (
        f"{OUTPUT_PATH.name} is out of date: run python -m endoscan.openapi_types"
    )


def test_every_script_of_the_console_is_type_checked():
    unchecked = [
        path.name
        for path in sorted((WEB_DIR / "js").glob("*.js"))
        if not path.read_text(encoding="utf-8").startswith("// @ts-check\n")
    ]
    assert not unchecked, f"without // @ts-check on their first line: {unchecked}"


def _typescript_installed() -> Path:
    """web/node_modules' tsc, installed from web/package-lock.json (npm ci) when it is missing."""
    if not TSC.exists():
        npm = shutil.which("npm")
        if npm is None:
            pytest.fail("npm is needed to install TypeScript (web/package.json) for the console's type check")
        done = subprocess.run(
            [npm, "ci", "--prefix", str(WEB_DIR), "--no-audit", "--no-fund"],
            capture_output=True,
            text=True,
            timeout=INSTALL_TIMEOUT_S,
        )
        assert done.returncode == 0, f"npm ci --prefix web failed:\n{done.stdout}\n{done.stderr}"
    return TSC


def test_the_console_type_checks_against_what_the_server_sends():
    tsc = _typescript_installed()
    done = subprocess.run([str(tsc), "-p", str(WEB_DIR)], capture_output=True, text=True, timeout=CHECK_TIMEOUT_S)
    assert done.returncode == 0, f"tsc -p web found errors:\n{done.stdout}{done.stderr}"
