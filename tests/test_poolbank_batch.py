"""PoolBank.admit_many: the same StepResults as per-job admit, on a random workload."""

from __future__ import annotations

import numpy as np
import pytest

from simplant.serving_model import PoolBank, ServingModel, StepResult

_FIELDS = StepResult.__slots__


@pytest.fixture(scope="module")
def model() -> ServingModel:
    return ServingModel()


def _workload(rng: np.random.Generator, n: int, span_s: float, n_pools: int):
    t = np.sort(rng.uniform(0.0, span_s, n))
    pool = rng.integers(0, n_pools, n)
    ctx = rng.integers(1, 6000, n)
    ctx[rng.random(n) < 0.003] = 400_000  # larger than any KV cache: clamped, runs alone
    gen = rng.integers(1, 900, n)
    gen[rng.random(n) < 0.05] = 1
    return t, pool, ctx, gen


def _run(model, batch: bool, seed: int, dt_s: float = 5.0) -> list[StepResult]:
    rng = np.random.default_rng(seed)
    n_pools = 6
    bank = PoolBank(model, n_pools, capacity_jobs=32)  # small buffers: exercises growth
    tps = (2, 4, 8, 2, 2, 4)
    for i, tp in enumerate(tps):
        bank.set_pool(i, tp, True)
    t_arr, pool, ctx, gen = _workload(rng, 4000, 300.0, n_pools)
    clocks = rng.choice([510.0, 900.0, 1312.0, 1530.0], (200, n_pools))
    ids = np.arange(t_arr.size) * 7 + 3  # sparse ids
    out = []
    i = 0
    t = 0.0
    for step in range(200):
        if step == 20:  # drain pool 5 (no new jobs), reconfigure it once it is empty
            bank.set_pool(5, 4, False)
        if step > 20 and bank.in_flight(5) == 0 and not bank.active[5]:
            bank.set_pool(5, 8, True)
        j = int(np.searchsorted(t_arr, t + dt_s))
        sel = np.arange(i, j)
        i = j
        p = pool[sel].copy()
        p[~bank.active[p]] = 0
        arrival = np.maximum(t_arr[sel], t)
        if batch:
            # in pool-major order, as the dry run submits them (FIFO holds within a pool)
            order = np.argsort(p, kind="stable")
            half = order.size // 2
            for part in (order[:half], order[half:]):
                bank.admit_many(
                    p[part], ids[sel][part], arrival[part], ctx[sel][part], gen[sel][part]
                )
            if step % 7 == 0 and order.size:  # one pool as a scalar: the adapter's form
                q = int(p[order[-1]])
                bank.admit_many(q, np.array([10**7 + step]), [t], [300], [20])
        else:
            for q, jid, a, c, g in zip(p, ids[sel], arrival, ctx[sel], gen[sel], strict=True):
                bank.admit(int(q), int(jid), float(a), int(c), int(g))
            if step % 7 == 0 and sel.size:
                q = int(p[np.argsort(p, kind="stable")[-1]])
                bank.admit(q, 10**7 + step, t, 300, 20)
        out.append(bank.advance(t, dt_s, clocks[step]))
        t += dt_s
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_admit_many_gives_identical_step_results(model, seed: int) -> None:
    ref = _run(model, batch=False, seed=seed)
    got = _run(model, batch=True, seed=seed)
    n_done = sum(r.job_ids.size for r in ref)
    assert n_done > 1000  # the workload exercises queues, finishes and the drained pool
    assert any(r.waiting.sum() > 0 for r in ref)
    for a, b in zip(ref, got, strict=True):
        for f in _FIELDS:
            np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)


def test_admit_many_mixes_with_admit_in_order(model) -> None:
    def bank_of() -> PoolBank:
        b = PoolBank(model, 2)
        b.set_pool(0, 2, True)
        b.set_pool(1, 4, True)
        return b

    a, b = bank_of(), bank_of()
    jobs = [(0, 1, 0.0, 900, 40), (1, 2, 0.1, 50, 700), (0, 3, 0.2, 3000, 5), (0, 4, 0.3, 20, 20)]
    for q, j, t, c, g in jobs:
        a.admit(q, j, t, c, g)
    b.admit(*jobs[0])
    cols = np.array(jobs[1:3], dtype=float).T
    b.admit_many(cols[0].astype(np.int64), cols[1], cols[2], cols[3], cols[4])
    b.admit(*jobs[3])
    assert [a.in_flight(i) for i in range(2)] == [b.in_flight(i) for i in range(2)] == [3, 1]
    ra, rb = a.advance(0.0, 30.0, np.full(2, 1312.0)), b.advance(0.0, 30.0, np.full(2, 1312.0))
    for f in _FIELDS:
        np.testing.assert_array_equal(getattr(ra, f), getattr(rb, f), err_msg=f)


def test_admit_many_rejects_bad_input_and_queues_nothing(model) -> None:
    bank = PoolBank(model, 3)
    bank.set_pool(0, 2, True)
    bank.set_pool(1, 2, False)
    one = np.ones(2)
    with pytest.raises(ValueError, match="pool 1 is not an active pool"):
        bank.admit_many(np.array([0, 1]), one, one, one, one)
    with pytest.raises(ValueError, match="pool 3 is not an active pool"):
        bank.admit_many(np.array([0, 3]), one, one, one, one)
    with pytest.raises(ValueError, match="pool -1 is not an active pool"):
        bank.admit_many(np.array([-1, 0]), one, one, one, one)
    with pytest.raises(ValueError, match="aligned"):
        bank.admit_many(np.array([0, 0]), one, one, np.ones(3), one)
    with pytest.raises(ValueError, match="integers"):
        bank.admit_many(np.array([0.5, 0.0]), one, one, one, one)
    with pytest.raises(ValueError, match="pool 1 is not an active pool"):
        bank.admit_many(1, one, one, one, one)
    with pytest.raises(ValueError, match="pool 7 is not an active pool"):
        bank.admit_many(7, one, one, one, one)
    bank.admit_many(np.zeros(0, dtype=np.int64), [], [], [], [])
    assert bank.in_flight(0) == 0
    r = bank.advance(0.0, 5.0, np.full(3, 1312.0))
    assert r.job_ids.size == 0 and r.waiting.sum() == 0
