"""Forecast error metrics over the valid (non-gap, positive) targets, in percent."""

from __future__ import annotations

import numpy as np


def _valid(y: np.ndarray, yhat: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, ...]:
    y = np.asarray(y, dtype=float)
    yhat = np.asarray(yhat, dtype=float)
    ok = np.isfinite(y) & (y > 0)
    if mask is not None:
        ok &= np.asarray(mask, dtype=bool)
    if not ok.any():
        raise ValueError("no valid targets to score (all masked, non-positive or non-finite)")
    return y[ok], yhat[ok]


def mape_pct(y: np.ndarray, yhat: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute percentage error, %, over targets where ``mask`` (default all) is true."""
    a, b = _valid(y, yhat, mask)
    return float(100.0 * np.mean(np.abs(a - b) / a))


def nrmse_pct(y: np.ndarray, yhat: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Root mean squared error divided by the mean target, %."""
    a, b = _valid(y, yhat, mask)
    return float(100.0 * np.sqrt(np.mean((a - b) ** 2)) / np.mean(a))


def score(y: np.ndarray, yhat: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    return {"mape_pct": mape_pct(y, yhat, mask), "nrmse_pct": nrmse_pct(y, yhat, mask)}
