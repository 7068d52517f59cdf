"""The built-in synthetic workload: a day of requests with parameters fitted to public traces.

Three fitted parts (numbers in :mod:`simplant.workload_params`, the fit in
:func:`fit_workload_params`; see ``docs/workload.md``):

* **Diurnal envelope**: 48 half-hour multipliers of the request rate (ServeGen ``m-small``),
  made smooth by a monotone (PCHIP) interpolation of their running integral, so each slot's mean
  rate is exactly its multiplier and the rate is continuous and never negative.
* **Request mix** per Azure 2023 source (``conv``, ``code``): the token plane is cut into six
  rectangles by the Table III thresholds (S; M with ctx < 256; M with ctx >= 256; L by context
  only; L by generated only; L on both). Each rectangle has its share, a quantile table of each
  token count and a Gaussian-copula correlation, so class shares match by construction and the
  token percentiles follow the quantile tables.
* **Burstiness**: per source, a doubly stochastic Poisson process whose rate is multiplied by
  two mean-1 gamma factors, one per 60 s block and one per 10 s block, fitted
  (:func:`fit_burst`) so the count CV of the real hour is reproduced per minute (always) and
  per 10 s.

Scale: the peak expected 30-minute total-token demand (context + generated tokens per second)
equals ``peak_total_tokens_per_s``. Deterministic for a seed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from datetime import datetime, timedelta
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.special import ndtr, ndtri

from simplant.traces import Trace, aggregate, read_azure_csv

DAY_S = 86_400.0
RECT_NAMES: tuple[str, ...] = ("S", "M_short_ctx", "M_long_ctx", "L_ctx", "L_gen", "L_both")
RECT_CLASS: dict[str, str] = {
    "S": "S",
    "M_short_ctx": "M",
    "M_long_ctx": "M",
    "L_ctx": "L",
    "L_gen": "L",
    "L_both": "L",
}
# Probability levels of the quantile tables: dense in the tails.
QUANTILE_LEVELS: tuple[float, ...] = (
    0.0,
    0.002,
    0.005,
    0.01,
    0.02,
    0.035,
    *(round(0.05 + 0.025 * i, 4) for i in range(37)),
    0.965,
    0.98,
    0.99,
    0.995,
    0.998,
    1.0,
)
BURST_BLOCK_S = 60.0
BURST_FAST_BLOCK_S = 10.0
ARRIVAL_BIN_S = 1.0
MIXES: tuple[str, ...] = ("azure-2023", "azure-2023-conv", "azure-2023-code")


# ---------------------------------------------------------------------------------------------
# Fitting


def _rect_masks(ctx: np.ndarray, gen: np.ndarray) -> dict[str, np.ndarray]:
    """The six rectangles of the token plane cut at Table III's 256 / 100 / 1024 / 350."""
    c_s, c_m, g_s, g_m = ctx < 256, ctx < 1024, gen < 100, gen < 350
    return {
        "S": c_s & g_s,
        "M_short_ctx": c_s & ~g_s & g_m,
        "M_long_ctx": ~c_s & c_m & g_m,
        "L_ctx": ~c_m & g_m,
        "L_gen": c_m & ~g_m,
        "L_both": ~c_m & ~g_m,
    }


def _normal_scores(x: np.ndarray) -> np.ndarray:
    """Normal scores of mid-ranks (ties share a rank)."""
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, dtype=np.float64)
    ranks[order] = np.arange(1, x.size + 1)
    _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inv, weights=ranks)
    mid = sums[inv] / counts[inv]
    return ndtri((mid - 0.5) / x.size)


def _fit_rect(ctx: np.ndarray, gen: np.ndarray, n_total: int) -> dict[str, Any]:
    share = round(ctx.size / n_total, 6)
    if ctx.size == 0:
        return {"share": 0.0, "rho": 0.0, "context_q": None, "generated_q": None}
    levels = np.asarray(QUANTILE_LEVELS)
    rho = 0.0
    if ctx.size >= 3 and np.ptp(ctx) > 0 and np.ptp(gen) > 0:
        rho = float(np.corrcoef(_normal_scores(ctx), _normal_scores(gen))[0, 1])
    return {
        "share": share,
        "rho": round(rho, 4),
        "context_q": [round(float(v), 1) for v in np.quantile(ctx, levels)],
        "generated_q": [round(float(v), 1) for v in np.quantile(gen, levels)],
    }


def _excess_cv2(trace: Trace, window_s: float) -> tuple[float, float, float]:
    """Mean, CV and variance beyond Poisson (CV^2 - 1/mean) of counts per whole window."""
    counts = aggregate(trace, window_s).requests[: int(trace.span_s // window_s)]
    mean = float(counts.mean())
    cv2 = float(counts.var() / mean**2)
    return mean, math.sqrt(cv2), cv2 - 1.0 / mean


def fit_burst(excess_fast: float, excess_slow: float, ratio: float) -> tuple[float, float]:
    """1/k of the slow and fast gamma factors from the excess CV^2 at both block lengths.

    The rate is ``s * f`` with ``s`` per slow block and ``f`` per fast block (``ratio`` fast
    blocks in a slow one), both mean 1: over a fast window the excess is
    ``(1 + a)(1 + b) - 1``, over a slow window ``(1 + a)(1 + b / ratio) - 1``. The slow
    (per-minute) excess is always matched; negative solutions are clipped to 0.
    """
    e_f, e_s = max(excess_fast, 0.0), max(excess_slow, 0.0)
    q = (1.0 + e_f) / (1.0 + e_s)
    if q <= 1.0:  # no extra variance at the fast scale: slow factor only
        return e_s, 0.0
    if q < ratio:
        b = (q - 1.0) / (1.0 - q / ratio)
        a = (1.0 + e_f) / (1.0 + b) - 1.0
        if a >= 0.0:
            return a, b
    return 0.0, ratio * e_s  # all variance at the fast scale, slow excess still matched


def fit_source(trace: Trace) -> dict[str, Any]:
    """Rate, burstiness and request mix of one Azure trace (numbers only)."""
    ctx = trace.context_tokens.astype(np.int64)
    gen = trace.generated_tokens.astype(np.int64)
    mean_min, cv_min, ex_min = _excess_cv2(trace, BURST_BLOCK_S)
    _, cv_fast, ex_fast = _excess_cv2(trace, BURST_FAST_BLOCK_S)
    a, b = fit_burst(ex_fast, ex_min, BURST_BLOCK_S / BURST_FAST_BLOCK_S)
    masks = _rect_masks(ctx, gen)
    return {
        "rate_req_per_s": round(len(trace) / trace.span_s, 6),
        "per_minute_mean_requests": round(mean_min, 4),
        "per_minute_cv": round(cv_min, 6),
        "per_10s_cv": round(cv_fast, 6),
        # Variance beyond Poisson per minute (the fitted target) and its two gamma factors.
        "burst_excess_cv2": round(max(ex_min, 0.0), 6),
        "burst_slow_inv_shape": round(a, 6),
        "burst_fast_inv_shape": round(b, 6),
        "rects": {name: _fit_rect(ctx[m], gen[m], len(trace)) for name, m in masks.items()},
    }


def fit_workload_params(shared_data_dir: str | Path) -> dict[str, Any]:
    """Fit every generator parameter from the public data (``../shared/data`` layout)."""
    root = Path(shared_data_dir)
    env_path = root / "servegen" / "diurnal_envelope_30min.csv"
    lines = env_path.read_text().splitlines()
    header = lines[0].split(",")
    col = header.index("m-small_requests")
    env = np.array([float(ln.split(",")[col]) for ln in lines[1:] if ln.strip()])
    env = env / env.mean()
    sources = {}
    for name in ("conv", "code"):
        tr = read_azure_csv(root / "azure-llm-2023" / f"AzureLLMInferenceTrace_{name}.csv")
        sources[name] = fit_source(tr)
    return {
        "envelope_slot_s": 1800.0,
        "envelope": [round(float(v), 4) for v in env],
        "quantile_levels": list(QUANTILE_LEVELS),
        "burst_block_s": BURST_BLOCK_S,
        "burst_fast_block_s": BURST_FAST_BLOCK_S,
        "sources": sources,
    }


def render_params_module(params: Mapping[str, Any]) -> str:
    """Python source of :mod:`simplant.workload_params` for ``params``."""
    import pprint

    body = pprint.pformat(dict(params), width=99, compact=True, sort_dicts=False)
    return (
        '"""Fitted synthetic-workload parameters (numbers only; no trace data).\n\n'
        "Generated by ``python -m simplant.workload refit ../shared/data`` from\n"
        "servegen/diurnal_envelope_30min.csv (column m-small_requests) and\n"
        "azure-llm-2023/AzureLLMInferenceTrace_{conv,code}.csv. Do not edit by hand.\n"
        '"""\n\n'
        "# fmt: off\n"
        f"PARAMS = {body}\n"
        "# fmt: on\n"
    )


# ---------------------------------------------------------------------------------------------
# Envelope


class DiurnalEnvelope:
    """Periodic rate multiplier from equal slots over a day; slot means equal the multipliers.

    A monotone cubic (PCHIP) through the running integral at slot edges makes the rate smooth
    inside slots, continuous across the day boundary and never negative.
    """

    def __init__(self, multipliers: Sequence[float], period_s: float = DAY_S) -> None:
        m = np.asarray(multipliers, dtype=np.float64)
        if m.ndim != 1 or m.size < 1 or not np.all(np.isfinite(m)) or (m < 0).any():
            raise ValueError("envelope multipliers must be a non-empty list of numbers >= 0")
        if m.sum() <= 0:
            raise ValueError("envelope multipliers must not all be zero")
        self.multipliers = m / m.mean()
        self.period_s = float(period_s)
        self.slot_s = self.period_s / m.size
        pad = min(3, m.size)
        m = self.multipliers
        wrapped = np.concatenate([m[-pad:], m, m[:pad]])
        edges = (np.arange(wrapped.size + 1) - pad) * self.slot_s
        cum = np.concatenate([[0.0], np.cumsum(wrapped * self.slot_s)])
        cum -= cum[pad]  # zero at t = 0
        self._cum = PchipInterpolator(edges, cum, extrapolate=False)
        self._rate = self._cum.derivative()
        self._cum_period = float(self.multipliers.sum() * self.slot_s)

    def cumulative(self, t_s: np.ndarray | float) -> np.ndarray:
        """Integral of the multiplier from 0 to ``t_s`` (seconds)."""
        t = np.asarray(t_s, dtype=np.float64)
        cycles = np.floor(t / self.period_s)
        return cycles * self._cum_period + self._cum(t - cycles * self.period_s)

    def rate(self, t_s: np.ndarray | float) -> np.ndarray:
        """The smooth multiplier at ``t_s`` (mean 1 over a period)."""
        t = np.asarray(t_s, dtype=np.float64)
        return self._rate(t - np.floor(t / self.period_s) * self.period_s)


def _envelope(envelope: str | Sequence[float], params: Mapping[str, Any]) -> DiurnalEnvelope:
    if isinstance(envelope, str):
        if envelope == "m-small":
            return DiurnalEnvelope(params["envelope"])
        if envelope == "flat":
            return DiurnalEnvelope([1.0])
        raise ValueError(f"unknown envelope {envelope!r}; expected 'm-small', 'flat' or a list")
    return DiurnalEnvelope(envelope)


# ---------------------------------------------------------------------------------------------
# Request mix


def _sources(mix: str | Mapping[str, Any], params: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(mix, str):
        return dict(mix)
    all_src = params["sources"]
    if mix == "azure-2023":
        return dict(all_src)
    if mix.startswith("azure-2023-") and mix[len("azure-2023-") :] in all_src:
        name = mix[len("azure-2023-") :]
        return {name: all_src[name]}
    raise ValueError(f"unknown mix {mix!r}; expected one of {', '.join(MIXES)} or a mapping")


def _rect_tables(src: Mapping[str, Any]) -> list[tuple[str, float, float, Any, Any]]:
    rects = [(n, *(src["rects"][n][k] for k in ("share", "rho", "context_q", "generated_q")))
             for n in RECT_NAMES]  # fmt: skip
    total = sum(r[1] for r in rects)
    return [(n, s / total, rho, cq, gq) for n, s, rho, cq, gq in rects if s > 0]


def _quantile(u: np.ndarray, levels: np.ndarray, table: Sequence[float]) -> np.ndarray:
    """Token counts at probabilities ``u``: log-linear between table points, rounded."""
    q = np.asarray(table, dtype=np.float64)
    x = np.expm1(np.interp(u, levels, np.log1p(q)))
    return np.clip(np.rint(x), q[0], q[-1])


@lru_cache(maxsize=64)
def _mean_tokens_cached(cq: tuple[float, ...], gq: tuple[float, ...], levels: tuple[float, ...]):
    u = (np.arange(8192) + 0.5) / 8192
    lv = np.asarray(levels)
    return float(_quantile(u, lv, cq).mean()), float(_quantile(u, lv, gq).mean())


def mix_summary(
    mix: str | Mapping[str, Any] = "azure-2023", params: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Model expectations of a mix: class shares, mean tokens per request, source shares."""
    p = _params(params)
    srcs = _sources(mix, p)
    rates = {n: s["rate_req_per_s"] for n, s in srcs.items()}
    total_rate = sum(rates.values())
    shares = {"S": 0.0, "M": 0.0, "L": 0.0}
    mean_ctx = mean_gen = 0.0
    for name, src in srcs.items():
        w = rates[name] / total_rate
        for rn, s, _rho, cq, gq in _rect_tables(src):
            shares[RECT_CLASS[rn]] += w * s
            c, g = _mean_tokens_cached(tuple(cq), tuple(gq), tuple(p["quantile_levels"]))
            mean_ctx += w * s * c
            mean_gen += w * s * g
    return {
        "source_shares": {n: r / total_rate for n, r in rates.items()},
        "class_shares": shares,
        "mean_context_tokens": mean_ctx,
        "mean_generated_tokens": mean_gen,
        "mean_total_tokens": mean_ctx + mean_gen,
    }


def _sample_tokens(
    src: Mapping[str, Any], n: int, levels: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    tables = _rect_tables(src)
    cum = np.cumsum([t[1] for t in tables])
    which = np.minimum(np.searchsorted(cum, rng.random(n) * cum[-1], side="right"), len(cum) - 1)
    z = rng.standard_normal((2, n))
    ctx = np.empty(n, dtype=np.int32)
    gen = np.empty(n, dtype=np.int32)
    # group the requests by rectangle once (a radix sort of small ints), not one mask per rect
    order = np.argsort(which.astype(np.int8), kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(which, minlength=len(tables)))])
    for i, (_name, _s, rho, cq, gq) in enumerate(tables):
        m = order[bounds[i] : bounds[i + 1]]
        z1 = z[0, m]
        z2 = rho * z1 + math.sqrt(max(1.0 - rho * rho, 0.0)) * z[1, m]
        ctx[m] = _quantile(ndtr(z1), levels, cq)
        gen[m] = _quantile(ndtr(z2), levels, gq)
    return ctx, gen


# ---------------------------------------------------------------------------------------------
# Arrivals and the day


def _gamma_blocks(
    inv_shape: float, block_s: float, starts_s: np.ndarray, span_s: float, rng: np.random.Generator
) -> np.ndarray:
    """A mean-1 gamma factor per ``block_s`` block, looked up for each bin start."""
    n_blocks = math.ceil(span_s / block_s)
    g = rng.gamma(1.0 / inv_shape, inv_shape, size=n_blocks)
    return g[np.minimum((starts_s // block_s).astype(np.int64), n_blocks - 1)]


def _arrivals(
    env: DiurnalEnvelope,
    rate_req_per_s: float,
    src: Mapping[str, Any],
    params: Mapping[str, Any],
    t0_s: float,
    span_s: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Gamma-modulated Poisson arrivals on ``[0, span_s)``; envelope phase starts at ``t0_s``.

    The modulation is a slow factor per ``burst_block_s`` times a fast one per
    ``burst_fast_block_s``; a source fitted with one factor only (older params) keeps it.
    """
    edges = np.arange(0.0, span_s, ARRIVAL_BIN_S)
    edges = np.append(edges, span_s)
    expected = rate_req_per_s * np.diff(env.cumulative(t0_s + edges))
    slow = float(src.get("burst_slow_inv_shape", src["burst_excess_cv2"]))
    fast = float(src.get("burst_fast_inv_shape", 0.0))
    if slow > 0:
        expected *= _gamma_blocks(slow, float(params["burst_block_s"]), edges[:-1], span_s, rng)
    if fast > 0:
        block = float(params.get("burst_fast_block_s", BURST_FAST_BLOCK_S))
        expected *= _gamma_blocks(fast, block, edges[:-1], span_s, rng)
    counts = rng.poisson(np.maximum(expected, 0.0))
    starts = np.repeat(edges[:-1], counts)
    widths = np.repeat(np.diff(edges), counts)
    return np.sort(starts + rng.random(starts.size) * widths)


def _params(params: Mapping[str, Any] | None) -> Mapping[str, Any]:
    if params is not None:
        return params
    from simplant.workload_params import PARAMS

    return PARAMS


MAX_HOURS = 744.0  # longest synthetic trace (31 days; memory grows with the requests)


def synthetic_day(
    hours: float = 24.0,
    peak_total_tokens_per_s: float = 20_000.0,
    seed: int = 0,
    envelope: str | Sequence[float] = "m-small",
    mix: str | Mapping[str, Any] = "azure-2023",
    start_tod_h: float = 0.0,
    params: Mapping[str, Any] | None = None,
) -> Trace:
    """A synthetic trace of ``hours`` hours starting at time of day ``start_tod_h``.

    ``peak_total_tokens_per_s``: the expected total-token demand (context + generated per
    second) of the busiest 30-minute envelope slot; the caller sets it from the rack capacity
    (e.g. 80-90 % of it). ``envelope``: ``"m-small"`` (fitted), ``"flat"`` or a list of
    multipliers of equal slots over 24 h. ``mix``: ``"azure-2023"`` (conv + code at their real
    rates), ``"azure-2023-conv"``, ``"azure-2023-code"`` or a fitted source mapping.
    """
    if not (0 < hours <= MAX_HOURS):
        raise ValueError(f"hours must be > 0 and at most {MAX_HOURS:g} (31 days); got {hours!r}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0; got {seed!r}")
    if not math.isfinite(start_tod_h):
        raise ValueError(f"start_tod_h must be finite; got {start_tod_h!r}")
    if not (peak_total_tokens_per_s > 0 and math.isfinite(peak_total_tokens_per_s)):
        raise ValueError(f"peak_total_tokens_per_s must be > 0; got {peak_total_tokens_per_s!r}")
    p = _params(params)
    env = _envelope(envelope, p)
    srcs = _sources(mix, p)
    summary = mix_summary(srcs, p)
    peak_slot = float(env.multipliers.max())
    total_rate = peak_total_tokens_per_s / (peak_slot * summary["mean_total_tokens"])
    levels = np.asarray(p["quantile_levels"], dtype=np.float64)
    span_s = hours * 3600.0
    t0_s = (start_tod_h % 24.0) * 3600.0
    seqs = np.random.SeedSequence(seed).spawn(2 * len(srcs))
    parts_t, parts_c, parts_g = [], [], []
    for i, (name, src) in enumerate(srcs.items()):
        rate = total_rate * summary["source_shares"][name]
        t = _arrivals(env, rate, src, p, t0_s, span_s, np.random.default_rng(seqs[2 * i]))
        c, g = _sample_tokens(src, t.size, levels, np.random.default_rng(seqs[2 * i + 1]))
        parts_t.append(t)
        parts_c.append(c)
        parts_g.append(g)
    t_all = np.concatenate(parts_t)
    order = np.argsort(t_all, kind="stable")
    mix_name = mix if isinstance(mix, str) else "custom"
    env_name = envelope if isinstance(envelope, str) else "custom"
    return Trace(
        t_all[order],
        np.concatenate(parts_c)[order],
        np.concatenate(parts_g)[order],
        source=(
            f"synthetic(hours={hours:g}, peak_total_tokens_per_s={peak_total_tokens_per_s:g}, "
            f"seed={seed}, envelope={env_name}, mix={mix_name})"
        ),
        start_timestamp=datetime(2024, 1, 1) + timedelta(seconds=t0_s),
    )


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m simplant.workload")
    ap.add_argument("action", choices=["refit"])
    ap.add_argument("shared_data_dir", nargs="?", default=str(_default_shared_data()))
    args = ap.parse_args(argv)
    params = fit_workload_params(args.shared_data_dir)
    out = Path(__file__).with_name("workload_params.py")
    out.write_text(render_params_module(params))
    print(f"wrote {out}")
    return 0


def _default_shared_data() -> Path:
    return Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
