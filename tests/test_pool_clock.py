"""Pool clock arbitration: max of in-flight demands, immediate raise, held and hysteretic drop."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.controllers.pool_clock import PoolClockArbiter


def test_raise_is_immediate_and_lowering_waits_for_hold() -> None:
    a = PoolClockArbiter(min_hold_s=2.0, hysteresis_mhz=50, idle_clock_mhz=135)
    assert a.current_clock_mhz == 135
    assert a.job_started("j1", 997, now_s=0.0) == 997
    assert a.job_started("j2", 1395, now_s=0.5) == 1395
    assert a.job_started("j3", 1200, now_s=0.6) is None
    assert a.job_finished("j2", now_s=1.0) is None  # demand 1200, hold from t=1.0
    assert a.demand_mhz == 1200 and a.next_change_s() == 3.0
    assert a.tick(2.9) is None and a.current_clock_mhz == 1395
    assert a.tick(3.0) == 1200
    assert a.next_change_s() is None


def test_demand_back_up_restarts_the_hold() -> None:
    a = PoolClockArbiter(min_hold_s=2.0, hysteresis_mhz=0, idle_clock_mhz=135)
    a.job_started("a", 1530, 0.0)
    a.job_finished("a", 1.0)  # would drop to idle at 3.0
    a.job_started("b", 1530, 2.0)  # back at the clock: pending drop cancelled
    a.job_finished("b", 2.5)
    assert a.tick(3.0) is None
    assert a.next_change_s() == 4.5
    assert a.tick(4.5) == 135


def test_hysteresis_blocks_small_drops() -> None:
    a = PoolClockArbiter(min_hold_s=0.0, hysteresis_mhz=50, idle_clock_mhz=135)
    a.job_started("a", 1530, 0.0)
    a.job_started("b", 1500, 0.0)
    assert a.job_finished("a", 1.0) is None  # 30 MHz drop <= 50: stay at 1530
    assert a.tick(100.0) is None and a.current_clock_mhz == 1530
    assert a.next_change_s() is None
    assert a.job_finished("b", 101.0) == 135  # large drop, no hold


def test_reclassification_raises_and_lowers() -> None:
    a = PoolClockArbiter(min_hold_s=1.0, hysteresis_mhz=0, idle_clock_mhz=500)
    a.job_started("a", 997, 0.0)
    assert a.raise_job("a", 1395, 0.1) == 1395
    assert a.job_clock_mhz("a") == 1395
    assert a.raise_job("a", 1200, 0.2) is None
    assert a.tick(1.2) == 1200
    with pytest.raises(KeyError):
        a.raise_job("nope", 1000, 1.3)


def test_duplicate_start_and_unknown_finish() -> None:
    a = PoolClockArbiter(min_hold_s=0.0, hysteresis_mhz=0, idle_clock_mhz=500)
    a.job_started("a", 900, 0.0)
    with pytest.raises(ValueError, match="already"):
        a.job_started("a", 900, 0.0)
    assert a.job_finished("ghost", 0.0) is None and a.n_jobs == 1
    # A single job below the idle clock runs at its own clock (demand is its need).
    assert a.current_clock_mhz == 900
    assert a.job_finished("a", 1.0) == 500


def test_rejects_bad_parameters() -> None:
    with pytest.raises(ValueError):
        PoolClockArbiter(-1.0, 0, 100)
    with pytest.raises(ValueError):
        PoolClockArbiter(0.0, -5, 100)


_events = st.lists(
    st.tuples(
        st.sampled_from(["start", "finish", "raise", "tick"]),
        st.integers(0, 6),
        st.sampled_from([135, 997, 1200, 1395, 1500, 1530]),
        st.floats(0.0, 3.0),
    ),
    max_size=60,
)


@settings(max_examples=200, deadline=None)
@given(_events, st.floats(0.0, 2.0), st.sampled_from([0, 25, 50, 400]))
def test_property_never_below_any_in_flight_job(events, hold_s: float, hyst: int) -> None:
    a = PoolClockArbiter(min_hold_s=hold_s, hysteresis_mhz=hyst, idle_clock_mhz=300)
    jobs: dict[int, int] = {}
    now = 0.0
    below_since: float | None = None  # demand continuously below the clock since then
    for kind, jid, clk, dt in events:
        now += dt
        before = a.current_clock_mhz
        if kind == "start" and jid not in jobs:
            jobs[jid] = clk
            out = a.job_started(jid, clk, now)
        elif kind == "finish":
            jobs.pop(jid, None)
            out = a.job_finished(jid, now)
        elif kind == "raise" and jid in jobs:
            jobs[jid] = clk
            out = a.raise_job(jid, clk, now)
        else:
            out = a.tick(now)
        demand = max(jobs.values()) if jobs else 300
        assert a.demand_mhz == demand
        assert a.current_clock_mhz >= demand  # no job below its need
        if demand >= before:
            below_since = None
        elif below_since is None:
            below_since = now
        if out is None:
            assert a.current_clock_mhz == before
            # Liveness: a due drop is never left pending.
            due = below_since is not None and now - below_since >= hold_s
            assert not (due and before - demand > hyst)
        else:
            assert out == a.current_clock_mhz != before
            if out > before:
                assert out == demand
            else:  # a drop: to the demand, larger than the hysteresis, after the hold
                assert out == demand and before - out > hyst
                assert below_since is not None and now - below_since >= hold_s
            below_since = None
