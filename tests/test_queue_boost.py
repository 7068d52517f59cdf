"""Queue boost: the pure decision, the JobPath clock floor, and the daemon's safety rules."""

from __future__ import annotations

import math

from daemon.controllers.queue_boost import (
    BoostState,
    CompletionRate,
    QueueBoostParams,
    decide_boost,
    expected_wait_s,
)
from daemon.core.job_path import JobPath
from daemon.job_classes import JobClass
from tests.job_paths import ready_path

LEVELS = (997, 1200, 1395, 1530)
P = QueueBoostParams(up_waiting_per_pool=8.0, down_waiting_per_pool=2.0, up_ticks=2, hold_s=60.0)


def step(state: BoostState, waiting: float, t: float, can_add: bool = False) -> BoostState:
    return decide_boost(state, waiting, can_add, 997, LEVELS, P, t)


def test_raises_after_two_high_ticks_up_to_the_max_and_lowers_after_the_hold() -> None:
    s = step(BoostState(), 20.0, 0.0)
    assert s.floor_mhz is None and s.ticks_high == 1
    s = step(s, 20.0, 5.0)
    assert s.floor_mhz == 1200  # one profiled level up
    s = step(step(s, 20.0, 10.0), 20.0, 15.0)
    assert s.floor_mhz == 1200  # 1395 is above max_mhz (1312)
    s = step(s, 1.0, 20.0)
    assert s.floor_mhz == 1200 and s.low_since_s == 20.0
    s = step(s, 5.0, 50.0)  # between the thresholds: the hold restarts
    assert s.low_since_s is None
    s = step(step(s, 1.0, 60.0), 1.0, 119.0)
    assert s.floor_mhz == 1200
    s = step(s, 1.0, 120.0)
    assert s.floor_mhz is None


def test_no_boost_while_sizing_can_still_add_servers() -> None:
    s = BoostState()
    for t in range(10):
        s = step(s, 50.0, float(t), can_add=True)
    assert s.floor_mhz is None


def test_several_levels_step_one_at_a_time() -> None:
    p = QueueBoostParams(max_mhz=1530, up_ticks=1)
    s = BoostState()
    seen = []
    for t in range(5):
        s = decide_boost(s, 30.0, False, 997, LEVELS, p, float(t))
        seen.append(s.floor_mhz)
    assert seen == [1200, 1395, 1530, 1530, 1530]


def test_completion_rate_smooths_the_finished_count() -> None:
    r = CompletionRate().update(100, 0.0)
    assert r.rate_per_s == 0.0  # the first observation only sets the mark
    r = r.update(150, 5.0)  # 10 jobs/s over the interval
    assert math.isclose(r.rate_per_s, 0.3 * 10.0)
    r = r.update(150, 5.0)  # no time passed: unchanged rate, new mark
    assert math.isclose(r.rate_per_s, 3.0)
    r = r.update(200, 10.0)
    assert math.isclose(r.rate_per_s, 0.7 * 3.0 + 0.3 * 10.0)


def test_expected_wait_is_jobs_ahead_over_the_completion_rate() -> None:
    assert expected_wait_s(0.0, 0.0) == 0.0
    assert expected_wait_s(40.0, 8.0) == 5.0
    assert expected_wait_s(1.0, 0.0) == math.inf


def _path() -> tuple[JobPath, list]:
    return ready_path({"a": (0,), "b": (1,)})


def test_floor_raises_every_pool_now_and_jobs_keep_their_own_clock() -> None:
    jp, applied = _path()
    jp.admit(1, JobClass.S, 0.0)
    jp.set_clock_floor(1200)
    assert {p.clock_mhz for p in jp.pools.values()} == {1200}
    assert ("a", 1200) in applied and ("b", 1200) in applied
    jp.admit(2, JobClass.S, 1.0)
    jp.finish(1, 2.0)
    jp.tick(3.0)
    assert {p.clock_mhz for p in jp.pools.values()} == {1200}  # never below the floor
    jp.set_clock_floor(None)
    assert {p.clock_mhz for p in jp.pools.values()} == {997}


def test_daemon_runs_the_boost_only_when_enabled_and_with_per_job_dvfs() -> None:
    from daemon.config import config_from_mapping
    from daemon.core.policy import BASELINE, COOLSERVE
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload
    from daemon.sim.run import SimOptions, run_policy

    prof = load_default_profile()
    # A day far above the rack's capacity: queues build with every server on.
    cfg = config_from_mapping({"dvfs": {"queue_boost": True}})
    tr = default_workload(cfg, prof, 0.5, 0, peak_frac=1.6).trace
    on = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0), prof)
    assert on.decisions_by_layer.get("queue_boost", 0) > 0
    off = run_policy(config_from_mapping({}), COOLSERVE, tr, SimOptions(seed=0), prof)
    assert "queue_boost" not in off.decisions_by_layer
    fixed = run_policy(cfg, BASELINE, tr, SimOptions(seed=0), prof)  # fixed clocks: no boost
    assert "queue_boost" not in fixed.decisions_by_layer
    ew = config_from_mapping({"dvfs": {"queue_boost": True, "boost_trigger": "expected_wait"}})
    wait = run_policy(ew, COOLSERVE, tr, SimOptions(seed=0), prof)
    assert wait.decisions_by_layer.get("queue_boost", 0) > 0
