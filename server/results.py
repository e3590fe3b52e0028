"""Each scan's result files, written beside the database so that a crash loses at most the last moments.

A scan's folder (DataDir.scan_dir) holds mosaic.png (display-scaled), mosaic.ome.tif (intensities and the physical
pixel size), trajectory.csv (planned, commanded, estimated and measured tip positions), events.jsonl (the events
of the scan) and summary.json (status, figures, frames, coverage; partial while the files are a snapshot). While a
scan runs they are rewritten every snapshot_interval_s, and on request (a download of the mosaic so far); when it
ends they are written once more, final, and the database row with them. Files are replaced atomically (written
aside, then renamed), so a reader or a crash never sees half a file.

Everything here runs on the archiver's own thread or a request's worker thread, never on the engine's.
"""

from __future__ import annotations

import errno
import itertools
import json
import logging
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from engine.engine import Engine
from engine.events import EventCode
from engine.mosaic_export import write_ome_tiff, write_png
from engine.scan_record import ScanRecord, write_trajectory_csv
from server.settings import DataDir
from server.store import Store, StoreError

log = logging.getLogger(__name__)
_write_numbers = itertools.count(1)
"""Numbers each write of this process (itertools.count's next() is atomic under the GIL)."""

RESULT_FILES = ("mosaic.png", "mosaic.ome.tif", "trajectory.csv", "events.jsonl", "summary.json")
_POLL_S = 0.25
_FINAL_SETTLE_S = 0.2
"""The final results are written this long after the scan's end at the earliest: the frames still in the image
pipeline when it ended (a few frame periods) are inserted into its mosaic by then."""
_DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
_FRESH_ENOUGH_S = 0.5
"""A download within this long of the last snapshot is served that snapshot instead of rendering a new one."""


@dataclass
class _Tracked:
    record: ScanRecord
    directory: Path
    created_at: float
    lock: threading.Lock = field(default_factory=threading.Lock)
    snapshot_at: float | None = None
    final: bool = False
    disk_full: bool = False


class ScanArchiver:
    """Keeps every scan of this session on disk and in the database; see the module docstring."""

    def __init__(
        self,
        engine: Engine,
        store: Store,
        paths: DataDir,
        session_id: int,
        wall_time_of: Callable[[float], float],
        snapshot_interval_s: float,
    ) -> None:
        self._engine = engine
        self._store = store
        self._paths = paths
        self._session_id = session_id
        self._wall_time_of = wall_time_of
        self._interval_s = snapshot_interval_s
        self._tracked: dict[int, _Tracked] = {}
        self._archived: set[int] = set()
        """Scans whose final files and row are committed: released from memory, served from the archive."""
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._running = threading.Event()
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------------------------------------- lifecycle

    def start(self) -> None:
        self._running.set()
        self._thread = threading.Thread(target=self._main, name="endoscan-archiver", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Write what every scan has, final for the finished ones."""
        self._running.clear()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30.0)
            self._thread = None
        self._pass()

    def wake(self) -> None:
        """Look now (a scan started or ended); safe from any thread, including the engine's."""
        self._wake.set()

    def _main(self) -> None:
        while self._running.is_set():
            self._wake.wait(_POLL_S)
            self._wake.clear()
            try:
                self._pass()
            except Exception:  # the archiver must outlive one bad write; the next pass retries
                log.exception("scan archiving failed")

    def _pass(self) -> None:
        for record in list(self._engine.scans):
            if record.scan_id in self._archived:
                continue
            tracked = self.track(record)
            if tracked.final:
                self._release(tracked)  # one whose release waited for the database
                continue
            if record.finished:
                self._write(tracked, final=True)
            elif tracked.snapshot_at is None or time.time() - tracked.snapshot_at >= self._interval_s:
                self._write(tracked, final=False)

    # ------------------------------------------------------------------------------------------------ tracking

    def track(self, record: ScanRecord) -> _Tracked:
        """Register a scan of this session (idempotent): its folder made and its database row queued before any
        other thread can see it. The request that starts a scan and the archiver woken by its start event both
        register it; a registration published before its folder existed let the archiver's first write fail."""
        with self._lock:
            tracked = self._tracked.get(record.scan_id)
            if tracked is not None:
                return tracked
            directory = self._paths.scan_dir(record.scan_id)
            directory.mkdir(parents=True, exist_ok=True)
            remove_leftover_temporaries(directory)
            tracked = _Tracked(record, directory, time.time())
            self._store.add_scan(
                record.scan_id,
                self._session_id,
                record.status.value,
                record.plan.model_dump(mode="json"),
                record.figures.to_dict(),
                tracked.created_at,
                str(directory),
            )
            self._tracked[record.scan_id] = tracked
        return tracked

    def live_record(self, scan_id: int) -> ScanRecord | None:
        with self._lock:
            tracked = self._tracked.get(scan_id)
        return None if tracked is None else tracked.record

    def current_files(self, scan_id: int) -> Path | None:
        """For a download: a scan of this session gets its files brought up to date (the mosaic so far while it
        runs, the final files once it has ended); returns its folder, or None for a scan of an earlier session."""
        with self._lock:
            tracked = self._tracked.get(scan_id)
        if tracked is None:
            return None
        if not tracked.final:
            fresh = tracked.snapshot_at is not None and time.time() - tracked.snapshot_at < _FRESH_ENOUGH_S
            if tracked.record.finished or not fresh:
                self._write(tracked, final=tracked.record.finished)
        return tracked.directory

    # ------------------------------------------------------------------------------------------------- writing

    def _write(self, tracked: _Tracked, final: bool) -> None:
        with tracked.lock:
            if tracked.final:
                return
            try:
                self._write_files(tracked, final)
            except OSError as error:
                if error.errno not in _DISK_FULL_ERRNOS:
                    raise
                self._disk_full(tracked)
                return
            if tracked.disk_full:
                tracked.disk_full = False
                log.warning(
                    "scan %d: there is room on the data disk again; its files are written", tracked.record.scan_id
                )
        if tracked.final:
            self._release(tracked)

    def _release(self, tracked: _Tracked) -> None:
        """A scan archived for good is let go (its mosaic, samples and estimates), once its row is committed, so
        that a reader of the database never sees an older row than the files. Until then it stays tracked."""
        try:
            self._store.flush()
        except StoreError:
            return
        with self._lock:
            self._tracked.pop(tracked.record.scan_id, None)
            self._archived.add(tracked.record.scan_id)

    def _disk_full(self, tracked: _Tracked) -> None:
        """The data disk is full: the scan is stopped (its mosaic kept in memory, its files on disk the last whole
        snapshot, since every file is replaced whole or not at all), the operator told once, and the final files
        written by a later pass once there is room."""
        if tracked.disk_full:
            return
        tracked.disk_full = True
        record = tracked.record
        if not record.finished and not self._engine.stop_scan(source="archiver").accepted:
            self._engine.abort_scan(source="archiver")
        free_mb = shutil.disk_usage(tracked.directory).free / 1e6
        kept = "no files yet" if tracked.snapshot_at is None else "its files as they were at the last snapshot"
        self._engine.events.append(
            EventCode.storage_full,
            f"The data disk is full ({free_mb:.0f} MB free): scan {record.scan_id} was stopped so that nothing more is "
            f"lost. It keeps {kept}; make room on the disk and its final files are written.",
            scan_id=record.scan_id,
            data_dir=str(self._paths.root),
            free_bytes=int(free_mb * 1e6),
        )
        log.error("scan %d: the data disk is full; the scan was stopped", record.scan_id)

    def _write_files(self, tracked: _Tracked, final: bool) -> None:
        """Each result file replaced whole; the summary last, then the database row (see the module docstring)."""
        record = tracked.record
        directory = tracked.directory
        mosaic = record.mosaic
        if final and record.t_ended_s is not None:
            # A frame in the image pipeline when the scan ended still lands in the mosaic: wait for it.
            time.sleep(max(0.0, _FINAL_SETTLE_S - (self._engine.clock.now_s() - record.t_ended_s)))
        region_um = None if mosaic is None else mosaic.bounds_um()
        if region_um is not None:
            # One region for both, so that the PNG and the OME-TIFF match pixel for pixel.
            _replace(directory / "mosaic.png", lambda path: write_png(path, mosaic, region_um), ".png")
            _replace(
                directory / "mosaic.ome.tif",
                lambda path: write_ome_tiff(path, mosaic, region_um=region_um),
                ".ome.tif",
            )
        if record.samples:
            _replace(directory / "trajectory.csv", lambda path: write_trajectory_csv(path, record), ".csv")
        events = self._store.events(scan_id=record.scan_id, limit=100_000)
        _replace(
            directory / "events.jsonl",
            lambda path: path.write_text("".join(json.dumps(event) + "\n" for event in events), encoding="utf-8"),
            ".jsonl",
        )
        now = time.time()
        summary = self.summary(record, partial=not final)
        if final:
            summary["control_loop"] = self._engine.loop_stats.snapshot().as_dict()
        _replace_json(directory / "summary.json", summary)
        self._store.update_scan(
            record.scan_id, record.status.value, summary, summary["started_at"], summary["ended_at"], now, final
        )
        tracked.snapshot_at = now
        tracked.final = final
        log.info("scan %d: %s results written to %s", record.scan_id, "final" if final else "partial", directory)

    def summary(self, record: ScanRecord, partial: bool) -> dict:
        """The scan's summary as the files and the database keep it, with wall-clock times."""
        summary = record.summary().as_dict()
        summary.update(
            {
                "session_id": self._session_id,
                "partial": partial,
                "started_at": None if record.t_started_s is None else self._wall_time_of(record.t_started_s),
                "ended_at": None if record.t_ended_s is None else self._wall_time_of(record.t_ended_s),
            }
        )
        return summary


_TEMPORARY_MARK = ".tmp-"
"""In the name of a file being written aside (".events.tmp-<unique>.jsonl"): only such files are ever removed."""


def _replace(target: Path, write: Callable[[Path], object], suffix: str) -> None:
    """Write through a temporary file beside the target, then rename over it: readers see old or new, whole. The
    temporary name is unique to this one write, so no other writer (thread or process) can rename or remove it."""
    stem = target.name.removesuffix(suffix)
    temporary = target.with_name(f".{stem}{_TEMPORARY_MARK}{os.getpid()}-{next(_write_numbers)}{suffix}")
    try:
        write(temporary)
        os.replace(temporary, target)
    finally:
        temporary.unlink(missing_ok=True)


def remove_leftover_temporaries(directory: Path) -> list[Path]:
    """Remove what a writer killed mid-write left in a scan folder (its temporaries; never a result file)."""
    removed = [path for path in directory.glob(f".*{_TEMPORARY_MARK}*") if path.is_file()]
    for path in removed:
        path.unlink(missing_ok=True)
        log.warning("removed %s, left by a write that did not finish", path)
    return removed


def _replace_json(target: Path, document: dict) -> None:
    """A JSON document (indented, for people too) written as _replace writes."""
    text = json.dumps(document, indent=2) + "\n"
    _replace(target, lambda path: path.write_text(text, encoding="utf-8"), ".json")


def mark_interrupted(rows: list) -> None:
    """After a restart: the summary.json of each scan the previous server left running says interrupted, ended at
    its last snapshot (its other files are that snapshot, kept as they are)."""
    for row in rows:
        path = Path(row["results_dir"]) / "summary.json"
        try:
            summary = json.loads(path.read_text(encoding="utf-8"))
        except (FileNotFoundError, json.JSONDecodeError):
            summary = {"scan_id": row["id"]}
        ended = row["snapshot_at"] or row["started_at"] or row["created_at"]
        summary.update({"status": "interrupted", "partial": True, "ended_at": ended})
        path.parent.mkdir(parents=True, exist_ok=True)
        remove_leftover_temporaries(path.parent)
        _replace_json(path, summary)
