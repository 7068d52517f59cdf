"""The cooling unit's I/O thread: a hanging or lost unit never blocks the caller."""

from __future__ import annotations

import asyncio
import threading

import pytest

from adapters.cooling.background import BackgroundCoolingUnit
from adapters.cooling.base import (
    CoolingReading,
    CoolingUnit,
    CoolingUnitError,
    CoolingUnitRejected,
    CoolingUnitUnreachable,
)

WAIT_S = 10.0  # generous: only bounds a test that would otherwise hang


def reading(supply_c: float = 20.0) -> CoolingReading:
    return CoolingReading(supply_c, 30.0, 2.0, supply_c, 2.0)


class FakeUnit(CoolingUnit):
    """A blocking unit: each call can be made to hang (``gate``) or fail (``fail``)."""

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.gate.set()
        self.fail: str | None = None
        self.writes: list[tuple[float, float]] = []
        self.beats = 0
        self.reads = 0
        self.closed = False
        self.wrote = threading.Event()
        self.read_evt = threading.Event()
        self.entered = threading.Event()  # set when a call has started (and may hang)

    def _io(self) -> None:
        self.entered.set()
        assert self.gate.wait(WAIT_S), "test gate never opened"
        if self.fail:
            raise CoolingUnitUnreachable(self.fail)

    def read(self) -> CoolingReading:
        self._io()
        self.reads += 1
        self.read_evt.set()
        return reading(20.0 + self.reads)

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        self._io()
        self.writes.append((supply_c, airflow_m3s))
        self.wrote.set()

    def heartbeat(self) -> None:
        self._io()
        self.beats += 1

    def close(self) -> None:
        self.closed = True

    def save(self) -> dict:
        return {"saved": True}


def test_calls_return_while_the_unit_hangs_and_newest_setpoints_win() -> None:
    inner = FakeUnit()
    unit = BackgroundCoolingUnit(inner, poll_s=60.0)
    assert unit.read().supply_c == 21.0  # the synchronous first reading
    inner.gate.clear()  # from now on every call to the unit hangs
    inner.entered.clear()
    unit.write_setpoints(22.0, 2.0)  # returns although the worker is stuck in this write
    assert inner.entered.wait(WAIT_S)  # the worker is inside the unit's write now
    unit.write_setpoints(23.0, 2.1)
    unit.write_setpoints(24.0, 2.2)
    unit.heartbeat()
    assert unit.read().supply_c == 21.0  # the cached reading, not a blocking read
    inner.gate.set()
    unit.close()
    # the first write was in flight; of the queued ones only the newest is written
    assert inner.writes == [(22.0, 2.0), (24.0, 2.2)] and inner.beats >= 2 and inner.closed


def test_event_loop_is_not_blocked_by_a_hanging_unit() -> None:
    inner = FakeUnit()
    unit = BackgroundCoolingUnit(inner, poll_s=60.0)
    inner.gate.clear()

    async def main() -> int:
        ticks = 0

        async def ticker() -> None:
            nonlocal ticks
            while True:
                ticks += 1
                await asyncio.sleep(0)

        t = asyncio.create_task(ticker())
        for i in range(5):
            unit.write_setpoints(20.0 + i, 2.0)
            unit.heartbeat()
            await asyncio.sleep(0.01)
        t.cancel()
        return ticks

    assert asyncio.run(main()) > 5
    inner.gate.set()
    unit.close()


def test_a_lost_unit_is_reported_by_read_and_by_the_next_write() -> None:
    inner = FakeUnit()
    unit = BackgroundCoolingUnit(inner, poll_s=0.05)
    inner.fail = "127.0.0.1:502: cannot connect"
    inner.wrote.clear()
    unit.write_setpoints(25.0, 1.5)  # accepted: the failure is not known yet
    deadline = threading.Event()
    for _ in range(200):  # until the worker's write and a poll have failed
        if unit._write_error and unit._read_error:
            break
        deadline.wait(0.02)
    with pytest.raises(CoolingUnitUnreachable, match="cannot connect"):
        unit.read()
    with pytest.raises(CoolingUnitUnreachable, match="last write .* cannot connect"):
        unit.write_setpoints(25.0, 1.5)
    inner.fail = None  # the unit is back: the queued setpoints are retried and go through
    assert inner.wrote.wait(WAIT_S)
    inner.read_evt.clear()
    assert inner.read_evt.wait(WAIT_S)
    assert inner.writes[-1] == (25.0, 1.5)
    for _ in range(200):
        if unit._read_error is None and unit._write_error is None:
            break
        deadline.wait(0.02)
    unit.read()
    unit.heartbeat()
    unit.close()


def test_a_stale_reading_is_an_error_and_close_restores_and_refuses() -> None:
    now = [0.0]
    inner = FakeUnit()
    unit = BackgroundCoolingUnit(inner, poll_s=1.0, stale_s=3.0, clock=lambda: now[0])
    assert unit.read().supply_c == 21.0
    now[0] = 10.0  # no poll has landed for 10 s (the worker is blocked)
    inner.gate.clear()
    with pytest.raises(CoolingUnitUnreachable, match="no reading from the cooling unit for 10 s"):
        unit.read()
    assert unit.save() == {"saved": True}  # adapter-specific calls reach the inner unit
    inner.gate.set()
    unit.close()
    assert inner.closed
    with pytest.raises(CoolingUnitError, match="closed"):
        unit.write_setpoints(20.0, 2.0)
    unit.close()  # idempotent


class RefusingUnit(FakeUnit):
    """Refuses any airflow above ``max_m3s`` (as a Modbus unit past 100 % fan does)."""

    def __init__(self, max_m3s: float = 3.0) -> None:
        super().__init__()
        self.max_m3s = max_m3s

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        if airflow_m3s > self.max_m3s:
            raise CoolingUnitRejected(f"airflow {airflow_m3s:g} m3/s is above 100 % fan")
        super().write_setpoints(supply_c, airflow_m3s)


def _results(bg: BackgroundCoolingUnit) -> tuple[list, threading.Event]:
    got: list[tuple] = []
    evt = threading.Event()

    def listener(setpoints, error) -> None:
        got.append((setpoints, error))
        evt.set()

    assert bg.set_write_listener(listener)
    return got, evt


def test_each_write_is_reported_with_its_own_result_and_none_raises_late() -> None:
    bg = BackgroundCoolingUnit(RefusingUnit(), poll_s=60.0)
    got, evt = _results(bg)
    bg.write_setpoints(18.0, 4.0)  # refused by the unit
    assert evt.wait(WAIT_S)
    evt.clear()
    assert got == [((18.0, 4.0), "airflow 4 m3/s is above 100 % fan")]
    bg.write_setpoints(26.0, 1.4)  # no late error for the previous write: the listener has it
    assert evt.wait(WAIT_S)
    assert got[-1] == ((26.0, 1.4), None)
    bg.close()  # the last write succeeded: nothing to report


def test_close_raises_when_the_last_setpoints_were_not_written() -> None:
    unit = RefusingUnit()
    bg = BackgroundCoolingUnit(unit, poll_s=60.0)
    _results(bg)
    bg.write_setpoints(18.0, 4.0)  # the fail-safe setpoint at stop, refused
    with pytest.raises(CoolingUnitError, match=r"last write .*\(18 C / 4 m3/s\) failed: airflow"):
        bg.close()
    assert unit.closed  # the inner unit is closed all the same


def test_close_names_both_a_refused_last_write_and_a_failed_restore() -> None:
    class RestoreFails(RefusingUnit):
        def close(self) -> None:
            self.closed = True
            raise CoolingUnitError("restore failed for 3 point(s)")

    unit = RestoreFails()
    bg = BackgroundCoolingUnit(unit, poll_s=60.0)
    _results(bg)
    bg.write_setpoints(18.0, 4.0)
    with pytest.raises(CoolingUnitError) as e:
        bg.close()
    assert "(18 C / 4 m3/s) failed" in str(e.value) and "restore failed" in str(e.value)
    assert unit.closed
