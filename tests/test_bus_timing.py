"""The state bus and the periodic timer."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from copilot.bus import Bus, Topic
from copilot.messages import Fault, now_ns
from copilot.timing import LoopMeter, PeriodicTimer, Ring, timerfd_available


def test_latest_and_count() -> None:
    bus = Bus()
    assert bus.faults.latest() is None
    bus.faults.publish(Fault(1, "x", "a"))
    bus.faults.publish(Fault(2, "x", "b"))
    assert bus.faults.latest().reason == "b" and bus.faults.count == 2
    assert set(bus.topics()) >= {
        "leader_state",
        "follower_state",
        "teleop_command",
        "policy_command",
        "follower_command",
        "leader_command",
        "mode",
        "operator",
        "faults",
        "holds",
        "loop_stats",
        "map_state",
    }


def test_slow_subscriber_never_stalls_publisher() -> None:
    topic: Topic[int] = Topic("t")
    slow = topic.subscribe(maxsize=4)
    fast = topic.subscribe(maxsize=100)
    t0 = time.perf_counter()
    for i in range(50):
        topic.publish(i)
    assert time.perf_counter() - t0 < 0.05
    assert slow.drain() == [46, 47, 48, 49] and slow.dropped == 46
    assert fast.drain() == list(range(50)) and fast.dropped == 0


def test_async_subscription_and_close() -> None:
    async def main() -> list[int]:
        topic: Topic[int] = Topic("t")
        sub = topic.subscribe()
        got: list[int] = []

        async def consume() -> None:
            async for v in sub:
                got.append(v)

        task = asyncio.create_task(consume())
        for i in range(5):
            topic.publish(i)
            await asyncio.sleep(0)
        await asyncio.sleep(0.01)
        sub.close()
        await asyncio.wait_for(task, 1.0)
        assert topic.subscribers == 0
        return got

    assert asyncio.run(main()) == [0, 1, 2, 3, 4]


def test_publish_threadsafe() -> None:
    async def main() -> int:
        import threading

        topic: Topic[int] = Topic("t")
        loop = asyncio.get_running_loop()
        th = threading.Thread(target=lambda: [topic.publish_threadsafe(i, loop) for i in range(10)])
        th.start()
        th.join()
        await asyncio.sleep(0.01)
        return topic.count

    assert asyncio.run(main()) == 10


@pytest.mark.skipif(not timerfd_available(), reason="Linux timerfd only")
def test_timer_is_drift_free_and_counts_overruns() -> None:
    async def main() -> tuple[int, int, float]:
        timer = PeriodicTimer(0.002)
        start = timer.start_ns
        total = 0
        for k in range(20):
            total += await timer.tick()
            if k == 10:
                time.sleep(0.011)  # block on purpose: about 5 periods missed
        end = now_ns()
        timer.close()
        return total, end - start, 0.0

    total, span_ns, _ = asyncio.run(main())
    # Ticks counted (including missed ones) match the wall time elapsed on the 2 ms grid.
    assert abs(total - span_ns / 2e6) <= 1.5
    assert total >= 24


def test_blocking_wait_in_a_thread() -> None:
    timer = PeriodicTimer(0.001)
    t0 = time.perf_counter()
    n = sum(timer.wait() for _ in range(50))
    elapsed = time.perf_counter() - t0
    timer.close()
    assert n >= 50 and 0.045 <= elapsed <= 0.5


def test_timer_rejects_bad_period() -> None:
    with pytest.raises(ValueError):
        PeriodicTimer(0.0)


def test_loop_meter_and_ring() -> None:
    m = LoopMeter("x", 1000.0, window=10)
    for k in range(20):
        m.tick(k * 1_000_000, 2 if k == 5 else 1)
        m.work(100_000)
    st = m.stats()
    assert st.ticks == 20 and st.overruns == 1
    assert st.period_ms_p50 == pytest.approx(1.0) and st.hz == pytest.approx(1000.0)
    assert m.rate_since_start() == pytest.approx(1000.0)
    r = Ring(3, np.float64)
    for v in (1.0, 2.0, 3.0, 4.0):
        r.append(v)
    assert sorted(r.values()) == [2.0, 3.0, 4.0] and len(r) == 3
