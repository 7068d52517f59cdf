"""Whether a model may read a window, and whether its step forecast is plausible.

The LSTMs take each window relative to its own mean level, so a window unlike anything in
training (hours of zeros before traffic resumed) can give forecasts many times off the demand
just observed. Two checks, each refusing the model so that the chain answers
(docs/predictors.md, "Plausibility guard"): a window holding a step more than
``max_window_dip`` times below the window's median, and a forecast more than
``max_step_ratio`` times above or below the last valid step.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from daemon.forecast.lstm import TrainedLstm
    from daemon.forecast.lstm_numpy import NumpyLstm


def step_ratio(forecast: float, last: float) -> float | None:
    """``forecast / last`` as a factor >= 1 (either direction); None when ``last`` is 0."""
    if not last > 0:
        return None
    if not forecast > 0:
        return math.inf
    r = forecast / last
    return max(r, 1.0 / r)


def implausible(forecast: float, last: float, max_step_ratio: float | None) -> bool:
    """True when ``forecast`` is more than ``max_step_ratio`` times off ``last`` (tokens per
    step, both). Never for a disabled guard (None) or a last step of 0 tokens (no scale)."""
    if max_step_ratio is None:
        return False
    r = step_ratio(forecast, last)
    return r is not None and r > max_step_ratio


def window_dip(tokens: np.ndarray) -> float:
    """Median over minimum of the step totals ``tokens`` (valid steps only): 1 for a flat
    window, inf when a step has 0 tokens, 1 for an empty or idle one."""
    v = np.asarray(tokens, float)
    if v.size == 0:
        return 1.0
    lo, med = float(v.min()), float(np.median(v))
    if not med > 0:
        return 1.0  # an idle window: nothing to be unlike
    return math.inf if not lo > 0 else med / lo


def read_steps(model: NumpyLstm | TrainedLstm, ridge_blend: bool = True) -> int:
    """Input steps of history the model reads: its window, or its fine ridge's if longer."""
    n = model.hyper.lookback_steps
    b = model.blend
    if ridge_blend and b is not None and b.fine:
        n = max(n, b.ridge.min_history_steps)
    return n


def unusual_window(
    total: np.ndarray, gap: np.ndarray, max_window_dip: float | None
) -> float | None:
    """The dip (:func:`window_dip`) of the window ``total`` (valid where not ``gap``) when it
    exceeds ``max_window_dip``, else None (also for a disabled check)."""
    if max_window_dip is None:
        return None
    dip = window_dip(np.asarray(total)[~np.asarray(gap, bool)])
    return dip if dip > max_window_dip else None


def guard_predictions(
    forecast: np.ndarray,
    last: np.ndarray,
    max_step_ratio: float | None,
    refused: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Vector form for scoring: forecasts whose window was ``refused`` or that are implausible
    replaced by ``last`` (persistence); returns the guarded forecasts and how many."""
    pairs = zip(forecast, last, strict=True)
    bad = np.array([implausible(float(f), float(v), max_step_ratio) for f, v in pairs], bool)
    if refused is not None:
        bad |= np.asarray(refused, bool)
    return np.where(bad, last, forecast), int(bad.sum())
