"""Everything one running server holds: the instrument session (the live engine on the configured instrument, built
by the factory the composition root hands over), the database, the scan archiver, the streaming hub, tokens, the
control lease, the plans made so far and the 3D view.

Start-up order matters for what a crash can lose: the database is opened first and what the previous server left
running is marked interrupted (partial results kept), then scan ids continue after the last one recorded, then the
session is built (its engine started) and every one of its events goes to the database from the first.
"""

from __future__ import annotations

import fcntl
import logging
import os
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, TypeVar

import numpy as np

from engine.clock import RealClock
from engine.config import InstrumentConfig
from engine.engine import Engine
from engine.events import SCAN_END_CODES, Event, EventCode, EventKind
from engine.scan_record import number_scans_from
from engine.trajectory import ScanPlan
from server.auth import Principal, TokenStore
from server.lease import ControlLease
from server.messages import to_json
from server.results import ScanArchiver, mark_interrupted
from server.session_port import ServedSession, SessionFactory
from server.settings import ServerSettings
from server.store import Store
from server.streams import Channel, Hub

if TYPE_CHECKING:
    from server.scene3d import TipScene

log = logging.getLogger(__name__)

_PLANS_KEPT = 256
_Part = TypeVar("_Part")


class ServerStartError(RuntimeError):
    """The server cannot start; the message says why (shown as one line by `endoscan serve`)."""


@dataclass(frozen=True)
class StoredPlan:
    plan_id: str
    plan: ScanPlan
    figures: dict
    outline_um: list[list[float]]


class PlanBook:
    """Plans validated by POST /api/plans, by id, the newest _PLANS_KEPT of them."""

    def __init__(self) -> None:
        self._plans: OrderedDict[str, StoredPlan] = OrderedDict()
        self._count = 0

    def add(self, plan: ScanPlan, figures: dict, outline_um: list[list[float]]) -> StoredPlan:
        self._count += 1
        stored = StoredPlan(f"p{self._count}", plan, figures, outline_um)
        self._plans[stored.plan_id] = stored
        while len(self._plans) > _PLANS_KEPT:
            self._plans.popitem(last=False)
        return stored

    def get(self, plan_id: str) -> StoredPlan | None:
        return self._plans.get(plan_id)


class ServerRuntime:
    """See the module docstring. start() and stop() run on the main thread, around uvicorn.

    open_session builds the session (its engine live, on the RealClock) when start() has opened the database;
    config is the one the session was built from (the devices and probe reported in the state, the plans'
    workspace). The store, session, archiver and hub exist from start() on: the routes read them only then."""

    def __init__(self, settings: ServerSettings, config: InstrumentConfig, open_session: SessionFactory) -> None:
        self.settings = settings
        self.config = config
        self._open_session = open_session
        self.paths = settings.paths
        self.tokens = TokenStore(self.paths.tokens)
        self.lease = ControlLease()
        self.plans = PlanBook()
        self.sim_state = {"probe_lifted": False, "stage_moving": False}
        self._lock_file: IO[str] | None = None
        self._store: Store | None = None
        self._session: ServedSession | None = None
        self._clock: RealClock | None = None
        self.session_id = 0
        self._archiver: ScanArchiver | None = None
        self._hub: Hub | None = None
        self.viewer: TipScene | None = None
        self._wall_offset_s = 0.0
        self._current_scan_id: int | None = None

    # ------------------------------------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self.paths.root.mkdir(parents=True, exist_ok=True)
        self._take_data_dir()
        store = Store(self.paths.database)
        self._store = store
        interrupted = store.close_previous_sessions()
        mark_interrupted(interrupted)
        number_scans_from(store.max_scan_id() + 1)
        self.session_id = store.begin_session(self.settings.host, self.settings.port, os.getpid())
        store.start()
        session = self._open_session()
        engine = session.engine
        if not isinstance(engine.clock, RealClock):
            session.close()
            raise ServerStartError(
                f"the console server serves a live session (on the RealClock), not one on a "
                f"{type(engine.clock).__name__}"
            )
        self._session = session
        self._clock = engine.clock
        self._wall_offset_s = time.time() - engine.clock.now_s()
        # Events the engine logged while it was built (a calibration loaded) are recorded too.
        built = engine.events.last_seq
        engine.events.subscribe(self._on_event)
        for event in engine.events.events():
            if event.seq <= built:
                self._on_event(event)
        engine.events.append(
            EventCode.session_started,
            f"console server session {self.session_id} started",
            session_id=self.session_id,
            data_dir=str(self.paths.root),
            calibration_dir=str(self.settings.effective_calibration_dir),
        )
        for row in interrupted:
            engine.events.append(
                EventCode.scan_interrupted,
                f"scan {row['id']} was interrupted: the server of "
                f"session {row['session_id']} stopped while it ran; "
                f"partial results kept",
                scan_id=row["id"],
            )
        archiver = ScanArchiver(
            engine, store, self.paths, self.session_id, self.wall_time_of, self.settings.snapshot_interval_s
        )
        self._archiver = archiver
        archiver.start()
        hub = Hub(engine, self.settings, self.state_document, self.wall_time_of)
        self._hub = hub
        self.lease.on_change(
            lambda state: hub.broadcast_threadsafe(Channel.state, to_json({"type": "lease", "lease": state.as_dict()}))
        )
        if self.settings.viewer_port is not None:
            self._start_viewer()

    def _take_data_dir(self) -> None:
        """One server per data directory: a second one would interleave two sessions' writes."""
        lock_file = open(self.paths.lock, "a+")
        try:
            fcntl.flock(lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock_file.close()
            raise ServerStartError(f"{self.paths.root} is in use by another endoscan server") from None
        lock_file.truncate(0)
        lock_file.write(f"{os.getpid()}\n")
        lock_file.flush()
        self._lock_file = lock_file

    def _start_viewer(self) -> None:
        from server.scene3d import TipScene

        viewer = TipScene(
            self.config,
            self.settings.viewer_host,
            self.settings.viewer_port or 0,
            auth_configured=self.tokens.configured,
        )
        viewer.start()
        viewer.attach(self.engine)
        self.viewer = viewer

    def stop(self) -> None:
        """End the session cleanly: a running scan is aborted and archived, then everything closes."""
        if self.viewer is not None:
            self.viewer.stop()
        session = self._session
        if session is not None:
            scan = session.engine.current_scan
            if scan is not None and not scan.finished:
                session.engine.abort_scan(source="server shutdown")
        if self._archiver is not None:
            self._archiver.stop()
        if session is not None:
            session.close()
        if self._store is not None:
            self._store.end_session(self.session_id, "stopped")
            self._store.stop()
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    # ---------------------------------------------------------------------------------------------- read-outs

    @property
    def store(self) -> Store:
        """The session's database (opened by start())."""
        return _started(self._store, "store")

    @property
    def session(self) -> ServedSession:
        """The instrument session served (built by start())."""
        return _started(self._session, "session")

    @property
    def engine(self) -> Engine:
        return self.session.engine

    @property
    def clock(self) -> RealClock:
        """The engine's clock: a live session's, so that clients can relate its times to time.perf_counter."""
        return _started(self._clock, "clock")

    @property
    def archiver(self) -> ScanArchiver:
        """What writes each scan's results to disk (started by start())."""
        return _started(self._archiver, "archiver")

    @property
    def hub(self) -> Hub:
        """The WebSocket streams' hub (made by start(); its pumps run for the app's lifespan)."""
        return _started(self._hub, "hub")

    def wall_time_of(self, t_s: float) -> float:
        """Unix time of an engine-clock time of this session."""
        return self._wall_offset_s + t_s

    def current_scan_id(self) -> int | None:
        scan = self.engine.current_scan
        return None if scan is None or scan.finished else scan.scan_id

    def _on_event(self, event: Event) -> None:
        """EventLog listener, on whichever engine thread appended: tag the event with its scan, queue it."""
        details = event.details
        tagged_scan_id = details.get("scan_id")
        scan_id = tagged_scan_id if isinstance(tagged_scan_id, int) else self._current_scan_id
        if event.kind is EventKind.scan and scan_id is not None:
            self._current_scan_id = None if event.code in SCAN_END_CODES else scan_id
            if self._archiver is not None:
                self._archiver.wake()
        self.store.add_event(self.session_id, event.as_dict(), self.wall_time_of(event.t_s), scan_id)

    def session_document(self, principal: Principal) -> dict:
        """GET /api/session, and the hello of /ws/state."""
        return {
            "auth": "token" if self.tokens.configured else "none",
            "user": principal.as_dict(),
            "lease": self.lease.state.as_dict(),
            "holds_lease": self.lease.held_by(principal),
            "can_control": principal.may_control,
            "can_fire": principal.can_fire,
            "session_id": self.session_id,
        }

    def state_document(self) -> dict:
        """GET /api/state, and the state messages of /ws/state."""
        engine = self.engine
        engine_status = engine.status()
        status = engine_status.as_dict()
        backends = self.session.device_backends
        delays_ms = np.asarray(engine.acquisition_delays_s, dtype=float) * 1e3
        telemetry = self._hub.latest_telemetry if self._hub is not None else None
        clock = self.clock
        scan = status["scan"]
        return {
            "session_id": self.session_id,
            "state": status["state"],
            "devices": {
                "motors": backends["motors"],
                "daq": backends["daq"],
                "camera": backends["camera"],
                "laser": backends["laser"],
                "simulated": self.session.sim is not None,
                "sim": dict(self.sim_state),
                "probe": self.config.probe,
            },
            "calibration": status["calibrated"],
            "timing": {
                **engine_status.loop.as_dict(),
                "scheduler": engine.loop_scheduler,
                "frames_seen": engine.frames_seen,
                "frame_rate_hz": None if telemetry is None else telemetry.frame_rate_hz,
                "frame_to_correction_p50_ms": float(np.percentile(delays_ms, 50)) if delays_ms.size else None,
                "frame_to_correction_p95_ms": float(np.percentile(delays_ms, 95)) if delays_ms.size else None,
            },
            "laser": status["laser"],
            "laser_target": status["target"],
            "scan": scan,
            "lease": self.lease.state.as_dict(),
            "clock": {"now_s": clock.now_s(), "epoch_perf_s": clock.epoch_perf_s, "wall_time": time.time()},
            "storage": {"data_dir": str(self.paths.root), "database_write_failures": self.store.write_failures},
        }


def _started(part: _Part | None, name: str) -> _Part:
    """part, which exists once the runtime has started; before that a route or stream has nothing to read."""
    if part is None:
        raise RuntimeError(f"the server runtime has no {name} before start()")
    return part
