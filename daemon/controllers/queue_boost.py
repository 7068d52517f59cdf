"""Queue boost: raise every pool's clock floor when jobs queue and no server can be added (pure).

Per-job DVFS (eq. 10) picks the lowest clock that meets a job's latency bound on the
profile, which measures a job alone: it does not see queueing. When the rack is saturated at
that clock (every server already on, jobs waiting in the pools), the low clock costs throughput
and the queue, not the job, breaks the SLO. The boost then raises a clock floor for all pools one
supported level at a time, up to ``max_mhz`` (default the device's default application clock,
at which the static rack is provisioned), and lowers it one level at a time once the queues
have stayed short for ``hold_s``. Thermal safety still outranks it: the daemon drops the floor
in safe mode and under a clock override.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class QueueBoostParams:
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
    """The next state after one telemetry tick.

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
