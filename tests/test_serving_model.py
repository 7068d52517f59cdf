"""Serving model: calibration to Tables I-II, clock response, capacity limits, PoolBank."""

from __future__ import annotations

import numpy as np
import pytest

from simplant.paper_tables import TABLE_I, TABLE_II
from simplant.params import ServingParams
from simplant.serving_model import (
    PoolBank,
    ServingModel,
    fit_serving_params,
    serving_fit_report,
)

# Errors docs/gpu-and-serving-model.md reports (rounded up).
TABLE_II_MAX_REL_ERR = 0.065
TABLE_II_RMSE_S = 0.08
TABLE_I_RATIO_ERR = 0.02


@pytest.fixture(scope="module")
def model() -> ServingModel:
    return ServingModel()


def test_defaults_are_the_fit():
    fitted, _ = fit_serving_params()
    d = ServingParams()
    for k in ("prefill_flops_efficiency", "step_overhead_s", "step_clock_s", "allreduce_s"):
        assert getattr(fitted, k) == pytest.approx(getattr(d, k), rel=2e-3), k


def test_reproduces_table_ii_within_stated_error():
    rep = serving_fit_report(ServingParams())
    assert rep.table_ii_max_rel_err <= TABLE_II_MAX_REL_ERR
    assert rep.table_ii_rmse_s <= TABLE_II_RMSE_S
    # Latency falls with the clock, by 2-11 % from 1000 to 1800 MHz as in the table.
    lat = rep.table_ii_latency_s
    assert np.all(np.diff(lat, axis=0) <= 1e-12)
    drop = 1 - lat[-1] / lat[0]
    assert np.all((drop > 0.02) & (drop < 0.11))


def test_reproduces_table_i_tp_ordering(model):
    rep = serving_fit_report(ServingParams())
    assert np.all(np.abs(rep.table_i_ratio_err) <= TABLE_I_RATIO_ERR)
    # Same job, same clock: TP2 > TP4 > TP8 (Table I).
    lat = [model.request_latency_s(tp, 1312, 512, 16) for tp in (2, 4, 8)]
    assert lat[0] > lat[1] > lat[2]
    assert np.all(TABLE_I.latency_s[:, 0] > TABLE_I.latency_s[:, 2])


def test_decode_barely_responds_to_clock_prefill_does(model):
    for tp in (2, 4, 8):
        d_lo = float(model.decode_step_s(tp, 1000, 16, 16 * 1500))
        d_hi = float(model.decode_step_s(tp, 1530, 16, 16 * 1500))
        assert d_lo / d_hi - 1 < 0.06
        p_lo = float(model.prefill_s(tp, 1000, 2000))
        p_hi = float(model.prefill_s(tp, 1530, 2000))
        assert p_lo / p_hi - 1 > 0.3
    # Clocks above the V100's 1530 MHz change nothing.
    assert model.request_latency_s(2, 1800, 2919, 128) == model.request_latency_s(
        2, 1530, 2919, 128
    )
    assert TABLE_II.clocks_mhz.max() == 1800


def test_kv_cache_and_capacity_grow_per_gpu_with_tp(model):
    kv = {tp: model.kv_capacity_tokens(tp) for tp in (2, 4, 8)}
    assert kv[8] / 8 > kv[4] / 4 > kv[2] / 2
    mix = (1434.0, 154.0)
    per_gpu = {tp: model.capacity_tokens_per_s(tp, 1312, *mix) / tp for tp in (2, 4, 8)}
    assert per_gpu[2] < per_gpu[4]
    assert per_gpu[2] < per_gpu[8]
    # Batch and step: bigger batches take longer steps but give more tokens per second.
    s1 = float(model.decode_step_s(8, 1312, 1, 1500))
    s64 = float(model.decode_step_s(8, 1312, 64, 64 * 1500))
    assert s64 > s1
    assert 64 / s64 > 10 / s1


def test_capacity_unit_is_total_tokens(model):
    r = model.capacity_requests_per_s(8, 1312, 1000, 100)
    assert model.capacity_tokens_per_s(8, 1312, 1000, 100) == pytest.approx(r * 1100)
    assert model.capacity_tokens_per_s(8, 1000, 1000, 100) < model.capacity_tokens_per_s(
        8, 1530, 1000, 100
    )


def test_utilization_helper(model):
    assert model.utilization(2, 1312, 0.0, 1000, 100) == 0.0
    lo = model.utilization(8, 1312, 0.05, 1000, 100)
    hi = model.utilization(8, 1312, 2.0, 1000, 100)
    assert 0.0 < lo < hi <= 1.0
    cap = model.capacity_requests_per_s(8, 1312, 1000, 100)
    assert model.utilization(8, 1312, 1.1 * cap, 1000, 100) == 1.0


# -- PoolBank ------------------------------------------------------------------------------------
def _drive(bank, jobs, clock, horizon_s, dt_s=1.0):
    """Admit (t, pool, ctx, gen) jobs in time order and step until all finish."""
    jobs = sorted(jobs)
    k = 0
    out = {}
    t = 0.0
    n_adm = 0
    while t < horizon_s:
        while k < len(jobs) and jobs[k][0] < t + dt_s:
            ta, pool, ctx, gen = jobs[k]
            bank.admit(pool, k, ta, ctx, gen)
            n_adm += 1
            k += 1
        r = bank.advance(t, dt_s, clock)
        for j, lat, ttft, fin in zip(r.job_ids, r.latency_s, r.ttft_s, r.finish_s, strict=True):
            assert j not in out, "a job finished twice"
            out[int(j)] = (float(lat), float(ttft), float(fin))
        t += dt_s
        if k == len(jobs) and sum(bank.in_flight(i) for i in range(bank.n_pools)) == 0:
            break
    return out, n_adm


def test_single_job_matches_request_latency(model):
    bank = PoolBank(model, 1)
    bank.set_pool(0, 2, True)
    out, _ = _drive(bank, [(0.0, 0, 807, 128)], np.array([1000.0]), 30)
    lat, ttft, _ = out[0]
    assert lat == pytest.approx(model.request_latency_s(2, 1000, 807, 128), rel=0.01)
    assert ttft == pytest.approx(float(model.prefill_s(2, 1000, 807)), rel=0.01)


def test_conservation_every_job_finishes_once(model):
    rng = np.random.default_rng(7)
    bank = PoolBank(model, 5, capacity_jobs=16)  # small buffers: exercises growth
    for i, tp in enumerate((2, 4, 8, 2, 4)):
        bank.set_pool(i, tp, True)
    jobs = [
        (
            float(rng.uniform(0, 120)),
            int(rng.integers(0, 5)),
            int(rng.integers(1, 6000)),
            int(rng.integers(1, 700)),
        )
        for _ in range(1500)
    ]
    out, n_adm = _drive(bank, jobs, np.full(5, 1312.0), 5000)
    assert n_adm == 1500
    assert sorted(out) == list(range(1500))
    lat = np.array([v[0] for v in out.values()])
    ttft = np.array([v[1] for v in out.values()])
    assert np.all(ttft > 0) and np.all(lat >= ttft - 1e-9)
    for i in range(5):
        assert bank.in_flight(i) == 0
    # finish times are after arrival and FIFO-consistent
    for j, (ta, _p, _c, _g) in enumerate(sorted(jobs)):
        assert out[j][2] >= ta


def test_overload_queues_and_saturates(model):
    tp, mix = 2, (1000, 120)
    cap = model.capacity_requests_per_s(tp, 1312, *mix)
    rng = np.random.default_rng(3)
    horizon = 300.0
    arrivals = np.cumsum(rng.exponential(1 / (1.6 * cap), size=int(1.6 * cap * horizon)))
    jobs = [(float(t), 0, *mix) for t in arrivals if t < horizon]
    bank = PoolBank(model, 1)
    bank.set_pool(0, tp, True)
    clock = np.array([1312.0])
    done = 0
    t = 0.0
    k = 0
    util = []
    first_lat, last_lat = [], []
    while t < horizon:
        while k < len(jobs) and jobs[k][0] < t + 1:
            bank.admit(0, k, jobs[k][0], mix[0], mix[1])
            k += 1
        r = bank.advance(t, 1.0, clock)
        done += r.job_ids.size
        util.append(float(r.utilization[0]))
        (first_lat if t < 60 else last_lat).extend(r.latency_s.tolist())
        t += 1
    served = done / horizon
    assert served <= 1.05 * cap  # no free throughput
    assert served >= 0.85 * cap  # but the pool works at capacity
    assert np.mean(last_lat) > 3 * np.mean(first_lat)  # the queue grows
    assert np.mean(util[10:]) > 0.95
    assert int(r.waiting[0]) > 50


def test_throughput_tracks_load_below_capacity(model):
    mix = (1000, 120)
    cap = model.capacity_requests_per_s(8, 1312, *mix)
    rng = np.random.default_rng(4)
    horizon = 200.0
    arrivals = np.cumsum(rng.exponential(1 / (0.5 * cap), size=int(0.5 * cap * horizon) + 50))
    jobs = [(float(t), 0, *mix) for t in arrivals if t < horizon]
    bank = PoolBank(model, 1)
    bank.set_pool(0, 8, True)
    out, _ = _drive(bank, jobs, np.array([1312.0]), 2000)
    assert len(out) == len(jobs)
    lat = np.array([v[0] for v in out.values()])
    base = model.request_latency_s(8, 1312, *mix)
    assert np.median(lat) < 2.0 * base


def test_lower_clock_raises_latency_under_load(model):
    mix = (1500, 150)
    cap = model.capacity_requests_per_s(8, 1312, *mix)
    rng = np.random.default_rng(5)
    arrivals = np.cumsum(rng.exponential(1 / (0.8 * cap), size=int(0.8 * cap * 200)))
    jobs = [(float(t), 0, *mix) for t in arrivals if t < 200]
    lats = {}
    for clk in (1000.0, 1530.0):
        bank = PoolBank(model, 1)
        bank.set_pool(0, 8, True)
        out, _ = _drive(bank, jobs, np.array([clk]), 3000)
        lats[clk] = np.mean([v[0] for v in out.values()])
    assert lats[1000.0] > lats[1530.0]


def test_pool_configuration_errors(model):
    bank = PoolBank(model, 2)
    with pytest.raises(ValueError, match="not an active pool"):
        bank.admit(0, 1, 0.0, 10, 10)
    bank.set_pool(0, 4, True)
    bank.admit(0, 1, 0.0, 10, 10)
    with pytest.raises(ValueError, match="drain it"):
        bank.set_pool(0, 8, True)
    bank.set_pool(0, 4, False)  # draining: keeps its job, takes no new ones
    with pytest.raises(ValueError, match="not an active pool"):
        bank.admit(0, 2, 0.0, 10, 10)
    _drive(bank, [], np.full(2, 1312.0), 20)
    assert bank.in_flight(0) == 0
    bank.set_pool(0, 8, True)
    with pytest.raises(IndexError):
        bank.set_pool(5, 2, True)


def test_idle_bank_reports_zero(model):
    bank = PoolBank(model, 3)
    bank.set_pool(0, 2, True)
    r = bank.advance(0.0, 1.0, np.full(3, 1312.0))
    assert r.job_ids.size == 0
    np.testing.assert_array_equal(r.utilization, 0.0)
    np.testing.assert_array_equal(r.running, 0)


def test_large_job_ids_and_numpy_inputs_round_trip(model):
    bank = PoolBank(model, 2)
    bank.set_pool(1, 8, True)
    big = 10**12 + 7
    bank.admit(np.int64(1), big, np.float64(0.25), np.int64(300), np.int32(20))
    ids = []
    for s in range(10):
        ids += bank.advance(float(s), 1.0, np.full(2, 1312.0)).job_ids.tolist()
    assert ids == [big]


def test_job_finishes_inside_the_step_that_reports_it(model):
    # A long prompt on TP2 overruns the first step; a 1-token job behind it finishes later.
    bank = PoolBank(model, 1)
    bank.set_pool(0, 2, True)
    bank.admit(0, 1, 0.0, 7000, 1)
    bank.admit(0, 2, 0.0, 7000, 1)
    seen = {}
    for s in range(5):
        r = bank.advance(float(s), 1.0, np.array([1000.0]))
        for j, fin in zip(r.job_ids, r.finish_s, strict=True):
            assert s <= fin <= s + 1.0 + 1e-9
            seen[int(j)] = fin
    assert set(seen) == {1, 2}
    assert seen[2] > seen[1] > 0.5


def test_tokens_are_conserved_and_a_drained_pool_starts_fresh(model):
    rng = np.random.default_rng(11)
    bank = PoolBank(model, 3)
    for i, tp in enumerate((2, 4, 8)):
        bank.set_pool(i, tp, True)
    jobs = [
        (float(rng.uniform(0, 60)), int(rng.integers(0, 3)), int(rng.integers(1, 3000)),
         int(rng.integers(1, 400)))
        for _ in range(400)
    ]  # fmt: skip
    jobs.sort()
    total = 0.0
    k = 0
    for s in range(2000):
        while k < len(jobs) and jobs[k][0] < s + 1:
            ta, pool, ctx, gen = jobs[k]
            bank.admit(pool, k, ta, ctx, gen)
            k += 1
        total += float(bank.advance(float(s), 1.0, np.full(3, 1312.0)).tokens.sum())
        if k == len(jobs) and all(bank.in_flight(i) == 0 for i in range(3)):
            break
    expected = sum(c + g for _t, _p, c, g in jobs)
    assert total == pytest.approx(expected, rel=0.02)
    # After draining, the same job takes the same time as in a fresh bank.
    fresh = PoolBank(model, 3)
    fresh.set_pool(1, 4, True)
    lat = {}
    for b, t0 in ((bank, 5000.0), (fresh, 0.0)):
        b.admit(1, 99999, t0 + 0.5, 1200, 100)
        for s in range(30):
            r = b.advance(t0 + s, 1.0, np.full(3, 1312.0))
            if r.job_ids.size:
                lat[id(b)] = float(r.latency_s[0])
                break
    assert lat[id(bank)] == pytest.approx(lat[id(fresh)], rel=1e-9)


@pytest.mark.parametrize("tp", [4, 8])
def test_poolbank_saturates_at_the_profiled_capacity(model, tp):
    # The capacity the controllers are told (profile) is what the simulated pool delivers.
    p = model.p
    mix = (int(p.ref_ctx_tokens), int(p.ref_gen_tokens))
    cap = model.capacity_requests_per_s(tp, 1312, *mix)
    rng = np.random.default_rng(tp)
    horizon = 240
    arrivals = np.cumsum(rng.exponential(1 / (1.3 * cap), size=int(1.3 * cap * horizon)))
    bank = PoolBank(model, 1)
    bank.set_pool(0, tp, True)
    k, done = 0, 0
    for s in range(horizon):
        while k < arrivals.size and arrivals[k] < s + 1:
            bank.admit(0, k, float(arrivals[k]), *mix)
            k += 1
        r = bank.advance(float(s), 1.0, np.array([1312.0]))
        if s >= 60:
            done += r.job_ids.size
    assert done / (horizon - 60) == pytest.approx(cap, rel=0.06)


def test_max_num_seqs_and_kv_cache_limit_the_batch():
    m = ServingModel(ServingParams(max_num_seqs=2))
    bank = PoolBank(m, 1)
    bank.set_pool(0, 8, True)
    for j in range(5):
        bank.admit(0, j, 0.0, 100, 200)
    seen = []
    for s in range(60):
        r = bank.advance(float(s), 1.0, np.array([1312.0]))
        assert int(r.running[0]) <= 2
        seen += r.job_ids.tolist()
    assert sorted(seen) == list(range(5))
    # KV: TP2 holds ~27k tokens; three 12k-token requests cannot all run at once.
    m2 = ServingModel()
    bank = PoolBank(m2, 1)
    bank.set_pool(0, 2, True)
    for j in range(3):
        bank.admit(0, j, 0.0, 11_000, 1000)
    r = bank.advance(0.0, 1.0, np.array([1312.0]))
    assert int(r.running[0]) == 2 and int(r.waiting[0]) == 1


def test_tokens_left_counts_down_as_a_job_streams(model):
    bank = PoolBank(model, 2)
    bank.set_pool(0, 2, True)
    bank.set_pool(1, 2, True)
    bank.admit(0, 7, 0.0, 200, 300)
    bank.admit(1, 9, 0.0, 200, 40)
    clock = np.array([1000.0, 1000.0])
    ids, left = bank.tokens_left()
    assert ids.size == 0  # admitted, not yet running
    seen: list[dict[int, float]] = []
    t = 0.0
    while t < 60.0:
        r = bank.advance(t, 1.0, clock)
        t += 1.0
        ids, left = bank.tokens_left()
        seen.append(dict(zip(ids.tolist(), left.tolist(), strict=True)))
        assert not set(r.job_ids.tolist()) & set(ids.tolist())  # finished jobs leave the list
        if not ids.size:
            break
    left7 = [s[7] for s in seen if 7 in s]
    assert left7[0] < 300 and left7 == sorted(left7, reverse=True) and min(left7) >= 0
    # one token per decode step at the step time the model gives for this batch
    n9 = sum(1 for s in seen if 9 in s)
    assert 0 < n9 < len(left7)  # the short job ended first
