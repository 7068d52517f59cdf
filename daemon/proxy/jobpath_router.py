""":class:`JobRouter` (and the pool manager's routing interface) over the core's ``JobPath``.

``daemon.core.job_path.JobPath`` holds the per-job decisions (Algorithm 1, the DVFS clock, pool
clock arbitration) with integer job ids and explicit time; this adapter gives it the proxy's
protocol: string job ids, base URLs, growth of a streaming job's class (``progress`` ->
``JobPath.reclassify``), a temporary exclusion of an unreachable pool, and the pool set the
:class:`~adapters.serving.pool_manager.PoolManager` edits.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from daemon.job_classes import (
    DEFAULT_THRESHOLDS,
    ClassThresholds,
    JobClass,
    combine_class,
    generated_class,
)
from daemon.proxy.router import Admission, JobInfo, NoPoolAvailable, PoolRoute


@dataclass(slots=True)
class _Job:
    iid: int
    prompt_tokens: int
    job_class: JobClass


class JobPathRouter:
    """Adapter; ``path`` is a ``JobPath`` (or anything with its pool and job methods)."""

    def __init__(
        self,
        path: Any,
        *,
        now_s: Callable[[], float] = time.monotonic,
        thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
        exclude_for_s: float = 5.0,
    ) -> None:
        self.path = path
        self._now_s = now_s
        self._thr = thresholds
        self._exclude_for_s = exclude_for_s
        self._ids = itertools.count(1)
        self._jobs: dict[str, _Job] = {}
        self._urls: dict[str, str] = {}
        self._accepting: dict[str, bool] = {}
        self._excluded_until: dict[str, float] = {}

    # --- pool set (PoolManager side) ---
    def _sync(self, pool_id: str, now_s: float) -> None:
        open_ = self._accepting.get(pool_id, False) and now_s >= self._excluded_until.get(
            pool_id, float("-inf")
        )
        if open_:
            self.path.set_ready(pool_id, now_s)
        else:
            self.path.set_draining(pool_id)

    def add_pool(self, route: PoolRoute, accepting: bool = True) -> None:
        if route.pool_id not in self.path.pools:
            self.path.add_pool(route.pool_id, route.tp, route.gpu_indices, route.capacity_tps)
        self._urls[route.pool_id] = route.base_url
        self._accepting[route.pool_id] = accepting
        self._sync(route.pool_id, self._now_s())

    def set_accepting(self, pool_id: str, accepting: bool) -> None:
        if pool_id not in self._urls:
            raise KeyError(f"unknown pool {pool_id!r}")
        self._accepting[pool_id] = accepting
        if accepting:
            self._excluded_until.pop(pool_id, None)
        self._sync(pool_id, self._now_s())

    def remove_pool(self, pool_id: str) -> None:
        self.path.remove_pool(pool_id)
        for d in (self._urls, self._accepting, self._excluded_until):
            d.pop(pool_id, None)

    def in_flight(self, pool_id: str) -> int:
        p = self.path.pools.get(pool_id)
        return int(p.in_flight) if p is not None else 0

    def ready_pools(self) -> int:
        """Pools a new request could be dispatched to now (the proxy's readiness)."""
        return int(self.path.ready_pool_count())

    # --- JobRouter ---
    def admit(self, job: JobInfo) -> Admission:
        now = self._now_s()
        for pid, until in list(self._excluded_until.items()):
            if now >= until:
                del self._excluded_until[pid]
                self._sync(pid, now)
        jc = combine_class(job.prompt_tokens, job.job_class, self._thr)
        iid = next(self._ids)
        exclude = next(iter(sorted(job.exclude_pools)), None)
        try:
            adm = self.path.admit(iid, jc, now, exclude=exclude, prompt_tokens=job.prompt_tokens)
        except Exception as e:  # the core's own NoPoolAvailable
            if type(e).__name__ == "NoPoolAvailable":
                raise NoPoolAvailable(str(e)) from None
            raise
        if adm.pool_id in job.exclude_pools:  # JobPath excludes one pool; refuse a second
            self.path.finish(iid, now)
            raise NoPoolAvailable("no other serving pool is up")
        self._jobs[job.job_id] = _Job(iid, job.prompt_tokens, jc)
        prio = None if getattr(self.path, "priority_mode", "fcfs") == "fcfs" else adm.priority
        return Admission(
            job.job_id,
            adm.pool_id,
            self._urls[adm.pool_id],
            adm.job_class,
            float(adm.clock_mhz),
            prio,
        )

    def first_token(self, job_id: str, now_s: float) -> None:
        return None

    def progress(self, job_id: str, generated_tokens: int) -> None:
        j = self._jobs.get(job_id)
        if j is None:
            return
        grown = combine_class(
            j.prompt_tokens, generated_class(generated_tokens, self._thr), self._thr
        )
        if grown > j.job_class:
            j.job_class = grown
            self.path.reclassify(j.iid, grown, self._now_s())

    def finish(
        self, job_id: str, now_s: float, prompt_tokens: int, generated_tokens: int, ok: bool
    ) -> None:
        j = self._jobs.pop(job_id, None)
        if j is not None:
            self.path.finish(j.iid, now_s)
            if ok:
                self.path.record_job(prompt_tokens, generated_tokens, now_s)

    def exclude(self, pool_id: str) -> None:
        if pool_id in self._urls:
            self._excluded_until[pool_id] = self._now_s() + self._exclude_for_s
            self._sync(pool_id, self._now_s())
