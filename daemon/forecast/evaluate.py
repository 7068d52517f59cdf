"""Chronological evaluation of the LSTM against the baselines on one held-out tail.

Split: the last ``test_frac`` (20 %) of the steps are test targets; everything before is the
training range (its own last 15 % is the validation tail for early stopping and for choosing
the ridge lags). Each forecaster predicts test step ``t`` from steps ``< t`` only; gap targets
are excluded from the metrics and gap inputs are filled causally, never read as zeros.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from daemon.forecast.baselines import fit_ridge_select, persistence_predict, seasonal_naive_predict
from daemon.forecast.plausibility import guard_predictions, read_steps, unusual_window
from daemon.forecast.windows import level_logs

if TYPE_CHECKING:
    from daemon.forecast.lstm import TrainedLstm
    from daemon.forecast.lstm_numpy import NumpyLstm
from daemon.forecast.metrics import score
from daemon.forecast.series import DAY_S, TokenSeries, step_origins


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


MIN_TRAIN_STEPS = 8  # steps before the test tail


def min_split_steps(test_frac: float = 0.2) -> int:
    """The fewest steps :func:`chronological_split` accepts."""
    if not 0.0 < test_frac < 1.0:
        raise ValueError(f"test_frac must be in (0, 1), got {test_frac}")
    n = MIN_TRAIN_STEPS + 1
    while round(n * test_frac) < 1 or n - round(n * test_frac) < MIN_TRAIN_STEPS:
        n += 1
    return n


def chronological_split(n: int, test_frac: float = 0.2, val_frac: float = 0.15) -> Split:
    n_test = round(n * test_frac)
    if n_test < 1 or n - n_test < MIN_TRAIN_STEPS:
        raise ValueError(
            f"series of {n} steps is too short for a {test_frac:.0%} test tail "
            f"(at least {min_split_steps(test_frac)} steps)"
        )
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


def lstm_predictions(
    model: TrainedLstm | NumpyLstm,
    series: TokenSeries,
    targets: np.ndarray,
    input_series: TokenSeries | None,
    blend: bool = True,
) -> np.ndarray:
    """The LSTM's forecast of each target step of ``series``; with ``blend`` (and a model that
    carries a ridge blend) the blended forecast the daemon makes.

    A model with a finer input step reads ``input_series`` (the same data at its input step)
    and forecasts each target step from the input steps before the target's start.
    """
    h = model.hyper
    if h.sub_steps == 1:
        p = model.predict_totals(level_logs(series), series.gap, series.t0_s, targets)
    else:
        if input_series is None or input_series.step_s != h.in_step_s:
            raise ValueError(f"this model reads a {h.in_step_s:g} s input series")
        origins = step_origins(series.t0_s + np.asarray(targets) * series.step_s, input_series)
        if origins.min() < 1 or origins.max() + h.sub_steps > len(input_series):
            raise ValueError("input series does not cover the target steps")
        inp = input_series
        p = model.predict_totals(level_logs(inp), inp.gap, inp.t0_s, origins)
    return apply_blend(model, series, targets, p, input_series) if blend else p


def apply_blend(
    model: TrainedLstm | NumpyLstm,
    series: TokenSeries,
    targets: np.ndarray,
    lstm: np.ndarray,
    input_series: TokenSeries | None = None,
) -> np.ndarray:
    """The LSTM forecasts ``lstm`` of ``targets`` blended with the model's ridge (as is, when
    the model carries no blend). A fine ridge reads ``input_series``."""
    b = model.blend
    if b is None:
        return lstm
    return b.combine(lstm, b.ridge_forecast(series, targets, input_series))


def unusual_windows(
    model: TrainedLstm | NumpyLstm,
    series: TokenSeries,
    targets: np.ndarray,
    input_series: TokenSeries | None,
    max_window_dip: float | None,
) -> np.ndarray:
    """Per target: whether the history the model reads for it fails the daemon's window check
    (:func:`daemon.forecast.plausibility.unusual_window`)."""
    targets = np.asarray(targets)
    if max_window_dip is None:
        return np.zeros(len(targets), bool)
    src, origins = series, targets
    if model.hyper.sub_steps > 1 and input_series is not None:
        src = input_series
        origins = step_origins(series.t0_s + targets * series.step_s, input_series)
    n, tot = read_steps(model), src.total_tokens
    return np.array(
        [
            unusual_window(tot[max(0, o - n) : o], src.gap[max(0, o - n) : o], max_window_dip)
            is not None
            for o in origins
        ],
        bool,
    )


def input_train_end(series: TokenSeries, split: Split, input_series: TokenSeries) -> int:
    """``split.train_end`` expressed in steps of ``input_series`` (same time boundary)."""
    t_end = series.t0_s + split.train_end * series.step_s
    return int(np.floor((t_end - input_series.t0_s) / input_series.step_s + 1e-9))


def evaluate(
    series: TokenSeries,
    model: TrainedLstm | NumpyLstm | None,
    split: Split | None = None,
    input_series: TokenSeries | None = None,
    max_step_ratio: float | None = None,
    max_window_dip: float | None = None,
) -> dict[str, object]:
    """Metrics of every forecaster on the test tail, as one JSON-ready dict.

    ``input_series``: the data at the LSTM's input step when it is finer than the step.
    ``max_step_ratio``, ``max_window_dip``: the daemon's plausibility guard (the
    ``forecaster`` keys) on the scored forecast ``lstm``: a forecast further off the last valid
    step, or made from a window with a deeper dip, is scored as persistence (the daemon's chain
    answers there, its ridge skipped) and counted in ``lstm_guarded_steps``.
    """
    split = split or chronological_split(len(series))
    te = split.test
    y = series.total_tokens[te]
    mask = ~series.gap[te]
    preds, info = baseline_predictions(series, split, te)
    out: dict[str, object] = {}
    n_guarded = 0
    if model is not None:
        alone = lstm_predictions(model, series, te, input_series, blend=False)
        b = model.blend
        if b is None:
            lstm = {"lstm": alone}
        else:  # the blend, and each part alone for transparency
            r = b.ridge_forecast(series, te, input_series)
            lstm = {"lstm": b.combine(alone, r), "lstm_alone": alone, "blend_ridge": r}
        refused = unusual_windows(model, series, te, input_series, max_window_dip)
        lstm["lstm"], n_guarded = guard_predictions(
            lstm["lstm"], preds["persistence"], max_step_ratio, refused
        )
        preds = {**lstm, **preds}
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
            "lstm_guarded_steps": n_guarded,
            "max_step_ratio": max_step_ratio,
            "max_window_dip": max_window_dip,
            "lstm_ridge_blend_weight": (
                model.blend.weight if model is not None and model.blend is not None else 0.0
            ),
            "source": series.source,
        }
    )
    return out
