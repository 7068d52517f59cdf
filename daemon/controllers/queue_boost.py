"""Queue boost: raise every pool's clock floor when jobs queue and no server can be added (pure).

Per-job DVFS (eq. 10) picks the lowest clock that meets a job's latency bound on the
profile, which measures a job alone: it does not see queueing. When the rack is saturated at
that clock (every server already on, jobs waiting in the pools), the low clock costs throughput
and the queue, not the job, breaks the SLO. The boost then raises a clock floor for all pools one
supported level at a time, up to ``max_mhz`` (default the device's default application clock,
at which the static rack is provisioned), and lowers it one level at a time once the queues
have stayed short for ``hold_s``. "Short" is measured by a pressure the caller passes: by
default the expected wait of a job joining the queues (jobs waiting / the rack's completion
rate, :func:`expected_wait_s`), which is high only when jobs are near their bounds, or the
jobs waiting per pool. Thermal safety still outranks it: the daemon drops the floor in safe
mode and under a clock override.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class QueueBoostParams:
    # The pressure thresholds, in the trigger's unit: jobs waiting per pool, or with the
    # daemon's default trigger the expected wait in s (:func:`expected_wait_s`).
    up_waiting_per_pool: float = 8.0  # raise after `up_ticks` ticks above this
    down_waiting_per_pool: float = 2.0  # lower after `hold_s` below this
    up_ticks: int = 2
    hold_s: float = 120.0
    max_mhz: int = 1312


@dataclass(frozen=True)
class BoostState:
    """The floor in force (None: no floor), ticks above the raise threshold, and since when the
    queues have been below the lowering threshold (None: they are not)."""

    floor_mhz: int | None = None
    ticks_high: int = 0
    low_since_s: float | None = None


def decide_boost(
    state: BoostState,
    waiting_per_pool: float,
    can_add_servers: bool,
    base_mhz: int,
    supported_mhz: Sequence[int],
    params: QueueBoostParams,
    now_s: float,
) -> BoostState:
    """The next state after one telemetry tick; ``waiting_per_pool`` is the pressure, in the
    unit of ``params``' thresholds (jobs per pool, or expected wait s).

    ``base_mhz``: the clock the pools run at without a floor (the lowest DVFS clock in use);
    ``supported_mhz``: the applied clocks, ascending. The floor moves along the supported
    clocks above ``base_mhz`` and not above ``params.max_mhz``; while servers can still be
    added, sizing handles the queue and the floor only comes down.
    """
    levels = [c for c in supported_mhz if base_mhz < c <= params.max_mhz]
    floor = state.floor_mhz
    high = waiting_per_pool > params.up_waiting_per_pool
    low = waiting_per_pool < params.down_waiting_per_pool
    ticks = state.ticks_high + 1 if high else 0
    low_since = (state.low_since_s if state.low_since_s is not None else now_s) if low else None
    if high and not can_add_servers and ticks >= params.up_ticks and levels:
        above = [c for c in levels if floor is None or c > floor]
        if above:
            return BoostState(above[0], 0, None)
        return BoostState(floor, ticks, None)
    if floor is not None and low_since is not None and now_s - low_since >= params.hold_s:
        below = [c for c in levels if c < floor]
        return BoostState(below[-1] if below else None, 0, now_s)
    return BoostState(floor, ticks, low_since)


@dataclass(frozen=True)
class CompletionRate:
    """Smoothed rate of finished jobs (jobs/s) from a running count of finished jobs."""

    rate_per_s: float = 0.0
    finished: int = 0
    at_s: float | None = None
    weight: float = 0.3  # weight of the newest interval in the moving average

    def update(self, finished: int, now_s: float) -> CompletionRate:
        """The state after observing the count ``finished`` at ``now_s``."""
        if self.at_s is None or now_s <= self.at_s:
            return CompletionRate(self.rate_per_s, finished, now_s, self.weight)
        rate = max(finished - self.finished, 0) / (now_s - self.at_s)
        smoothed = (1.0 - self.weight) * self.rate_per_s + self.weight * rate
        return CompletionRate(smoothed, finished, now_s, self.weight)


def expected_wait_s(waiting_jobs: float, completion_rate_per_s: float) -> float:
    """How long a job joining the queues now waits (s): jobs ahead / jobs finished per s.
    With nothing finishing, any waiting job means an unbounded wait (``inf``)."""
    if waiting_jobs <= 0:
        return 0.0
    if completion_rate_per_s <= 0:
        return float("inf")
    return waiting_jobs / completion_rate_per_s
