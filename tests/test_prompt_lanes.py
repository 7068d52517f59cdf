"""Prompt lanes: the pure split, routing through the JobPath (single and batch), the work meter,
and the daemon wiring (policy flag, config switch, decision log)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from daemon.controllers.prompt_lanes import LONG, SHORT, job_work, prompt_lane, split_lanes
from daemon.core.job_path import JobPath
from daemon.core.policy import BASELINE, COOLSERVE, COOLSERVE_PID, DVFS_ONLY, ORACLE, TP_ONLY
from daemon.job_classes import JobClass
from tests.job_paths import ready_path


def test_split_equal_pools_follows_the_work_share() -> None:
    caps = {f"p{i}": 100.0 for i in range(10)}
    s = split_lanes(caps, 0.7)
    assert s is not None and len(s.long_pools) == 7 and len(s.short_pools) == 3
    assert s.long_capacity_share == pytest.approx(0.7)
    assert s.long_pools == ("p0", "p1", "p2", "p3", "p4", "p5", "p6")  # lower ids first
    # every lane keeps at least one pool
    assert len(split_lanes(caps, 0.999).short_pools) == 1
    assert len(split_lanes(caps, 0.001).long_pools) == 1


def test_split_mixed_pools_gives_the_long_lane_the_big_pools() -> None:
    s = split_lanes({"tp8": 400.0, "tp4a": 200.0, "tp4b": 200.0, "tp2": 100.0}, 0.5)
    assert s is not None and s.long_pools == ("tp8",)
    assert s.short_pools == ("tp2", "tp4a", "tp4b")


@pytest.mark.parametrize(
    "caps, share",
    [({"a": 100.0}, 0.5), ({"a": 100.0, "b": 0.0}, 0.5), ({"a": 1.0, "b": 1.0}, 0.0), ({}, 0.5)],
)
def test_nothing_to_split(caps, share) -> None:
    assert split_lanes(caps, share) is None


@given(
    st.lists(st.floats(1.0, 1000.0), min_size=2, max_size=12),
    st.floats(0.01, 0.99),
)
def test_split_is_a_partition_closest_to_the_share(caps_list, share) -> None:
    caps = {f"p{i:02d}": c for i, c in enumerate(caps_list)}
    s = split_lanes(caps, share)
    assert s is not None
    assert set(s.long_pools) | set(s.short_pools) == set(caps)
    assert not set(s.long_pools) & set(s.short_pools)
    assert s.long_pools and s.short_pools
    # no other prefix of the size-ordered pools is closer to the share
    order = sorted(caps, key=lambda p: (-caps[p], p))
    tot = sum(caps.values())
    errs = [abs(sum(caps[p] for p in order[:k]) / tot - share) for k in range(1, len(caps))]
    assert abs(s.long_capacity_share - share) <= min(errs) + 1e-9


def test_lane_of_a_prompt_and_job_work() -> None:
    assert prompt_lane(1024, 1024) == LONG and prompt_lane(1023, 1024) == SHORT
    assert job_work(100, 10, 6.0) == 160.0


def _path(threshold: int | None = 1024, n: int = 4) -> JobPath:
    pools = {f"p{i}": tuple(range(8 * i, 8 * i + 8)) for i in range(n)}
    return ready_path(pools, lane_threshold_tokens=threshold, lane_long_share=0.75)[0]


def test_jobs_go_to_their_lane() -> None:
    jp = _path()
    assert jp.split is not None
    assert jp.split.long_pools == ("p0", "p1", "p2") and jp.split.short_pools == ("p3",)
    longs = {jp.admit(i, JobClass.S, 1.0, prompt_tokens=4000).pool_id for i in range(30)}
    shorts = {jp.admit(100 + i, JobClass.S, 1.0, prompt_tokens=50).pool_id for i in range(30)}
    assert longs == {"p0", "p1", "p2"} and shorts == {"p3"}
    # no prompt length known: Algorithm 1 over every pool
    any_ = {jp.admit(200 + i, JobClass.S, 1.0).pool_id for i in range(8)}
    assert any_ == {"p0", "p1", "p2", "p3"}


def test_lanes_off_or_one_pool_is_algorithm_1_over_all() -> None:
    off = _path(threshold=None)
    assert off.split is None
    assert {off.admit(i, JobClass.S, 0.0, prompt_tokens=50).pool_id for i in range(8)} == {
        "p0",
        "p1",
        "p2",
        "p3",
    }
    one = _path(n=1)
    assert one.split is None and one.admit(1, JobClass.S, 0.0, prompt_tokens=50).pool_id == "p0"


def test_a_draining_pool_leaves_its_lane_and_retry_stays_in_the_lane() -> None:
    jp = _path()
    jp.set_draining("p3")  # the only short pool: the split is redone over p0..p2
    assert jp.split is not None and "p3" not in jp.split.long_pools + jp.split.short_pools
    assert all(jp.admit(i, JobClass.S, 1.0, prompt_tokens=50).pool_id != "p3" for i in range(9))
    jp2 = _path()
    picks = {jp2.admit(i, JobClass.S, 0.0, "p0", prompt_tokens=4000).pool_id for i in range(9)}
    assert picks <= {"p1", "p2"}  # the other long-lane pools


def test_batch_admission_equals_single_admissions() -> None:
    rng = np.random.default_rng(0)
    prompts = rng.choice([50, 500, 2000, 5000], size=200)
    a, b = _path(), _path()
    single = [
        a.admit(i, JobClass.M, 0.0, prompt_tokens=float(p)).pool_id for i, p in enumerate(prompts)
    ]
    idx = b.admit_batch(np.arange(200), np.full(200, int(JobClass.M)), 0.0, prompts)
    batch = [b.by_index[i].pool_id for i in idx.tolist()]
    assert single == batch


def test_long_jobs_overflow_to_the_short_lane_when_the_long_lane_is_loaded() -> None:
    jp = _path()  # long lane p0..p2, short lane p3, equal capacities
    jp.lane_overflow_ratio = 2.0
    # load = (1 + jobs in flight) / capacity: long (1 + n) / 300 vs short (1 + 0) / 100; the
    # long lane overflows once 1 + n > 2 x 3, i.e. from the 7th long job on
    for i in range(6):
        assert jp.admit(i, JobClass.L, 0.0, prompt_tokens=4000).pool_id != "p3"
    assert jp.admit(6, JobClass.L, 0.0, prompt_tokens=4000).pool_id == "p3"
    # short jobs never go to the long lane
    assert jp.admit(10, JobClass.S, 0.0, prompt_tokens=10).pool_id == "p3"
    # batch path: the same test, once per batch
    b = _path()
    b.lane_overflow_ratio = 2.0
    idx = b.admit_batch(np.arange(6), np.full(6, int(JobClass.L)), 0.0, np.full(6, 4000))
    assert {b.by_index[i].pool_id for i in idx.tolist()} == {"p0", "p1", "p2"}
    idx = b.admit_batch(np.arange(6, 9), np.full(3, int(JobClass.L)), 0.0, np.full(3, 4000))
    assert {b.by_index[i].pool_id for i in idx.tolist()} == {"p3"}
    off = _path()  # no ratio: never overflows
    for i in range(30):
        assert off.admit(i, JobClass.L, 0.0, prompt_tokens=4000).pool_id != "p3"


def test_work_meter_decays_and_resplits() -> None:
    jp = _path()
    assert jp.measured_long_share() is None
    jp.record_lane_work(300.0, 100.0, 0.0)
    assert jp.measured_long_share() == pytest.approx(0.75)
    jp.record_lane_work(0.0, 400.0, jp.lane_tau_s)  # the old work decayed by 1/e
    want = 300 / np.e / (300 / np.e + 100 / np.e + 400)
    assert jp.measured_long_share() == pytest.approx(want)
    s = jp.set_lane_share(0.5)
    assert s is not None and len(s.long_pools) == 2 and len(s.short_pools) == 2


def test_policies_that_use_lanes() -> None:
    assert COOLSERVE.prompt_lanes and COOLSERVE_PID.prompt_lanes and ORACLE.prompt_lanes
    assert not any(p.prompt_lanes for p in (BASELINE, DVFS_ONLY, TP_ONLY))


def test_daemon_wires_lanes_from_config_and_logs_the_split(tmp_path) -> None:
    from daemon.config import config_from_mapping
    from daemon.core.decision_log import read_decisions
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload
    from daemon.sim.run import SimOptions, run_policy

    cfg = config_from_mapping({})
    prof = load_default_profile()
    tr = default_workload(cfg, prof, 1.0, 0).trace
    log = tmp_path / "on.jsonl"
    res = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, decision_log_path=str(log)), prof)
    assert res.decisions_by_layer.get("lanes", 0) > 0
    recs = list(read_decisions(log, "lanes"))
    split = [r for r in recs if r["output"]["long_pools"] and r["output"]["short_pools"]]
    assert split, recs[-1]
    assert 0.0 < split[-1]["inputs"]["measured_long_share"] < 1.0
    one = [r for r in recs if not r["output"]["long_pools"]]
    assert all("one lane" in r["reason"] for r in one)
    off = config_from_mapping({"lanes": {"enabled": False}})
    res2 = run_policy(off, COOLSERVE, tr, SimOptions(seed=0), prof)
    assert "lanes" not in res2.decisions_by_layer
    base = run_policy(cfg, BASELINE, tr, SimOptions(seed=0), prof)
    assert "lanes" not in base.decisions_by_layer


def test_latency_by_prompt_splits_at_the_lane_threshold() -> None:
    from daemon.sim.run import _latency_by_prompt

    lat = np.array([1.0, 2.0, 3.0, 10.0, 20.0, np.nan])
    done = ~np.isnan(lat)
    ctx = np.array([10, 1023, 500, 1024, 5000, 2000])
    m = _latency_by_prompt(lat, done, ctx, 1024)
    assert m["latency_p50_short_prompt_s"] == 2.0
    assert m["latency_p50_long_prompt_s"] == 15.0  # the unfinished long job is not counted
    assert m["short_prompt_share"] == m["long_prompt_share"] == 0.5
    assert 19.0 < m["latency_p99_long_prompt_s"] <= 20.0
    empty = _latency_by_prompt(lat[:3], done[:3], ctx[:3], 1024)
    assert np.isnan(empty["latency_p50_long_prompt_s"]) and empty["long_prompt_share"] == 0.0


def test_one_lane_reason_names_the_cause() -> None:
    """Before, every unsplit lane read 'fewer than two ready pools', also with 10 ready pools
    and a measured long-prompt share of 0 or 1."""
    jp = _path(n=10)
    jp.record_job(50, 20, 0.0)  # short prompts only: long share 0
    assert jp.set_lane_share(jp.measured_long_share()) is None
    why = jp.one_lane_reason()
    assert why == (
        "long-prompt share of the work 0 (no prompt >= 1024 tokens): one lane over the 10 ready "
        "pools"
    )
    jp.set_lane_share(1.0)
    assert "share of the work 1 (every prompt >= 1024 tokens)" in jp.one_lane_reason()
    assert _path(n=1).one_lane_reason() == "1 ready pool, fewer than two: one lane"


def test_daemon_logs_why_a_short_prompt_trace_has_one_lane(tmp_path) -> None:
    from daemon.config import config_from_mapping
    from daemon.core.decision_log import read_decisions
    from daemon.profile import load_default_profile
    from daemon.sim.run import SimOptions, run_policy
    from simplant.traces import Trace

    n = 4000
    arrival = np.linspace(0.0, 1200.0, n)
    tr = Trace(arrival, np.full(n, 120), np.full(n, 40), source="short prompts")
    log = tmp_path / "lanes.jsonl"
    cfg, prof = config_from_mapping({}), load_default_profile()
    run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, decision_log_path=str(log)), prof)
    recs = [r for r in read_decisions(log, "lanes") if r["inputs"]["measured_long_share"] == 0]
    # the first window after the start: all 10 pools ready, no long prompt measured (later
    # windows scale in to one pool, which is then the reason given)
    assert recs[0]["reason"] == (
        "long-prompt share of the work 0 (no prompt >= 1024 tokens): one lane over the 10 ready "
        "pools"
    )
