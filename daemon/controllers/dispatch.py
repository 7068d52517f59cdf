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

import heapq
from collections import OrderedDict
from collections.abc import Hashable, Iterable, Mapping, Sequence
from fractions import Fraction
from math import gcd, isfinite, lcm

import numpy as np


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


_PERIOD_MAX_STEPS = 1 << 17  # cache whole periods up to this many steps (int32: 512 KiB)
_PERIOD_CACHE_SIZE = 32
_period_cache: OrderedDict[tuple[int, ...], np.ndarray] = OrderedDict()


def _ceil_div(a: int, b: int) -> int:
    return -(-a // b)


def _deadline_order(
    num: np.ndarray, den: np.ndarray, pool: np.ndarray, exact: bool = False
) -> np.ndarray:
    """Indices sorting the deadlines num/den ascending, ties to the lower pool.

    Floats order rationals with denominators <= W exactly unless they are equal or closer than
    the float spacing; each neighbouring pair is checked in integers, and on any doubt (or with
    ``exact``) the order comes from exact fractions.
    """
    if not exact:
        order = np.lexsort((pool, num / den))
        a, b = order[:-1], order[1:]
        lhs, rhs = num[a] * den[b], num[b] * den[a]
        if bool(np.all((lhs < rhs) | ((lhs == rhs) & (pool[a] < pool[b])))):
            return order
    keys = [
        (Fraction(int(n), int(d)), int(p))
        for n, d, p in zip(num.tolist(), den.tolist(), pool.tolist(), strict=True)
    ]
    return np.array(sorted(range(len(keys)), key=keys.__getitem__), dtype=np.int64)


def _period(weights: tuple[int, ...]) -> np.ndarray:
    """One period of the Tijdeman sequence (W = sum(weights) steps; pool indices, int32).

    After W steps every pool p has exactly w_p jobs, and the rule only compares differences
    (deficits, deadlines shifted by the same k), so the sequence repeats with period W.
    Computed as the earliest-deadline-first schedule of the unit tasks (p, a), a = 0..w_p - 1:
    task (p, a) becomes eligible at step ceil((a*k + 1)*W / (w_p*k)) and its deadline is
    proportional to ((a + 1)*k - 1) / w_p (ties: lower pool), which is exactly the rule of
    :meth:`_Tijdeman.next` (a pool's later tasks always have later deadlines).
    """
    hit = _period_cache.get(weights)
    if hit is not None:
        _period_cache.move_to_end(weights)
        return hit
    w = np.asarray(weights, dtype=np.int64)
    total = int(w.sum())
    active = np.flatnonzero(w > 0)
    k = 2 * active.size - 2
    if k == 0:
        out = np.full(total, active[0], dtype=np.int32)
    else:
        wa = w[active]
        pool = np.repeat(active, wa)  # one row per task (p, a)
        a = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(wa) - wa, wa)
        wp = w[pool]
        release = -((-(a * k + 1) * total) // (wp * k))
        num = (a + 1) * k - 1  # deadline numerator over w_p
        order = _deadline_order(num, wp, pool)
        rank = np.empty(total, dtype=np.int64)
        rank[order] = np.arange(total)
        pool_of_rank = pool[order].tolist()
        by_release = np.lexsort((rank, release))
        ranks = rank[by_release].tolist()
        released = np.bincount(release, minlength=total + 1).tolist()
        heap: list[int] = []
        seq = [0] * total
        pos = 0
        push, pop = heapq.heappush, heapq.heappop
        for j in range(1, total + 1):
            for _ in range(released[j]):
                push(heap, ranks[pos])
                pos += 1
            if not heap:  # impossible by Tijdeman's theorem; kept as a loud guard
                raise AssertionError("dispatch schedule found no eligible pool")
            seq[j - 1] = pool_of_rank[pop(heap)]
        out = np.array(seq, dtype=np.int32)
    out.flags.writeable = False
    _period_cache[weights] = out
    if len(_period_cache) > _PERIOD_CACHE_SIZE:
        _period_cache.popitem(last=False)
    return out


class _Tijdeman:
    """Tijdeman's chairman-assignment sequence over integer weights (see module docstring).

    Per step, a pool is eligible from its release step ``ceil((a_p*k + 1)*W / (w_p*k))`` on
    (deficit j*s_p - a_p >= 1/k) and its deadline is ((a_p + 1)*k - 1) / w_p, both integers
    kept per pool. :meth:`take` serves whole blocks from the cached period (W <= 2^17 steps).
    """

    __slots__ = (
        "_active",
        "_assigned",
        "_deadline_num",
        "_period",
        "_period_list",
        "_release",
        "_step",
        "_total",
        "_two_m2",
        "_weights",
    )

    def __init__(self, weights: Sequence[int]) -> None:
        self._weights = list(weights)
        self._total = sum(self._weights)
        if self._total <= 0:
            raise NoEligiblePoolError("no eligible pool with positive capacity")
        self._active = [p for p, v in enumerate(self._weights) if v > 0]
        k = self._two_m2 = 2 * len(self._active) - 2
        self._assigned = [0] * len(self._weights)
        self._step = 0
        total = self._total
        self._release = [_ceil_div(total, v * k) if v and k else 0 for v in self._weights]
        self._deadline_num = [k - 1] * len(self._weights)
        self._period: np.ndarray | None = None
        self._period_list: list[int] | None = None
        key = tuple(self._weights)
        if key in _period_cache:
            self._use_period(_period(key))

    @property
    def assigned(self) -> list[int]:
        if self._period is None:
            return list(self._assigned)
        full, rem = divmod(self._step, self._total)
        part = np.bincount(self._period[:rem], minlength=len(self._weights))
        return [full * v + int(c) for v, c in zip(self._weights, part.tolist(), strict=True)]

    @property
    def step(self) -> int:
        return self._step

    def _use_period(self, period: np.ndarray) -> None:
        self._period = period
        self._period_list = period.tolist()

    def next(self) -> int:
        seq = self._period_list
        if seq is not None:
            p = seq[self._step % self._total]
            self._step += 1
            return p
        self._step += 1
        j, w, k = self._step, self._weights, self._two_m2
        if k == 0:
            best = self._active[0]
        else:
            rel, dl = self._release, self._deadline_num
            best = -1
            best_num = best_w = 0
            for p in self._active:
                if j < rel[p]:  # not eligible yet: deficit j*s_p - a_p < 1/k
                    continue
                num = dl[p]
                if best < 0 or num * best_w < best_num * w[p]:
                    best, best_num, best_w = p, num, w[p]
            if best < 0:  # impossible by Tijdeman's theorem; kept as a loud guard
                raise AssertionError("dispatch schedule found no eligible pool")
            a = self._assigned[best] + 1
            rel[best] = _ceil_div((a * k + 1) * self._total, w[best] * k)
            dl[best] += k
        self._assigned[best] += 1
        return best

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` steps at once (int64 pool indices), as ``n`` calls of :meth:`next`."""
        if n <= 0:
            return np.zeros(0, dtype=np.int64)
        total = self._total
        if self._period is None and total <= _PERIOD_MAX_STEPS and 8 * (self._step + n) >= total:
            self._use_period(_period(tuple(self._weights)))
        if self._period is None:
            nxt = self.next
            return np.array([nxt() for _ in range(n)], dtype=np.int64)
        start = self._step % total
        self._step += n
        if start + n <= total:
            return self._period[start : start + n].astype(np.int64)
        idx = (start + np.arange(n, dtype=np.int64)) % total
        return self._period.take(idx).astype(np.int64)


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

    def assign_indices(self, k: int) -> np.ndarray:
        """The next ``k`` jobs' pools as positions in :attr:`pools` (int64 array): the same
        sequence as ``k`` calls of :meth:`assign` (``NoEligiblePoolError`` as there, k > 0)."""
        if k < 0:
            raise ValueError(f"k must be >= 0; got {k}")
        if k == 0:
            return np.zeros(0, dtype=np.int64)
        if self._sched is None:
            raise NoEligiblePoolError(
                "no pool can take jobs: all are draining, excluded or without capacity"
            )
        return self._sched.take(k)

    def assign_many(self, k: int) -> list[Hashable]:
        """The next ``k`` jobs' pools, as ``k`` calls of :meth:`assign`."""
        pools = self._pools
        return [pools[i] for i in self.assign_indices(k).tolist()]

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
