"""Job -> pool routing: the :class:`JobRouter` protocol the proxy calls, and its implementation.

The proxy calls, per request, on its event loop (every method must return in microseconds):

1. ``admit(job)`` -> :class:`Admission` (pool, its URL, the job class, the clock it needs), or
   raises :class:`NoPoolAvailable` (the proxy answers 503 with ``Retry-After``);
2. ``first_token(job_id, now_s)`` when the first byte of the answer arrives;
3. ``progress(job_id, generated_tokens)`` every few streamed tokens, so a job that outgrows its
   class can get a higher clock;
4. ``finish(job_id, now_s, prompt_tokens, generated_tokens, ok)`` exactly once per admitted job.

A failure before the first byte is retried once: the proxy calls ``finish(..., ok=False)``,
``exclude(pool_id)`` when the pool could not be reached at all, and ``admit`` again with the
failed pool in ``JobInfo.exclude_pools``.

:class:`DispatchRouter` implements it with the online form of the paper's Algorithm 1
(capacity-proportional shares over the accepting pools) and tells a :class:`ClockRequester`
which clock each job needs on which pool.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

from daemon.controllers.dispatch import NoEligiblePoolError, OnlineDispatcher
from daemon.job_classes import (
    DEFAULT_THRESHOLDS,
    ClassThresholds,
    JobClass,
    combine_class,
    generated_class,
)


class NoPoolAvailable(Exception):
    """No pool can take the job now (none up, all draining or excluded)."""


@dataclass(frozen=True, slots=True)
class JobInfo:
    job_id: str
    model: str
    endpoint: str  # "completions" | "chat"
    stream: bool
    prompt_tokens: int  # estimate until usage arrives
    max_tokens: int | None
    job_class: JobClass  # the classifier's class
    class_probs: tuple[float, float, float]
    arrival_s: float
    client_id: str | None = None
    exclude_pools: frozenset[str] = frozenset()


@dataclass(frozen=True, slots=True)
class Admission:
    job_id: str
    pool_id: str
    base_url: str  # e.g. "http://127.0.0.1:8101" (no trailing slash)
    job_class: JobClass
    clock_mhz: float | None  # None: no clock request (no DVFS configured)
    priority: int | None = None  # vLLM request priority to send (None: send none, FCFS)


@runtime_checkable
class JobRouter(Protocol):
    def admit(self, job: JobInfo) -> Admission: ...

    def first_token(self, job_id: str, now_s: float) -> None: ...

    def progress(self, job_id: str, generated_tokens: int) -> None: ...

    def finish(
        self, job_id: str, now_s: float, prompt_tokens: int, generated_tokens: int, ok: bool
    ) -> None: ...

    def exclude(self, pool_id: str) -> None: ...


@runtime_checkable
class ClockRequester(Protocol):
    """The GPU layer: arbitrates a pool's clock from the clocks of its jobs in flight."""

    def job_needs(self, pool_id: str, job_id: str, clock_mhz: float) -> None: ...

    def job_done(self, pool_id: str, job_id: str) -> None: ...


# clock_for(tp, job_class) -> MHz or None; the DVFS decision (eq. 10) of the lead's core.
ClockPolicy = Callable[[int, JobClass], float | None]


@dataclass(frozen=True, slots=True)
class PoolRoute:
    """A pool the router may dispatch to."""

    pool_id: str
    base_url: str
    tp: int
    capacity_tps: float  # profiled capacity (tokens/s): the dispatch share weight
    gpu_indices: tuple[int, ...] = ()  # the pool's GPUs (for routers that set clocks)


@dataclass(slots=True)
class _Job:
    pool_id: str
    job_class: JobClass
    prompt_tokens: int
    clock_mhz: float | None
    tp: int


@dataclass(slots=True)
class _Pool:
    route: PoolRoute
    accepting: bool = True
    excluded_until_s: float = float("-inf")
    in_flight: set[str] = field(default_factory=set)


class DispatchRouter:
    """:class:`JobRouter` over a changing set of pools (the pool manager edits it).

    New jobs follow ``daemon.controllers.dispatch.OnlineDispatcher`` (online Algorithm 1, shares
    proportional to ``PoolRoute.capacity_tps``); a retry goes to the least-loaded other pool.

    ``exclude(pool_id)`` takes a pool out of dispatch for ``exclude_for_s`` seconds (it could not
    be reached); ``set_accepting(pool_id, False)`` takes it out until set back (draining, not
    ready). ``in_flight(pool_id)`` is what a drain waits on.
    """

    def __init__(
        self,
        *,
        clock_requester: ClockRequester | None = None,
        clock_for: ClockPolicy | None = None,
        thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
        exclude_for_s: float = 5.0,
        now_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self._clocks = clock_requester
        self._clock_for = clock_for
        self._thr = thresholds
        self._exclude_for_s = exclude_for_s
        self._now_s = now_s
        self._pools: dict[str, _Pool] = {}
        self._jobs: dict[str, _Job] = {}
        self._dispatcher = OnlineDispatcher({})
        self._excluded: set[str] = set()
        self._dirty = True
        self._next_expiry_s = float("inf")

    # --- pool set (pool manager side) ---
    def add_pool(self, route: PoolRoute, accepting: bool = True) -> None:
        old = self._pools.get(route.pool_id)
        p = _Pool(route, accepting)
        if old is not None:
            p.in_flight = old.in_flight
        self._pools[route.pool_id] = p
        self._dirty = True

    def set_pools(self, routes: Sequence[PoolRoute]) -> None:
        """Make exactly these pools accepting; others stop accepting (kept until drained)."""
        keep = {r.pool_id for r in routes}
        for pid, p in self._pools.items():
            if pid not in keep:
                p.accepting = False
        for r in routes:
            self.add_pool(r, True)
        self._dirty = True

    def set_accepting(self, pool_id: str, accepting: bool) -> None:
        p = self._pools.get(pool_id)
        if p is None:
            raise KeyError(f"unknown pool {pool_id!r}")
        if accepting:
            p.excluded_until_s = float("-inf")
        if p.accepting != accepting:
            p.accepting = accepting
            self._dirty = True

    def remove_pool(self, pool_id: str) -> None:
        self._pools.pop(pool_id, None)
        self._dirty = True

    def in_flight(self, pool_id: str) -> int:
        p = self._pools.get(pool_id)
        return len(p.in_flight) if p is not None else 0

    def routes(self) -> list[PoolRoute]:
        return [p.route for p in self._pools.values()]

    def accepting(self) -> list[str]:
        now = self._now_s()
        return [pid for pid, p in self._pools.items() if self._open(p, now)]

    def ready_pools(self) -> int:
        """Pools a new request could be dispatched to now (the proxy's readiness)."""
        return len(self.accepting())

    @staticmethod
    def _open(p: _Pool, now_s: float) -> bool:
        return p.accepting and now_s >= p.excluded_until_s

    # --- JobRouter ---
    def _rebuild(self, now_s: float) -> None:
        """Sync the Algorithm 1 dispatcher with the pool set (a new epoch only on change)."""
        d = self._dispatcher
        d.set_capacities(
            {pid: p.route.capacity_tps for pid, p in self._pools.items()},
            draining=[pid for pid, p in self._pools.items() if not p.accepting],
        )
        for pid, p in self._pools.items():
            out = now_s < p.excluded_until_s
            if out and pid not in self._excluded:
                d.exclude(pid)
                self._excluded.add(pid)
            elif not out and pid in self._excluded:
                d.include(pid)
                self._excluded.discard(pid)
        self._excluded &= set(self._pools)
        self._next_expiry_s = min(
            (p.excluded_until_s for p in self._pools.values() if p.excluded_until_s > now_s),
            default=float("inf"),
        )
        self._dirty = False

    def _least_loaded(self, now_s: float, exclude: frozenset[str]) -> str:
        """Retry choice: the open pool not in ``exclude`` with the fewest jobs per capacity."""
        best, best_load = None, float("inf")
        for pid, p in self._pools.items():
            if pid in exclude or not self._open(p, now_s) or p.route.capacity_tps <= 0:
                continue
            load = len(p.in_flight) / p.route.capacity_tps
            if load < best_load:
                best, best_load = pid, load
        if best is None:
            raise NoPoolAvailable("no other serving pool is up")
        return best

    def admit(self, job: JobInfo) -> Admission:
        now = self._now_s()
        if self._dirty or now >= self._next_expiry_s:
            self._rebuild(now)
        if job.exclude_pools:
            pid = self._least_loaded(now, job.exclude_pools)
        else:
            try:
                pid = self._dispatcher.assign()
            except NoEligiblePoolError:
                raise NoPoolAvailable("no serving pool is up") from None
        pool = self._pools[str(pid)]
        jc = combine_class(job.prompt_tokens, job.job_class, self._thr)
        clock = self._clock_for(pool.route.tp, jc) if self._clock_for else None
        pool.in_flight.add(job.job_id)
        self._jobs[job.job_id] = _Job(
            pool.route.pool_id, jc, job.prompt_tokens, clock, pool.route.tp
        )
        if clock is not None and self._clocks is not None:
            self._clocks.job_needs(pool.route.pool_id, job.job_id, clock)
        return Admission(job.job_id, pool.route.pool_id, pool.route.base_url, jc, clock)

    def first_token(self, job_id: str, now_s: float) -> None:
        return None

    def progress(self, job_id: str, generated_tokens: int) -> None:
        j = self._jobs.get(job_id)
        if j is None:
            return
        grown = combine_class(
            j.prompt_tokens, generated_class(generated_tokens, self._thr), self._thr
        )
        if grown <= j.job_class:
            return
        j.job_class = grown
        if self._clock_for is None:
            return
        clock = self._clock_for(j.tp, grown)
        if clock is not None and clock != j.clock_mhz:
            j.clock_mhz = clock
            if self._clocks is not None:
                self._clocks.job_needs(j.pool_id, job_id, clock)

    def job_class(self, job_id: str) -> JobClass | None:
        j = self._jobs.get(job_id)
        return j.job_class if j else None

    def finish(
        self, job_id: str, now_s: float, prompt_tokens: int, generated_tokens: int, ok: bool
    ) -> None:
        j = self._jobs.pop(job_id, None)
        if j is None:
            return
        p = self._pools.get(j.pool_id)
        if p is not None:
            p.in_flight.discard(job_id)
        if j.clock_mhz is not None and self._clocks is not None:
            self._clocks.job_done(j.pool_id, job_id)

    def exclude(self, pool_id: str) -> None:
        p = self._pools.get(pool_id)
        if p is None:
            return
        p.excluded_until_s = self._now_s() + self._exclude_for_s
        self._dirty = True


def retry_job(job: JobInfo, failed_pool_id: str) -> JobInfo:
    """The job to admit again after ``failed_pool_id`` failed (same id, that pool excluded)."""
    return replace(job, exclude_pools=job.exclude_pools | {failed_pool_id})
