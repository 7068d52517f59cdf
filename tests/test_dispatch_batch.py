"""Batch dispatch: ``assign_many``/``assign_indices`` and the cached period of Algorithm 1.

The oracle is the plain per-step rule of the module docstring (the original loop), so both the
faster ``next`` and the period served in slices are checked against it.
"""

from __future__ import annotations

import random

import numpy as np
import pytest

import daemon.controllers.dispatch as dispatch
from daemon.controllers.dispatch import NoEligiblePoolError, OnlineDispatcher


def _reference(weights: list[int], n: int) -> list[int]:
    """Tijdeman's rule, step by step with integer deficits (the definition)."""
    total = sum(weights)
    active = [p for p, v in enumerate(weights) if v > 0]
    k = 2 * len(active) - 2
    a = [0] * len(weights)
    out = []
    for j in range(1, n + 1):
        best, best_num, best_w = -1, 0, 0
        for p in active:
            if k and (j * weights[p] - a[p] * total) * k < total:
                continue
            num = (a[p] + 1) * k - 1
            if best < 0 or num * best_w < best_num * weights[p]:
                best, best_num, best_w = p, num, weights[p]
        a[best] += 1
        out.append(best)
    return out


def _random_weights(rng: random.Random) -> list[int]:
    m = rng.randint(1, 12)
    w = [
        rng.choice([0, rng.randint(1, 9), rng.randint(1, 400), rng.randint(100, 2000)])
        for _ in range(m)
    ]
    if not any(w):
        w[rng.randrange(m)] = rng.randint(1, 50)
    return w


def test_period_and_next_match_the_rule() -> None:
    rng = random.Random(7)
    for _ in range(120):
        w = _random_weights(rng)
        total = sum(w)
        ref = _reference(w, 2 * total + 5)
        dispatch._period_cache.clear()
        period = dispatch._period(tuple(w))
        assert period.tolist() == ref[:total]
        assert ref[total : 2 * total] == ref[:total]  # the sequence has period W
        assert np.bincount(period, minlength=len(w)).tolist() == w
        loop = dispatch._Tijdeman(w)  # no cached period: the per-step loop
        assert [loop.next() for _ in range(len(ref))] == ref
        cached = dispatch._Tijdeman(w)  # period cached by now: served from it
        assert [cached.next() for _ in range(len(ref))] == ref


def test_take_matches_next_including_wrap_and_assigned() -> None:
    rng = random.Random(11)
    for _ in range(60):
        w = _random_weights(rng)
        total = sum(w)
        dispatch._period_cache.clear()
        ref = _reference(w, 3 * total + 50)
        t = dispatch._Tijdeman(w)
        got: list[int] = []
        while len(got) < len(ref):
            k = rng.choice([0, 1, 2, rng.randint(1, 40), rng.randint(1, 2 * total + 3)])
            k = min(k, len(ref) - len(got))
            if rng.random() < 0.3:
                got += [t.next() for _ in range(k)]
            else:
                block = t.take(k)
                assert block.dtype == np.int64 and block.shape == (k,)
                got += block.tolist()
            counts = np.bincount(np.array(got, dtype=np.int64), minlength=len(w)).tolist()
            assert t.assigned == counts
            assert t.step == len(got)
        assert got == ref


def test_large_total_falls_back_to_the_loop() -> None:
    w = [100_003, 70_001, 3]  # W > 2^17: no period is cached
    assert sum(w) > dispatch._PERIOD_MAX_STEPS
    ref = _reference(w, 700)
    t = dispatch._Tijdeman(w)
    got = t.take(300).tolist() + [t.next() for _ in range(100)] + t.take(300).tolist()
    assert got == ref
    assert t._period is None


def _drive(d: OnlineDispatcher, rng: random.Random, pools: list[str], batch: bool) -> list:
    """Random epochs (capacities, draining, exclusions) with jobs in between; same rng draws
    whatever ``batch`` says, so two dispatchers see the same history."""
    out: list = []
    for _ in range(25):
        op = rng.random()
        if op < 0.3:
            caps = {p: float(rng.choice([0, 335, 811, 1620, 1624, 3.25e3, 17.5])) for p in pools}
            drain = [p for p in pools if rng.random() < 0.15]
            d.set_capacities(caps, draining=drain)
        elif op < 0.4:
            d.exclude(rng.choice(pools))
        elif op < 0.5:
            d.include(rng.choice(pools))
        k = rng.choice([1, 3, 50, rng.randint(1, 3000)])
        if batch:
            try:
                out += d.assign_many(k)
            except NoEligiblePoolError:
                out.append(None)
        else:
            block = []
            try:
                for _ in range(k):
                    block.append(d.assign())
            except NoEligiblePoolError:
                assert not block
                block = [None]
            out += block
        assert sum(d.assigned_in_epoch().values()) >= 0
    return out


@pytest.mark.parametrize("seed", range(6))
def test_assign_many_equals_repeated_assign_over_epochs(seed: int) -> None:
    pools = [f"p{i}" for i in range(random.Random(seed).randint(1, 8))]
    dispatch._period_cache.clear()
    a = OnlineDispatcher(dict.fromkeys(pools, 1.0))
    b = OnlineDispatcher(dict.fromkeys(pools, 1.0))
    seq_a = _drive(a, random.Random(seed), pools, batch=False)
    dispatch._period_cache.clear()
    seq_b = _drive(b, random.Random(seed), pools, batch=True)
    assert seq_a == seq_b
    assert a.epoch == b.epoch
    assert a.assigned_in_epoch() == b.assigned_in_epoch()


def test_assign_indices_positions_and_errors() -> None:
    d = OnlineDispatcher({"a": 3.0, "b": 1.0, "c": 2.0})
    idx = d.assign_indices(12)
    assert [d.pools[i] for i in idx.tolist()] == [
        "a", "c", "a", "b", "c", "a", "a", "c", "a", "b", "c", "a"
    ]  # fmt: skip
    assert d.assign_indices(0).size == 0
    with pytest.raises(ValueError, match=">= 0"):
        d.assign_indices(-1)
    d.set_capacities({"a": 3.0, "b": 1.0, "c": 2.0}, draining=["a", "b", "c"])
    with pytest.raises(NoEligiblePoolError):
        d.assign_many(4)
    assert d.assign_many(0) == []


def test_deadline_order_float_path_equals_exact_fractions() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        n = int(rng.integers(2, 400))
        den = rng.integers(1, 60, n)
        num = rng.integers(0, 200, n)
        num[: n // 3] = 2 * num[n // 3 : 2 * (n // 3)]  # equal rationals on purpose
        den[: n // 3] = 2 * den[n // 3 : 2 * (n // 3)]
        pool = rng.integers(0, 9, n)
        exact = dispatch._deadline_order(num, den, pool, exact=True)
        keys = [(num[i] / den[i], pool[i]) for i in exact.tolist()]
        assert keys == sorted(keys)
        same_key = [(int(num[i]) * 10**6 // int(den[i]), int(pool[i])) for i in exact.tolist()]
        fast = dispatch._deadline_order(num, den, pool)
        assert [(int(num[i]) * 10**6 // int(den[i]), int(pool[i])) for i in fast.tolist()] == (
            same_key
        )
