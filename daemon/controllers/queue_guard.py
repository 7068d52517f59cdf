"""Queue guard: jobs piling up in the pools mean the plan is short of capacity (pure).

Sizing and the TP window plan for a forecast; when the pools hold more than
``waiting_per_pool`` waiting jobs each on ``ticks`` telemetry ticks in a row (default two, 10 s),
the forecast was too low. The guard then fires: the layers plan for ``(1 + boost_frac) x`` the
demand for ``hold_s`` (the TP window, 300 s), and a firing re-plans at once (sizing, then the TP
window) instead of waiting for the next window when it is the first of a boost period. A severe
queue (over ``escalate_factor`` x the limit) that ``hold_s`` after the last re-plan would not
clear within another ``hold_s`` at the rate it shrank since re-plans again and *escalates*
(sizing then adds servers beyond its own answer): that re-plan did not add enough. Before, a
queue that kept the guard firing kept the boost period open and was never re-planned again.
It does not fire while a pool switch runs (the switch itself changes the capacity measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class GuardState:
    """Ticks in a row above the limit, and until when demand is boosted (s, daemon clock)."""

    ticks_over: int = 0
    boost_until_s: float = -math.inf
    replanned_s: float = -math.inf  # the last firing that re-planned
    replanned_waiting: float = 0.0  # jobs waiting then
    replanned_finished: int = 0  # jobs finished by then (the daemon's running count)

    def boosted(self, now_s: float) -> bool:
        """True while a firing's demand boost holds."""
        return now_s < self.boost_until_s


@dataclass(frozen=True)
class GuardDecision:
    state: GuardState
    limit: float  # waiting jobs the pools may hold in all
    fired: bool  # the guard fires now: boost demand until ``state.boost_until_s``
    replan: bool  # re-plan at once: the first firing of a boost period, or hold_s after the last
    escalate: bool = False  # a re-plan while the queue outlasted the previous one
    # when escalating: the capacity needed over the capacity serving since the last re-plan,
    # (arrivals + the queue cleared within hold_s) / completions; None when none completed
    capacity_factor: float | None = None


def decide_queue_guard(
    state: GuardState,
    waiting: float,
    n_pools: int,
    now_s: float,
    *,
    waiting_per_pool: float,
    hold_s: float,
    switching: bool,
    ticks: int = 2,
    escalate_factor: float = 4.0,
    finished: int = 0,
) -> GuardDecision:
    """One telemetry tick of the guard: ``waiting`` jobs in ``n_pools`` ready pools at
    ``now_s``; ``switching`` while a pool switch runs; ``finished``: jobs finished so far (a
    running count; it measures the capacity serving when the guard escalates). No pools:
    nothing to measure."""
    limit = waiting_per_pool * n_pools
    if n_pools <= 0:
        return GuardDecision(state, limit, False, False)
    over = state.ticks_over + 1 if waiting > limit else 0
    if over < ticks or switching:
        return GuardDecision(replace(state, ticks_over=over), limit, False, False)
    first = not state.boosted(now_s)
    # hold_s after the last re-plan, a queue that would not clear within another hold_s at the
    # rate it shrank since: that re-plan did not add enough
    elapsed = now_s - state.replanned_s
    drained = state.replanned_waiting - waiting
    severe = waiting > escalate_factor * limit
    stuck = severe and elapsed >= hold_s and drained * hold_s < waiting * elapsed
    replan = first or stuck
    if not replan:
        new = replace(state, ticks_over=0, boost_until_s=now_s + hold_s)
        return GuardDecision(new, limit, True, False)
    new = GuardState(0, now_s + hold_s, now_s, waiting, finished)
    escalate = stuck and not first
    factor = None
    completed = finished - state.replanned_finished
    if escalate and completed > 0 and elapsed > 0:
        served_per_s = completed / elapsed
        arriving_per_s = served_per_s + (waiting - state.replanned_waiting) / elapsed
        factor = (max(arriving_per_s, 0.0) + waiting / hold_s) / served_per_s
    return GuardDecision(new, limit, True, True, escalate=escalate, capacity_factor=factor)
