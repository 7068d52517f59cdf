"""The LSTM forecaster's data settings and input windows, without torch.

:class:`LstmHyper` (what must match between training and use), :class:`Scaler`, and the input
windows (:func:`raw_windows`) are shared by training (``daemon.forecast.lstm``, torch) and the
daemon's torch-free runtime (``daemon.forecast.lstm_numpy``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from daemon.forecast.series import (
    TokenSeries,
    interpolate_gaps,
    origin_window,
    time_of_day_features,
)

LEVEL_FEATURES = ("log_ctx", "log_gen")
TOD_FEATURES = ("tod_sin", "tod_cos")
KNOWN_FEATURES = LEVEL_FEATURES + TOD_FEATURES


@dataclass(frozen=True)
class LstmHyper:
    """Architecture and data settings that must match between training and use."""

    step_s: float = 1800.0
    lookback_steps: int = 48
    features: tuple[str, ...] = LEVEL_FEATURES
    # Reference each input window is taken relative to: "relative" (its last step),
    # "window_mean" (its mean), "zscore" (none: absolute log levels).
    normalization: str = "window_mean"
    hidden: int = 64
    layers: int = 1
    horizon_steps: int = 1
    # "ratio": log-ratio of the next step to the window reference; "level": absolute log1p.
    target: str = "ratio"
    # Step of the input window (s); None: ``step_s``. A finer input step (e.g. 600 s for a
    # 1800 s forecast) feeds the window at that resolution and the target is the sum of the
    # next ``step_s / input_step_s`` input steps: lookback counts input steps.
    input_step_s: float | None = None

    def __post_init__(self) -> None:
        if tuple(self.features[:2]) != LEVEL_FEATURES or any(
            f not in KNOWN_FEATURES for f in self.features
        ):
            raise ValueError(
                f"features must start with {list(LEVEL_FEATURES)} and use only "
                f"{list(KNOWN_FEATURES)}, got {list(self.features)}"
            )
        if self.normalization not in ("relative", "window_mean", "zscore"):
            raise ValueError(
                "normalization must be 'relative', 'window_mean' or 'zscore', "
                f"not {self.normalization!r}"
            )
        if (self.target == "level") != (self.normalization == "zscore"):
            raise ValueError(
                "target 'level' goes with normalization 'zscore' (absolute inputs), target "
                "'ratio' with 'relative' or 'window_mean'"
            )
        if self.lookback_steps < 2 or self.horizon_steps < 1:
            raise ValueError("lookback_steps must be >= 2 and horizon_steps >= 1")
        if self.input_step_s is not None:
            ratio = self.step_s / self.input_step_s
            if self.input_step_s <= 0 or ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
                raise ValueError(
                    f"input_step_s ({self.input_step_s:g} s) must divide step_s ({self.step_s:g} s)"
                )
            if ratio > 1 and self.use_tod:
                raise ValueError("time-of-day features need input_step_s == step_s")

    @property
    def in_step_s(self) -> float:
        """Step of the input window (s)."""
        return self.step_s if self.input_step_s is None else float(self.input_step_s)

    @property
    def sub_steps(self) -> int:
        """Input steps per forecast step (1 unless the input is finer)."""
        return round(self.step_s / self.in_step_s)

    @property
    def use_tod(self) -> bool:
        return "tod_sin" in self.features


@dataclass
class Scaler:
    """Per-feature mean/std of the inputs and per-channel mean/std of the targets."""

    x_mean: list[float]
    x_std: list[float]
    y_mean: list[float]
    y_std: list[float]

    def to_json(self) -> dict[str, list[float]]:
        return {
            "x_mean": self.x_mean,
            "x_std": self.x_std,
            "y_mean": self.y_mean,
            "y_std": self.y_std,
        }


# ------------------------------------------------------------------------------ features


def level_logs(series: TokenSeries) -> np.ndarray:
    """(n, 2) ``log1p`` of context and generated tokens, gaps linearly interpolated."""
    lc = interpolate_gaps(np.log1p(np.maximum(series.context_tokens, 0.0)), series.gap)
    lg = interpolate_gaps(np.log1p(np.maximum(series.generated_tokens, 0.0)), series.gap)
    return np.stack([lc, lg], axis=-1)


def raw_windows(
    hyper: LstmHyper, logs: np.ndarray, gap: np.ndarray, t0_s: float, origins: Sequence[int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unscaled inputs (N, H, F), decoder time of day (N, horizon, 2), last log level (N, 2).

    Step ``i`` of ``logs``/``gap`` (at the input step) starts at ``t0_s + i * in_step_s``;
    origin ``t`` forecasts the ``step_s`` from step ``t`` on from steps ``< t`` (steps before 0
    repeat step 0).
    """
    H, K = hyper.lookback_steps, hyper.horizon_steps
    xs, dts, lasts = [], [], []
    for t in origins:
        w = origin_window(logs, gap, int(t), H)  # (H, 2)
        if hyper.normalization == "relative":
            last = w[-1].copy()
        elif hyper.normalization == "window_mean":
            last = w.mean(axis=0)
        else:
            last = np.zeros(2)
        lev = w - last
        parts = [lev]
        if hyper.use_tod:
            k = np.arange(int(t) - H, int(t) + K)
            tk = time_of_day_features(t0_s + hyper.step_s * k, hyper.step_s)
            parts.append(tk[:H])
            dts.append(tk[H:])
        xs.append(np.concatenate(parts, axis=-1))
        lasts.append(last if hyper.target == "ratio" else np.zeros(2))
    x = np.array(xs).reshape(len(xs), H, len(hyper.features))
    dt = np.array(dts).reshape(len(xs), K, 2) if hyper.use_tod else np.zeros((len(xs), K, 0))
    return x, dt, np.array(lasts).reshape(len(xs), 2)


def predict_totals_with(
    model, logs: np.ndarray, gap: np.ndarray, t0_s: float, origins: Sequence[int]
) -> np.ndarray:
    """Total tokens (context + generated) of the forecast step at each origin, for any model
    with ``hyper`` and ``predict_log_ratio`` (the torch and the numpy ensemble alike)."""
    x, dt, last = raw_windows(model.hyper, logs, gap, t0_s, origins)
    r = model.predict_log_ratio(x, dt, 1)[:, 0, :]
    return np.expm1(last + r).sum(axis=-1)
