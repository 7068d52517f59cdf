"""Algorithm 1: shares, balanced rounding, interleaved schedule; online form and its bound."""

from __future__ import annotations

from collections import Counter
from fractions import Fraction

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.controllers.dispatch import (
    NoEligiblePoolError,
    OnlineDispatcher,
    balanced_counts,
    capacity_shares,
    dispatch_window,
    drift_bound,
)


def _max_drift(seq: list[int], weights: list[Fraction]) -> Fraction:
    total = sum(weights)
    count = [0] * len(weights)
    worst = Fraction(0)
    for j, p in enumerate(seq, start=1):
        count[p] += 1
        for q, w in enumerate(weights):
            worst = max(worst, abs(count[q] - w * j / total))
    return worst


def test_shares_and_balanced_rounding() -> None:
    assert capacity_shares([3, 1]) == [0.75, 0.25]
    assert balanced_counts([1, 1, 1], 10) == [4, 3, 3]  # tie on remainders: lower index first
    assert balanced_counts([1, 1, 1], 11) == [4, 4, 3]
    assert balanced_counts([2, 1], 0) == [0, 0]
    assert balanced_counts([0.1, 0.2, 0.7], 10) == [1, 2, 7]  # exact, despite float shares
    with pytest.raises(ValueError, match="positive capacity"):
        balanced_counts([0, 0], 5)
    with pytest.raises(ValueError, match=">= 0"):
        balanced_counts([-1, 2], 5)


def test_window_is_interleaved_and_deterministic() -> None:
    s = dispatch_window([3, 1, 2], 12)
    assert s == [0, 2, 0, 1, 2, 0, 0, 2, 0, 1, 2, 0]
    assert s == dispatch_window([3.0, 1.0, 2.0], 12) == dispatch_window([30, 10, 20], 12)
    # Two pools of the same type are load-balanced by design (alternating).
    assert dispatch_window([5, 5], 6) == [0, 1, 0, 1, 0, 1]
    assert dispatch_window([1, 0, 1], 4) == [0, 2, 0, 2]
    assert dispatch_window([4], 3) == [0, 0, 0]
    assert dispatch_window([1, 2], 0) == []


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.one_of(st.integers(0, 1000), st.floats(0, 1e6, allow_nan=False)),
        min_size=1,
        max_size=9,
    ).filter(lambda c: sum(c) > 0),
    st.integers(0, 200),
)
def test_property_window_counts_and_bound(caps: list[float], n_jobs: int) -> None:
    s = dispatch_window(caps, n_jobs)
    counts = balanced_counts(caps, n_jobs)
    assert len(s) == n_jobs and sum(counts) == n_jobs
    assert Counter(s) == Counter({p: n for p, n in enumerate(counts) if n})
    shares = [Fraction(c) / sum(Fraction(c) for c in caps) for c in caps]
    assert all(abs(n - sh * n_jobs) < 1 for n, sh in zip(counts, shares, strict=True))
    # The interleaving tracks the integer counts within Tijdeman's bound.
    m = sum(1 for n in counts if n)
    assert _max_drift(s, [Fraction(n) for n in counts]) <= Fraction(1) - (
        Fraction(1, 2 * m - 2) if m > 1 else 1
    )
    assert s == dispatch_window(caps, n_jobs)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.floats(0.0, 1e5, allow_nan=False), min_size=1, max_size=8).filter(
        lambda c: sum(c) > 0
    ),
    st.integers(1, 250),
)
def test_property_online_never_drifts_one_job(caps: list[float], n_jobs: int) -> None:
    d = OnlineDispatcher(caps)
    seq = [d.assign() for _ in range(n_jobs)]
    weights = [Fraction(c) for c in caps]
    m = sum(1 for c in caps if c > 0)
    assert _max_drift(seq, weights) <= Fraction(drift_bound(m)) + Fraction(1, 10**12)
    assert _max_drift(seq, weights) < 1
    again = OnlineDispatcher(caps)
    assert seq == [again.assign() for _ in range(n_jobs)]  # deterministic


@given(st.lists(st.integers(1, 50), min_size=1, max_size=6), st.integers(1, 8))
def test_property_online_equals_window_when_quotas_are_exact(w: list[int], k: int) -> None:
    n_jobs = sum(w) * k  # s_p * J is an integer for every pool
    d = OnlineDispatcher([float(x) for x in w])
    assert [d.assign() for _ in range(n_jobs)] == dispatch_window(w, n_jobs)


_ops = st.lists(
    st.one_of(
        st.tuples(st.just("assign"), st.integers(1, 15)),
        st.tuples(st.just("exclude"), st.integers(0, 4)),
        st.tuples(st.just("include"), st.integers(0, 4)),
        st.tuples(
            st.just("caps"),
            st.lists(st.floats(0.0, 1000.0), min_size=1, max_size=5),
            st.sets(st.integers(0, 4), max_size=2),
        ),
    ),
    max_size=25,
)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(0.0, 1000.0), min_size=1, max_size=5), _ops)
def test_property_online_bound_holds_per_epoch_through_changes(caps, ops) -> None:
    d = OnlineDispatcher(caps)
    epoch_seq: list = []
    epoch = d.epoch
    shares = d.shares()

    def check() -> None:
        elig = d.eligible()
        counts = Counter(epoch_seq)
        for j in range(1, len(epoch_seq) + 1):
            pref = Counter(epoch_seq[:j])
            for p, sh in shares.items():
                assert abs(pref[p] - sh * j) <= drift_bound(len(elig)) + 1e-9
        assert all(p in elig for p in counts)

    for op in ops:
        if op[0] == "assign":
            for _ in range(op[1]):
                try:
                    epoch_seq.append(d.assign())
                except NoEligiblePoolError:
                    assert not d.eligible()
                    break
        elif op[0] == "exclude":
            if op[1] in d.pools:
                d.exclude(op[1])
                assert op[1] not in d.eligible()
        elif op[0] == "include":
            d.include(op[1])
        else:
            new_caps, drain = op[1], {p for p in op[2] if p < len(op[1])}
            d.set_capacities(new_caps, draining=drain)
            assert not (drain & set(d.eligible()))
        if d.epoch != epoch:  # a new epoch: the bound restarts with the new shares
            epoch, epoch_seq, shares = d.epoch, [], d.shares()
        check()


def test_online_exclusion_and_draining() -> None:
    d = OnlineDispatcher({"tp8": 8.0, "tp4a": 4.0, "tp4b": 4.0})
    first = [d.assign() for _ in range(4)]
    assert first == ["tp8", "tp4a", "tp4b", "tp8"]
    d.exclude("tp8")
    assert d.shares()["tp8"] == 0.0
    assert [d.assign() for _ in range(4)] == ["tp4a", "tp4b", "tp4a", "tp4b"]
    e = d.epoch
    d.exclude("tp8")  # idempotent: no new epoch
    assert d.epoch == e
    d.include("tp8")
    d.set_capacities({"tp8": 8.0, "tp4a": 4.0, "tp4b": 4.0}, draining={"tp4a"})
    assert set(d.assign() for _ in range(12)) == {"tp8", "tp4b"}
    e = d.epoch
    d.set_capacities({"tp8": 8.0, "tp4a": 4.0, "tp4b": 4.0}, draining={"tp4a"})
    assert d.epoch == e  # unchanged input keeps the epoch
    d.set_capacities({"tp2": 1.0})  # pools replaced; exclusions of vanished pools dropped
    assert d.assign() == "tp2" and d.pools == ("tp2",)
    d.exclude("tp2")
    with pytest.raises(NoEligiblePoolError, match="no pool can take jobs"):
        d.assign()
    with pytest.raises(KeyError):
        d.exclude("nope")
    with pytest.raises(ValueError, match="not pools"):
        d.set_capacities([1.0], draining={7})
    with pytest.raises(ValueError, match="finite"):
        OnlineDispatcher([float("inf")])
