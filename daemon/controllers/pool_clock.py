"""Pool clock arbitration: one clock for a pool that serves many jobs at once.

The pool's *demand* is the highest clock any in-flight job needs (``idle_clock_mhz`` when none).

* Raising is immediate: whenever demand exceeds the current clock the clock becomes the demand,
  so no job runs below the clock its SLO needs.
* Lowering waits: the demand must have stayed below the current clock for ``min_hold_s``
  without a break (a demand back at or above the current clock restarts the wait), and the drop
  must exceed ``hysteresis_mhz``; the clock then falls to the demand at that moment. A drop of at
  most ``hysteresis_mhz`` is never taken (the pool stays a little fast rather than flap).

Pure: time is an argument and nothing is applied here; every method returns the new clock when
it changed, else None. Call :meth:`tick` at :meth:`next_change_s` so a pending drop happens.
Jobs are counted per clock level (levels are few), so every event costs O(number of levels).
"""

from __future__ import annotations

from collections.abc import Hashable


class PoolClockArbiter:
    """Clock of one pool from the clocks of its in-flight jobs (MHz, seconds)."""

    __slots__ = (
        "_below_since_s",
        "_clock_mhz",
        "_count",
        "_demand_mhz",
        "_jobs",
        "hysteresis_mhz",
        "idle_clock_mhz",
        "min_hold_s",
    )

    def __init__(self, min_hold_s: float, hysteresis_mhz: float, idle_clock_mhz: int) -> None:
        if min_hold_s < 0:
            raise ValueError(f"min_hold_s must be >= 0; got {min_hold_s}")
        if hysteresis_mhz < 0:
            raise ValueError(f"hysteresis_mhz must be >= 0; got {hysteresis_mhz}")
        self.min_hold_s = float(min_hold_s)
        self.hysteresis_mhz = float(hysteresis_mhz)
        self.idle_clock_mhz = int(idle_clock_mhz)
        self._jobs: dict[Hashable, int] = {}
        self._count: dict[int, int] = {}
        self._demand_mhz = self.idle_clock_mhz
        self._clock_mhz = self.idle_clock_mhz
        self._below_since_s: float | None = None

    @property
    def current_clock_mhz(self) -> int:
        return self._clock_mhz

    @property
    def demand_mhz(self) -> int:
        """Highest clock any in-flight job needs (the idle clock when the pool is empty)."""
        return self._demand_mhz

    @property
    def n_jobs(self) -> int:
        """Jobs in flight, named and anonymous (batch path)."""
        return sum(self._count.values())

    def job_clock_mhz(self, job_id: Hashable) -> int | None:
        return self._jobs.get(job_id)

    def job_started(self, job_id: Hashable, clock_mhz: int, now_s: float) -> int | None:
        """A job needing ``clock_mhz`` started; ``ValueError`` if the id is already in flight."""
        if job_id in self._jobs:
            raise ValueError(f"job {job_id!r} already in flight in this pool")
        c = int(clock_mhz)
        was_empty = not self._count
        self._jobs[job_id] = c
        self._count[c] = self._count.get(c, 0) + 1
        if was_empty or c > self._demand_mhz:
            self._demand_mhz = c
        return self._update(now_s)

    def job_finished(self, job_id: Hashable, now_s: float) -> int | None:
        """A job left the pool; an unknown id (already finished) is ignored."""
        c = self._jobs.pop(job_id, None)
        if c is None:
            return self._update(now_s)
        self._remove_level(c)
        return self._update(now_s)

    def raise_job(self, job_id: Hashable, clock_mhz: int, now_s: float) -> int | None:
        """The job was reclassified and now needs ``clock_mhz`` (higher or lower).

        ``KeyError`` if the job is not in flight.
        """
        old = self._jobs.get(job_id)
        if old is None:
            raise KeyError(f"job {job_id!r} is not in flight in this pool")
        c = int(clock_mhz)
        if c != old:
            self._remove_level(old)
            was_empty = not self._count
            self._jobs[job_id] = c
            self._count[c] = self._count.get(c, 0) + 1
            if was_empty or c > self._demand_mhz:
                self._demand_mhz = c
        return self._update(now_s)

    def tick(self, now_s: float) -> int | None:
        """Apply a pending drop whose hold time has passed."""
        return self._update(now_s)

    def next_change_s(self) -> float | None:
        """When a pending drop will be due (call :meth:`tick` then), or None if none is pending."""
        if self._below_since_s is None or not self._drop_large_enough():
            return None
        return self._below_since_s + self.min_hold_s

    def jobs_started(self, level_counts: dict[int, int], now_s: float) -> int | None:
        """``n`` anonymous jobs per clock level started at ``now_s`` (the dry run's batch path).

        Same resulting clock as ``n`` :meth:`job_started` calls at the same time.
        """
        added = {int(c): int(n) for c, n in level_counts.items() if n > 0}
        if not added:
            return self._update(now_s)
        was_empty = not self._count
        for c, n in added.items():
            self._count[c] = self._count.get(c, 0) + n
        top = max(added)
        if was_empty or top > self._demand_mhz:
            self._demand_mhz = top
        return self._update(now_s)

    def jobs_finished(self, level_counts: dict[int, int], now_s: float) -> int | None:
        """Anonymous jobs per level left the pool; same result as the :meth:`job_finished` calls."""
        for c, n in level_counts.items():
            left = self._count.get(int(c), 0) - int(n)
            if left < 0:
                raise ValueError(f"more jobs finished at {c} MHz than were in flight")
            if left:
                self._count[int(c)] = left
            else:
                self._count.pop(int(c), None)
        if self._demand_mhz not in self._count:
            self._demand_mhz = max(self._count) if self._count else self.idle_clock_mhz
        return self._update(now_s)

    def _remove_level(self, c: int) -> None:
        n = self._count[c] - 1
        if n:
            self._count[c] = n
            return
        del self._count[c]
        if c == self._demand_mhz:
            self._demand_mhz = max(self._count) if self._count else self.idle_clock_mhz

    def _drop_large_enough(self) -> bool:
        return self._clock_mhz - self._demand_mhz > self.hysteresis_mhz

    def _update(self, now_s: float) -> int | None:
        d = self._demand_mhz
        if d >= self._clock_mhz:
            self._below_since_s = None
            if d > self._clock_mhz:
                self._clock_mhz = d
                return d
            return None
        if self._below_since_s is None:
            self._below_since_s = now_s
        if now_s - self._below_since_s >= self.min_hold_s and self._drop_large_enough():
            self._clock_mhz = d
            self._below_since_s = None
            return d
        return None
