"""Bounded publication from the engine to its consumers, which never slows the engine.

The engine publishes live frames, mosaic tiles, telemetry, state snapshots and events at its own rate, from its own
threads (the camera pipeline, the 1 kHz control loop). Viewers on a tablet over Wi-Fi, a remote supervisor or the
recorder drain them at theirs. A Topic decouples the two: publish() appends to every subscription's own bounded
buffer and returns, in time independent of how far behind any consumer is. A full buffer drops its OLDEST item
(the newest is the one a viewer wants to see) and counts it; the next Delivery tells the consumer how many items it
lost just before this one, so a viewer can say "lagging, 37 updates skipped" and a recorder, which must not lose
anything, can raise a visible fault instead of losing frames silently.

maxlen=1 is the "latest value" mode for state and telemetry snapshots: a consumer always gets the newest snapshot,
and dropped_before tells it how many it skipped.

Threads: publish() may be called from any thread. It takes the topic's lock for a few dictionary-sized operations
per subscriber; the lock is never held while waiting for a consumer, and consumers hold it only to pop one item.
A consumer may read from a thread (get_nowait) or from an asyncio loop (await get()); an awaiting consumer is woken
with loop.call_soon_threadsafe once per wait, not once per item, and nothing polls.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Delivery(Generic[T]):
    """One item handed to a consumer; dropped_before items were discarded (oldest first) just before it."""

    item: T
    dropped_before: int


class SubscriptionClosed(Exception):
    """The subscription was closed: nothing more will be delivered."""


def _wake(waiter: asyncio.Future[None]) -> None:
    if not waiter.done():
        waiter.set_result(None)


class Subscription(Generic[T]):
    """One consumer's bounded view of a Topic. Created by Topic.subscribe(); one consumer per subscription."""

    def __init__(self, topic: Topic[T], maxlen: int) -> None:
        self._topic = topic
        self._lock = topic._lock
        self._buffer: deque[T] = deque(maxlen=maxlen)
        self._dropped_since_delivery = 0
        self._dropped_total = 0
        self._closed = False
        self._waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]] | None = None

    @property
    def topic_name(self) -> str:
        return self._topic.name

    @property
    def maxlen(self) -> int:
        return self._buffer.maxlen or 0

    @property
    def pending(self) -> int:
        """Items buffered and not yet taken."""
        return len(self._buffer)

    @property
    def dropped_total(self) -> int:
        """Items this subscription lost to a full buffer since it was created."""
        return self._dropped_total

    @property
    def closed(self) -> bool:
        return self._closed

    def _offer(self, item: T) -> tuple[asyncio.AbstractEventLoop, asyncio.Future[None]] | None:
        """Buffer one item (topic lock held); returns the waiter to wake, if one is waiting."""
        if len(self._buffer) == self._buffer.maxlen:
            self._dropped_since_delivery += 1
            self._dropped_total += 1
        self._buffer.append(item)
        waiter, self._waiter = self._waiter, None
        return waiter

    def _take(self) -> Delivery[T]:
        delivery = Delivery(self._buffer.popleft(), self._dropped_since_delivery)
        self._dropped_since_delivery = 0
        return delivery

    def get_nowait(self) -> Delivery[T] | None:
        """The oldest buffered item, or None when there is none; raises SubscriptionClosed once closed."""
        with self._lock:
            if self._closed:
                raise SubscriptionClosed(f"subscription to {self._topic.name!r} is closed")
            return self._take() if self._buffer else None

    async def get(self) -> Delivery[T]:
        """Wait for the next item, from an asyncio loop; publishers may run on any thread."""
        while True:
            with self._lock:
                if self._closed:
                    raise SubscriptionClosed(f"subscription to {self._topic.name!r} is closed")
                if self._buffer:
                    return self._take()
                if self._waiter is not None:
                    raise RuntimeError(f"subscription to {self._topic.name!r} already has a waiting consumer")
                loop = asyncio.get_running_loop()
                waiter: asyncio.Future[None] = loop.create_future()
                self._waiter = (loop, waiter)
            try:
                await waiter
            finally:
                with self._lock:
                    if self._waiter is not None and self._waiter[1] is waiter:
                        self._waiter = None

    def close(self) -> None:
        """Stop receiving: buffered items are discarded and a waiting get() raises SubscriptionClosed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._buffer.clear()
            waiter, self._waiter = self._waiter, None
            self._topic._remove(self)
        if waiter is not None:
            _notify(waiter)


def _notify(waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]) -> None:
    loop, future = waiter
    try:
        loop.call_soon_threadsafe(_wake, future)
    except RuntimeError:
        pass  # the consumer's loop has closed: nobody is left to wake


class Topic(Generic[T]):
    """A named stream of items fanned out to bounded subscriptions."""

    def __init__(self, name: str) -> None:
        if not name:
            raise ValueError("a topic needs a name")
        self.name = name
        self._lock = threading.Lock()
        self._subscriptions: tuple[Subscription[T], ...] = ()
        self._published_count = 0

    @property
    def subscriber_count(self) -> int:
        return len(self._subscriptions)

    @property
    def published_count(self) -> int:
        return self._published_count

    def subscribe(self, maxlen: int) -> Subscription[T]:
        """A subscription buffering at most maxlen items (1: latest value only), from the next publish on."""
        if not isinstance(maxlen, int) or isinstance(maxlen, bool) or maxlen < 1:
            raise ValueError(f"maxlen must be a positive integer, got {maxlen!r}")
        subscription: Subscription[T] = Subscription(self, maxlen)
        with self._lock:
            self._subscriptions = (*self._subscriptions, subscription)
        return subscription

    def _remove(self, subscription: Subscription[T]) -> None:
        """Drop a subscription (topic lock held by the caller)."""
        self._subscriptions = tuple(known for known in self._subscriptions if known is not subscription)

    def publish(self, item: T) -> None:
        """Hand item to every subscription; never waits for a consumer."""
        with self._lock:
            self._published_count += 1
            waiters = [
                waiter for subscription in self._subscriptions if (waiter := subscription._offer(item)) is not None
            ]
        for waiter in waiters:
            _notify(waiter)
