"""The daemon's token-demand forecaster: LSTM when it can, a documented fallback otherwise.

Observations (tokens that arrived in a window) are summed into model steps of ``step_s``
(default 30 min) aligned to multiples of ``step_s``. A step is *complete* once ``now_s`` (the
end of the latest observation, or the time passed to :meth:`Forecaster.forecast_tokens`) has
passed its end; a complete step with no observation, or with observations covering less than
99 % of it, is a gap and is filled causally, never read as a lull (the same rule the offline
aggregation uses: a step with any missing sub-window is a gap). Callers report every window,
zero-token windows included, so a real lull is an observation, not a gap.

Fallback chain, re-evaluated at every forecast (:meth:`Forecaster.status` says which is active
and why):

1. ``lstm``: a model is loaded, matches the config, at least ``lstm_min_history_steps``
   complete valid steps exist (shorter windows are padded with the first step, as in
   training), and the output is finite and non-negative; when the model file carries a ridge
   blend (and ``ridge_blend`` is on) each step forecast is its geometric blend with that
   fitted ridge AR (daemon/forecast/blend.py);
2. ``ridge`` (if ``fallback: ridge``): ridge AR on the log-differences, fitted on the observed
   history, once ``ridge_min_history_steps`` valid steps exist;
3. ``persistence``: the last complete valid step, or the rate of the current partial step when
   no step is complete yet;
4. ``prior``: ``prior_tokens_per_s`` × horizon, before anything was observed; with no prior
   configured (the default) the source is ``unknown`` and the forecast NaN: the daemon plans
   for every server and pool (docs/tp-and-sizing.md).

Sub-step horizons (the 5-minute forecast): the model forecasts whole steps; a window covering
part of a step gets that step's forecast × the covered fraction (uniform within the step — the
ServeGen data is 10-minute resolution, so no within-step profile below that is learnable).
For horizons shorter than a step, that rate is blended (geometric mean, weight
``substep_recent_weight``) with the rate observed over the last ``substep_recent_s``: at
10-minute resolution, short-horizon persistence beats the uniform split of the 30-minute
forecast (docs/predictors.md). Horizons past the next step roll the forecaster forward on its
own predictions.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from daemon.config import ForecasterConfig
from daemon.forecast.baselines import RidgeAR
from daemon.forecast.lstm_numpy import NumpyLstm
from daemon.forecast.model_file import (
    ModelFileError,
    load_runtime_model,
    model_paths,
    read_metadata,
)
from daemon.forecast.plausibility import implausible, read_steps, unusual_window
from daemon.forecast.series import DAY_S, interpolate_gaps
from daemon.forecast.windows import raw_windows

if TYPE_CHECKING:
    from daemon.forecast.blend import RidgeBlend
    from daemon.forecast.fine_ridge import FineRidgeAR
    from daemon.forecast.lstm import TrainedLstm

Source = Literal["lstm", "ridge", "persistence", "prior", "unknown"]

DEFAULT_MODEL = Path(__file__).resolve().parent / "models" / "servegen_m_small_30min.json"
DEFAULT_SUBSTEP_MODEL = Path(__file__).resolve().parent / "models" / "servegen_m_small_10min.json"
DEFAULT_SUBSTEP_STEP_S = 600.0
MIN_COVERAGE_FRAC = 0.99

log = logging.getLogger("coolserve.forecast")


@dataclass(frozen=True)
class Forecast:
    """Expected tokens (context + generated) arriving in ``[start_s, start_s + horizon_s)``."""

    total_tokens: float
    source: Source
    reason: str
    start_s: float
    horizon_s: float

    @property
    def tokens_per_s(self) -> float:
        return self.total_tokens / self.horizon_s


def resolve_model_path(cfg: ForecasterConfig) -> Path | None:
    if cfg.model_path:
        return Path(cfg.model_path)
    if cfg.use_default_model:
        return DEFAULT_MODEL
    return None


def _split_into(
    buckets: dict[int, list[float]], step: float, t_start_s: float, d: float, ctx: float, gen: float
) -> None:
    """Add a window's tokens to step buckets in proportion to its overlap with each step."""
    t, end = float(t_start_s), float(t_start_s) + d
    while t < end - 1e-9:
        k = math.floor(t / step)
        seg_end = min(end, (k + 1) * step)
        frac = (seg_end - t) / d
        b = buckets.setdefault(k, [0.0, 0.0, 0.0])
        b[0] += ctx * frac
        b[1] += gen * frac
        b[2] += seg_end - t
        t = seg_end


class Forecaster:
    """Runtime forecaster. Pure: every time is an argument; no clock, no I/O after load."""

    def __init__(
        self,
        cfg: ForecasterConfig,
        model: NumpyLstm | TrainedLstm | None = None,
        model_note: str = "",
    ) -> None:
        self.cfg = cfg
        self.model = model
        self.model_note = model_note or ("loaded" if model else "no model configured")
        self._buckets: dict[int, list[float]] = {}  # step index -> [ctx, gen, covered_s]
        self._now_s: float | None = None
        self._ridge: RidgeAR | None = None
        self._ridge_key: tuple[int, int] | None = None
        self._last: tuple[Source, str] | None = None
        self._recent: list[tuple[float, float, float]] = []  # (t_start_s, duration_s, tokens)
        # (roll-out or None, the model's error if it raised) per history and horizon
        self._lstm_memo: dict[tuple[int, int, int], tuple[list[float] | None, str | None]] = {}
        self._model_error: str | None = None
        self.substep: Forecaster | None = None  # finer-step model for horizons < step_s
        self.substep_note = "no sub-step model configured"
        # A model with a finer input step reads its window from buckets at that step.
        self._sub = model.hyper.sub_steps if model is not None else 1
        self._in_step_s = model.hyper.in_step_s if model is not None else cfg.step_s
        self._fine: dict[int, list[float]] = {}

    # ----------------------------------------------------------------------- construction

    @classmethod
    def from_config(cls, cfg: ForecasterConfig, strict: bool = False) -> Forecaster:
        """Load the configured (or shipped default) model; on any problem use the fallback.

        With ``strict`` a model problem raises :class:`ModelFileError` instead.
        """
        path = resolve_model_path(cfg)
        if path is None:
            fc = cls(cfg, None, "no model configured (forecaster.model_path is null)")
            fc._attach_substep_model(strict)
            return fc
        try:
            if not model_paths(path)[0].exists():
                raise ModelFileError(f"forecast model {model_paths(path)[0]} not found")
            try:
                model, _ = load_runtime_model(
                    path, cfg.step_s, cfg.lookback_steps, tuple(cfg.features), cfg.input_step_s
                )
            except (KeyError, TypeError, ValueError, AttributeError) as e:  # malformed metadata
                if isinstance(e, ModelFileError):
                    raise
                raise ModelFileError(
                    f"forecast model {model_paths(path)[0]}: malformed metadata "
                    f"({type(e).__name__}: {e})"
                ) from e
        except ModelFileError as e:
            if strict:
                raise
            log.warning("forecast model refused, using the fallback (%s): %s", cfg.fallback, e)
            fc = cls(cfg, None, f"model refused: {e}")
        else:
            fc = cls(cfg, model, f"loaded {model_paths(path)[0]}")
        fc._attach_substep_model(strict)
        return fc

    def _attach_substep_model(self, strict: bool) -> None:
        """Load ``substep_model_path``: a finer-step model serving horizons under one step."""
        cfg = self.cfg
        if cfg.substep_model_path:
            sub_path = str(cfg.substep_model_path)
        elif (
            cfg.use_default_model
            and cfg.use_default_substep_model
            and DEFAULT_SUBSTEP_MODEL.exists()
            and cfg.step_s > DEFAULT_SUBSTEP_STEP_S
            and cfg.step_s % DEFAULT_SUBSTEP_STEP_S == 0
        ):
            sub_path = str(DEFAULT_SUBSTEP_MODEL)
        else:
            return
        try:
            meta = read_metadata(sub_path)
            sub_step = float(meta["step_s"])
            ratio = cfg.step_s / sub_step
            if not (sub_step < cfg.step_s and abs(ratio - round(ratio)) < 1e-9):
                raise ModelFileError(
                    f"sub-step model {sub_path}: its step {sub_step:g} s must divide "
                    f"forecaster.step_s ({cfg.step_s:g} s) and be shorter"
                )
        except (ModelFileError, KeyError, TypeError, ValueError) as e:
            if strict:
                raise ModelFileError(str(e)) from None
            self.substep_note = f"sub-step model refused: {e}"
            return
        sub_cfg = cfg.model_copy(
            update={
                "step_s": sub_step,
                "lookback_steps": int(meta["lookback_steps"]),
                "features": tuple(meta["features"]),
                "model_path": sub_path,
                "substep_model_path": None,
                "use_default_substep_model": False,
                "substep_recent_weight": 0.0,
                "max_history_steps": max(cfg.max_history_steps, 2 * int(meta["lookback_steps"])),
            }
        )
        child = Forecaster.from_config(sub_cfg, strict)
        if child.model is None:
            self.substep_note = f"sub-step {child.model_note}"
            return
        self.substep = child
        self.substep_note = f"sub-step model {child.model_note} ({sub_step:g} s step)"

    # ----------------------------------------------------------------------- observing

    def observe(
        self,
        t_start_s: float,
        context_tokens: float,
        generated_tokens: float,
        duration_s: float | None = None,
    ) -> None:
        """Add the tokens that arrived in ``[t_start_s, t_start_s + duration_s)``.

        ``duration_s`` defaults to ``forecaster.observation_s``. A window spanning several
        steps is split among them in proportion to the overlap.
        """
        d = self.cfg.observation_s if duration_s is None else float(duration_s)
        if d <= 0 or not all(
            math.isfinite(v) for v in (t_start_s, context_tokens, generated_tokens)
        ):
            raise ValueError("observe: duration_s must be > 0 and all values finite")
        if context_tokens < 0 or generated_tokens < 0:
            raise ValueError("observe: token counts must be >= 0")
        _split_into(self._buckets, self.cfg.step_s, t_start_s, d, context_tokens, generated_tokens)
        if self._sub > 1:
            _split_into(self._fine, self._in_step_s, t_start_s, d, context_tokens, generated_tokens)
        end = float(t_start_s) + d
        self._now_s = end if self._now_s is None else max(self._now_s, end)
        if self.substep is not None:
            self.substep.observe(t_start_s, context_tokens, generated_tokens, d)
        self._recent.append((float(t_start_s), d, float(context_tokens + generated_tokens)))
        horizon = self._now_s - self.cfg.substep_recent_s - d
        self._recent = [r for r in self._recent if r[0] + r[1] > horizon][-10_000:]
        self._trim()

    def _trim(self) -> None:
        if len(self._buckets) > self.cfg.max_history_steps + 2:
            keep = sorted(self._buckets)[-(self.cfg.max_history_steps + 2) :]
            self._buckets = {k: self._buckets[k] for k in keep}
        n_fine = self._fine_history_steps() + 2
        if len(self._fine) > n_fine:
            keep = sorted(self._fine)[-n_fine:]
            self._fine = {k: self._fine[k] for k in keep}

    def _fine_history_steps(self) -> int:
        m = self.model
        lookback = m.hyper.lookback_steps if m is not None else 0
        return max(self.cfg.max_history_steps * self._sub, 2 * lookback)

    # ----------------------------------------------------------------------- history

    def _history(
        self, now_s: float, fine: bool = False
    ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
        """(first step index, ctx, gen, gap) over the complete steps before ``now_s``.

        ``fine``: at the model's input step (from the fine buckets) instead of ``step_s``.
        """
        step = self._in_step_s if fine else self.cfg.step_s
        buckets = self._fine if fine else self._buckets
        max_steps = self._fine_history_steps() if fine else self.cfg.max_history_steps
        n_complete_end = math.floor(now_s / step + 1e-9)  # steps < this index are complete
        ks = [k for k in buckets if k < n_complete_end]
        if not ks:
            return n_complete_end, np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
        k0 = max(min(ks), n_complete_end - max_steps)
        n = n_complete_end - k0
        ctx, gen = np.zeros(n), np.zeros(n)
        gap = np.ones(n, dtype=bool)
        for k in ks:
            if k < k0:
                continue
            c, g, cov = buckets[k]
            ctx[k - k0], gen[k - k0] = c, g
            gap[k - k0] = cov < MIN_COVERAGE_FRAC * step
        return k0, ctx, gen, gap

    def history_steps(self, now_s: float | None = None) -> int:
        """Complete, valid (non-gap) steps available at ``now_s``."""
        now = self._resolve_now(now_s)
        return 0 if now is None else int((~self._history(now)[3]).sum())

    def _resolve_now(self, now_s: float | None) -> float | None:
        return self._now_s if now_s is None else float(now_s)

    # ----------------------------------------------------------------------- forecasting

    def forecast_tokens(self, horizon_s: float, now_s: float | None = None) -> Forecast:
        """Expected tokens in ``[now_s, now_s + horizon_s)``; never raises for lack of data.

        ``now_s`` defaults to the end of the latest observation (0 before any).
        """
        if not horizon_s > 0:
            raise ValueError(f"horizon_s must be > 0, got {horizon_s}")
        now = self._resolve_now(now_s)
        now = 0.0 if now is None else now
        step = self.cfg.step_s
        if self.substep is not None and horizon_s < step:
            f = self.substep.forecast_tokens(horizon_s, now)
            if f.source == "lstm":
                self._last = (f.source, f"sub-step model: {f.reason}")
                return Forecast(f.total_tokens, "lstm", self._last[1], now, float(horizon_s))
        k0, ctx, gen, gap = self._history(now)
        first_open = k0 + len(ctx)  # first step not complete at now
        last_k = math.floor((now + horizon_s) / step - 1e-9)
        n_ahead = last_k - first_open + 1
        per_step, src, why = self._step_forecasts(k0, ctx, gen, gap, n_ahead, now)
        total = 0.0
        for j in range(n_ahead):
            k = first_open + j
            a, b = max(now, k * step), min(now + horizon_s, (k + 1) * step)
            if b > a:
                total += per_step[j] * (b - a) / step
        w = self.cfg.substep_recent_weight
        recent = self._recent_rate(now) if horizon_s < step and w > 0 else None
        if recent is not None and total > 0:
            rate = math.exp(w * math.log(max(recent, 1e-9)) + (1 - w) * math.log(total / horizon_s))
            total = rate * horizon_s
            why += f"; blended with the last {self.cfg.substep_recent_s:g} s rate (weight {w:g})"
        self._last = (src, why)
        return Forecast(float(total), src, why, now, float(horizon_s))

    def _recent_rate(self, now: float) -> float | None:
        """Tokens/s over ``[now - substep_recent_s, now)`` if observations cover >= 99 % of it."""
        a = now - self.cfg.substep_recent_s
        tok = cov = 0.0
        for t0, d, v in self._recent:
            ov = min(now, t0 + d) - max(a, t0)
            if ov > 0:
                tok += v * ov / d
                cov += ov
        if cov < MIN_COVERAGE_FRAC * self.cfg.substep_recent_s:
            return None
        return tok / cov

    def _step_forecasts(
        self, k0: int, ctx: np.ndarray, gen: np.ndarray, gap: np.ndarray, n_ahead: int, now: float
    ) -> tuple[list[float], Source, str]:
        cfg = self.cfg
        n_valid = int((~gap).sum())
        reasons = []
        if self._sub > 1:  # the model reads its window at its finer input step
            lk0, lctx, lgen, lgap = self._history(now, fine=True)
        else:
            lk0, lctx, lgen, lgap = k0, ctx, gen, gap
        l_valid = int((~lgap).sum())
        last = float((ctx + gen)[~gap][-1]) if n_valid else None  # tokens of the last valid step
        doubt: str | None = None  # why the LSTM's window or forecast was refused
        l_need = cfg.lstm_min_history_steps * self._sub
        unit = "steps" if self._sub == 1 else f"{self._in_step_s:g} s input steps"
        if self.model is None:
            reasons.append(f"lstm unavailable ({self.model_note})")
        elif l_valid < l_need:
            reasons.append(f"lstm needs {l_need} complete {unit} of history, have {l_valid}")
        elif (doubt := self._unusual_window(lctx + lgen, lgap)) is not None:
            reasons.append(doubt)
        else:
            # complete steps only change once a step: memoise the rollout (the daemon asks for
            # several horizons per step; an LSTM call costs tens of ms on a busy CPU)
            key = (lk0, n_ahead, hash((lctx.tobytes(), lgen.tobytes(), lgap.tobytes())))
            memo = self._lstm_memo
            if key not in memo:
                if len(memo) > 64:
                    memo.clear()
                self._model_error = None
                memo[key] = (self._lstm_rollout(lk0, lctx, lgen, lgap, n_ahead), self._model_error)
            out, err = memo[key]
            if out is not None:
                why = f"lstm ({self.model_note}; {l_valid} {unit} of history)"
                blend = self.model.blend if cfg.ridge_blend else None
                if blend is not None:  # a fine ridge reads the LSTM's input steps
                    hist = (lk0, lctx + lgen, lgap) if blend.fine else (k0, ctx + gen, gap)
                    out, why = self._blend(blend, out, why, *hist, n_ahead)
                doubt = self._implausible("lstm", out, last)
                if doubt is None:
                    return out, "lstm", why
                reasons.append(doubt)
            else:
                reasons.append(
                    f"lstm raised {err}" if err else "lstm output was not finite and non-negative"
                )
        if cfg.fallback == "ridge":
            if doubt is not None:  # the ridge would be fitted on the same unusual history
                reasons.append("ridge skipped (same history)")
            elif n_valid >= cfg.ridge_min_history_steps:
                out = self._ridge_rollout(k0, ctx + gen, gap, n_ahead)
                doubt = None if out is None else self._implausible("ridge", out, last)
                if out is not None and doubt is None:
                    return out, "ridge", "; ".join([*reasons, f"ridge on {n_valid} steps"])
                reasons.append(doubt or "ridge fit failed or was not finite")
            else:
                reasons.append(
                    f"ridge needs {cfg.ridge_min_history_steps} complete steps, have {n_valid}"
                )
        if last is not None:
            return [last] * n_ahead, "persistence", "; ".join([*reasons, "persistence"])
        partial = self._partial_rate(now)
        if partial is not None:
            why = "; ".join([*reasons, "persistence of the current partial step's rate"])
            return [partial * cfg.step_s] * n_ahead, "persistence", why
        if cfg.prior_tokens_per_s is None:
            why = "; ".join([*reasons, "no history and no prior: demand unknown"])
            return [math.nan] * n_ahead, "unknown", why
        why = "; ".join([*reasons, f"no history: prior {cfg.prior_tokens_per_s:g} tokens/s"])
        return [cfg.prior_tokens_per_s * cfg.step_s] * n_ahead, "prior", why

    def _blend(
        self,
        blend: RidgeBlend,
        lstm: list[float],
        why: str,
        k0: int,
        total: np.ndarray,
        gap: np.ndarray,
        n_ahead: int,
    ) -> tuple[list[float], str]:
        """The LSTM roll-out blended with the model's ridge, and the reason extended.

        ``k0`` and the arrays are at the forecast step, or at the input step for a fine ridge."""
        need = blend.ridge.min_history_steps
        unit = f"{self._in_step_s:g} s input steps" if blend.fine else "steps"
        if len(gap) < need:
            return lstm, why + f", ridge blend waits for {need} {unit} of history (have {len(gap)})"
        step, sub = (self._in_step_s, self._sub) if blend.fine else (None, 1)
        try:
            r = self._rollout(blend.ridge, k0, total, gap, n_ahead, step, sub)
            if r is None:
                return lstm, why + ", ridge blend skipped (ridge output not finite)"
            out = [float(v) for v in blend.combine(lstm, r)]
        except Exception as e:  # the LSTM's forecast stands
            return lstm, why + f", ridge blend skipped ({type(e).__name__}: {e})"
        if not all(math.isfinite(v) and v >= 0 for v in out):
            return lstm, why + ", ridge blend skipped (blend not finite)"
        kind = "fine seasonal " if blend.fine else "seasonal " if blend.ridge.season_steps else ""
        return out, why + f", blended with the model's {kind}ridge AR (weight {blend.weight:g})"

    def _unusual_window(self, total: np.ndarray, gap: np.ndarray) -> str | None:
        """Why the model must not read the history it would read (its window, and the
        blend's if longer), or None. ``total`` and ``gap`` are at the model's input step."""
        k = self.cfg.max_window_dip
        assert self.model is not None
        n = read_steps(self.model, self.cfg.ridge_blend)
        dip = unusual_window(total[-n:], gap[-n:], k)
        if dip is None:
            return None
        how = "a step of 0 tokens" if math.isinf(dip) else f"a step {dip:.3g}x below its median"
        return (
            f"lstm not run: its window holds {how} (forecaster.max_window_dip {k:g}; "
            "an idle period is unlike the training data)"
        )

    def _implausible(self, name: str, out: list[float], last: float | None) -> str | None:
        """Why ``name``'s next-step forecast is refused next to the last valid step, or None."""
        k = self.cfg.max_step_ratio
        if last is None or not out or not implausible(out[0], last, k):
            return None
        return (
            f"{name} forecast {out[0]:.4g} tokens is more than {k:g}x off the last step's "
            f"{last:.4g} (forecaster.max_step_ratio; a window unlike the training data)"
        )

    def _partial_rate(self, now: float) -> float | None:
        b = self._buckets.get(math.floor(now / self.cfg.step_s - 1e-9))
        if b is None or b[2] <= 0:
            return None
        return (b[0] + b[1]) / b[2]

    def _lstm_rollout(
        self, k0: int, ctx: np.ndarray, gen: np.ndarray, gap: np.ndarray, n_ahead: int
    ) -> list[float] | None:
        """Forecasts of the next ``n_ahead`` steps, each fed back as history.

        ``k0`` and the arrays are at the model's input step. A finer-input model forecasts the
        ``step_s`` starting at the end of its last complete input step (up to one input step
        before ``now``); the forecast is fed back as ``sub_steps`` equal input steps.
        """
        m = self.model
        assert m is not None
        sub = m.hyper.sub_steps
        logs = np.stack([np.log1p(ctx), np.log1p(gen)], axis=-1)
        g = gap.copy()
        t0_s = k0 * m.hyper.in_step_s + 0.0
        out = []
        try:
            filled = np.stack([interpolate_gaps(logs[:, i], g) for i in (0, 1)], axis=-1)
            for _ in range(max(n_ahead, 0)):
                x, dt, last = raw_windows(
                    m.hyper, filled, g, t0_s + self.cfg.tod_offset_s, [len(g)]
                )
                r = m.predict_log_ratio(x, dt, 1)[0, 0]
                nxt = last[0] + r
                if not np.all(np.isfinite(nxt)) or np.any(nxt > 60.0):
                    return None
                out.append(float(np.expm1(nxt).sum()))
                each = np.log1p(np.expm1(nxt) / sub)
                filled = np.vstack([filled, np.repeat(each[None, :], sub, axis=0)])
                g = np.append(g, np.zeros(sub, dtype=bool))
        except Exception as e:  # any model failure: the next forecaster in the chain answers
            self._model_error = f"{type(e).__name__}: {e}"
            log.warning("forecast: the LSTM failed (%s); falling back", self._model_error)
            return None
        if any(v < 0 or not math.isfinite(v) for v in out):
            return None
        return out

    def _ridge_rollout(
        self, k0: int, total: np.ndarray, gap: np.ndarray, n_ahead: int
    ) -> list[float] | None:
        """The fallback: a ridge AR fitted on the observed history, rolled forward."""
        cfg = self.cfg
        step = cfg.step_s
        n = len(total)
        key = (k0, n)
        try:
            if self._ridge is None or self._ridge_key != key:
                lags = min(cfg.ridge_lags, max(1, n // 4))
                # Time of day only once a full day is seen (else it just fits the trend).
                use_tod = n * step >= DAY_S
                t_start = (k0 + np.arange(n)) * step + cfg.tod_offset_s
                self._ridge = RidgeAR(lags, cfg.ridge_alpha, use_tod).fit(
                    total, gap, t_start, step, np.arange(1, n)
                )
                self._ridge_key = key
        except (ValueError, np.linalg.LinAlgError):
            return None
        try:
            return self._rollout(self._ridge, k0, total, gap, n_ahead)
        except Exception as e:  # persistence answers
            log.warning("forecast: the ridge fallback failed (%s: %s)", type(e).__name__, e)
            return None

    def _rollout(
        self,
        ridge: RidgeAR | FineRidgeAR,
        k0: int,
        total: np.ndarray,
        gap: np.ndarray,
        n_ahead: int,
        step_s: float | None = None,
        sub: int = 1,
    ) -> list[float] | None:
        """``ridge``'s forecasts of the next ``n_ahead`` steps, each fed back as history.

        The arrays are at ``step_s`` (default the forecast step); a fine ridge reads input
        steps (``sub`` per forecast step) and each forecast is fed back as ``sub`` equal ones."""
        step = self.cfg.step_s if step_s is None else step_s
        n = len(total)
        if n == 0 or gap.all():
            return None
        t_start = (k0 + np.arange(n + sub * n_ahead + 1)) * step + self.cfg.tod_offset_s
        tot, g, out = total.copy(), gap.copy(), []
        try:
            for _ in range(max(n_ahead, 0)):
                p = float(ridge.predict(tot, g, t_start[: len(tot) + 1], step, [len(tot)])[0])
                if not math.isfinite(p) or p < 0:
                    return None
                out.append(p)
                tot = np.append(tot, np.full(sub, p / sub))
                g = np.append(g, np.zeros(sub, dtype=bool))
        except (ValueError, np.linalg.LinAlgError):
            return None
        return out

    # ----------------------------------------------------------------------- status

    def status(self, now_s: float | None = None) -> dict[str, object]:
        """Which forecaster is active (as a next-step forecast at ``now_s`` would use) and why."""
        fc = self.forecast_tokens(self.cfg.step_s, now_s)
        return {
            "active": fc.source,
            "reason": fc.reason,
            "model_loaded": self.model is not None,
            "model": self.model_note,
            "history_steps": self.history_steps(now_s),
            "step_s": self.cfg.step_s,
            "fallback": self.cfg.fallback,
            "substep_model": self.substep_note,
            "ridge_blend_weight": (
                self.model.blend.weight
                if self.cfg.ridge_blend and self.model is not None and self.model.blend
                else 0.0
            ),
        }
