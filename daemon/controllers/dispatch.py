"""Capacity-proportional deterministic dispatch (paper Algorithm 1), window and online forms.

Window form (:func:`dispatch_window`), exactly the paper's steps:

1. shares s_p = C_p / sum_q C_q (exact rational arithmetic);
2. balanced rounding n_p ~ s_p J_w with sum n_p = J_w: largest remainder (Hamilton), each pool
   first gets floor(s_p J_w), the leftover jobs go to the largest remainders, ties to the lower
   pool index; so |n_p - s_p J_w| < 1;
3. a deterministic interleaved schedule with exactly n_p entries for pool p: Tijdeman's
   chairman-assignment rule on the integer counts (below); job j goes to S[j].

The schedule rule (Tijdeman 1980, "The chairman assignment problem", Discrete Math. 32): with
m pools of positive weight and delta = 1/(2m - 2), at step j choose, among pools whose deficit
j s_p - a_p(j-1) is at least delta, the one with the earliest deadline (a_p(j-1) + 1 - delta) / s_p
(ties: lower index). It guarantees |a_p(j) - j s_p| <= 1 - delta < 1 for every pool and every
prefix j, so after J_w steps a_p = n_p exactly. Smooth weighted round-robin and plain stride
scheduling do not meet the one-job bound (both exceed it for some weight vectors with 5+ pools).
All arithmetic is on integers, so the schedule is bit-for-bit reproducible.

Online form (:class:`OnlineDispatcher`): the same rule on the capacity weights themselves, one
job at a time. Each change of the eligible set (capacities, pools added or removed, draining or
excluded pools) starts a new *epoch*; within an epoch, for every prefix of j jobs and every
eligible pool, |assigned_p - s_p j| <= 1 - delta < 1, with s_p the shares in force. Excluded
(unhealthy) and draining pools get no jobs; the others' shares are renormalised among themselves.
When J_w s_p are integers, the online form assigns the same sequence as the window form.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterable, Mapping, Sequence
from fractions import Fraction
from math import gcd, isfinite, lcm


class NoEligiblePoolError(LookupError):
    """Every pool is excluded, draining or has zero capacity: no job can be dispatched."""


def _exact_weights(capacities: Sequence[float]) -> list[int]:
    """Non-negative capacities -> proportional integers (exact: floats are dyadic rationals)."""
    fr: list[Fraction] = []
    for i, c in enumerate(capacities):
        c = float(c)
        if not isfinite(c) or c < 0:
            raise ValueError(f"pool {i} capacity must be finite and >= 0; got {c}")
        fr.append(Fraction(c))
    den = lcm(*(f.denominator for f in fr)) if fr else 1
    ints = [f.numerator * (den // f.denominator) for f in fr]
    g = gcd(*ints) if any(ints) else 1
    return [v // g for v in ints]


def capacity_shares(capacities: Sequence[float]) -> list[float]:
    """s_p = C_p / sum_q C_q (``ValueError`` when no pool has capacity)."""
    w = _exact_weights(capacities)
    total = sum(w)
    if total == 0:
        raise ValueError("no pool has positive capacity")
    return [float(Fraction(v, total)) for v in w]


def balanced_counts(capacities: Sequence[float], n_jobs: int) -> list[int]:
    """Largest-remainder rounding of s_p * n_jobs to integers summing to ``n_jobs``."""
    if n_jobs < 0:
        raise ValueError(f"n_jobs must be >= 0; got {n_jobs}")
    w = _exact_weights(capacities)
    total = sum(w)
    if total == 0:
        raise ValueError("no pool has positive capacity")
    base = [(v * n_jobs) // total for v in w]
    rem = [(v * n_jobs) % total for v in w]  # remainder numerators over ``total``
    left = n_jobs - sum(base)
    order = sorted(range(len(w)), key=lambda p: (-rem[p], p))
    for p in order[:left]:
        base[p] += 1
    return base


class _Tijdeman:
    """Tijdeman's chairman-assignment sequence over integer weights (see module docstring)."""

    __slots__ = ("_active", "_assigned", "_step", "_total", "_two_m2", "_weights")

    def __init__(self, weights: Sequence[int]) -> None:
        self._weights = list(weights)
        self._total = sum(self._weights)
        if self._total <= 0:
            raise NoEligiblePoolError("no eligible pool with positive capacity")
        self._active = [p for p, v in enumerate(self._weights) if v > 0]
        self._two_m2 = 2 * len(self._active) - 2
        self._assigned = [0] * len(self._weights)
        self._step = 0

    @property
    def assigned(self) -> list[int]:
        return list(self._assigned)

    @property
    def step(self) -> int:
        return self._step

    def next(self) -> int:
        self._step += 1
        j, w, a, total, k = self._step, self._weights, self._assigned, self._total, self._two_m2
        if k == 0:
            best = self._active[0]
        else:
            best = -1
            best_num = best_w = 0
            for p in self._active:
                # eligible: j*s_p - a_p >= 1/k  <=>  (j*w_p - a_p*W)*k >= W
                if (j * w[p] - a[p] * total) * k < total:
                    continue
                # deadline (a_p + 1 - 1/k) / s_p is proportional to ((a_p+1)*k - 1) / w_p
                num = (a[p] + 1) * k - 1
                if best < 0 or num * best_w < best_num * w[p]:
                    best, best_num, best_w = p, num, w[p]
            if best < 0:  # impossible by Tijdeman's theorem; kept as a loud guard
                raise AssertionError("dispatch schedule found no eligible pool")
        a[best] += 1
        return best


def dispatch_window(capacities: Sequence[float], n_jobs: int) -> list[int]:
    """Algorithm 1: the pool index of each of the window's ``n_jobs`` jobs, in arrival order."""
    counts = balanced_counts(capacities, n_jobs)
    if n_jobs == 0:
        return []
    sched = _Tijdeman(counts)
    return [sched.next() for _ in range(n_jobs)]


class OnlineDispatcher:
    """Algorithm 1 one job at a time, for the proxy.

    ``capacities`` is a sequence (pools are its indices) or a mapping (pools are its keys, in
    insertion order). :meth:`assign` returns the next job's pool.
    """

    def __init__(
        self,
        capacities: Sequence[float] | Mapping[Hashable, float],
        *,
        draining: Iterable[Hashable] = (),
        excluded: Iterable[Hashable] = (),
    ) -> None:
        self._pools: tuple[Hashable, ...] = ()
        self._caps: tuple[float, ...] = ()
        self._draining: frozenset[Hashable] = frozenset()
        self._excluded: set[Hashable] = set(excluded)
        self._sched: _Tijdeman | None = None
        self._epoch = 0
        self.set_capacities(capacities, draining=draining)

    @property
    def pools(self) -> tuple[Hashable, ...]:
        return self._pools

    @property
    def epoch(self) -> int:
        """Incremented each time the eligible set or the capacities change."""
        return self._epoch

    def eligible(self) -> tuple[Hashable, ...]:
        return tuple(
            p
            for p, c in zip(self._pools, self._caps, strict=True)
            if c > 0 and p not in self._draining and p not in self._excluded
        )

    def shares(self) -> dict[Hashable, float]:
        """Shares in force (0 for draining, excluded and zero-capacity pools)."""
        w = self._weights()
        total = sum(w)
        return {p: (v / total if total else 0.0) for p, v in zip(self._pools, w, strict=True)}

    def assigned_in_epoch(self) -> dict[Hashable, int]:
        a = self._sched.assigned if self._sched else [0] * len(self._pools)
        return dict(zip(self._pools, a, strict=True))

    def set_capacities(
        self,
        capacities: Sequence[float] | Mapping[Hashable, float],
        *,
        draining: Iterable[Hashable] = (),
    ) -> None:
        """New capacities / pool set; unchanged input keeps the epoch running."""
        if isinstance(capacities, Mapping):
            pools = tuple(capacities.keys())
            caps = tuple(float(capacities[p]) for p in pools)
        else:
            caps = tuple(float(c) for c in capacities)
            pools = tuple(range(len(caps)))
        _exact_weights(caps)  # validates
        drain = frozenset(draining)
        unknown = drain - set(pools)
        if unknown:
            raise ValueError(f"draining pools {sorted(map(str, unknown))} are not pools")
        if (pools, caps, drain) == (self._pools, self._caps, self._draining):
            return
        self._pools, self._caps, self._draining = pools, caps, drain
        self._excluded &= set(pools)
        self._new_epoch()

    def exclude(self, pool: Hashable) -> None:
        """Stop sending jobs to ``pool`` (unhealthy) until :meth:`include`."""
        if pool not in self._pools:
            raise KeyError(f"{pool!r} is not a pool")
        if pool not in self._excluded:
            self._excluded.add(pool)
            self._new_epoch()

    def include(self, pool: Hashable) -> None:
        """Send jobs to an excluded ``pool`` again."""
        if pool in self._excluded:
            self._excluded.discard(pool)
            self._new_epoch()

    def assign(self) -> Hashable:
        """The next job's pool (``NoEligiblePoolError`` when no pool may take jobs)."""
        if self._sched is None:
            raise NoEligiblePoolError(
                "no pool can take jobs: all are draining, excluded or without capacity"
            )
        return self._pools[self._sched.next()]

    def _weights(self) -> list[int]:
        w = _exact_weights(self._caps)
        return [
            0 if (p in self._draining or p in self._excluded) else v
            for p, v in zip(self._pools, w, strict=True)
        ]

    def _new_epoch(self) -> None:
        self._epoch += 1
        w = self._weights()
        self._sched = _Tijdeman(w) if sum(w) > 0 else None


def drift_bound(n_pools: int) -> float:
    """Tijdeman's bound on |assigned_p - s_p j| for ``n_pools`` eligible pools (< 1)."""
    return 0.0 if n_pools <= 1 else 1.0 - 1.0 / (2 * n_pools - 2)


__all__ = [
    "NoEligiblePoolError",
    "OnlineDispatcher",
    "balanced_counts",
    "capacity_shares",
    "dispatch_window",
    "drift_bound",
]
