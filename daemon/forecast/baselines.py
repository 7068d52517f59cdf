"""Baseline forecasters of next-step total tokens: persistence, seasonal naive, ridge AR.

Every predictor forecasts target step ``t`` from steps ``< t`` only (gap steps filled causally,
see :func:`daemon.forecast.series.origin_window`), so they can be scored against the LSTM on
the same targets and reused at run time.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from daemon.forecast.metrics import mape_pct
from daemon.forecast.series import interpolate_gaps, origin_window, time_of_day_features


def persistence_predict(total: np.ndarray, gap: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Forecast for ``t``: the last valid value before ``t``."""
    filled = interpolate_gaps(total, gap)
    return np.array([origin_window(filled, gap, int(t), 1)[0] for t in targets])


def seasonal_naive_predict(
    total: np.ndarray, gap: np.ndarray, targets: np.ndarray, season_steps: int
) -> np.ndarray:
    """Forecast for ``t``: the value at ``t - season_steps`` (same time yesterday), filled."""
    filled = interpolate_gaps(total, gap)
    return np.array([origin_window(filled, gap, int(t), season_steps)[0] for t in targets])


SEASONAL_FEATURES = 3  # features a seasonal ridge adds (see RidgeAR)


def standardized_ridge(
    X: np.ndarray, y: np.ndarray, alpha: float
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """Ridge of ``y`` on the z-scored columns of ``X``: (coef, intercept, mu, sd); the
    prediction is ``((X - mu) / sd) @ coef + intercept``."""
    mu = X.mean(axis=0)
    sd = X.std(axis=0) + 1e-9
    Z = (X - mu) / sd
    ym = y.mean()
    coef = np.linalg.solve(Z.T @ Z + alpha * np.eye(Z.shape[1]), Z.T @ (y - ym))
    return coef, float(ym), mu, sd


@dataclass
class RidgeAR:
    """Ridge regression of the next log-difference on the last ``lags`` log-differences.

    Works on ``log1p(total tokens)``; optional time-of-day sin/cos of the target step. With
    ``season_steps`` S > 0 (one day of steps) three seasonal terms are added: the log levels a
    day before the target (``t-S``) and of the step after it (``t-S+1``), each relative to the
    last step ``t-1``, and yesterday's own step change (``t-S`` minus ``t-S-1``). All are
    steps before ``t``; a forecast needs :attr:`min_history_steps` of history (S + 1 steps:
    one day). The forecast is ``expm1(log_last + predicted_diff)``.
    """

    lags: int = 8
    alpha: float = 10.0
    use_tod: bool = True
    coef: np.ndarray = field(default_factory=lambda: np.zeros(0))
    intercept: float = 0.0
    mu: np.ndarray = field(default_factory=lambda: np.zeros(0))
    sd: np.ndarray = field(default_factory=lambda: np.ones(0))
    season_steps: int = 0

    def __post_init__(self) -> None:
        if self.lags < 1 or self.season_steps < 0 or self.season_steps == 1:
            raise ValueError(
                f"ridge AR needs lags >= 1 and season_steps 0 or >= 2, got {self.lags}, "
                f"{self.season_steps}"
            )

    @property
    def min_history_steps(self) -> int:
        """Steps before the target the features read (earlier ones repeat the first step)."""
        return max(self.lags + 1, self.season_steps + 1) if self.season_steps else self.lags + 1

    @property
    def n_features(self) -> int:
        """Length of the feature vector (lags, time of day, seasonal terms)."""
        return (
            self.lags + (2 if self.use_tod else 0) + (SEASONAL_FEATURES if self.season_steps else 0)
        )

    def _features(
        self, log_filled: np.ndarray, gap: np.ndarray, tod: np.ndarray, t: int
    ) -> tuple[np.ndarray, float]:
        S = self.season_steps
        w = origin_window(log_filled, gap, t, self.min_history_steps)  # w[-k] is step t-k
        x = np.diff(w[-(self.lags + 1) :])
        if self.use_tod:
            x = np.concatenate([x, tod])
        if S:
            cur = w[-1]
            seas = (w[-S] - cur, w[-(S - 1)] - cur, w[-S] - w[-(S + 1)])
            x = np.concatenate([x, seas])
        return x, float(w[-1])

    def _design(
        self,
        total: np.ndarray,
        gap: np.ndarray,
        t_start_s: np.ndarray,
        step_s: float,
        targets: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        lf = interpolate_gaps(np.log1p(total), gap)
        tod = time_of_day_features(t_start_s, step_s)
        rows, last = [], []
        for t in targets:
            x, lv = self._features(lf, gap, tod[int(t)], int(t))
            rows.append(x)
            last.append(lv)
        return np.array(rows).reshape(len(targets), -1), np.array(last)

    def fit(
        self,
        total: np.ndarray,
        gap: np.ndarray,
        t_start_s: np.ndarray,
        step_s: float,
        targets: np.ndarray,
    ) -> RidgeAR:
        """Fit on the non-gap ``targets`` (indices >= 1 into ``total``)."""
        targets = np.asarray([t for t in targets if t >= 1 and not gap[t]], dtype=int)
        if len(targets) < 2:
            raise ValueError(f"ridge AR needs at least 2 valid targets, got {len(targets)}")
        X, last = self._design(total, gap, t_start_s, step_s, targets)
        self.coef, self.intercept, self.mu, self.sd = standardized_ridge(
            X, np.log1p(total[targets]) - last, self.alpha
        )
        return self

    def predict(
        self,
        total: np.ndarray,
        gap: np.ndarray,
        t_start_s: np.ndarray,
        step_s: float,
        targets: np.ndarray,
    ) -> np.ndarray:
        """Forecast total tokens at each target index from the steps before it.

        ``t_start_s`` must cover every target (one entry past the history is fine).
        """
        X, last = self._design(total, gap, t_start_s, step_s, np.asarray(targets, dtype=int))
        d = ((X - self.mu) / self.sd) @ self.coef + self.intercept
        return np.expm1(last + d)


def fit_ridge_select(
    total: np.ndarray,
    gap: np.ndarray,
    t_start_s: np.ndarray,
    step_s: float,
    train_targets: np.ndarray,
    val_targets: np.ndarray,
    lags_grid: Sequence[int] = (1, 2, 4, 8, 16, 24, 48),
    alpha_grid: Sequence[float] = (0.1, 1.0, 10.0, 100.0, 1000.0),
    season_steps: int = 0,
) -> tuple[RidgeAR, dict[str, float]]:
    """Pick lags/alpha/time-of-day by validation MAPE, then refit on train + validation.

    ``season_steps`` > 0: a seasonal ridge (:class:`RidgeAR`) with that season."""
    best: tuple[float, int, float, bool] | None = None
    vmask = ~gap[val_targets]
    for lags in lags_grid:
        if lags + 1 > int(np.min(train_targets)) + len(train_targets):
            continue
        for alpha in alpha_grid:
            for use_tod in (False, True):
                m = RidgeAR(lags, alpha, use_tod, season_steps=season_steps).fit(
                    total, gap, t_start_s, step_s, train_targets
                )
                pred = m.predict(total, gap, t_start_s, step_s, val_targets)
                e = mape_pct(total[val_targets], pred, vmask)
                if best is None or e < best[0]:
                    best = (e, lags, alpha, use_tod)
    assert best is not None
    e, lags, alpha, use_tod = best
    allt = np.concatenate([train_targets, val_targets])
    m = RidgeAR(lags, alpha, use_tod, season_steps=season_steps).fit(
        total, gap, t_start_s, step_s, allt
    )
    info = {"val_mape_pct": e, "lags": lags, "alpha": alpha, "use_tod": use_tod}
    if season_steps:
        info["season_steps"] = season_steps
    return m, info
