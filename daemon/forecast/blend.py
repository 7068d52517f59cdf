"""The LSTM forecast blended with a ridge AR forecast (geometric mean, fixed weight).

Chosen by rolling-origin validation inside the training range (``bench/forecast_eval.py
--mode blend``; docs/predictors.md): the LSTM ensemble and the ridge AR on log-differences err
on different steps, and ``exp((1 - w) log lstm + w log ridge)`` at ``w = 0.3`` beat the LSTM
alone on every fold. The ridge is fitted offline on the model's own training range (lags,
alpha and time of day chosen on its validation tail, as the ``ridge`` baseline of
``forecast eval``) and stored in the model file's metadata, so the daemon and the evaluation
run the same forecaster. Both parts are scale-free (log ratios), so the blend carries over to
another rack's scale as the LSTM does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.forecast.baselines import RidgeAR, fit_ridge_select

DEFAULT_RIDGE_WEIGHT = 0.3


@dataclass
class RidgeBlend:
    """``weight`` of the ridge forecast in the geometric blend, and the fitted ridge."""

    weight: float
    ridge: RidgeAR
    info: dict[str, Any]

    def __post_init__(self) -> None:
        if not 0.0 < self.weight < 1.0:
            raise ValueError(f"ridge blend weight must be in (0, 1), got {self.weight}")

    def combine(self, lstm: Sequence[float], ridge: Sequence[float]) -> np.ndarray:
        """Geometric blend of two positive forecasts (arrays of equal length)."""
        a = np.maximum(np.asarray(lstm, dtype=float), 1e-9)
        b = np.maximum(np.asarray(ridge, dtype=float), 1e-9)
        w = self.weight
        return np.exp((1.0 - w) * np.log(a) + w * np.log(b))

    def to_json(self) -> dict[str, Any]:
        r = self.ridge
        return {
            "weight": self.weight,
            "ridge": {
                "lags": r.lags,
                "alpha": r.alpha,
                "use_tod": r.use_tod,
                "coef": [float(v) for v in r.coef],
                "intercept": float(r.intercept),
                "mu": [float(v) for v in r.mu],
                "sd": [float(v) for v in r.sd],
            },
            "info": self.info,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RidgeBlend:
        """Parse the metadata block; raises KeyError/TypeError/ValueError when it is malformed."""
        r = d["ridge"]
        lags, use_tod = int(r["lags"]), bool(r["use_tod"])
        coef, mu, sd = (np.asarray(r[k], dtype=float) for k in ("coef", "mu", "sd"))
        n = lags + (2 if use_tod else 0)
        if not (coef.shape == mu.shape == sd.shape == (n,)):
            raise ValueError(f"ridge blend: coef/mu/sd need {n} entries for {lags} lags")
        vals = [*coef, *mu, *sd, float(r["intercept"]), float(d["weight"])]
        if not all(math.isfinite(v) for v in vals) or np.any(sd <= 0):
            raise ValueError("ridge blend: coefficients must be finite and sd > 0")
        ridge = RidgeAR(lags, float(r["alpha"]), use_tod, coef, float(r["intercept"]), mu, sd)
        return cls(float(d["weight"]), ridge, dict(d.get("info", {})))


def fit_blend(
    total: np.ndarray,
    gap: np.ndarray,
    t_start_s: np.ndarray,
    step_s: float,
    train_end: int,
    weight: float = DEFAULT_RIDGE_WEIGHT,
    val_frac: float = 0.15,
) -> RidgeBlend:
    """Fit the ridge on targets ``[1, train_end)`` of a series at the forecast step: lags,
    alpha and time of day chosen on the last ``val_frac`` of that range, then refit on all of
    it (the same procedure as the evaluation's ridge baseline)."""
    n_val = max(1, round((train_end - 1) * val_frac))
    val_start = train_end - n_val
    ridge, sel = fit_ridge_select(
        total, gap, t_start_s, step_s, np.arange(1, val_start), np.arange(val_start, train_end)
    )
    info = {**sel, "train_targets": train_end - 1, "step_s": step_s}
    return RidgeBlend(weight, ridge, info)
