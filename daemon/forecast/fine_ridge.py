"""Seasonal ridge AR that reads its history at a finer input step (the blend's "fine" ridge).

The seasonal ridge (:class:`daemon.forecast.baselines.RidgeAR`) sees only whole forecast steps;
this one reads the same series at the input step of a finer-input LSTM (10 min for a 30-min
forecast) and adds the *shape* of the last forecast step: its last ``shape_steps`` input steps
relative to the step's mean. A half hour that ends higher than it began says more about the
next half hour than its sum does. Chosen by the rolling folds (docs/predictors.md): in the blend
it beat the seasonal ridge on every fold.

Features at an origin ``o`` (an input-step index; the target is the sum of input steps
``[o, o + sub_steps)``), all from input steps before ``o``, gaps filled causally as in
:func:`daemon.forecast.series.origin_window`, ``L_k`` the log1p of the k-th last forecast step
(a sum of ``sub_steps`` input steps):

* ``lags`` log-differences ``L_k - L_(k+1)``;
* ``shape_steps`` terms ``log1p(x[o-j]) - (L_1 - log sub_steps)``, j = 1 … shape_steps;
* time of day (sin/cos at the middle of the target) when ``use_tod``;
* the three seasonal terms of :class:`RidgeAR`, one day (``season_steps`` forecast steps) back:
  the target's window and the one after it relative to ``L_1``, and yesterday's own change.

The regression target is ``log1p(target sum) - L_1``; the forecast ``expm1(L_1 + prediction)``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from daemon.forecast.baselines import SEASONAL_FEATURES, standardized_ridge
from daemon.forecast.series import interpolate_gaps, origin_window


@dataclass
class FineRidgeAR:
    """Ridge on a finer input series; ``predict`` returns totals of the next forecast step."""

    sub_steps: int
    season_steps: int
    lags: int = 4
    shape_steps: int = 2
    alpha: float = 0.1
    use_tod: bool = True
    coef: np.ndarray = field(default_factory=lambda: np.zeros(0))
    intercept: float = 0.0
    mu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sd: np.ndarray = field(default_factory=lambda: np.ones(0))

    def __post_init__(self) -> None:
        if self.sub_steps < 2 or self.season_steps < 2 or self.lags < 1:
            raise ValueError(
                "fine ridge needs sub_steps >= 2, season_steps >= 2 and lags >= 1, got "
                f"{self.sub_steps}, {self.season_steps}, {self.lags}"
            )
        if not 0 <= self.shape_steps <= 2 * self.sub_steps:
            raise ValueError(
                f"fine ridge shape_steps must be 0 to {2 * self.sub_steps}, got {self.shape_steps}"
            )

    @property
    def min_history_steps(self) -> int:
        """Input steps before the origin the features read (one day and one forecast step)."""
        k = self.sub_steps
        return max(k * (self.lags + 1), k * (self.season_steps + 1), self.shape_steps)

    @property
    def n_features(self) -> int:
        """Length of the feature vector."""
        return self.lags + self.shape_steps + (2 if self.use_tod else 0) + SEASONAL_FEATURES

    def _features(self, log_filled: np.ndarray, gap: np.ndarray, o: int, tod_s: float):
        k, S = self.sub_steps, self.season_steps * self.sub_steps
        w = np.expm1(origin_window(log_filled, gap, o, self.min_history_steps))
        n = len(w)

        def level(a: int, b: int) -> float:  # log1p of the input steps o-a .. o-b-1
            return math.log1p(float(w[n - a : n - b].sum()))

        lv = [level(k * j, k * (j - 1)) for j in range(1, self.lags + 2)]
        x = [lv[j] - lv[j + 1] for j in range(self.lags)]
        base = lv[0] - math.log(k)
        x += [math.log1p(float(w[-j])) - base for j in range(1, self.shape_steps + 1)]
        if self.use_tod:
            phase = 2.0 * math.pi * (tod_s % 86400.0) / 86400.0
            x += [math.sin(phase), math.cos(phase)]
        y0, y1, yp = level(S, S - k), level(S - k, S - 2 * k), level(S + k, S)
        x += [y0 - lv[0], y1 - lv[0], y0 - yp]
        return np.array(x), lv[0]

    def _design(
        self, total: np.ndarray, gap: np.ndarray, t_start_s: np.ndarray, step_s: float, origins
    ) -> tuple[np.ndarray, np.ndarray]:
        lf = interpolate_gaps(np.log1p(np.asarray(total, dtype=float)), gap)
        half = self.sub_steps * step_s / 2.0  # time of day at the middle of the target
        rows, last = [], []
        for o in origins:
            x, lv = self._features(lf, gap, int(o), float(t_start_s[int(o)]) + half)
            rows.append(x)
            last.append(lv)
        return np.array(rows).reshape(len(rows), self.n_features), np.array(last)

    def fit(
        self,
        total: np.ndarray,
        gap: np.ndarray,
        t_start_s: np.ndarray,
        step_s: float,
        origins: Sequence[int],
    ) -> FineRidgeAR:
        """Fit on the origins whose whole target window lies in the series and has no gap.

        ``total``/``gap``/``t_start_s`` are the input-step series, ``step_s`` its step."""
        k = self.sub_steps
        n = len(total)
        ok = [int(o) for o in origins if o >= 1 and o + k <= n and not gap[o : o + k].any()]
        if len(ok) < 2:
            raise ValueError(f"fine ridge needs at least 2 valid targets, got {len(ok)}")
        X, last = self._design(total, gap, t_start_s, step_s, ok)
        y = np.array([math.log1p(float(np.sum(total[o : o + k]))) for o in ok]) - last
        self.coef, self.intercept, self.mu, self.sd = standardized_ridge(X, y, self.alpha)
        return self

    def predict(
        self,
        total: np.ndarray,
        gap: np.ndarray,
        t_start_s: np.ndarray,
        step_s: float,
        origins: Sequence[int],
    ) -> np.ndarray:
        """Forecast totals of the ``sub_steps`` input steps from each origin.

        ``t_start_s`` must cover every origin (one entry past the history is fine)."""
        X, last = self._design(total, gap, t_start_s, step_s, origins)
        return np.expm1(last + ((X - self.mu) / self.sd) @ self.coef + self.intercept)
