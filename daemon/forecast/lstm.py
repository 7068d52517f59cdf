"""The paper's sequence-to-sequence LSTM token-demand forecaster: features, model, training.

Input per step ``k`` of the lookback window ``[t-H, t)`` (``H`` = ``lookback_steps``):

* ``log_ctx``, ``log_gen``: ``log1p`` of the step's context and generated tokens (the paper's
  ``L_k = [n_k, g_k]``), taken relative to a per-window reference: ``"window_mean"`` (default,
  the window's mean log level), ``"relative"`` (its last step) or ``"zscore"`` (none: absolute
  levels). The first two make the model free of the series' absolute scale, so a model trained
  on ServeGen transfers to a rack of another size. Every feature is then z-scored with the
  training set's mean/std (the scaler, stored with the model).
* ``tod_sin``, ``tod_cos`` (optional): time of day of the step.

Output: the next step's log level of each channel relative to the same reference (target
``"ratio"``; with ``"zscore"`` the absolute level, target ``"level"``), z-scored. An encoder
LSTM reads the window; a decoder LSTM cell, started from the encoder state, emits one step at
a time, fed its previous output (and the time of day of the step it predicts).

Gap steps are never fed as zeros: inputs are filled causally (linear between valid steps, a
trailing gap held at the last valid value) and gap targets are left out of the loss.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from daemon.forecast.blend import RidgeBlend
from daemon.forecast.metrics import mape_pct
from daemon.forecast.series import TokenSeries
from daemon.forecast.windows import (  # noqa: F401  (re-exported: the training API)
    KNOWN_FEATURES,
    LEVEL_FEATURES,
    TOD_FEATURES,
    LstmHyper,
    Scaler,
    level_logs,
    predict_totals_with,
    raw_windows,
)


class Seq2SeqLstm(nn.Module):
    """Encoder LSTM over the lookback window, decoder LSTM cell unrolled ``horizon_steps``."""

    def __init__(self, hyper: LstmHyper) -> None:
        super().__init__()
        n_in = len(hyper.features)
        n_dec = 2 + (2 if hyper.use_tod else 0)
        self.hyper = hyper
        self.encoder = nn.LSTM(n_in, hyper.hidden, num_layers=hyper.layers, batch_first=True)
        self.decoder = nn.LSTMCell(n_dec, hyper.hidden)
        self.head = nn.Linear(hyper.hidden, 2)

    def forward(self, x: torch.Tensor, dec_tod: torch.Tensor | None, steps: int) -> torch.Tensor:
        """``x`` (batch, H, features), ``dec_tod`` (batch, steps, 2) -> (batch, steps, 2)."""
        _, (h, c) = self.encoder(x)
        h_t, c_t = h[-1], c[-1]
        prev = torch.zeros(x.shape[0], 2, dtype=x.dtype)
        outs = []
        for k in range(steps):
            inp = prev if dec_tod is None else torch.cat([prev, dec_tod[:, k]], dim=-1)
            h_t, c_t = self.decoder(inp, (h_t, c_t))
            prev = self.head(h_t)
            outs.append(prev)
        return torch.stack(outs, dim=1)


def fit_scaler(hyper: LstmHyper, x: np.ndarray, y: np.ndarray, ymask: np.ndarray) -> Scaler:
    flat = x.reshape(-1, x.shape[-1])
    xm, xs = flat.mean(axis=0), flat.std(axis=0)
    if hyper.use_tod:  # sin/cos are already bounded; keep them as they are
        xm[2:], xs[2:] = 0.0, 1.0
    yv = y[ymask]
    return Scaler(
        xm.tolist(),
        np.maximum(xs, 1e-6).tolist(),
        yv.mean(axis=0).tolist(),
        np.maximum(yv.std(axis=0), 1e-6).tolist(),
    )


# ------------------------------------------------------------------------------ training


@dataclass
class TrainConfig:
    epochs: int = 150
    patience: int = 25
    lr: float = 3e-3
    batch: int = 32
    weight_decay: float = 1e-5
    seeds: tuple[int, ...] = (0, 1, 2)
    val_frac: float = 0.15
    threads: int = 1
    loss: str = "l1"  # "mse" | "l1" | "huber" on the z-scored log-ratios
    channel_weights: tuple[float, float] = (1.0, 1.0)
    # After early stopping, retrain each seed on train + validation for its best epoch count.
    refit_full: bool = False


@dataclass
class TrainedLstm:
    """An ensemble of LSTMs sharing one scaler; the forecast averages their log-ratios."""

    hyper: LstmHyper
    scaler: Scaler
    models: list[Seq2SeqLstm]
    info: dict[str, object] = field(default_factory=dict)
    # The ridge forecast blended into this model's step forecasts (None: the LSTM alone).
    blend: RidgeBlend | None = None

    def predict_log_ratio(self, x: np.ndarray, dec_tod: np.ndarray, steps: int) -> np.ndarray:
        """Unscaled inputs -> (N, steps, 2) predicted log-ratio to the last step."""
        sc = self.scaler
        xt = torch.tensor((x - np.array(sc.x_mean)) / np.array(sc.x_std), dtype=torch.float32)
        dt = torch.tensor(dec_tod, dtype=torch.float32) if self.hyper.use_tod else None
        if dt is not None and dt.shape[1] < steps:
            raise ValueError("decoder time-of-day input shorter than the requested steps")
        with torch.no_grad():
            out = torch.stack([m(xt, dt, steps) for m in self.models]).mean(dim=0).numpy()
        return out * np.array(sc.y_std) + np.array(sc.y_mean)

    def predict_totals(
        self, logs: np.ndarray, gap: np.ndarray, t0_s: float, origins: Sequence[int]
    ) -> np.ndarray:
        """Next-step total tokens (context + generated) at each origin."""
        return predict_totals_with(self, logs, gap, t0_s, origins)


def _targets(
    hyper: LstmHyper, logs: np.ndarray, gap: np.ndarray, origins: np.ndarray, last: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Target log levels (relative to ``last``) of each forecast step, and their validity.

    Forecast step ``k`` of origin ``t`` sums input steps ``t + k*s .. t + (k+1)*s - 1``
    (``s = sub_steps``); it is valid only if all of them are inside ``gap`` and not gaps.
    """
    K, s = hyper.horizon_steps, hyper.sub_steps
    n = len(gap)
    y = np.zeros((len(origins), K, 2))
    m = np.zeros((len(origins), K), dtype=bool)
    for i, t in enumerate(origins):
        for k in range(K):
            a, b = t + k * s, t + (k + 1) * s
            if b <= n and not gap[a:b].any():
                lv = logs[a] if s == 1 else np.log1p(np.expm1(logs[a:b]).sum(axis=0))
                y[i, k] = lv - last[i]
                m[i, k] = True
    return y, m


def step_totals(series: TokenSeries, sub_steps: int, origins: np.ndarray) -> np.ndarray:
    """Total tokens of the forecast step starting at each input-step origin (NaN past the end)."""
    tot = series.total_tokens
    out = np.full(len(origins), np.nan)
    for i, t in enumerate(origins):
        if t + sub_steps <= len(tot):
            out[i] = tot[t : t + sub_steps].sum()
    return out


# environment variables that pick the CPU kernels' instruction set (docs/predictors.md)
_KERNEL_ENV = ("ATEN_CPU_CAPABILITY", "DNNL_MAX_CPU_ISA", "MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def training_numerics(threads: int) -> dict[str, object]:
    """Where the weights were computed: the same command, seeds and torch give other weights on
    a CPU with another instruction set (oneDNN / MKL pick their kernels by it), so a model file
    records the CPU, torch's kernel capability, the thread count and any kernel override."""
    return {
        "cpu": _cpu_model(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "threads": threads,
        "kernel_env": {k: os.environ[k] for k in _KERNEL_ENV if k in os.environ},
    }


def train_lstm(
    series: TokenSeries,
    hyper: LstmHyper,
    cfg: TrainConfig,
    train_end: int | None = None,
    log: bool = False,
    extra_series: Sequence[TokenSeries] = (),
) -> TrainedLstm:
    """Train on origins ``[1, train_end)`` (default all); early stopping on the last ``val_frac``.

    ``series`` is at the model's input step (``hyper.in_step_s``) and ``train_end`` counts
    its steps; a training target must end inside the range. With a finer input step every
    input step is a training origin (``sub_steps`` × more windows than aligned steps) and
    the validation origins are the ones aligned to ``step_s`` (as the forecast is used).
    The validation tail is the chronologically last part of the training range; the model of
    the epoch with the lowest validation MAPE on total tokens is kept, per seed.
    ``extra_series`` (same step, same time axis, e.g. other models' traces) add training
    windows from the same time range before the validation tail only; they need a
    scale-free normalization (not ``zscore``).
    """
    if series.step_s != hyper.in_step_s:
        raise ValueError(
            f"series step {series.step_s:g} s != model input step {hyper.in_step_s:g} s"
        )
    torch.set_num_threads(cfg.threads)
    t_start = time.monotonic()
    n = len(series) if train_end is None else train_end
    s = hyper.sub_steps
    logs = level_logs(series)
    n_val = max(1, round((n - 1) * cfg.val_frac))

    def valid_origins(gap: np.ndarray, end: int) -> np.ndarray:
        # a target with any gap sub-step teaches nothing; it must end before ``end``
        return np.array([o for o in range(1, end - s + 1) if not gap[o : o + s].any()], dtype=int)

    all_o = valid_origins(series.gap, n)
    if len(all_o) < 8:
        raise ValueError(f"too little training data: {len(all_o)} valid targets (need >= 8)")
    tr_o = all_o[all_o + s <= n - n_val]
    va_o = all_o[all_o >= n - n_val]
    if s > 1:  # validate where the forecast is used: origins on step_s boundaries
        q = (series.t0_s + va_o * hyper.in_step_s) / hyper.step_s
        aligned = np.abs(q - np.round(q)) < 1e-6
        va_o = va_o[aligned] if aligned.any() else va_o
    x_tr, dt_tr, last_tr = raw_windows(hyper, logs, series.gap, series.t0_s, tr_o)
    y_tr, m_tr = _targets(hyper, logs, series.gap[:n], tr_o, last_tr)
    n_extra = 0
    for es in extra_series:
        if es.step_s != hyper.in_step_s or hyper.normalization == "zscore":
            raise ValueError("extra_series need the model step and a scale-free normalization")
        el = level_logs(es)
        eo = valid_origins(es.gap, min(len(es), n - n_val))
        xe, de, le = raw_windows(hyper, el, es.gap, es.t0_s, eo)
        ye, me = _targets(hyper, el, es.gap[: n - n_val], eo, le)
        x_tr, dt_tr = np.concatenate([x_tr, xe]), np.concatenate([dt_tr, de])
        y_tr, m_tr = np.concatenate([y_tr, ye]), np.concatenate([m_tr, me])
        n_extra += len(eo)
    x_va, dt_va, last_va = raw_windows(hyper, logs, series.gap, series.t0_s, va_o)
    scaler = fit_scaler(hyper, x_tr, y_tr, m_tr)
    y_va, m_va = _targets(hyper, logs, series.gap[:n], va_o, last_va)

    def tensors(x, dt, y, m):
        return (
            torch.tensor(
                (x - np.array(scaler.x_mean)) / np.array(scaler.x_std), dtype=torch.float32
            ),
            torch.tensor(dt, dtype=torch.float32) if hyper.use_tod else None,
            torch.tensor(
                (y - np.array(scaler.y_mean)) / np.array(scaler.y_std), dtype=torch.float32
            ),
            torch.tensor(m, dtype=torch.float32),
        )

    data_tr = tensors(x_tr, dt_tr, y_tr, m_tr)
    y_va_tot = step_totals(series, s, va_o)

    def val_mape(model: Seq2SeqLstm) -> float:
        r = TrainedLstm(hyper, scaler, [model]).predict_log_ratio(x_va, dt_va, 1)[:, 0, :]
        pred = np.expm1(last_va + r).sum(axis=-1)
        return mape_pct(y_va_tot, pred)

    models, per_seed = [], []
    for seed in cfg.seeds:
        model, best_epoch, best_v = _fit_one(hyper, cfg, data_tr, seed, cfg.epochs, val_mape)
        rec = {"seed": seed, "best_epoch": best_epoch, "val_mape_pct": best_v}
        if cfg.refit_full:
            full = tensors(
                np.concatenate([x_tr, x_va]),
                np.concatenate([dt_tr, dt_va]),
                np.concatenate([y_tr, y_va]),
                np.concatenate([m_tr, m_va]),
            )
            model, _, _ = _fit_one(hyper, cfg, full, seed, best_epoch + 1, None)
            rec["refit_epochs"] = best_epoch + 1
        models.append(model)
        per_seed.append(rec)
        if log:
            print(f"seed {seed}: best epoch {best_epoch} val MAPE {best_v:.2f} %")
    out = TrainedLstm(hyper, scaler, models)
    r = out.predict_log_ratio(x_va, dt_va, 1)[:, 0, :]
    ens_val = float(mape_pct(y_va_tot, np.expm1(last_va + r).sum(axis=-1)))
    out.info = {
        "train_origins": len(tr_o),
        "extra_train_origins": n_extra,
        "extra_sources": [es.source for es in extra_series],
        "val_origins": len(va_o),
        "seeds": per_seed,
        "ensemble_val_mape_pct": ens_val,
        "train_wall_s": time.monotonic() - t_start,
        "numerics": training_numerics(cfg.threads),
        "config": {
            "epochs": cfg.epochs,
            "patience": cfg.patience,
            "lr": cfg.lr,
            "batch": cfg.batch,
            "weight_decay": cfg.weight_decay,
            "seeds": list(cfg.seeds),
            "val_frac": cfg.val_frac,
            "loss": cfg.loss,
            "refit_full": cfg.refit_full,
        },
    }
    return out


def _fit_one(
    hyper: LstmHyper,
    cfg: TrainConfig,
    data: tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, torch.Tensor],
    seed: int,
    epochs: int,
    val_mape: Callable[[Seq2SeqLstm], float] | None,
) -> tuple[Seq2SeqLstm, int, float]:
    """Train one seed; with ``val_mape``, keep the best epoch and stop after ``patience``."""
    X, DT, Y, M = data
    CW = torch.tensor(cfg.channel_weights, dtype=torch.float32)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Seq2SeqLstm(hyper)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    best: tuple[float, int, dict[str, torch.Tensor] | None] = (float("inf"), epochs - 1, None)
    for epoch in range(epochs):
        model.train()
        perm = rng.permutation(len(X))
        for b in range(0, len(perm), cfg.batch):
            idx = torch.as_tensor(perm[b : b + cfg.batch])
            out = model(X[idx], None if DT is None else DT[idx], hyper.horizon_steps)
            if cfg.loss == "l1":
                e = (out - Y[idx]).abs()
            elif cfg.loss == "huber":
                e = nn.functional.huber_loss(out, Y[idx], reduction="none", delta=1.0)
            else:
                e = (out - Y[idx]) ** 2
            err = (e * CW).sum(dim=-1) * M[idx]
            loss = err.sum() / M[idx].sum().clamp(min=1.0)
            opt.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        if val_mape is None:
            continue
        model.eval()
        v = val_mape(model)
        if v < best[0]:
            best = (v, epoch, {k: t.clone() for k, t in model.state_dict().items()})
        elif epoch - best[1] >= cfg.patience:
            break
    if best[2] is not None:
        model.load_state_dict(best[2])
    model.eval()
    return model, best[1], best[0]
