"""Demand the sizing and TP layers plan for (pure).

A layer plans for the forecast over its horizon, but never for less than the demand the proxy
observed recently (a forecast that lags a ramp must not release capacity jobs are using), and
for ``(1 + guard_boost_frac)`` times that while the queue guard's boost holds (the pools
queued beyond the plan: the forecast was too low). The observed rate is averaged over the TP
window, or over the time since the first observation when that is shorter (at least
``min_span_s``), so a daemon that has just started does not read its first seconds as a lull.
An unknown forecast (NaN: cold start without a prior) passes through: the layers then keep
every server on.
"""

from __future__ import annotations

import math


def observed_rate_span_s(
    window_s: float, now_s: float, observed_from_s: float | None, min_span_s: float
) -> float:
    """Span (s) the observed demand rate is averaged over at ``now_s``: the window, or the
    time since the first observation ``observed_from_s`` if shorter, at least ``min_span_s``."""
    if observed_from_s is None:
        return window_s
    return min(window_s, max(now_s - observed_from_s, min_span_s))


def planning_demand_tokens(
    forecast_tokens: float,
    observed_tokens: float,
    span_s: float,
    horizon_s: float,
    guard_boost_frac: float = 0.0,
) -> float:
    """Tokens to plan for over ``horizon_s``: ``forecast_tokens``, at least the observed rate
    (``observed_tokens`` finished in the last ``span_s`` seconds) over the horizon, times
    ``1 + guard_boost_frac`` (0 when the queue guard's boost does not hold)."""
    if math.isnan(forecast_tokens):
        return forecast_tokens
    demand = max(forecast_tokens, observed_tokens / span_s * horizon_s)
    return demand * (1.0 + guard_boost_frac)
