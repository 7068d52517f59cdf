"""The LSTM forecast blended with a ridge AR forecast (geometric mean, fixed weight).

Chosen by rolling-origin validation inside the training range (``bench/forecast_eval.py
--mode blend``; docs/predictors.md): the LSTM ensemble and a ridge AR on log-differences err
on different steps, and ``exp((1 - w) log lstm + w log ridge)`` beat the LSTM alone on every
fold. ``kind="seasonal"`` is :class:`~daemon.forecast.baselines.RidgeAR` with ``season_steps``
= one day (4 lags, time of day, and the levels a day before the target relative to the last
step), fitted offline on the model's own training range with fixed settings chosen by the
folds, weight 0.45; ``kind="fine"`` (the default for a model with a finer input step, which the
shipped one has) is the same seasonal ridge read at the LSTM's input step with the shape of the
last step added (:class:`~daemon.forecast.fine_ridge.FineRidgeAR`, weight 0.6); ``kind="plain"``
is the earlier recipe (the ``ridge`` baseline's model: lags, alpha and time of day chosen on the
validation tail; weight 0.3). The ridge is stored in the model file's metadata, so the daemon
and the evaluation run the same forecaster. Both parts are scale-free (log ratios), so the blend
carries over to another rack's scale as the LSTM does.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.forecast.baselines import RidgeAR, fit_ridge_select
from daemon.forecast.fine_ridge import FineRidgeAR
from daemon.forecast.series import TokenSeries, step_origins

DAY_S = 86400.0
DEFAULT_RIDGE_WEIGHT = 0.45  # with the seasonal ridge
PLAIN_RIDGE_WEIGHT = 0.3  # the weight the folds chose for the plain ridge
FINE_RIDGE_WEIGHT = 0.6  # with the fine ridge (the default for a finer-input model)
KIND_WEIGHTS = {
    "seasonal": DEFAULT_RIDGE_WEIGHT,
    "plain": PLAIN_RIDGE_WEIGHT,
    "fine": FINE_RIDGE_WEIGHT,
}
# The seasonal and fine ridges' settings (chosen by the rolling folds, docs/predictors.md).
SEASONAL_LAGS, SEASONAL_ALPHA, SEASONAL_TOD = 4, 0.1, True
FINE_SHAPE_STEPS = 2
BLEND_KINDS = ("fine", "seasonal", "plain")


@dataclass
class RidgeBlend:
    """``weight`` of the ridge forecast in the geometric blend, and the fitted ridge."""

    weight: float
    ridge: RidgeAR | FineRidgeAR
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

    @property
    def fine(self) -> bool:
        """True when the ridge reads the LSTM's finer input series."""
        return isinstance(self.ridge, FineRidgeAR)

    def ridge_forecast(
        self, series: TokenSeries, targets: np.ndarray, input_series: TokenSeries | None
    ) -> np.ndarray:
        """The ridge's forecast of each target step of ``series`` (a fine ridge reads
        ``input_series``, the same data at its input step, up to each target's start)."""
        r = self.ridge
        if isinstance(r, FineRidgeAR):
            if input_series is None:
                raise ValueError("this blend's ridge reads the model's finer input series")
            inp = input_series
            o = step_origins(series.t_start_s[np.asarray(targets, dtype=int)], inp)
            return r.predict(inp.total_tokens, inp.gap, inp.t_start_s, inp.step_s, o)
        return r.predict(series.total_tokens, series.gap, series.t_start_s, series.step_s, targets)

    def to_json(self) -> dict[str, Any]:
        r = self.ridge
        ridge: dict[str, Any] = {
            "lags": r.lags,
            "alpha": r.alpha,
            "use_tod": r.use_tod,
            "coef": [float(v) for v in r.coef],
            "intercept": float(r.intercept),
            "mu": [float(v) for v in r.mu],
            "sd": [float(v) for v in r.sd],
            "season_steps": r.season_steps,
        }
        if isinstance(r, FineRidgeAR):
            ridge.update({"kind": "fine", "sub_steps": r.sub_steps, "shape_steps": r.shape_steps})
        return {"weight": self.weight, "ridge": ridge, "info": self.info}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> RidgeBlend:
        """Parse the metadata block; raises KeyError/TypeError/ValueError when it is malformed."""
        r = d["ridge"]
        season = int(r.get("season_steps", 0))  # absent in files before the seasonal ridge
        coef, mu, sd = (np.asarray(r[k], dtype=float) for k in ("coef", "mu", "sd"))
        lags, alpha, tod = int(r["lags"]), float(r["alpha"]), bool(r["use_tod"])
        icpt = float(r["intercept"])
        ridge: RidgeAR | FineRidgeAR
        if r.get("kind", "step") == "fine":  # checks sub-steps, season, lags and shape
            ridge = FineRidgeAR(
                int(r["sub_steps"]), season, lags, int(r["shape_steps"]), alpha, tod, coef, icpt,
                mu, sd,
            )  # fmt: skip
        else:
            ridge = RidgeAR(lags, alpha, tod, coef, icpt, mu, sd, season)  # checks lags and season
        n = ridge.n_features
        if not (coef.shape == mu.shape == sd.shape == (n,)):
            raise ValueError(
                f"ridge blend: coef/mu/sd need {n} entries for {ridge.lags} lags"
                + (f" and a season of {season} steps" if season else "")
            )
        vals = [*coef, *mu, *sd, ridge.intercept, float(d["weight"])]
        if not all(math.isfinite(v) for v in vals) or np.any(sd <= 0):
            raise ValueError("ridge blend: coefficients must be finite and sd > 0")
        return cls(float(d["weight"]), ridge, dict(d.get("info", {})))


def fit_blend(
    total: np.ndarray,
    gap: np.ndarray,
    t_start_s: np.ndarray,
    step_s: float,
    train_end: int,
    weight: float | None = None,
    val_frac: float = 0.15,
    kind: str = "fine",
    input_series: TokenSeries | None = None,
) -> RidgeBlend:
    """Fit the blend's ridge on targets ``[1, train_end)`` of a series at the forecast step.

    ``kind="fine"`` (default): the seasonal ridge below read at the finer step of
    ``input_series`` (the same data at the LSTM's input step), trained on the origins of the
    step targets; without a finer ``input_series`` it falls back to ``seasonal``.
    ``"seasonal"``: the seasonal ridge with the fixed settings above, season one day
    (needs at least three days of steps; a shorter range falls back to ``plain``, for the fine
    ridge too); ``"plain"``: lags, alpha and time of day chosen on the last
    ``val_frac`` of the range, then refit on all of it (the evaluation's ridge baseline).
    ``weight`` None: the kind's default.
    """
    if kind not in BLEND_KINDS:
        raise ValueError(f"ridge blend kind must be one of {list(BLEND_KINDS)}, not {kind!r}")
    season = round(DAY_S / step_s)
    sub = round(step_s / input_series.step_s) if input_series is not None else 1
    if kind == "fine" and sub < 2:
        kind = "seasonal"
    if kind in ("seasonal", "fine") and (season < 2 or train_end < 3 * season):
        kind = "plain"
    if weight is None:
        weight = KIND_WEIGHTS[kind]
    ridge: RidgeAR | FineRidgeAR
    if kind == "fine":
        assert input_series is not None
        inp = input_series
        origins = step_origins(np.asarray(t_start_s)[1:train_end], inp)
        ridge = FineRidgeAR(
            sub, season, SEASONAL_LAGS, FINE_SHAPE_STEPS, SEASONAL_ALPHA, SEASONAL_TOD
        ).fit(inp.total_tokens, inp.gap, inp.t_start_s, inp.step_s, origins)
        sel = {"lags": ridge.lags, "alpha": ridge.alpha, "use_tod": ridge.use_tod}
        info = {
            "kind": kind, **sel, "season_steps": season, "sub_steps": sub,
            "shape_steps": ridge.shape_steps, "input_step_s": inp.step_s,
        }  # fmt: skip
    elif kind == "seasonal":
        ridge = RidgeAR(SEASONAL_LAGS, SEASONAL_ALPHA, SEASONAL_TOD, season_steps=season).fit(
            total, gap, t_start_s, step_s, np.arange(1, train_end)
        )
        sel = {"lags": ridge.lags, "alpha": ridge.alpha, "use_tod": ridge.use_tod}
        info = {"kind": kind, **sel, "season_steps": season}
    else:
        n_val = max(1, round((train_end - 1) * val_frac))
        val_start = train_end - n_val
        ridge, sel = fit_ridge_select(
            total, gap, t_start_s, step_s, np.arange(1, val_start), np.arange(val_start, train_end)
        )
        info = {"kind": kind, **sel}
    info.update({"train_targets": train_end - 1, "step_s": step_s})
    return RidgeBlend(weight, ridge, info)
