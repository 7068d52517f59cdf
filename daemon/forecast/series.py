"""Token-demand series on a uniform time grid, with gap masks.

A :class:`TokenSeries` holds, per step of ``step_s`` seconds, the aggregated context (prompt)
tokens and generated tokens that arrived in that step, and a ``gap`` flag for steps whose data
is missing or incomplete (collection outage, partial coverage at the edges of a trace, a step
the daemon did not observe). Gap steps are never real lulls: they are excluded from metric
targets and their values are filled causally (see :func:`origin_window`) before being used
as inputs.

Readers: the ServeGen 10-minute aggregate CSV, an Azure per-request trace CSV (aggregated to a
step), and a generic CSV ``t_start_s,context_tokens,generated_tokens[,gap]``.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DAY_S = 86400.0


class SeriesError(ValueError):
    """A series file that cannot be read or aggregated (the message says why)."""


@dataclass(frozen=True)
class TokenSeries:
    """Per-step token totals on a uniform grid; step ``i`` starts at ``t0_s + i * step_s``."""

    t0_s: float
    step_s: float
    context_tokens: np.ndarray  # float64, tokens per step (undefined where gap)
    generated_tokens: np.ndarray
    gap: np.ndarray  # bool
    source: str = ""

    def __post_init__(self) -> None:
        n = len(self.context_tokens)
        if len(self.generated_tokens) != n or len(self.gap) != n:
            raise SeriesError("context, generated and gap arrays must have the same length")
        _check_step(self.step_s)

    def __len__(self) -> int:
        return len(self.context_tokens)

    @property
    def total_tokens(self) -> np.ndarray:
        return self.context_tokens + self.generated_tokens

    @property
    def t_start_s(self) -> np.ndarray:
        return self.t0_s + self.step_s * np.arange(len(self))

    def summary(self) -> dict[str, object]:
        tot = self.total_tokens[~self.gap]
        return {
            "source": self.source,
            "step_s": self.step_s,
            "n_steps": len(self),
            "n_gap_steps": int(self.gap.sum()),
            "t0_s": self.t0_s,
            "mean_total_tokens_per_step": float(tot.mean()) if len(tot) else None,
        }


def _check_step(step_s: float) -> None:
    if not (math.isfinite(step_s) and step_s > 0):
        raise SeriesError(f"step_s must be a finite number > 0, got {step_s:g}")


def time_of_day_features(t_start_s: np.ndarray, step_s: float) -> np.ndarray:
    """sin/cos of the time of day at the middle of each step, shape (n, 2)."""
    phase = 2.0 * np.pi * ((np.asarray(t_start_s, dtype=float) + step_s / 2.0) % DAY_S) / DAY_S
    return np.stack([np.sin(phase), np.cos(phase)], axis=-1)


def aggregate(series: TokenSeries, step_s: float) -> TokenSeries:
    """Sum consecutive steps into steps of ``step_s`` aligned to multiples of ``step_s``.

    ``step_s`` must be a whole multiple of the series step. An output step is a gap if any of
    its sub-steps is a gap or lies outside the series (partial coverage would look like a lull).
    """
    _check_step(step_s)
    ratio = step_s / series.step_s
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-9:
        raise SeriesError(
            f"cannot aggregate a {series.step_s:g} s series to {step_s:g} s: "
            "the target step must be a whole multiple of the source step"
        )
    if k == 1:
        return series
    # Align: pad the front so that the first output step starts at a multiple of step_s.
    t0_out = np.floor(series.t0_s / step_s) * step_s
    lead = round((series.t0_s - t0_out) / series.step_s)
    n = len(series)
    n_out = -(-(lead + n) // k)
    size = n_out * k
    ctx = np.zeros(size)
    gen = np.zeros(size)
    gap = np.ones(size, dtype=bool)
    ctx[lead : lead + n] = np.where(series.gap, 0.0, series.context_tokens)
    gen[lead : lead + n] = np.where(series.gap, 0.0, series.generated_tokens)
    gap[lead : lead + n] = series.gap
    return TokenSeries(
        float(t0_out),
        float(step_s),
        ctx.reshape(n_out, k).sum(axis=1),
        gen.reshape(n_out, k).sum(axis=1),
        gap.reshape(n_out, k).any(axis=1),
        series.source,
    )


def interpolate_gaps(values: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """Linear interpolation over gap steps (edges held at the nearest valid value).

    Uses values on both sides of a gap, so it is for offline history only; at prediction
    time use :func:`origin_window`, which never looks past the forecast origin.
    """
    values = np.asarray(values, dtype=float)
    ok = ~np.asarray(gap, dtype=bool)
    if not ok.any():
        raise SeriesError("series has no valid (non-gap) step")
    idx = np.arange(len(values))
    return np.interp(idx, idx[ok], values[ok])


def origin_window(filled_full: np.ndarray, gap: np.ndarray, t: int, length: int) -> np.ndarray:
    """Input window ``[t-length, t)`` as a forecaster at origin ``t`` sees it.

    ``filled_full`` is :func:`interpolate_gaps` of the whole array; inside the window it equals
    the causal fill except for a trailing gap run, which is held at the last valid value before
    ``t`` (so nothing after ``t-1`` leaks in). Steps before the series start repeat its first
    value. ``filled_full`` may be 1-D or (n, features).
    """
    ok = np.flatnonzero(~np.asarray(gap[:t], dtype=bool))
    lv = int(ok[-1]) if len(ok) else -1
    idx = np.clip(np.arange(t - length, t), 0, None)
    if lv >= 0:
        idx = np.minimum(idx, lv)
    return filled_full[idx]


def step_origins(step_start_s: np.ndarray, input_series: TokenSeries) -> np.ndarray:
    """Index in ``input_series`` of the input step that starts at each time (the origin of a
    forecast of the step starting then)."""
    t = np.asarray(step_start_s, dtype=float)
    return np.round((t - input_series.t0_s) / input_series.step_s).astype(int)


# ---------------------------------------------------------------------------------- readers


def _open_csv(path: Path) -> tuple[list[str], list[tuple[int, list[str]]]]:
    """(header, [(file line, row)] of the non-blank rows); a row shorter than the header is
    refused with its line number."""
    try:
        data = path.read_bytes()
    except OSError as e:
        raise SeriesError(f"cannot read series file {path}: {e.strerror}") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data.count(b"\n", 0, e.start) + 1
        raise SeriesError(
            f"{path}: line {line}: not UTF-8 text ({e.reason} at byte {e.start})"
        ) from None
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        rows = [(reader.line_num, r) for r in reader]
    except csv.Error as e:
        raise SeriesError(f"{path}: line {reader.line_num}: {e}") from None
    if not rows:
        raise SeriesError(f"series file {path} is empty")
    header = [h.strip() for h in rows[0][1]]
    body = [(n, r) for n, r in rows[1:] if r]
    for n, r in body:
        if len(r) < len(header):
            raise SeriesError(
                f"{path}: line {n}: {len(r)} fields, the header has {len(header)} "
                f"({','.join(header)})"
            )
    return header, body


def _numbers(
    rows: list[tuple[int, list[str]]], i: int, name: str, path: Path, finite: bool = False
) -> np.ndarray:
    """Column ``i`` (``name``) of ``rows`` as floats; a bad cell is refused with its line."""
    out = np.empty(len(rows))
    for k, (n, r) in enumerate(rows):
        try:
            out[k] = float(r[i])
        except ValueError:
            raise SeriesError(f"{path}: line {n}: {name} {r[i]!r} is not a number") from None
        if finite and not math.isfinite(out[k]):
            raise SeriesError(f"{path}: line {n}: {name} {r[i]!r} is not a finite number")
    return out


def _col(header: list[str], name: str, path: Path) -> int:
    try:
        return header.index(name)
    except ValueError:
        raise SeriesError(f"{path}: missing column {name!r} (header: {','.join(header)})") from None


def read_servegen_csv(path: str | Path, model_name: str = "m-small") -> TokenSeries:
    """ServeGen 10-minute aggregate (``servegen_language_10min.csv``), rows of ``model_name``.

    ``input_tokens`` -> context tokens, ``output_tokens`` -> generated tokens, ``gap`` masked.
    """
    p = Path(path)
    header, rows = _open_csv(p)
    ci = {c: _col(header, c, p) for c in ("model", "t_start_s", "input_tokens", "output_tokens")}
    gi = header.index("gap") if "gap" in header else None
    sel = [(n, r) for n, r in rows if r[ci["model"]] == model_name]
    if not sel:
        models = sorted({r[ci["model"]] for _, r in rows})
        raise SeriesError(f"{p}: no rows for model {model_name!r} (models: {', '.join(models)})")
    t = _numbers(sel, ci["t_start_s"], "t_start_s", p, finite=True)
    ctx = _numbers(sel, ci["input_tokens"], "input_tokens", p)
    gen = _numbers(sel, ci["output_tokens"], "output_tokens", p)
    gap = np.array([gi is not None and r[gi].strip() not in ("", "0") for _, r in sel])
    return _to_grid(t, ctx, gen, gap, f"servegen:{p.name}:{model_name}", p)


def read_generic_csv(path: str | Path) -> TokenSeries:
    """CSV with ``t_start_s,context_tokens,generated_tokens[,gap]``; missing steps become gaps."""
    p = Path(path)
    header, rows = _open_csv(p)
    ti, ci, gi_ = (_col(header, c, p) for c in ("t_start_s", "context_tokens", "generated_tokens"))
    gapi = header.index("gap") if "gap" in header else None
    t = _numbers(rows, ti, "t_start_s", p, finite=True)
    ctx = _numbers(rows, ci, "context_tokens", p)
    gen = _numbers(rows, gi_, "generated_tokens", p)
    gap = np.array([gapi is not None and r[gapi].strip() not in ("", "0") for _, r in rows])
    return _to_grid(t, ctx, gen, gap, f"csv:{p.name}", p)


def _to_grid(
    t: np.ndarray, ctx: np.ndarray, gen: np.ndarray, gap: np.ndarray, source: str, p: Path
) -> TokenSeries:
    if len(t) < 2:
        raise SeriesError(f"{p}: need at least 2 rows, got {len(t)}")
    order = np.argsort(t, kind="stable")
    t, ctx, gen, gap = t[order], ctx[order], gen[order], gap[order]
    step_s = float(np.median(np.diff(t)))
    if step_s <= 0:
        raise SeriesError(f"{p}: t_start_s values must be distinct")
    pos = (t - t[0]) / step_s
    idx = np.round(pos).astype(int)
    if np.any(np.abs(pos - idx) > 1e-6) or np.any(np.diff(idx) == 0):
        raise SeriesError(f"{p}: t_start_s is not on a uniform {step_s:g} s grid")
    n = idx[-1] + 1
    c = np.zeros(n)
    g = np.zeros(n)
    m = np.ones(n, dtype=bool)  # missing rows are gaps
    c[idx], g[idx], m[idx] = ctx, gen, gap
    bad = ~m & ((c < 0) | (g < 0) | ~np.isfinite(c) | ~np.isfinite(g))
    if bad.any():
        raise SeriesError(f"{p}: negative or non-finite token counts at {int(bad.sum())} rows")
    return TokenSeries(float(t[0]), step_s, c, g, m, source)


def read_azure_csv(path: str | Path, step_s: float) -> TokenSeries:
    """Azure LLM inference trace (TIMESTAMP, ContextTokens, GeneratedTokens) summed per step.

    Parsed by :func:`simplant.traces.read_azure_csv`. Time is measured from midnight of the
    first request's day and steps are aligned to multiples of ``step_s``; the first and last
    step, which the trace covers only in part, are gaps.
    """
    from simplant.traces import TraceError

    _check_step(step_s)
    from simplant.traces import read_azure_csv as read_trace

    p = Path(path)
    try:
        tr = read_trace(p, on_unsorted="sort")
    except (TraceError, OSError) as e:
        raise SeriesError(f"cannot read Azure trace {p}: {e}") from None
    if len(tr) == 0:
        raise SeriesError(f"{p}: no requests")
    st = tr.start_timestamp
    since_midnight_s = (
        0.0
        if st is None
        else (st.hour * 3600.0 + st.minute * 60.0 + st.second + st.microsecond / 1e6)
    )
    t = tr.arrival_s + since_midnight_s
    b = np.floor(t / step_s).astype(int)
    b0 = int(b.min())
    n = int(b.max()) - b0 + 1
    c = np.bincount(b - b0, weights=tr.context_tokens.astype(float), minlength=n)
    g = np.bincount(b - b0, weights=tr.generated_tokens.astype(float), minlength=n)
    gap = np.zeros(n, dtype=bool)
    gap[0] = gap[-1] = True  # partial coverage at the edges
    return TokenSeries(b0 * float(step_s), float(step_s), c, g, gap, f"azure:{p.name}")


def load_series(path: str | Path, step_s: float, model_name: str = "m-small") -> TokenSeries:
    """Read a series file (format detected from its header), aggregated to ``step_s``."""
    p = Path(path)
    header, _ = _open_csv(p)
    if "TIMESTAMP" in header and "ContextTokens" in header:
        return read_azure_csv(p, step_s)
    if "input_tokens" in header and "model" in header:
        s = read_servegen_csv(p, model_name)
    elif "context_tokens" in header:
        s = read_generic_csv(p)
    else:
        raise SeriesError(
            f"{p}: unrecognised series format (header: {','.join(header)}); expected ServeGen "
            "(model,t_start_s,input_tokens,output_tokens,gap), Azure (TIMESTAMP,ContextTokens,"
            "GeneratedTokens) or t_start_s,context_tokens,generated_tokens[,gap]"
        )
    return aggregate(s, step_s)
