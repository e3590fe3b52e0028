"""Fan-out of the engine's streams to WebSocket clients, so that no client can slow the engine or another client.

One subscription per engine topic, whatever the number of clients: the engine's publish() costs the same for 1 or
50 viewers. Pumps on the server's event loop drain those subscriptions, encode once (JPEG on a worker thread) and
hand the same bytes to every client's Outbox. An Outbox holds what its client has not been sent yet and only what
is still worth sending: the newest live frame (a newer one replaces it), the newest version of each changed mosaic
tile (keyed by tile), and a bounded queue of JSON messages (events, state, telemetry). A client whose connection
is slow has its own writer task waiting on its own socket; meanwhile its Outbox replaces old frames and tiles and
counts them, and the next thing it is sent is {"type": "dropped", ...} saying how many it lost.

Channels: state (events, state documents, lease changes: never queued behind images), telemetry (JSON at the
engine's 60 Hz, or what the client asked for), images (binary frames and tiles). A client joining the images
channel mid-scan first gets the scan's mosaic_reset and every tile encoded so far.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

from engine.engine import Engine
from engine.mosaic import Mosaic
from engine.publish import Delivery, Subscription
from engine.telemetry import MosaicUpdate, StateUpdate, Telemetry
from server.auth import Principal
from server.messages import frame_message, mosaic_reset_message, tile_messages, to_json
from server.settings import ServerSettings

log = logging.getLogger(__name__)

Message = str | bytes
_TILE_FOLLOW_S = 0.5
"""How often the tile pump looks for a new scan's mosaic when no update arrives."""
_STATE_PERIOD_S = 1.0
"""A state document goes to state clients at least this often (timing statistics change without events)."""


class Channel(str, Enum):
    state = "state"
    telemetry = "telemetry"
    images = "images"


# Per-client bound of queued JSON messages: telemetry keeps a short backlog (a hiccup of the event loop must not
# count as a loss), the state channel a long one (events should not be lost).
_QUEUE_LIMITS = {Channel.state: 10_000, Channel.telemetry: 8, Channel.images: 64}


class Outbox:
    """One client's pending messages (event-loop thread only); see the module docstring."""

    def __init__(self, queue_limit: int) -> None:
        self._queue: deque[Message] = deque()
        self._queue_limit = queue_limit
        self._frame: bytes | None = None
        self._tiles: dict[tuple[int, int], bytes] = {}
        self._dropped = {"frames": 0, "tiles": 0, "messages": 0}
        self._ready = asyncio.Event()

    def put(self, message: Message) -> None:
        if len(self._queue) >= self._queue_limit:
            self._queue.popleft()
            self._dropped["messages"] += 1
        self._queue.append(message)
        self._ready.set()

    def put_frame(self, message: bytes) -> None:
        if self._frame is not None:
            self._dropped["frames"] += 1
        self._frame = message
        self._ready.set()

    def put_tiles(self, tiles: list[tuple[tuple[int, int], bytes]]) -> None:
        for key, message in tiles:
            if key in self._tiles:
                self._dropped["tiles"] += 1
            self._tiles[key] = message
        if tiles:
            self._ready.set()

    def reset_tiles(self, reset: bytes) -> None:
        """A new mosaic: tiles of the old one still pending are obsolete (not lost), the reset goes first."""
        self._tiles.clear()
        self.put(reset)

    def pending(self) -> int:
        return len(self._queue) + (self._frame is not None) + len(self._tiles)

    async def take(self) -> list[Message]:
        """Wait for something to send; returns it in order: a dropped notice, queued messages, frame, tiles."""
        while not self.pending():
            self._ready.clear()
            await self._ready.wait()
        batch: list[Message] = []
        lost = sum(self._dropped.values())
        if lost:
            batch.append(to_json({"type": "dropped", "count": lost, **self._dropped}))
            self._dropped = {key: 0 for key in self._dropped}
        batch.extend(self._queue)
        self._queue.clear()
        if self._frame is not None:
            batch.append(self._frame)
            self._frame = None
        batch.extend(self._tiles.values())
        self._tiles.clear()
        return batch


@dataclass(eq=False)
class StreamClient:
    """One WebSocket connection and the decimation it asked for (subscribe messages); hashed by identity."""

    principal: Principal
    channel: Channel
    outbox: Outbox
    frame_hz: float = 15.0
    tiles: bool = True
    telemetry_hz: float | None = None  # None: every sample the engine publishes
    last_frame_t_s: float = field(default=-1e9)
    last_telemetry_t_s: float = field(default=-1e9)

    def subscription(self) -> dict[str, Any]:
        return {"frame_hz": self.frame_hz, "tiles": self.tiles, "telemetry_hz": self.telemetry_hz}


def new_client(principal: Principal, channel: Channel) -> StreamClient:
    """A client of a channel with its Outbox and the default decimation."""
    return StreamClient(principal, channel, Outbox(_QUEUE_LIMITS[channel]))


def _due(last_t_s: float, t_s: float, rate_hz: float | None, period_s: float) -> bool:
    """Whether a sample at t_s is due for a client decimated to rate_hz (half a source period of slack, so that
    asking for the source's own rate gets every sample)."""
    if rate_hz is None:
        return True
    return rate_hz > 0 and t_s - last_t_s >= 1.0 / rate_hz - period_s / 2.0


class Hub:
    """The pumps and the clients; start() and every client method run on the server's event loop."""

    def __init__(
        self,
        engine: Engine,
        settings: ServerSettings,
        state_document: Callable[[], dict],
        wall_time_of: Callable[[float], float],
    ) -> None:
        self._engine = engine
        self._settings = settings
        self._state_document = state_document
        self._wall_time_of = wall_time_of
        self._clients: dict[Channel, set[StreamClient]] = {channel: set() for channel in Channel}
        self._encoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="endoscan-jpeg")
        self._loop: asyncio.AbstractEventLoop | None = None
        self._tasks: list[asyncio.Task] = []
        self._subscriptions: list[Subscription] = []
        self._frame_period_s = 1.0 / engine.config.active_probe.fps
        self._telemetry_period_s = 1.0 / engine.settings.telemetry_hz
        self._images_wanted = asyncio.Event()  # bound to the event loop that first waits on it (start()'s)
        self._mosaic: Mosaic | None = None
        self._mosaic_scan_id: int | None = None
        self._viewer_id: int | None = None
        self._reset: bytes | None = None
        self._tile_cache: dict[tuple[int, int], bytes] = {}
        self.latest_telemetry: Telemetry | None = None

    # ---------------------------------------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        engine = self._engine
        telemetry = engine.telemetry.subscribe(maxlen=64)
        state = engine.state_updates.subscribe(maxlen=4096)
        self._subscriptions = [telemetry, state]
        self._tasks = [
            asyncio.create_task(_supervised(name, pump), name=name)
            for name, pump in (
                ("telemetry-pump", lambda: self._pump_telemetry(telemetry)),
                ("frame-pump", self._pump_frames),
                ("tile-pump", self._pump_tiles),
                ("state-pump", lambda: self._pump_state(state)),
            )
        ]

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for subscription in self._subscriptions:
            subscription.close()
        if self._mosaic is not None and self._viewer_id is not None:
            self._mosaic.unregister_viewer(self._viewer_id)
        self._encoder.shutdown(wait=True)

    # ------------------------------------------------------------------------------------------------ clients

    def add(self, client: StreamClient) -> None:
        if client.channel is Channel.images:
            if self._reset is not None:
                client.outbox.reset_tiles(self._reset)
                client.outbox.put_tiles(list(self._tile_cache.items()))
            self._images_wanted.set()
        self._clients[client.channel].add(client)

    def remove(self, client: StreamClient) -> None:
        self._clients[client.channel].discard(client)
        if not self._clients[Channel.images]:
            self._images_wanted.clear()

    def broadcast(self, channel: Channel, message: Message) -> None:
        for client in self._clients[channel]:
            client.outbox.put(message)

    def broadcast_threadsafe(self, channel: Channel, message: Message) -> None:
        """From a worker thread (a request handler): hand the message to the event loop."""
        if self._loop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self.broadcast, channel, message)

    # -------------------------------------------------------------------------------------------------- pumps

    async def _pump_telemetry(self, subscription: Subscription[Telemetry]) -> None:
        while True:
            delivery = await subscription.get()
            item = delivery.item
            self.latest_telemetry = item
            if delivery.dropped_before:  # the event loop itself fell behind the engine
                self.broadcast(
                    Channel.telemetry,
                    to_json({"type": "dropped", "count": delivery.dropped_before, "messages": delivery.dropped_before}),
                )
            clients = [
                client
                for client in self._clients[Channel.telemetry]
                if _due(client.last_telemetry_t_s, item.t_s, client.telemetry_hz, self._telemetry_period_s)
            ]
            if not clients:
                continue
            text = to_json({"type": "telemetry", **item.as_dict()})
            for client in clients:
                client.last_telemetry_t_s = item.t_s
                client.outbox.put(text)

    async def _pump_frames(self) -> None:
        """Live frames while image clients are connected; without them the engine's 120 frames a second do not
        even wake the event loop (the subscription is closed)."""
        while True:
            await self._images_wanted.wait()
            subscription = self._engine.frames.subscribe(maxlen=1)
            try:
                await self._frames_while_wanted(subscription)
            finally:
                subscription.close()

    async def _frames_while_wanted(self, subscription: Subscription) -> None:
        loop = asyncio.get_running_loop()
        hz_max = self._settings.frame_hz_max
        while self._images_wanted.is_set():
            frame = (await subscription.get()).item
            clients = [
                client
                for client in self._clients[Channel.images]
                if _due(client.last_frame_t_s, frame.t_acq_s, min(client.frame_hz, hz_max), self._frame_period_s)
            ]
            if not clients:
                continue
            message = await loop.run_in_executor(
                self._encoder, frame_message, frame, self._settings.jpeg_quality, self._engine.clock.now_s()
            )
            for client in clients:
                client.last_frame_t_s = frame.t_acq_s
                if client in self._clients[Channel.images]:
                    client.outbox.put_frame(message)

    async def _pump_tiles(self) -> None:
        """Changed tiles while image clients are connected. Without them the mosaic keeps marking what changed for
        the hub's viewer, so the first batch after a client joins brings the cache up to date."""
        while True:
            self._follow_current_mosaic()
            try:
                await asyncio.wait_for(self._images_wanted.wait(), _TILE_FOLLOW_S)
            except TimeoutError:
                continue
            subscription = self._engine.mosaic_updates.subscribe(maxlen=512)
            try:
                await self._tiles_while_wanted(subscription)
            finally:
                subscription.close()

    async def _tiles_while_wanted(self, subscription: Subscription[MosaicUpdate]) -> None:
        loop = asyncio.get_running_loop()
        min_interval_s = 1.0 / self._settings.tile_hz_max
        t_acq_s: float | None = None
        t_first_s: float | None = None
        t_server_s: float | None = None
        while self._images_wanted.is_set():
            deliveries = await _next_batch(subscription, _TILE_FOLLOW_S)
            started = time.monotonic()
            if deliveries:
                t_server_s = self._engine.clock.now_s()
            self._follow_current_mosaic()
            mosaic, scan_id, viewer = self._mosaic, self._mosaic_scan_id, self._viewer_id
            if mosaic is None or scan_id is None or viewer is None:
                continue
            mine = [d.item for d in deliveries if d.item.scan_id == scan_id]
            if mine:
                t_first_s = mine[0].t_acq_s if t_first_s is None else t_first_s
                t_acq_s = mine[-1].t_acq_s
            keys = sorted(mosaic.take_dirty(viewer))
            if not keys:
                continue
            tiles = await loop.run_in_executor(
                self._encoder,
                tile_messages,
                mosaic,
                keys,
                scan_id,
                t_acq_s,
                t_first_s,
                t_server_s,
                self._settings.jpeg_quality,
            )
            t_first_s = None
            if mosaic is not self._mosaic:
                continue  # a new scan began while these were encoded: they belong to a mosaic nobody shows now
            self._tile_cache.update(tiles)
            for client in self._clients[Channel.images]:
                if client.tiles:
                    client.outbox.put_tiles(tiles)
            await asyncio.sleep(max(0.0, min_interval_s - (time.monotonic() - started)))

    def _follow_current_mosaic(self) -> None:
        """Switch to the current scan's mosaic when a scan has started since the last look."""
        record = self._engine.current_scan
        if record is None or record.mosaic is self._mosaic:
            return
        if self._mosaic is not None and self._viewer_id is not None:
            self._mosaic.unregister_viewer(self._viewer_id)
        self._mosaic, self._mosaic_scan_id = record.mosaic, record.scan_id
        self._viewer_id = record.mosaic.register_viewer()
        self._tile_cache = {}
        self._reset = mosaic_reset_message(record.scan_id, record.mosaic)
        for client in self._clients[Channel.images]:
            client.outbox.reset_tiles(self._reset)

    async def _pump_state(self, subscription: Subscription[StateUpdate]) -> None:
        while True:
            deliveries = await _next_batch(subscription, _STATE_PERIOD_S)
            lost = sum(delivery.dropped_before for delivery in deliveries)
            if lost:
                self.broadcast(Channel.state, to_json({"type": "dropped", "count": lost, "messages": lost}))
            for delivery in deliveries:
                event = delivery.item.event.as_dict()
                event["wall_time"] = self._wall_time_of(event["t_s"])
                self.broadcast(Channel.state, to_json({"type": "event", "event": event}))
            if self._clients[Channel.state]:
                self.broadcast(Channel.state, to_json({"type": "state", "state": self._state_document()}))


async def _supervised(name: str, pump: Callable[[], Awaitable[None]]) -> None:
    """Run a pump for the server's lifetime: a failure is logged and the pump starts again a second later,
    instead of its stream ending silently for every client."""
    while True:
        try:
            await pump()
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("%s failed; restarting it", name)
            await asyncio.sleep(1.0)


async def _next_batch(subscription: Subscription, timeout_s: float) -> list[Delivery]:
    """The next delivery and everything already buffered behind it; empty after timeout_s without one."""
    try:
        first = await asyncio.wait_for(subscription.get(), timeout_s)
    except TimeoutError:
        return []
    batch = [first]
    while (more := subscription.get_nowait()) is not None:
        batch.append(more)
    return batch
