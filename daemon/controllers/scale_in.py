"""Scale-in stabilisation of the TP window and of sizing (pure): plan for the highest recent demand.

Planned window by window, the pool mix follows every dip of the forecast: a pool is stopped
when a window's demand fits one pool fewer, queues build, the queue guard re-plans with boosted
demand, and a pool is started again, which serves nothing for ``tp.reconfig_cost_s``. On the
default day that saw-tooth ran ~540 pool starts and stops a day (docs/tp-and-sizing.md). As in
the Kubernetes HPA's scale-down stabilisation window, the demand a window plans for is the
highest demand planned over the last ``stabilization_s`` seconds (the current one included), so
capacity is released only once demand has stayed lower for that long; scale-out is never
delayed, since a higher demand always wins the maximum. Sizing uses the same rule for servers
(the forecast sized the cluster down at each 30-min boundary and the guard woke the servers
again within minutes, 43 server-count changes a day).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable


def stabilized_demand(
    recent: Iterable[tuple[float, float]],
    now_s: float,
    demand_tokens: float,
    stabilization_s: float,
) -> float:
    """The demand (tokens) to plan for at ``now_s``: the highest of ``demand_tokens`` and the
    demands of ``recent`` ``(t_s, tokens)`` planned within ``stabilization_s`` seconds before
    ``now_s``. Non-finite past demands are ignored (a failed forecast is sized separately)."""
    best = demand_tokens
    for t_s, tokens in recent:
        if now_s - stabilization_s <= t_s <= now_s and math.isfinite(tokens) and tokens > best:
            best = tokens
    return best


def remember_demand(
    recent: deque[tuple[float, float]], now_s: float, demand_tokens: float, stabilization_s: float
) -> None:
    """Append ``(now_s, demand_tokens)`` and drop entries older than ``stabilization_s``."""
    recent.append((now_s, demand_tokens))
    while recent and recent[0][0] < now_s - stabilization_s:
        recent.popleft()


def _note(planned_tokens: float, own_tokens: float, stabilization_s: float) -> str:
    return (
        f"; planning for {planned_tokens:.3g} tokens, the highest demand of the last "
        f"{stabilization_s:.0f} s (scale-in stabilisation; this decision's own: {own_tokens:.3g})"
    )


class ScaleInStabiliser:
    """One layer's recent demands and the demand it plans for (0 s: each decision its own)."""

    def __init__(self, stabilization_s: float) -> None:
        self.stabilization_s = float(stabilization_s)
        self._recent: deque[tuple[float, float]] = deque()

    @property
    def enabled(self) -> bool:
        return self.stabilization_s > 0

    def plan(
        self, now_s: float, demand_tokens: float, unknown_tokens: float | None = None
    ) -> tuple[float, str]:
        """(tokens to plan for, a reason suffix for the decision log: empty unless the plan is
        held above ``demand_tokens``). A non-finite demand (no forecast yet: the layer plans
        for everything) passes through; it is remembered as ``unknown_tokens``, the capacity
        planned for then, so the first forecasts do not scale in at once after a cold start."""
        if not self.enabled:
            return demand_tokens, ""
        if not math.isfinite(demand_tokens):
            if unknown_tokens is not None and math.isfinite(unknown_tokens):
                remember_demand(self._recent, now_s, unknown_tokens, self.stabilization_s)
            return demand_tokens, ""
        s = self.stabilization_s
        planned = stabilized_demand(self._recent, now_s, demand_tokens, s)
        remember_demand(self._recent, now_s, demand_tokens, s)
        return planned, _note(planned, demand_tokens, s) if planned > demand_tokens else ""
