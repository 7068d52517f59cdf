"""The forecaster's LSTM at run time, in numpy: the daemon needs no torch to forecast.

Same equations as ``torch.nn.LSTM`` / ``torch.nn.LSTMCell`` (``c' = f*c + i*g``,
``h' = o*tanh(c')``) and the same encoder-decoder wiring as
:class:`daemon.forecast.lstm.Seq2SeqLstm`, with the weights of the model file's state dict
(``m<i>.encoder.weight_ih_l<k>`` ...). A test checks it against the torch model to 1e-5.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from daemon.forecast.blend import RidgeBlend
from daemon.forecast.windows import LstmHyper, Scaler, predict_totals_with


@dataclass(frozen=True)
class _Cell:
    """One LSTM layer (or cell) of every ensemble member, weights stacked on axis 0.

    Gate columns are reordered to (i, f, o, g) and the sigmoid gates pre-scaled by 1/2, so one
    ``tanh`` over all gates gives ``sigmoid(x) = (1 + tanh(x / 2)) / 2`` and ``tanh(g)``.
    """

    w_ih_t: np.ndarray  # (M, in, 4H)
    w_hh_t: np.ndarray  # (M, H, 4H)
    b: np.ndarray  # (M, 1, 4H) = b_ih + b_hh

    @property
    def hidden(self) -> int:
        return self.w_hh_t.shape[1]

    def gates(self, zx: np.ndarray, h: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step from the input projection ``zx`` (M, B, 4H) and state (M, B, H)."""
        t = np.tanh(zx + h @ self.w_hh_t)
        n = self.hidden
        s = 0.5 + 0.5 * t[..., : 3 * n]  # sigmoid of i, f, o
        c = s[..., n : 2 * n] * c + s[..., :n] * t[..., 3 * n :]
        return s[..., 2 * n :] * np.tanh(c), c


def _reorder(w: np.ndarray, hidden: int) -> np.ndarray:
    """Torch gate order (i, f, g, o) on axis -2 of (M, 4H, ·) -> (i, f, o, g), sigmoid rows / 2."""
    n = hidden
    i, f, g, o = (w[..., k * n : (k + 1) * n, :] for k in range(4))
    return np.concatenate([0.5 * i, 0.5 * f, 0.5 * o, g], axis=-2)


@dataclass(frozen=True)
class _Ensemble:
    encoder: tuple[_Cell, ...]  # one per layer
    decoder: _Cell
    head_w_t: np.ndarray  # (M, H, 2)
    head_b: np.ndarray  # (M, 1, 2)

    def forward(self, x: np.ndarray, dec_tod: np.ndarray | None, steps: int) -> np.ndarray:
        """``x`` (B, T, F) scaled inputs -> (M, B, steps, 2) scaled outputs of every member."""
        m_n, b_n = self.head_b.shape[0], x.shape[0]
        seq = np.swapaxes(x, 0, 1)[:, None]  # (T, 1, B, F): the same input for every member
        h = c = np.zeros((m_n, b_n, 1))
        for cell in self.encoder:
            zx = seq @ cell.w_ih_t + cell.b  # (T, M, B, 4H): input projections at once
            h = np.zeros((m_n, b_n, cell.hidden))
            c = np.zeros_like(h)
            outs = []
            for t in range(zx.shape[0]):
                h, c = cell.gates(zx[t], h, c)
                outs.append(h)
            seq = np.stack(outs)  # (T, M, B, H), the next layer's input
        prev = np.zeros((m_n, b_n, 2))
        dec = self.decoder
        out = []
        for k in range(steps):
            inp = prev
            if dec_tod is not None:
                tod = np.broadcast_to(dec_tod[None, :, k], (m_n, b_n, dec_tod.shape[-1]))
                inp = np.concatenate([prev, tod], axis=-1)
            h, c = dec.gates(inp @ dec.w_ih_t + dec.b, h, c)
            prev = h @ self.head_w_t + self.head_b
            out.append(prev)
        return np.stack(out, axis=2)


def _cell(tensors: Sequence[Mapping[str, np.ndarray]], name: str, suffix: str = "") -> _Cell:
    """Stack one layer's weights of every member (torch layout: (4H, in), gates i, f, g, o)."""

    def g(param: str) -> np.ndarray:
        return np.stack([np.asarray(t[f"{name}{param}{suffix}"], np.float64) for t in tensors])

    w_hh = g("weight_hh")
    n = w_hh.shape[-1]
    bias = (g("bias_ih") + g("bias_hh"))[..., None]  # (M, 4H, 1)
    return _Cell(
        np.swapaxes(_reorder(g("weight_ih"), n), 1, 2),
        np.swapaxes(_reorder(w_hh, n), 1, 2),
        np.swapaxes(_reorder(bias, n), 1, 2),
    )


@dataclass
class NumpyLstm:
    """The ensemble of a model file, with :class:`~daemon.forecast.lstm.TrainedLstm`'s API."""

    hyper: LstmHyper
    scaler: Scaler
    ensemble: _Ensemble
    info: dict[str, object] = field(default_factory=dict)
    blend: RidgeBlend | None = None  # the model file's ridge blend, if any

    @property
    def n_models(self) -> int:
        return self.ensemble.head_b.shape[0]

    @classmethod
    def from_tensors(
        cls, hyper: LstmHyper, scaler: Scaler, tensors: Mapping[str, np.ndarray], n_models: int
    ) -> NumpyLstm:
        """Build from a flat state dict (``m<i>.<param>``); raises KeyError/ValueError if the
        tensors do not fit ``hyper``."""
        if n_models < 1:
            raise ValueError("a model file needs at least one ensemble member")
        per = []
        for i in range(n_models):
            p = f"m{i}."
            per.append({k[len(p) :]: v for k, v in tensors.items() if k.startswith(p)})
        hid, n_in = hyper.hidden, len(hyper.features)
        n_dec = 2 + (2 if hyper.use_tod else 0)
        want = {
            "encoder.weight_ih_l0": (4 * hid, n_in),
            "decoder.weight_ih": (4 * hid, n_dec),
            "decoder.weight_hh": (4 * hid, hid),
            "head.weight": (2, hid),
        }
        for i, t in enumerate(per):
            for k, shape in want.items():
                got = tuple(np.shape(t[k]))
                if got != shape:
                    raise ValueError(f"member {i}: {k} has shape {got}, expected {shape}")
        enc = tuple(_cell(per, "encoder.", f"_l{k}") for k in range(hyper.layers))
        head_w = np.stack([np.asarray(t["head.weight"], np.float64) for t in per])
        head_b = np.stack([np.asarray(t["head.bias"], np.float64) for t in per])
        ens = _Ensemble(enc, _cell(per, "decoder."), np.swapaxes(head_w, 1, 2), head_b[:, None])
        return cls(hyper, scaler, ens)

    def predict_log_ratio(self, x: np.ndarray, dec_tod: np.ndarray, steps: int) -> np.ndarray:
        """Unscaled inputs -> (N, steps, 2) predicted log-ratio to the window reference."""
        sc = self.scaler
        xs = (np.asarray(x, dtype=np.float64) - np.array(sc.x_mean)) / np.array(sc.x_std)
        dt = np.asarray(dec_tod, dtype=np.float64) if self.hyper.use_tod else None
        if dt is not None and dt.shape[1] < steps:
            raise ValueError("decoder time-of-day input shorter than the requested steps")
        out = self.ensemble.forward(xs, dt, steps).mean(axis=0)
        return out * np.array(sc.y_std) + np.array(sc.y_mean)

    def predict_totals(
        self, logs: np.ndarray, gap: np.ndarray, t0_s: float, origins: Sequence[int]
    ) -> np.ndarray:
        """Total tokens (context + generated) of the forecast step at each origin."""
        return predict_totals_with(self, logs, gap, t0_s, origins)
