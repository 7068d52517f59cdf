"""Chronological evaluation of the LSTM against the baselines on one held-out tail.

Split: the last ``test_frac`` (20 %) of the steps are test targets; everything before is the
training range (its own last 15 % is the validation tail for early stopping and for choosing
the ridge lags). Each forecaster predicts test step ``t`` from steps ``< t`` only; gap targets
are excluded from the metrics and gap inputs are filled causally, never read as zeros.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.forecast.baselines import fit_ridge_select, persistence_predict, seasonal_naive_predict
from daemon.forecast.lstm import TrainedLstm, level_logs
from daemon.forecast.metrics import score
from daemon.forecast.series import DAY_S, TokenSeries


@dataclass(frozen=True)
class Split:
    train_end: int  # targets [1, train_end) are training (incl. the validation tail)
    val_start: int
    test: np.ndarray  # test target indices

    @property
    def val(self) -> np.ndarray:
        return np.arange(self.val_start, self.train_end)

    @property
    def train(self) -> np.ndarray:
        return np.arange(1, self.val_start)


def chronological_split(n: int, test_frac: float = 0.2, val_frac: float = 0.15) -> Split:
    n_test = round(n * test_frac)
    if n_test < 1 or n - n_test < 8:
        raise ValueError(f"series of {n} steps is too short for a {test_frac:.0%} test tail")
    train_end = n - n_test
    n_val = max(1, round((train_end - 1) * val_frac))
    return Split(train_end, train_end - n_val, np.arange(train_end, n))


def baseline_predictions(
    series: TokenSeries, split: Split, targets: np.ndarray
) -> tuple[dict[str, np.ndarray], dict[str, object]]:
    """Persistence, seasonal naive (one day back) and ridge AR predictions at ``targets``."""
    y = series.total_tokens
    season = round(DAY_S / series.step_s)
    ridge, info = fit_ridge_select(
        y, series.gap, series.t_start_s, series.step_s, split.train, split.val
    )
    preds = {
        "persistence": persistence_predict(y, series.gap, targets),
        "seasonal_naive": seasonal_naive_predict(y, series.gap, targets, season),
        "ridge": ridge.predict(y, series.gap, series.t_start_s, series.step_s, targets),
    }
    return preds, {"ridge": info, "season_steps": season}


def evaluate(
    series: TokenSeries, model: TrainedLstm | None, split: Split | None = None
) -> dict[str, object]:
    """Metrics of every forecaster on the test tail, as one JSON-ready dict."""
    split = split or chronological_split(len(series))
    te = split.test
    y = series.total_tokens[te]
    mask = ~series.gap[te]
    preds, info = baseline_predictions(series, split, te)
    out: dict[str, object] = {}
    if model is not None:
        preds = {
            "lstm": model.predict_totals(level_logs(series), series.gap, series.t0_s, te),
            **preds,
        }
    for name, p in preds.items():
        m = mask & (te >= info["season_steps"]) if name == "seasonal_naive" else mask
        if m.any():
            out[name] = score(y, p, m)
        else:  # a series shorter than a day has no "same time yesterday"
            out[name] = {"mape_pct": None, "nrmse_pct": None, "note": "history shorter than a day"}
    out.update(
        {
            "step_s": series.step_s,
            "n_steps": len(series),
            "n_test": len(te),
            "n_test_scored": int(mask.sum()),
            "n_gap_steps": int(series.gap.sum()),
            "test_start_s": float(series.t0_s + split.train_end * series.step_s),
            "ridge_selected": info["ridge"],
            "source": series.source,
        }
    )
    return out
