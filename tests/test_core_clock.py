import asyncio
import time

import pytest

from daemon.core.clock import Clock, SimulationDeadlock, VirtualTimeLoop, run_virtual


def test_virtual_day_is_fast_and_ordered():
    events: list[tuple[float, str]] = []

    async def ticker(clock: Clock, period: float, name: str, n: int) -> None:
        for _ in range(n):
            await clock.sleep(period)
            events.append((clock.now_s(), name))

    async def main() -> float:
        clock = Clock()
        await asyncio.gather(
            ticker(clock, 300.0, "window", 288), ticker(clock, 1800.0, "sizing", 48)
        )
        return clock.now_s()

    t0 = time.perf_counter()
    end = run_virtual(main())
    assert end == pytest.approx(86400.0)
    assert time.perf_counter() - t0 < 5.0  # a day of timers in well under real time
    times = [t for t, _ in events]
    assert times == sorted(times)
    assert sum(1 for _, n in events if n == "sizing") == 48


def test_clock_reports_virtual_and_wall_time():
    async def main():
        c = Clock()
        await c.sleep_until(90.0)
        return c.now_s(), c.virtual, c.wall_time()

    now, virtual, wall = run_virtual(main(), epoch_s=1000.0)
    assert now == pytest.approx(90.0)
    assert virtual
    assert wall == pytest.approx(1090.0)


def test_deadlock_is_reported_not_hung():
    async def main():
        await asyncio.get_running_loop().create_future()  # nothing will ever resolve it

    with pytest.raises(SimulationDeadlock):
        run_virtual(main())


def test_wall_clock_on_normal_loop():
    async def main():
        c = Clock()
        await c.sleep(0.01)
        return c.now_s(), c.virtual

    now, virtual = asyncio.run(main())
    assert 0.005 < now < 1.0
    assert not virtual


def test_call_later_and_wait_for_in_virtual_time():
    async def main():
        loop = asyncio.get_running_loop()
        assert isinstance(loop, VirtualTimeLoop)
        ev = asyncio.Event()
        loop.call_later(60.0, ev.set)
        await asyncio.wait_for(ev.wait(), 120.0)
        t_set = loop.time()
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(asyncio.Event().wait(), 30.0)
        return t_set, loop.time()

    t_set, t_end = run_virtual(main())
    assert t_set == pytest.approx(60.0)
    assert t_end == pytest.approx(90.0)
