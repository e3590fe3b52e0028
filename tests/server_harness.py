"""A real console server for tests: `endoscan serve` in a subprocess on loopback, with a temporary data directory.

    with running_server(tmp_path, tokens={"alice": "surgeon", "eve": "observer"}) as server:
        client = server.client("alice")            # httpx.Client with alice's bearer token
        client.post("/api/lease/take")
        ...
        server.ws_url("telemetry", "eve")          # ws://127.0.0.1:PORT/ws/telemetry?ticket=... (eve's ticket)
        server.kill()                              # SIGKILL, as a crash (its orphaned children are cleaned up)
        server.restart()                           # the same data directory and port

The server runs in its own process group, so that its children (the simulated instrument's process, the image
pipeline's worker) can be found and ended with it; nothing else is ever signalled. Its stderr goes to
handle.log_path. Calibration: a server started with calibration_dir loads the phi calibration and darkfield saved
there, so it can scan right after connect and power on; make_calibration() makes one (on the virtual clock,
once per test session in the fixture server_calibration_dir); calibrate(client) runs the operator's calibration
through the REST API.

The instrument configuration is the shipped one with wider CAN timeouts (tolerant_config, TOLERANT_CAN) unless
config= is given. The live engine on a loaded machine can fault (registration lost, a late motor readback);
bring_to_ready(), scan_completed() and calibrate_until_done() retry what the engine got wrong and record it in
ENGINE_FAILURES, so that tests check the server's behaviour and still show how often the engine failed.

Fixtures (import them into a test module, e.g. `from server_harness import server_calibration_dir`):
  server_calibration_dir  a calibration directory made once per session (10-20 s on the virtual clock)
  token_server            a calibrated server with the ROLES tokens and the 3D view, one per test module
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import ssl
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

from endoscan.configuration import DEFAULT_CONFIG_PATH, load_config
from endoscan.procedures import open_session
from server.auth import TokenStore
from server.settings import DataDir

REPO_ROOT = Path(__file__).resolve().parents[1]

STARTUP_TIMEOUT_S = 120.0
_URL_LINE = re.compile(r"endoscan console: (https?://\S+?)/? ")

TokenSpec = str | tuple[str, bool]
"""A user's role ("surgeon", "automation", "observer"), or (role, may_fire) for an automation token."""


class ServerFailed(RuntimeError):
    """The server did not start or stopped unexpectedly; the message carries the end of its log."""


@dataclass
class ServerHandle:
    """A running `endoscan serve`; see the module docstring."""

    data_dir: Path
    args: list[str]
    log_path: Path
    tokens: dict[str, str] = field(default_factory=dict)
    port: int = 0
    process: subprocess.Popen | None = None
    tls_certificate: Path | None = None

    @property
    def url(self) -> str:
        return f"{'http' if self.tls_certificate is None else 'https'}://127.0.0.1:{self.port}"

    @property
    def verify(self) -> ssl.SSLContext | bool:
        """How clients verify the server: against its own (self-signed) certificate when it serves TLS."""
        if self.tls_certificate is None:
            return True
        return ssl.create_default_context(cafile=str(self.tls_certificate))

    def ticket(self, path: str, user: str) -> str:
        """A ticket for the path (a stream or a result file) from POST /api/tickets, as the user."""
        response = httpx.post(
            f"{self.url}/api/tickets", json={"path": path}, headers=self.headers(user), verify=self.verify, timeout=30
        )
        assert response.status_code == 200, f"POST /api/tickets {path}: {response.status_code} {response.text}"
        return response.json()["ticket"]

    def ws_path(self, channel: str, user: str | None = None) -> str:
        """/ws/<channel> (state, telemetry, images), with a ticket of the user's as ?ticket= (None: none)."""
        path = f"/ws/{channel}"
        return f"{path}?ticket={self.ticket(path, user)}" if user is not None else path

    def ws_url(self, channel: str, user: str | None = None) -> str:
        """ws:// (wss:// on TLS) address of ws_path(channel, user)."""
        scheme = "ws" if self.tls_certificate is None else "wss"
        return f"{scheme}://127.0.0.1:{self.port}{self.ws_path(channel, user)}"

    def headers(self, user: str | None = None) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[user]}"} if user is not None else {}

    def client(self, user: str | None = None, timeout_s: float = 30.0) -> httpx.Client:
        """An HTTP client on the server, authenticated as user (None: no token)."""
        return httpx.Client(base_url=self.url, headers=self.headers(user), verify=self.verify, timeout=timeout_s)

    # ------------------------------------------------------------------------------------------------ lifecycle

    def start(self, timeout_s: float = STARTUP_TIMEOUT_S, attempts: int = 3) -> None:
        """Start the server and wait until it answers. A simulated instrument that did not come up within its
        START_TIMEOUT_S (drivers.sim.hardware_process; its process builds the tissue first, slow on a loaded
        machine) is recorded in ENGINE_FAILURES and the server is started again, up to `attempts` times."""
        for attempt in range(1, attempts + 1):
            try:
                self._start_once(timeout_s)
                return
            except ServerFailed as failure:
                if attempt == attempts or "simulated instrument's process did not start" not in str(failure):
                    raise
                ENGINE_FAILURES.append("server start: the simulated instrument's process did not start in time")

    def _start_once(self, timeout_s: float) -> None:
        port_args = ["--port", str(self.port)]
        log = open(self.log_path, "a", encoding="utf-8")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "endoscan.cli", "serve", *self.args, *port_args],
            cwd=REPO_ROOT,
            stdout=subprocess.PIPE,
            stderr=log,
            text=True,
            env=env,
            start_new_session=True,
        )
        log.close()
        url = self._read_url(timeout_s)
        self.port = int(url.rsplit(":", 1)[1])
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                answer = httpx.get(
                    f"{self.url}/api/session", headers=self._any_headers(), verify=self.verify, timeout=5.0
                )
                if answer.status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if self.process.poll() is not None or time.monotonic() > deadline:
                raise ServerFailed(f"server did not answer on {self.url}\n{self.log_tail()}")
            time.sleep(0.1)

    def _any_headers(self) -> dict[str, str]:
        return self.headers(next(iter(self.tokens))) if self.tokens else {}

    def _read_url(self, timeout_s: float) -> str:
        """The address the server prints once the instrument is up (read on a thread: readline has no timeout)."""
        found: list[str] = []
        process = self.process

        def read() -> None:
            for line in process.stdout:
                match = _URL_LINE.search(line)
                if match:
                    found.append(match.group(1))
                    break
            # Keep draining: a full pipe would block the server's prints.
            for _ in process.stdout:
                pass

        threading.Thread(target=read, name="server-stdout", daemon=True).start()
        deadline = time.monotonic() + timeout_s
        while not found:
            if process.poll() is not None or time.monotonic() > deadline:
                self.kill()
                raise ServerFailed(f"server did not start (exit {process.returncode})\n{self.log_tail()}")
            time.sleep(0.05)
        return found[0]

    def stop(self, timeout_s: float = 30.0, signal_number: int = signal.SIGINT) -> int | None:
        """Ctrl-C (or signal_number: SIGTERM, a service stop): the server aborts a running scan, archives it and ends
        its session; killed if it hangs."""
        process = self.process
        if process is None or process.poll() is not None:
            return None if process is None else process.returncode
        process.send_signal(signal_number)
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
        self._end_group()
        return process.returncode

    def kill(self) -> None:
        """SIGKILL the server, as a crash would end it, then end what it left behind in its process group."""
        process = self.process
        if process is None:
            return
        if process.poll() is None:
            process.kill()
            process.wait(10.0)
        self._end_group()

    def _end_group(self) -> None:
        """Orphaned children of the server (its process group, which this handle created) are ended; the
        multiprocessing resource tracker is given a moment to remove their shared memory first."""
        pgid = self.process.pid
        members = _group_members(pgid)
        trackers = [pid for pid in members if "resource_tracker" in _cmdline(pid)]
        for pid in members:
            if pid not in trackers:
                _signal(pid, signal.SIGKILL)
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(_alive(pid) for pid in members):
            time.sleep(0.05)
        for pid in members:
            _signal(pid, signal.SIGKILL)

    def restart(self, timeout_s: float = STARTUP_TIMEOUT_S) -> None:
        """Stop (gracefully, unless it is already dead) and start again on the same data directory and port."""
        self.stop()
        self.start(timeout_s)

    def log_tail(self, lines: int = 40) -> str:
        try:
            return "\n".join(self.log_path.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
        except FileNotFoundError:
            return "(no log)"


def _group_members(pgid: int) -> list[int]:
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # Fields after the command name (which may hold spaces and parentheses): state ppid pgrp ...
        fields = stat.rsplit(")", 1)[1].split()
        if int(fields[2]) == pgid:
            members.append(int(entry.name))
    return members


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _signal(pid: int, signum: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, signum)


TOLERANT_CAN = {"guard_time_ms": 100, "life_time_factor": 10, "stale_periods": 100}
"""CAN timeouts for a loaded test machine: the shipped ones (node guarding every 50 ms, lost after 3 missed;
readback stale after 10 periods of 5 ms) fault the live engine within seconds when the 2 cores are shared with
other test runs. These tests are of the console server, not of the CAN bus (tests/test_canopen_* are)."""


def tolerant_config(directory: Path) -> Path:
    """The shipped configuration with TOLERANT_CAN, written to directory/endoscan.toml."""
    text = DEFAULT_CONFIG_PATH.read_text(encoding="utf-8")
    for key, value in TOLERANT_CAN.items():
        text, count = re.subn(rf"^{key} = .*$", f"{key} = {value}", text, flags=re.MULTILINE)
        if count != 1:
            raise ServerFailed(f"{DEFAULT_CONFIG_PATH}: expected one {key} line in [can], found {count}")
    path = directory / "endoscan.toml"
    directory.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


def add_tokens(data_dir: Path, tokens: Mapping[str, TokenSpec]) -> dict[str, str]:
    """Make a token for each user in the data directory's tokens file; returns name -> token."""
    store = TokenStore(DataDir(data_dir).tokens)
    made = {}
    for name, spec in tokens.items():
        role, may_fire = (spec, False) if isinstance(spec, str) else spec
        made[name] = store.add(name, role, may_fire=may_fire)
    return made


@contextlib.contextmanager
def running_server(
    tmp_path: Path,
    tokens: Mapping[str, TokenSpec] | None = None,
    calibration_dir: Path | None = None,
    config: Path | None = None,
    viewer: bool = False,
    snapshot_interval_s: float = 1.0,
    data_dir: Path | None = None,
    extra_args: tuple[str, ...] = (),
    tls: tuple[Path, Path] | None = None,
) -> Iterator[ServerHandle]:
    """Start `endoscan serve` on 127.0.0.1 (any free port) with a data directory under tmp_path (or data_dir);
    stopped (killed if it hangs) when the block ends. tokens: name -> role (or (role, may_fire)); without
    tokens the server runs without authentication and every client is the surgeon "local". config: the
    instrument configuration (default: tolerant_config(), the shipped one with TOLERANT_CAN). viewer: serve the 3D
    view on any free port (GET /api/viewer says where). tls: (certificate, key) to serve https with; the handle's
    clients then verify the server against that certificate."""
    data = data_dir or tmp_path / "data"
    data.mkdir(parents=True, exist_ok=True)
    made = add_tokens(data, tokens or {})
    config = config or tolerant_config(tmp_path / "config")
    args = [
        "--data-dir",
        str(data),
        "--host",
        "127.0.0.1",
        "--snapshot-interval-s",
        str(snapshot_interval_s),
        "--config",
        str(config),
    ]
    args += ["--viewer-port", "0"] if viewer else ["--no-viewer"]
    if calibration_dir is not None:
        args += ["--calibration-dir", str(calibration_dir)]
    if tls is not None:
        args += ["--tls-cert", str(tls[0]), "--tls-key", str(tls[1])]
    args += list(extra_args)
    handle = ServerHandle(
        data_dir=data,
        args=args,
        log_path=tmp_path / f"server-{data.name}.log",
        tokens=made,
        tls_certificate=None if tls is None else tls[0],
    )
    handle.start()
    try:
        yield handle
    finally:
        handle.stop()


# ------------------------------------------------------------------------------------------ the procedure, in REST


def state(client: httpx.Client) -> dict:
    response = client.get("/api/state")
    response.raise_for_status()
    return response.json()


def wait_for(client: httpx.Client, condition: Callable[[dict], bool], timeout_s: float, what: str) -> dict:
    """Poll GET /api/state until condition(state) holds; AssertionError naming `what` and the state otherwise."""
    deadline = time.monotonic() + timeout_s
    while True:
        current = state(client)
        if condition(current):
            return current
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not done after {timeout_s:g} s; state {current['state']}")
        time.sleep(0.1)


def current_state(document: dict) -> str:
    return document["state"]["current"]


def command(client: httpx.Client, path: str, body: dict | None = None) -> dict:
    """POST a command that must be accepted; AssertionError with the server's reason otherwise."""
    response = client.post(path, json=body)
    assert response.status_code == 200, f"POST {path}: {response.status_code} {response.text}"
    return response.json()


def bring_to_ready(client: httpx.Client, timeout_s: float = 60.0) -> dict:
    """Take the lease and bring the instrument to ready from wherever it is (fault, e-stop, a scan, disconnected).

    A step that the engine refuses because it has faulted meanwhile is retried from the new state; each fault
    met on the way is recorded in ENGINE_FAILURES."""
    command(client, "/api/lease/take")
    steps = {
        "fault": "/api/instrument/reset",
        "estop": "/api/instrument/reset",
        "disconnected": "/api/instrument/connect",
        "idle": "/api/instrument/power_on",
        "scanning": "/api/scans/current/abort",
        "paused": "/api/scans/current/abort",
        "calibrating": "/api/scans/current/abort",
        "moving_to_target": "/api/scans/current/abort",
        "laser_armed": "/api/laser/disarm",
    }
    deadline = time.monotonic() + timeout_s
    while True:
        current = state(client)
        name = current_state(current)
        if name == "ready":
            return current
        assert time.monotonic() < deadline, f"bring to ready: still {current['state']} after {timeout_s:g} s"
        if name == "fault":
            ENGINE_FAILURES.append(f"fault while bringing to ready: {current['state']['fault_cause']}")
        if name in steps:
            client.post(steps[name])
        time.sleep(0.1)


def calibrate(client: httpx.Client) -> dict:
    """The operator's calibration through the REST API: darkfield with the probe lifted, then phi. Returns the
    state at the end (its calibration says what was achieved; a fault on the way ends the attempt)."""
    bring_to_ready(client)
    command(client, "/api/sim/probe", {"lifted": True})
    try:
        command(client, "/api/calibration/background")
        wait_for(client, lambda s: current_state(s) != "calibrating", 30.0, "darkfield background")
    finally:
        command(client, "/api/sim/probe", {"lifted": False})
    bring_to_ready(client)
    command(client, "/api/calibration/phi")
    return wait_for(client, lambda s: current_state(s) != "calibrating", 60.0, "phi calibration")


def run_scan(client: httpx.Client, plan: dict, timeout_s: float = 60.0) -> dict:
    """Plan, start and wait for the end of a scan; returns GET /api/scans/{id} (whatever its outcome)."""
    planned = client.post("/api/plans", json=plan)
    assert planned.status_code == 200, planned.text
    started = command(client, "/api/scans", {"plan_id": planned.json()["plan_id"]})
    scan_id = started["scan_id"]
    deadline = time.monotonic() + timeout_s
    while True:
        document = client.get(f"/api/scans/{scan_id}").json()
        if document["status"] not in ("approaching", "running", "paused"):
            return document
        assert time.monotonic() < deadline, f"scan {scan_id} still {document['status']} after {timeout_s:g} s"
        time.sleep(0.1)


SMALL_SPIRAL = {"pattern": "spiral", "diameter_um": 400.0, "speed_um_s": 1000.0}
"""A scan of about a second: enough frames for a mosaic, short enough for many tests."""

ENGINE_FAILURES: list[str] = []
"""What the live engine got wrong during the test session and was retried; tests print it, so that a run
shows how often the engine (not the server) failed."""


def scan_completed(client: httpx.Client, plan: dict, attempts: int = 4, timeout_s: float = 60.0) -> dict:
    """A completed scan of the plan. The live engine on a loaded machine can fault a scan (registration lost
    after bursts of late frames, a motor controller's readback late); such a scan is recorded in ENGINE_FAILURES
    and the scan is run again."""
    for _ in range(attempts):
        try:
            bring_to_ready(client)
            document = run_scan(client, plan, timeout_s)
        except AssertionError as refused:  # the engine faulted between two steps and refused the next one
            ENGINE_FAILURES.append(f"scan attempt: {refused}")
            continue
        if document["status"] == "completed":
            return document
        cause = state(client)["state"].get("fault_cause")
        ENGINE_FAILURES.append(f"scan {document['scan_id']} {document['status']}: {cause}")
    raise AssertionError(f"no scan completed in {attempts} attempts: {ENGINE_FAILURES[-attempts:]}")


def calibrate_until_done(client: httpx.Client, attempts: int = 4) -> dict:
    """calibrate(), again if the engine faulted or refused the fit (the scans disagreed: registration trouble
    under load); each failure is recorded in ENGINE_FAILURES."""
    for _ in range(attempts):
        try:
            calibrated = calibrate(client)
        except AssertionError as refused:
            ENGINE_FAILURES.append(f"calibration attempt: {refused}")
            continue
        if calibrated["calibration"]["phi"]:
            return calibrated
        ENGINE_FAILURES.append(f"calibration: {calibrated['state']}")
    raise AssertionError(f"phi calibration failed {attempts} times: {ENGINE_FAILURES[-attempts:]}")


def make_calibration(directory: Path, config: Path | None = None) -> Path:
    """A probe calibration (phi and darkfield) of the simulated instrument saved in directory, made by the
    headless procedure on the virtual clock (deterministic, and not upset by a loaded machine the way a live
    calibration is); a live server started with --calibration-dir directory loads it and can scan after connect
    and power on."""
    session = open_session(load_config(config), realtime=False, calibration_dir=directory)
    session.close()
    return directory


# pytest registers a fixture once for every test module that imports it; the calibration is kept here, so that
# every module of a session shares one.
_SHARED: dict[str, Path] = {}


@pytest.fixture(scope="session")
def server_calibration_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A calibration directory (phi and darkfield) made once per test session (make_calibration)."""
    if "calibration" not in _SHARED:
        base = tmp_path_factory.mktemp("server-calibration")
        _SHARED["calibration"] = make_calibration(base / "calibration", tolerant_config(base / "config"))
    return _SHARED["calibration"]


ROLES: dict[str, TokenSpec] = {
    "alice": "surgeon",
    "bob": "surgeon",
    "bot": "automation",
    "robo": ("automation", True),
    "eve": "observer",
}
"""The users of token_server: two surgeons, an automation token without and one with may_fire, an observer."""


@pytest.fixture(scope="module")
def token_server(tmp_path_factory: pytest.TempPathFactory, server_calibration_dir: Path) -> Iterator[ServerHandle]:
    """A calibrated server with the ROLES tokens and the 3D view, for the tests of one module (leave it as you
    found it: release the lease; bring_to_ready() recovers the instrument from wherever it is). Per module, not
    per session: even idle, a live server's engine, CAN bus and simulator take more than a core, which the next
    module's own servers need."""
    base = tmp_path_factory.mktemp("token-server")
    calibration = shutil.copytree(server_calibration_dir, base / "calibration")  # its own: it may recalibrate
    with running_server(base, tokens=ROLES, calibration_dir=calibration, viewer=True) as server:
        yield server


@pytest.fixture()
def alice(token_server: ServerHandle) -> Iterator[httpx.Client]:
    """The surgeon holding the lease, the instrument ready; the lease is released afterwards."""
    with token_server.client("alice") as client:
        bring_to_ready(client)
        yield client
        client.post("/api/lease/release")
