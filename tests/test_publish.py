"""Bounded publication: slow consumers lose the oldest items and are told, publishers never wait."""

from __future__ import annotations

import asyncio
import threading
import tracemalloc

import pytest

from engine.publish import Delivery, SubscriptionClosed, Topic


def drain(subscription) -> list[Delivery]:
    deliveries = []
    while (delivery := subscription.get_nowait()) is not None:
        deliveries.append(delivery)
    return deliveries


def test_a_slow_subscriber_loses_the_oldest_and_is_told_how_many() -> None:
    topic: Topic[int] = Topic("telemetry")
    slow = topic.subscribe(maxlen=10)
    for i in range(100):
        topic.publish(i)
    deliveries = drain(slow)
    assert [delivery.item for delivery in deliveries] == list(range(90, 100))
    assert [delivery.dropped_before for delivery in deliveries] == [90] + [0] * 9
    assert slow.dropped_total == 90 and slow.pending == 0

    for i in range(100, 115):
        topic.publish(i)
    deliveries = drain(slow)
    assert deliveries[0] == Delivery(105, 5)
    assert slow.dropped_total == 95


def test_latest_value_mode_keeps_only_the_newest_snapshot() -> None:
    topic: Topic[dict] = Topic("state")
    latest = topic.subscribe(maxlen=1)
    for t_s in (0.0, 0.1, 0.2):
        topic.publish({"current": "scanning", "t_s": t_s})
    assert latest.get_nowait() == Delivery({"current": "scanning", "t_s": 0.2}, 2)
    assert latest.get_nowait() is None


def test_publishing_100k_items_to_a_subscriber_that_never_reads_stays_bounded() -> None:
    topic: Topic[bytes] = Topic("live_frame")
    idle = topic.subscribe(maxlen=8)
    payloads = [bytes([i % 256]) * 64 for i in range(256)]
    for i in range(1000):  # warm up allocations before measuring
        topic.publish(payloads[i % 256])

    tracemalloc.start()
    try:
        before, _ = tracemalloc.get_traced_memory()
        finished = threading.Event()

        def publisher() -> None:
            for i in range(100_000):
                topic.publish(payloads[i % 256])
            finished.set()

        thread = threading.Thread(target=publisher)
        thread.start()
        thread.join(timeout=60)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()

    assert finished.is_set(), "publish blocked on a subscriber that never reads"
    assert idle.pending == 8
    assert idle.dropped_total == 101_000 - 8
    assert topic.published_count == 101_000
    # 100k retained 64-byte items would be over 6 MB; the buffer holds 8 references to shared payloads.
    assert after - before < 64_000
    first = idle.get_nowait()
    assert first == Delivery(payloads[(100_000 - 8) % 256], 101_000 - 8)


def test_fast_subscribers_receive_everything_in_order() -> None:
    topic: Topic[int] = Topic("events")
    fast = [topic.subscribe(maxlen=1000) for _ in range(3)]
    slow = topic.subscribe(maxlen=2)
    received: list[list[int]] = [[] for _ in fast]
    for i in range(5000):
        topic.publish(i)
        if i % 100 == 99:
            for index, subscription in enumerate(fast):
                deliveries = drain(subscription)
                assert all(delivery.dropped_before == 0 for delivery in deliveries)
                received[index].extend(delivery.item for delivery in deliveries)
    assert received == [list(range(5000))] * 3
    assert slow.dropped_total == 4998


def test_close_unsubscribes_and_discards() -> None:
    topic: Topic[int] = Topic("tiles")
    kept = topic.subscribe(maxlen=4)
    closed = topic.subscribe(maxlen=4)
    assert topic.subscriber_count == 2
    topic.publish(1)
    closed.close()
    closed.close()
    topic.publish(2)
    assert topic.subscriber_count == 1
    assert [delivery.item for delivery in drain(kept)] == [1, 2]
    with pytest.raises(SubscriptionClosed):
        closed.get_nowait()


@pytest.mark.parametrize("maxlen", [0, -1, 2.5, True])
def test_maxlen_must_be_a_positive_integer(maxlen) -> None:
    with pytest.raises(ValueError, match="maxlen must be a positive integer"):
        Topic("x").subscribe(maxlen=maxlen)


def test_async_consumer_receives_everything_from_another_thread_in_order() -> None:
    topic: Topic[int] = Topic("telemetry")
    count = 20_000

    async def consume() -> list[Delivery]:
        subscription = topic.subscribe(maxlen=count)
        publisher = threading.Thread(target=lambda: [topic.publish(i) for i in range(count)])
        publisher.start()
        deliveries = [await asyncio.wait_for(subscription.get(), timeout=10) for _ in range(count)]
        publisher.join()
        return deliveries

    deliveries = asyncio.run(consume())
    assert [delivery.item for delivery in deliveries] == list(range(count))
    assert sum(delivery.dropped_before for delivery in deliveries) == 0


def test_async_consumer_waiting_first_is_woken_and_a_slow_one_accounts_for_every_item() -> None:
    topic: Topic[int] = Topic("live_frame")
    count = 5_000

    async def consume() -> tuple[Delivery, list[Delivery]]:
        subscription = topic.subscribe(maxlen=3)
        waiting = asyncio.ensure_future(subscription.get())
        await asyncio.sleep(0)  # the consumer is now parked on its waiter
        publisher = threading.Thread(target=lambda: [topic.publish(i) for i in range(count)])
        publisher.start()
        first = await asyncio.wait_for(waiting, timeout=10)
        publisher.join()
        rest = []
        while subscription.pending:
            rest.append(await subscription.get())
        return first, rest

    first, rest = asyncio.run(consume())
    deliveries = [first, *rest]
    items = [delivery.item for delivery in deliveries]
    assert items == sorted(items) and items[-1] == count - 1
    # every published item was either delivered or reported as dropped
    assert len(deliveries) + sum(delivery.dropped_before for delivery in deliveries) == count
    assert len(rest) <= 3


def test_a_cancelled_get_leaves_the_subscription_usable_and_close_wakes_a_waiter() -> None:
    topic: Topic[str] = Topic("state")

    async def scenario() -> tuple[Delivery, bool]:
        subscription = topic.subscribe(maxlen=1)
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(subscription.get(), timeout=0.01)
        threading.Thread(target=topic.publish, args=("ready",)).start()
        delivery = await asyncio.wait_for(subscription.get(), timeout=5)

        waiting = asyncio.ensure_future(subscription.get())
        await asyncio.sleep(0)  # one turn of the event loop, not a wait: the get() task runs up to its waiter
        threading.Thread(target=subscription.close).start()
        try:
            await asyncio.wait_for(waiting, timeout=5)
        except SubscriptionClosed:
            return delivery, True
        return delivery, False

    delivery, woken_by_close = asyncio.run(scenario())
    assert delivery == Delivery("ready", 0)
    assert woken_by_close
    assert topic.subscriber_count == 0


def test_one_waiting_consumer_per_subscription() -> None:
    topic: Topic[int] = Topic("tiles")

    async def scenario() -> None:
        subscription = topic.subscribe(maxlen=4)
        first = asyncio.ensure_future(subscription.get())
        await asyncio.sleep(0)  # one turn of the event loop: the first get() is parked on its waiter
        with pytest.raises(RuntimeError, match="already has a waiting consumer"):
            await subscription.get()
        topic.publish(7)
        assert await asyncio.wait_for(first, timeout=5) == Delivery(7, 0)

    asyncio.run(scenario())
