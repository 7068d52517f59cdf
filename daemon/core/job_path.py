"""The per-job path: class -> pool (Algorithm 1) -> clock (DVFS) -> pool clock (arbitration).

Both front ends use this one object: the live proxy calls :meth:`JobPath.admit` for each HTTP
request, the dry run calls it for each simulated arrival. It holds no clock; time is an argument.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from daemon.controllers.dispatch import NoEligiblePoolError, OnlineDispatcher
from daemon.controllers.job_priority import PriorityMode, job_priorities, job_priority
from daemon.controllers.pool_clock import PoolClockArbiter
from daemon.controllers.prompt_lanes import (
    LONG,
    SHORT,
    LaneSplit,
    job_work,
    one_lane_reason,
    prompt_lane,
    split_lanes,
)
from daemon.job_classes import CLASSES as _CLASSES
from daemon.job_classes import JobClass


def _round_sig(x: float, digits: int = 3) -> float:
    """Capacities to 3 significant figures: profiled numbers are no more exact than that, and
    small integer weights keep Algorithm 1's exact schedule cheap."""
    if x <= 0:
        return 0.0
    import math

    q = 10 ** (math.floor(math.log10(x)) - digits + 1)
    return round(x / q) * q


class NoPoolAvailable(Exception):
    """No pool is ready to take a job (the proxy answers 503 with Retry-After)."""


@dataclass(slots=True)
class PoolEntry:
    pool_id: str
    tp: int
    gpu_indices: tuple[int, ...]
    capacity_tokens_per_s: float
    arbiter: PoolClockArbiter
    ready: bool = False
    draining: bool = False
    in_flight: int = 0
    clock_mhz: int = 0
    temp_offset_k: float = 0.0
    index: int = -1  # dense integer id (batch path)
    finished: int = 0  # jobs it finished since it became ready
    ready_s: float = 0.0  # when it last became ready (daemon clock, s)


@dataclass(slots=True)
class Admission:
    job_id: int
    pool_id: str
    job_class: JobClass
    clock_mhz: int
    priority: int = 0  # vLLM's request priority (lower starts first; 0 with "fcfs")


@dataclass(slots=True)
class _Job:
    pool_id: str
    job_class: JobClass
    clock_mhz: int


ClockDecider = Callable[[int, JobClass, float], int]
"""(tp, job class, temperature offset K) -> the clock (MHz) the job needs."""

ClockSetter = Callable[[PoolEntry, int], None]
"""Apply a pool clock (MHz) to the pool's GPUs."""


@dataclass
class JobPath:
    decide_clock: ClockDecider
    set_pool_clock: ClockSetter
    min_hold_s: float
    hysteresis_mhz: float
    idle_clock_mhz: int
    pools: dict[str, PoolEntry] = field(default_factory=dict)
    _jobs: dict[int, _Job] = field(default_factory=dict)
    _order: list[str] = field(default_factory=list)
    _dispatcher: OnlineDispatcher | None = None
    _disp_index: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    admitted: int = 0
    finished: int = 0
    by_index: list[PoolEntry | None] = field(default_factory=list)
    # batch path (dense integer job ids): pool index and clock of each job in flight
    _b_pool: np.ndarray = field(default_factory=lambda: np.full(0, -1, dtype=np.int32))
    _b_clock: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    # prompt lanes (daemon/controllers/prompt_lanes.py); None: one lane, Algorithm 1 over all
    lane_threshold_tokens: int | None = None
    lane_long_share: float = 0.7  # the long lane's share of the work, until measured
    lane_tau_s: float = 1800.0  # time constant of the measured work shares
    lane_gen_token_weight: float = 24.0  # work = prompt + this x generated tokens
    # Long jobs overflow to the short lane while the long lane holds more than this many times
    # the short lane's jobs in flight per unit of capacity (None: never).
    lane_overflow_ratio: float | None = None
    # Order in which pools start their waiting jobs (daemon/controllers/job_priority.py).
    priority_mode: PriorityMode = "fcfs"
    priority_aging_per_s: float = 0.0  # priority units a later arrival costs per second
    # Lowest clock of every pool (the queue boost, daemon/controllers/queue_boost.py), or None.
    clock_floor_mhz: int | None = None
    split: LaneSplit | None = None
    _lane_disp: dict[str, OnlineDispatcher] = field(default_factory=dict)
    _lane_index: dict[str, np.ndarray] = field(default_factory=dict)
    _lane_work: list[float] = field(default_factory=lambda: [0.0, 0.0])  # long, short
    _lane_work_t: float | None = None

    # --- pools -----------------------------------------------------------------------------
    def add_pool(
        self, pool_id: str, tp: int, gpu_indices: tuple[int, ...], capacity: float
    ) -> None:
        arb = PoolClockArbiter(
            min_hold_s=self.min_hold_s,
            hysteresis_mhz=self.hysteresis_mhz,
            idle_clock_mhz=self.idle_clock_mhz,
        )
        entry = PoolEntry(pool_id, tp, gpu_indices, capacity, arb, index=len(self.by_index))
        self.pools[pool_id] = entry
        self.by_index.append(entry)

    def set_ready(self, pool_id: str, now_s: float) -> None:
        p = self.pools[pool_id]
        if not p.ready:  # its serving rate counts from here (a drain undone keeps it)
            p.ready_s, p.finished = now_s, 0
        p.ready = True
        p.draining = False
        self._apply(p, p.arbiter.current_clock_mhz)
        self._rebuild()

    def set_unready(self, pool_id: str) -> bool:
        """The pool stopped answering (crashed, restarting, unreachable): no new job goes to it
        until :meth:`set_ready`; its jobs in flight finish or fail as they do. True if it was
        routable."""
        p = self.pools.get(pool_id)
        if p is None or not p.ready or p.draining:
            return False
        p.ready = False
        self._rebuild()
        return True

    def ready_pool_count(self) -> int:
        """Pools a new job could be admitted to now (ready, not draining)."""
        return sum(1 for p in self.pools.values() if p.ready and not p.draining)

    def set_draining(self, pool_id: str) -> None:
        p = self.pools.get(pool_id)
        if p is not None:
            p.draining = True
            self._rebuild()

    def remove_pool(self, pool_id: str) -> None:
        p = self.pools.pop(pool_id, None)
        if p is not None:
            self.by_index[p.index] = None
            self._rebuild()

    def routable(self) -> list[PoolEntry]:
        return [self.pools[i] for i in self._order]

    def _rebuild(self) -> None:
        self._order = sorted(p.pool_id for p in self.pools.values() if p.ready and not p.draining)
        ready = sorted(p.pool_id for p in self.pools.values() if p.ready)
        caps = {i: _round_sig(self.pools[i].capacity_tokens_per_s) for i in ready}
        draining = [i for i in ready if self.pools[i].draining]
        if self._dispatcher is None:
            self._dispatcher = OnlineDispatcher(caps, draining=draining)
        else:
            self._dispatcher.set_capacities(caps, draining=draining)
        self._disp_index = np.array(
            [self.pools[i].index for i in self._dispatcher.pools], dtype=np.int32
        )
        self._rebuild_lanes(caps)

    # --- prompt lanes ----------------------------------------------------------------------
    def _rebuild_lanes(self, ready_caps: dict[str, float] | None = None) -> None:
        """Re-split the routable pools; ``ready_caps``: the rounded capacities of the ready
        pools when the caller has them."""
        if self.lane_threshold_tokens is None:
            return
        if ready_caps is None:
            ready_caps = {i: _round_sig(self.pools[i].capacity_tokens_per_s) for i in self._order}
        caps = {i: ready_caps[i] for i in self._order}
        split = split_lanes(caps, self.lane_long_share)
        self.split = split
        if split is None:
            self._lane_disp, self._lane_index = {}, {}
            return
        for lane, ids in ((LONG, split.long_pools), (SHORT, split.short_pools)):
            lc = {i: caps[i] for i in ids}
            d = self._lane_disp.get(lane)
            if d is None:
                d = self._lane_disp[lane] = OnlineDispatcher(lc)
            else:
                d.set_capacities(lc)
            self._lane_index[lane] = np.array([self.pools[i].index for i in d.pools], np.int32)

    def one_lane_reason(self) -> str:
        """Why the routable pools form one lane now (:func:`one_lane_reason`)."""
        caps = {i: self.pools[i].capacity_tokens_per_s for i in self._order}
        return one_lane_reason(caps, self.lane_long_share, self.lane_threshold_tokens or 0)

    def set_lane_share(self, long_work_share: float) -> LaneSplit | None:
        """Re-split the pools for the long lane's share of the work (0..1); returns the split."""
        self.lane_long_share = min(max(float(long_work_share), 0.0), 1.0)
        self._rebuild_lanes()
        return self.split

    def record_lane_work(self, long_work: float, short_work: float, now_s: float) -> None:
        """Work (prompt-token units) of jobs served, by lane; decays with ``lane_tau_s``."""
        if self._lane_work_t is not None and now_s > self._lane_work_t:
            k = float(np.exp(-(now_s - self._lane_work_t) / self.lane_tau_s))
            self._lane_work = [self._lane_work[0] * k, self._lane_work[1] * k]
        self._lane_work_t = now_s if self._lane_work_t is None else max(now_s, self._lane_work_t)
        self._lane_work[0] += max(float(long_work), 0.0)
        self._lane_work[1] += max(float(short_work), 0.0)

    def record_job(self, prompt_tokens: float, generated_tokens: float, now_s: float) -> None:
        """One served job's tokens into the lanes' work shares (no-op with lanes off)."""
        thr = self.lane_threshold_tokens
        if thr is None:
            return
        w = float(job_work(prompt_tokens, generated_tokens, self.lane_gen_token_weight))
        long = prompt_lane(prompt_tokens, thr) == LONG
        self.record_lane_work(w if long else 0.0, 0.0 if long else w, now_s)

    def measured_long_share(self) -> float | None:
        """The long lane's share of the recent work; None before any job was recorded."""
        tot = self._lane_work[0] + self._lane_work[1]
        return None if tot <= 0 else self._lane_work[0] / tot

    def _long_overflows(self) -> bool:
        """The long lane is loaded beyond ``lane_overflow_ratio`` x the short lane (jobs in
        flight per capacity, +1 job per lane so empty lanes compare sanely)."""
        r, sp = self.lane_overflow_ratio, self.split
        if r is None or sp is None:
            return False

        def load(ids: tuple[str, ...]) -> float:
            cap = sum(self.pools[i].capacity_tokens_per_s for i in ids)
            return (1 + sum(self.pools[i].in_flight for i in ids)) / max(cap, 1e-9)

        return load(sp.long_pools) > r * load(sp.short_pools)

    def _lane_pool(self, prompt_tokens: float | None) -> PoolEntry | None:
        if self.split is None or prompt_tokens is None or self.lane_threshold_tokens is None:
            return None
        lane = prompt_lane(prompt_tokens, self.lane_threshold_tokens)
        if lane == LONG and self._long_overflows():
            lane = SHORT
        try:
            return self.pools[self._lane_disp[lane].assign()]
        except (NoEligiblePoolError, KeyError):
            return None

    def _apply(self, p: PoolEntry, clock_mhz: int | None) -> None:
        if clock_mhz is None:
            return
        if self.clock_floor_mhz is not None:
            clock_mhz = max(clock_mhz, self.clock_floor_mhz)
        if clock_mhz != p.clock_mhz:
            p.clock_mhz = clock_mhz
            self.set_pool_clock(p, clock_mhz)

    def set_clock_floor(self, floor_mhz: int | None) -> None:
        """Raise (or drop, with None) every pool's clock floor now; jobs keep their own clocks."""
        if floor_mhz == self.clock_floor_mhz:
            return
        self.clock_floor_mhz = floor_mhz
        for p in self.pools.values():
            if p.ready:
                self._apply(p, p.arbiter.current_clock_mhz)

    # --- jobs ------------------------------------------------------------------------------
    def admit(
        self,
        job_id: int,
        job_class: JobClass,
        now_s: float,
        exclude: str | None = None,
        prompt_tokens: float | None = None,
    ) -> Admission:
        """Choose the pool and the clock for a job; raises NoPoolAvailable.

        With prompt lanes on and ``prompt_tokens`` known, Algorithm 1 runs among the pools of
        the job's lane (a long job overflows to the short lane while the long lane is loaded
        beyond ``lane_overflow_ratio``); otherwise among all ready pools.
        """
        pool = self._lane_pool(prompt_tokens)
        if pool is None:
            try:
                pool = self.pools[self._dispatcher.assign()]  # type: ignore[union-attr]
            except (NoEligiblePoolError, AttributeError):
                raise NoPoolAvailable("no serving pool is ready") from None
        if exclude is not None and pool.pool_id == exclude:
            lane = self.split.lane_of_pool(exclude) if self.split else None
            same = self.split.long_pools if lane == LONG else self.split.short_pools if lane else ()
            others = [i for i in same if i != exclude] or [i for i in self._order if i != exclude]
            if not others:
                raise NoPoolAvailable(f"no pool other than {exclude} is ready")
            pool = self.pools[others[job_id % len(others)]]
        clock = self.decide_clock(pool.tp, job_class, pool.temp_offset_k)
        pool.in_flight += 1
        self._jobs[job_id] = _Job(pool.pool_id, job_class, clock)
        self._apply(pool, pool.arbiter.job_started(job_id, clock, now_s))
        self.admitted += 1
        prio = job_priority(
            int(prompt_tokens or 0),
            int(job_class),
            self.priority_mode,
            now_s,
            self.priority_aging_per_s,
        )
        return Admission(job_id, pool.pool_id, job_class, max(clock, pool.clock_mhz), prio)

    def priorities(
        self, prompt_tokens: np.ndarray, classes: np.ndarray, arrival_s: np.ndarray | None = None
    ) -> np.ndarray:
        """The vLLM priority of each job (aligned arrays; arrival times in s of the daemon's
        clock, needed with aging), as :meth:`admit` gives it."""
        return job_priorities(
            prompt_tokens, classes, self.priority_mode, arrival_s, self.priority_aging_per_s
        )

    def reclassify(self, job_id: int, job_class: JobClass, now_s: float) -> int | None:
        """A streaming job outgrew its class: raise its clock at once. Returns the new clock."""
        job = self._jobs.get(job_id)
        if job is None or job_class <= job.job_class:
            return None
        pool = self.pools.get(job.pool_id)
        if pool is None:
            return None
        clock = self.decide_clock(pool.tp, job_class, pool.temp_offset_k)
        job.job_class = job_class
        if clock > job.clock_mhz:
            job.clock_mhz = clock
            self._apply(pool, pool.arbiter.raise_job(job_id, clock, now_s))
        return clock

    def finish(self, job_id: int, now_s: float) -> None:
        job = self._jobs.pop(job_id, None)
        if job is None:
            return
        self.finished += 1
        pool = self.pools.get(job.pool_id)
        if pool is None:
            return
        pool.in_flight -= 1
        pool.finished += 1
        self._apply(pool, pool.arbiter.job_finished(job_id, now_s))

    def tick(self, now_s: float) -> None:
        """Let each pool's arbiter lower its clock once the hold time has passed."""
        for p in self.pools.values():
            self._apply(p, p.arbiter.tick(now_s))

    # --- batch path (the dry run: dense integer job ids, many jobs per step) -------------------
    def admit_batch(
        self,
        job_ids: np.ndarray,
        classes: np.ndarray,
        now_s: float,
        prompt_tokens: np.ndarray | None = None,
    ) -> np.ndarray:
        """:meth:`admit` for many jobs at once; returns each job's pool index (-1: no pool).

        Same decisions as calling :meth:`admit` job by job at ``now_s``: Algorithm 1 in arrival
        order (within each prompt lane when lanes are on and ``prompt_tokens`` is given), the
        DVFS clock of each job, and the pool clocks from the arbiters' batch calls; only the
        lane overflow test is made once for the whole batch instead of once per job.
        """
        k = len(job_ids)
        out = np.full(k, -1, dtype=np.int32)
        if k == 0 or self._dispatcher is None:
            return out
        try:
            if self.split is not None and prompt_tokens is not None:
                thr = self.lane_threshold_tokens
                is_long = np.asarray(prompt_tokens) >= thr
                if self._long_overflows():  # evaluated once per batch
                    is_long = np.zeros(k, dtype=bool)
                for lane, m in ((LONG, is_long), (SHORT, ~is_long)):
                    n = int(m.sum())
                    if n:
                        d = self._lane_disp[lane]
                        out[m] = self._lane_index[lane][d.assign_indices(n)]
            else:
                out[:] = self._disp_index[self._dispatcher.assign_indices(k)]
        except NoEligiblePoolError:
            return out
        need = int(np.max(job_ids)) + 1
        if need > self._b_pool.size:
            grow = max(need, 2 * self._b_pool.size)
            self._b_pool = np.concatenate(
                [self._b_pool, np.full(grow - self._b_pool.size, -1, np.int32)]
            )
            self._b_clock = np.concatenate(
                [self._b_clock, np.zeros(grow - self._b_clock.size, np.int32)]
            )
        n_idx = len(self.by_index)
        touched = np.flatnonzero(np.bincount(out, minlength=n_idx))
        table = np.zeros((n_idx, len(_CLASSES)), dtype=np.int32)
        for pi in touched.tolist():
            p = self.by_index[pi]
            table[pi] = [self.decide_clock(p.tp, c, p.temp_offset_k) for c in _CLASSES]
        cls = np.asarray(classes, dtype=np.int64)
        clocks = table[out, cls]
        # jobs per (pool, class) -> clock levels per pool
        per = np.bincount(out * len(_CLASSES) + cls, minlength=n_idx * len(_CLASSES))
        per = per.reshape(n_idx, len(_CLASSES))
        for pi in touched.tolist():
            p = self.by_index[pi]
            levels: dict[int, int] = {}
            for ci, cnt in enumerate(per[pi].tolist()):
                if cnt:
                    c = int(table[pi, ci])
                    levels[c] = levels.get(c, 0) + cnt
            p.in_flight += int(per[pi].sum())
            self._apply(p, p.arbiter.jobs_started(levels, now_s))
        self._b_pool[job_ids] = out
        self._b_clock[job_ids] = clocks
        self.admitted += k
        return out

    def finish_batch(self, job_ids: np.ndarray, now_s: float) -> None:
        """:meth:`finish` for many jobs admitted through :meth:`admit_batch`."""
        if len(job_ids) == 0:
            return
        pidx = self._b_pool[job_ids]
        clk = self._b_clock[job_ids]
        self._b_pool[job_ids] = -1
        self.finished += len(job_ids)
        # jobs per (pool, clock): one sort of a combined key (clocks are < 2^16 MHz)
        keys, counts = np.unique(
            (pidx.astype(np.int64) << 16) | clk.astype(np.int64), return_counts=True
        )
        groups: dict[int, dict[int, int]] = {}
        for key, cnt in zip(keys.tolist(), counts.tolist(), strict=True):
            groups.setdefault(key >> 16, {})[key & 0xFFFF] = cnt
        for pi, levels in groups.items():
            p = self.by_index[pi] if pi >= 0 else None
            if p is None:
                continue
            n = sum(levels.values())
            p.in_flight -= n
            p.finished += n
            self._apply(p, p.arbiter.jobs_finished(levels, now_s))

    def reclassify_batch(self, job_ids: np.ndarray, classes: np.ndarray, now_s: float) -> int:
        """:meth:`reclassify` for jobs admitted through :meth:`admit_batch` (the dry run): each
        job's clock rises to its new class's DVFS clock on its pool when that is higher (never
        lowers it). Returns how many jobs' clocks rose."""
        ids = np.asarray(job_ids, dtype=np.int64)
        if ids.size == 0:
            return 0
        pidx = self._b_pool[ids].astype(np.int64)
        cls = np.asarray(classes, dtype=np.int64)
        n_idx = len(self.by_index)
        # index -1 (finished, or never admitted) reads the trailing False
        live = np.array([p is not None for p in self.by_index] + [False], dtype=bool)[pidx]
        if not live.all():  # a job whose pool is gone (or that finished): nothing to raise
            ids, pidx, cls = ids[live], pidx[live], cls[live]
        table = np.zeros((n_idx, len(_CLASSES)), dtype=np.int32)
        touched = np.unique(pidx).tolist()
        for pi in touched:
            p = self.by_index[pi]
            table[pi] = [self.decide_clock(p.tp, c, p.temp_offset_k) for c in _CLASSES]
        new = table[pidx, cls]
        old = self._b_clock[ids]
        up = new > old
        if not up.any():
            return 0
        ids, pidx, new, old = ids[up], pidx[up], new[up], old[up]
        for pi in np.unique(pidx).tolist():
            m = pidx == pi
            started = dict(zip(*np.unique(new[m], return_counts=True), strict=True))
            finished = dict(zip(*np.unique(old[m], return_counts=True), strict=True))
            p = self.by_index[pi]
            # the new levels first, so the pool's demand never dips in between
            raised = p.arbiter.jobs_started({int(c): int(n) for c, n in started.items()}, now_s)
            after = p.arbiter.jobs_finished({int(c): int(n) for c, n in finished.items()}, now_s)
            self._apply(p, after if after is not None else raised)
        self._b_clock[ids] = new
        return int(ids.size)

    def job_pool(self, job_id: int) -> str | None:
        j = self._jobs.get(job_id)
        return None if j is None else j.pool_id
