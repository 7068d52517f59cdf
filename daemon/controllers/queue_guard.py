"""Queue guard: jobs piling up in the pools mean the plan is short of capacity (pure).

Sizing and the TP window plan for a forecast; when the pools hold more than
``waiting_per_pool`` waiting jobs each on ``ticks`` telemetry ticks in a row (default two, 10 s),
the forecast was too low. The guard then fires: the layers plan for ``(1 + boost_frac) x`` the
demand for ``hold_s`` (the TP window, 300 s), and the first firing of such a period re-plans at
once (sizing, then the TP window) instead of waiting for the next window. It does not fire
while a pool switch runs (the switch itself changes the capacity being measured).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class GuardState:
    """Ticks in a row above the limit, and until when demand is boosted (s, daemon clock)."""

    ticks_over: int = 0
    boost_until_s: float = -math.inf

    def boosted(self, now_s: float) -> bool:
        """True while a firing's demand boost holds."""
        return now_s < self.boost_until_s


@dataclass(frozen=True)
class GuardDecision:
    state: GuardState
    limit: float  # waiting jobs the pools may hold in all
    fired: bool  # the guard fires now: boost demand until ``state.boost_until_s``
    replan: bool  # the first firing of a boost period: re-plan at once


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
) -> GuardDecision:
    """One telemetry tick of the guard: ``waiting`` jobs in ``n_pools`` ready pools at
    ``now_s``; ``switching`` while a pool switch runs. No pools: nothing to measure."""
    limit = waiting_per_pool * n_pools
    if n_pools <= 0:
        return GuardDecision(state, limit, False, False)
    over = state.ticks_over + 1 if waiting > limit else 0
    if over < ticks or switching:
        return GuardDecision(GuardState(over, state.boost_until_s), limit, False, False)
    first = not state.boosted(now_s)
    return GuardDecision(GuardState(0, now_s + hold_s), limit, True, first)
