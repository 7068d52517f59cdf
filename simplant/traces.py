"""Request traces: one arrival time and two token counts per request, read from CSV files.

A :class:`Trace` holds sorted arrival times (seconds from the trace origin) and the context and
generated tokens of each request. Readers:

* :func:`read_azure_csv` -- the Azure LLM inference format (``TIMESTAMP`` as
  ``YYYY-MM-DD HH:MM:SS.fffffff``, ``ContextTokens``, ``GeneratedTokens``);
* :func:`read_csv` -- any comma-separated file with a header, by column name.

A file trace's origin is its first request: ``arrival_s[0] == 0`` and ``start_timestamp`` is
that request's wall-clock time (``None`` for numeric time columns). Parsing is vectorised (about
1 s per million rows); a bad row raises :class:`TraceError` naming the file, the line number and
what is wrong, and nothing is returned, so a bad file never loads half-way.

Unsorted times are rejected by default (the error names the first line that goes back in time);
``on_unsorted="sort"`` sorts instead, stably, so requests with equal times keep file order, and
the origin becomes the earliest row.
"""

from __future__ import annotations

import csv
import io
import itertools
import math
import re
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np

from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds, classify_tokens_array

AZURE_COLUMNS: tuple[str, str, str] = ("TIMESTAMP", "ContextTokens", "GeneratedTokens")
_INT32_MAX = np.iinfo(np.int32).max
OnUnsorted = Literal["error", "sort"]


class TraceError(ValueError):
    """A trace file (or array) that cannot be used; the message names the file and line."""


def _frozen_array(values: Any, dtype: type, source: str) -> np.ndarray:
    src = np.asarray(values)
    if dtype is np.int32 and src.size:
        if src.dtype.kind not in "iub" and not np.all(np.mod(src, 1) == 0):
            raise TraceError(f"{source}: token counts must be whole numbers")
        if src.min() < 0 or src.max() > _INT32_MAX:
            raise TraceError(f"{source}: token counts must be in 0..{_INT32_MAX}")
    a = np.array(src, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class Trace:
    """Requests of a workload, sorted by arrival.

    ``arrival_s``: float64 seconds from the trace origin, non-decreasing; ``context_tokens`` and
    ``generated_tokens``: int32, non-negative; ``source``: where it came from (file path or
    generator); ``start_timestamp``: wall-clock time of the origin, if known. Arrays are copied
    and made read-only.
    """

    arrival_s: np.ndarray
    context_tokens: np.ndarray
    generated_tokens: np.ndarray
    source: str
    start_timestamp: datetime | None = field(default=None)

    def __post_init__(self) -> None:
        arr = _frozen_array(self.arrival_s, np.float64, self.source)
        ctx = _frozen_array(self.context_tokens, np.int32, self.source)
        gen = _frozen_array(self.generated_tokens, np.int32, self.source)
        if arr.ndim != 1 or ctx.shape != arr.shape or gen.shape != arr.shape:
            raise TraceError(
                f"{self.source}: arrival_s, context_tokens and generated_tokens must be 1-D "
                f"arrays of one length; got shapes {arr.shape}, {ctx.shape}, {gen.shape}"
            )
        if arr.size and not np.all(np.isfinite(arr)):
            raise TraceError(f"{self.source}: arrival_s holds NaN or infinite values")
        if arr.size > 1 and np.any(np.diff(arr) < 0):
            raise TraceError(f"{self.source}: arrival_s is not sorted")
        object.__setattr__(self, "arrival_s", arr)
        object.__setattr__(self, "context_tokens", ctx)
        object.__setattr__(self, "generated_tokens", gen)

    def __len__(self) -> int:
        return int(self.arrival_s.size)

    @property
    def span_s(self) -> float:
        """Time from the origin to the last arrival (0 for an empty trace)."""
        return float(self.arrival_s[-1]) if self.arrival_s.size else 0.0

    @property
    def total_tokens(self) -> np.ndarray:
        """Context + generated tokens per request (int64)."""
        return self.context_tokens.astype(np.int64) + self.generated_tokens


class StepTotals(NamedTuple):
    """Per-step sums of a trace: step start (s), context and generated tokens, requests."""

    t_start_s: np.ndarray
    context_tokens: np.ndarray
    generated_tokens: np.ndarray
    requests: np.ndarray


def aggregate(
    trace: Trace, step_s: float, t0_s: float = 0.0, span_s: float | None = None
) -> StepTotals:
    """Sum a trace into steps of ``step_s`` seconds starting at ``t0_s``.

    Covers ``[t0_s, t0_s + span_s)`` (default: up to the last arrival, whole steps); arrivals
    outside are dropped. Token sums are int64, request counts int64.
    """
    if not (step_s > 0 and math.isfinite(step_s)):
        raise ValueError(f"step_s must be a positive number of seconds; got {step_s!r}")
    t = trace.arrival_s
    if span_s is None:
        n = int(max(trace.span_s - t0_s, 0.0) // step_s) + 1 if len(trace) else 0
        end_s = t0_s + n * step_s
    else:
        if span_s < 0:
            raise ValueError(f"span_s must be >= 0; got {span_s!r}")
        n = math.ceil(span_s / step_s)
        end_s = t0_s + span_s
    keep = (t >= t0_s) & (t < end_s)
    idx = np.minimum(np.floor((t[keep] - t0_s) / step_s).astype(np.int64), max(n - 1, 0))
    ctx = np.bincount(idx, weights=trace.context_tokens[keep], minlength=n)
    gen = np.bincount(idx, weights=trace.generated_tokens[keep], minlength=n)
    req = np.bincount(idx, minlength=n)
    return StepTotals(
        t_start_s=t0_s + step_s * np.arange(n, dtype=np.float64),
        context_tokens=np.rint(ctx).astype(np.int64),
        generated_tokens=np.rint(gen).astype(np.int64),
        requests=req.astype(np.int64),
    )


# ---------------------------------------------------------------------------------------------
# Reading


@dataclass(slots=True)
class _Table:
    """String columns of a CSV body with the file line number of each row."""

    path: str
    header: list[str]
    columns: dict[str, list[str]]
    line_no: np.ndarray  # 1-based file line of each row


def _read_table(path: Path, wanted: Sequence[str]) -> _Table:
    name = str(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise TraceError(f"{name}: no such file") from None
    except UnicodeDecodeError as e:
        raise TraceError(f"{name}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise TraceError(f"{name}: cannot read: {e.strerror}") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise TraceError(f"{name}: line 1: empty file or header; expected a CSV header")
    if '"' in text:  # quoted fields: the csv module handles them (slower, still correct)
        return _read_table_quoted(name, text, wanted)
    header = [h.strip() for h in lines[0].split(",")]
    col_index = _column_indices(name, header, wanted)
    body = lines[1:]
    line_no = np.arange(2, len(body) + 2, dtype=np.int64)
    if "" in body:  # blank lines are skipped, line numbers stay true
        keep = [i for i, ln in enumerate(body) if ln]
        body = [body[i] for i in keep]
        line_no = line_no[keep]
    if not body:
        raise TraceError(f"{name}: no data rows after the header")
    n_fields = len(header)
    counts = np.fromiter(
        map(str.count, body, itertools.repeat(",", len(body))), dtype=np.int64, count=len(body)
    )
    bad = np.flatnonzero(counts != n_fields - 1)
    blank = [int(i) for i in bad if not body[i].strip()]
    if blank:  # whitespace-only lines are blank lines too (checked here: off the fast path)
        keep_mask = np.ones(len(body), dtype=bool)
        keep_mask[blank] = False
        body = [ln for ln, k in zip(body, keep_mask, strict=True) if k]
        line_no, counts = line_no[keep_mask], counts[keep_mask]
        if not body:
            raise TraceError(f"{name}: no data rows after the header")
        bad = np.flatnonzero(counts != n_fields - 1)
    if bad.size:
        i = int(bad[0])
        raise TraceError(
            f"{name}: line {line_no[i]}: expected {n_fields} comma-separated fields, "
            f"got {counts[i] + 1}"
        )
    flat = ",".join(body).split(",")
    columns = {col: flat[j::n_fields] for col, j in col_index.items()}
    return _Table(name, header, columns, line_no)


def _read_table_quoted(name: str, text: str, wanted: Sequence[str]) -> _Table:
    reader = csv.reader(io.StringIO(text))
    header = [h.strip() for h in next(reader)]
    col_index = _column_indices(name, header, wanted)
    columns: dict[str, list[str]] = {c: [] for c in col_index}
    line_nos: list[int] = []
    for row in reader:
        if not row or all(not f.strip() for f in row):
            continue
        if len(row) != len(header):
            raise TraceError(
                f"{name}: line {reader.line_num}: expected {len(header)} fields, got {len(row)}"
            )
        for c, j in col_index.items():
            columns[c].append(row[j])
        line_nos.append(reader.line_num)
    if not line_nos:
        raise TraceError(f"{name}: no data rows after the header")
    return _Table(name, header, columns, np.asarray(line_nos, dtype=np.int64))


def _column_indices(name: str, header: list[str], wanted: Sequence[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for col in wanted:
        if col not in header:
            raise TraceError(
                f"{name}: line 1: missing column {col!r}; the header has {', '.join(header)}"
            )
        if header.count(col) > 1:
            raise TraceError(f"{name}: line 1: column {col!r} appears more than once")
        out[col] = header.index(col)
    return out


def _first_failure(values: list[str], check: Callable[[str], str | None]) -> tuple[int, str] | None:
    """Index and reason of the first value ``check`` rejects (slow path, after a fast failure)."""
    for i, v in enumerate(values):
        why = check(v)
        if why is not None:
            return i, why
    return None


def _parse_tokens(table: _Table, col: str) -> np.ndarray:
    values = table.columns[col]

    def check(v: str) -> str | None:
        s = v.strip()
        if not s:
            return f"column {col!r} is empty"
        if not (s.isascii() and s.isdecimal()):
            try:
                float(s)
            except ValueError:
                return f"column {col!r}: {v!r} is not a number"
            if s.startswith("-"):
                return f"column {col!r}: {v!r} is negative; token counts must be >= 0"
            return f"column {col!r}: {v!r} is not a whole number of tokens"
        if int(s) > _INT32_MAX:
            return f"column {col!r}: {v!r} is larger than {_INT32_MAX}"
        return None

    joined = "".join(values)  # one C-level check for the common all-digits case
    if joined.isascii() and joined.isdecimal() and min(map(len, values)) > 0:
        out = np.fromiter(map(int, values), dtype=np.int64, count=len(values))
        if int(out.max()) <= _INT32_MAX:
            return out.astype(np.int32)
    bad = _first_failure(values, check)
    if bad is not None:
        i, why = bad
        raise TraceError(f"{table.path}: line {table.line_no[i]}: {why}")
    # Only surrounding spaces differed from the fast path.
    return np.fromiter((int(v) for v in values), dtype=np.int64, count=len(values)).astype(np.int32)


def _check_one_zone_convention(table: _Table, col: str, values: list[str]) -> None:
    """Offsets (converted to UTC) and local times in one column cannot be put on one axis."""
    first = bool(_TZ_OFFSET.search(values[0]))
    for i, v in enumerate(values):
        if bool(_TZ_OFFSET.search(v)) != first:
            what = "no time-zone offset" if first else "a time-zone offset"
            raise TraceError(
                f"{table.path}: line {table.line_no[i]}: column {col!r}: timestamp {v!r} has "
                f"{what}, unlike line {table.line_no[0]} ({values[0]!r}); use one convention "
                "for the whole file"
            )


def _try_datetimes(values: list[str], strict: bool) -> np.ndarray | None:
    """Parse ISO date-times; ``strict`` also fails on numpy's time-zone warning (which padding
    spaces trigger too); non-strict accepts offsets, converted to UTC by numpy."""
    with warnings.catch_warnings():
        warnings.simplefilter("error" if strict else "ignore", UserWarning)
        try:
            ts = np.array(values, dtype="datetime64[ns]")
        except (ValueError, UserWarning):
            return None
    return None if np.isnat(ts).any() else ts


_TZ_OFFSET = re.compile(r"(?:[+-]\d{2}:?\d{2}|Z)$")
_ISO_DATE = re.compile(r"\s*(\d{4})-\d{2}-\d{2}(?:[ T]|\s*$)")
# datetime64[ns] holds years 1678-2262 only; numpy wraps what lies outside without a word
_YEARS_NS = (1678, 2261)


def _check_iso_shape(table: _Table, col: str) -> None:
    """Every value starts with a date YYYY-MM-DD in the years nanoseconds can hold (numpy
    reads a bare number as a year and wraps dates out of range silently)."""

    def check(v: str) -> str | None:
        m = _ISO_DATE.match(v)
        if m is None:
            return (
                f"column {col!r}: bad timestamp {v!r}; expected YYYY-MM-DD HH:MM:SS[.fffffff] "
                "(numbers: --format csv --time-format seconds|milliseconds)"
            )
        year = int(m.group(1))
        if not _YEARS_NS[0] <= year <= _YEARS_NS[1]:
            return (
                f"column {col!r}: timestamp {v!r} out of range "
                f"(years {_YEARS_NS[0]}-{_YEARS_NS[1]})"
            )
        return None

    values = table.columns[col]
    if values and _iso_shape_ok(values):
        return
    bad = _first_failure(values, check)
    if bad is not None:
        i, why = bad
        raise TraceError(f"{table.path}: line {table.line_no[i]}: {why}")


def _iso_shape_ok(values: list[str]) -> bool:
    """Fast (vectorised) form of the check: at least a date's 10 characters, and every year in
    range when read at microseconds (which hold any year numpy parses here)."""
    if min(map(len, values)) < 10:  # shorter than YYYY-MM-DD: a bare number, at best
        return False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        try:
            years = np.array(values, dtype="datetime64[us]").astype("datetime64[Y]")
        except (ValueError, OverflowError):
            return False
    if np.isnat(years).any():
        return False
    y = years.astype(np.int64) + 1970
    return bool((y >= _YEARS_NS[0]).all() and (y <= _YEARS_NS[1]).all())


def _parse_iso(table: _Table, col: str) -> tuple[np.ndarray, datetime]:
    values = table.columns[col]
    _check_iso_shape(table, col)
    ts = _try_datetimes(values, strict=True)
    if ts is None:  # retry without surrounding spaces before scanning for the bad row
        stripped = [v.strip() for v in values]
        ts = _try_datetimes(stripped, strict=False)
        if ts is not None:
            _check_one_zone_convention(table, col, stripped)
    if ts is None:

        def check(v: str) -> str | None:
            try:
                if np.isnat(np.datetime64(v.strip(), "ns")):
                    return f"column {col!r}: empty or NaT timestamp {v!r}"
            except ValueError:
                return (
                    f"column {col!r}: bad timestamp {v!r}; expected YYYY-MM-DD HH:MM:SS[.fffffff]"
                )
            return None

        i, why = _first_failure(values, check) or (0, f"column {col!r}: bad timestamps")
        raise TraceError(f"{table.path}: line {table.line_no[i]}: {why}")
    t_ns = (ts - ts[0]).astype(np.int64)
    start = ts[0].astype("datetime64[us]").item()
    return t_ns / 1e9, start


def _parse_numeric_time(table: _Table, col: str, scale_s: float) -> np.ndarray:
    values = table.columns[col]
    try:
        t = np.array(values, dtype=np.float64)
    except ValueError:
        t = None
    if t is None or not np.all(np.isfinite(t)):

        def check(v: str) -> str | None:
            try:
                x = float(v)
            except ValueError:
                return f"column {col!r}: {v!r} is not a number"
            return None if math.isfinite(x) else f"column {col!r}: {v!r} is not finite"

        i, why = _first_failure(values, check) or (0, f"column {col!r}: bad times")
        raise TraceError(f"{table.path}: line {table.line_no[i]}: {why}")
    return (t - t[0]) * scale_s


def _parse_strptime(table: _Table, col: str, fmt: str) -> tuple[np.ndarray, datetime]:
    values = table.columns[col]
    stamps: list[datetime] = []
    for i, v in enumerate(values):
        try:
            stamps.append(datetime.strptime(v.strip(), fmt))
        except ValueError:
            raise TraceError(
                f"{table.path}: line {table.line_no[i]}: column {col!r}: timestamp {v!r} "
                f"does not match format {fmt!r}"
            ) from None
    t0 = stamps[0]
    return np.array([(s - t0).total_seconds() for s in stamps], dtype=np.float64), t0


def _order(table: _Table, t_s: np.ndarray, on_unsorted: OnUnsorted) -> np.ndarray | None:
    """None when sorted; else the stable sorting permutation (or raise)."""
    back = np.flatnonzero(np.diff(t_s) < 0)
    if not back.size:
        return None
    if on_unsorted == "sort":
        return np.argsort(t_s, kind="stable")
    i = int(back[0]) + 1
    raise TraceError(
        f"{table.path}: line {table.line_no[i]}: arrival time goes back "
        f"{t_s[i - 1] - t_s[i]:.6f} s from line {table.line_no[i - 1]}; rows must be sorted "
        f"by time (sort the file, or pass --sort to `coolserve simulate` / `coolserve trace "
        f"stats`; on_unsorted='sort' in Python)"
    )


def read_csv(
    path: str | Path,
    time_column: str,
    context_column: str,
    generated_column: str,
    time_format: str = "iso",
    on_unsorted: OnUnsorted = "error",
) -> Trace:
    """Read a CSV trace with a header, mapping three columns by name (others are ignored).

    ``time_format``: ``"iso"`` (ISO 8601 date-time, e.g. ``2023-11-16 18:17:03.97996``),
    ``"seconds"`` or ``"milliseconds"`` (numbers on any origin), or a :func:`datetime.strptime`
    pattern such as ``"%d/%m/%Y %H:%M:%S"`` (slower: a Python call per row).
    """
    if on_unsorted not in ("error", "sort"):
        raise ValueError(f"on_unsorted must be 'error' or 'sort'; got {on_unsorted!r}")
    p = Path(path)
    table = _read_table(p, (time_column, context_column, generated_column))
    start: datetime | None = None
    if time_format == "iso":
        t_s, start = _parse_iso(table, time_column)
    elif time_format == "seconds":
        t_s = _parse_numeric_time(table, time_column, 1.0)
    elif time_format == "milliseconds":
        t_s = _parse_numeric_time(table, time_column, 1e-3)
    elif "%" in time_format:
        t_s, start = _parse_strptime(table, time_column, time_format)
    else:
        raise ValueError(
            f"time_format must be 'iso', 'seconds', 'milliseconds' or a strptime pattern; "
            f"got {time_format!r}"
        )
    ctx = _parse_tokens(table, context_column)
    gen = _parse_tokens(table, generated_column)
    perm = _order(table, t_s, on_unsorted)
    if perm is not None:
        t_s, ctx, gen = t_s[perm], ctx[perm], gen[perm]
        if start is not None:  # the origin moves to the earliest row
            start = start + timedelta(seconds=float(t_s[0]))
        t_s = t_s - t_s[0]
    return Trace(t_s, ctx, gen, source=str(p), start_timestamp=start)


def read_azure_csv(path: str | Path, on_unsorted: OnUnsorted = "error") -> Trace:
    """Read an Azure LLM inference trace (``TIMESTAMP,ContextTokens,GeneratedTokens``)."""
    return read_csv(path, *AZURE_COLUMNS, time_format="iso", on_unsorted=on_unsorted)


def write_azure_csv(trace: Trace, path: str | Path, start: datetime | None = None) -> None:
    """Write ``trace`` in the Azure format; times at 100 ns resolution (7 fractional digits).

    ``start``: wall-clock time of the trace origin (default: ``trace.start_timestamp``, else
    2024-01-01 00:00:00, a Monday, so a synthetic day's times of day are kept).
    """
    origin = start or trace.start_timestamp or datetime(2024, 1, 1)
    base = np.datetime64(origin, "ns")
    ts = base + np.floor(trace.arrival_s * 1e7).astype(np.int64).astype("timedelta64[100ns]")
    iso = np.datetime_as_string(ts.astype("datetime64[ns]"), unit="ns").tolist()
    rows = [
        f"{s[:10]} {s[11:27]},{c},{g}"
        for s, c, g in zip(
            iso, trace.context_tokens.tolist(), trace.generated_tokens.tolist(), strict=True
        )
    ]
    text = ",".join(AZURE_COLUMNS) + "\n" + "".join(r + "\n" for r in rows)
    Path(path).write_text(text)


# ---------------------------------------------------------------------------------------------
# Summary


def _percentiles(x: np.ndarray) -> dict[str, float]:
    if not x.size:
        return {"p50": math.nan, "p90": math.nan, "p99": math.nan, "mean": math.nan}
    p50, p90, p99 = np.percentile(x, [50, 90, 99])
    return {"p50": float(p50), "p90": float(p90), "p99": float(p99), "mean": float(x.mean())}


def summarize(trace: Trace, thresholds: ClassThresholds = DEFAULT_THRESHOLDS) -> dict[str, Any]:
    """Span, rates, token percentiles and S/M/L shares (Table III) of a trace, JSON-ready.

    The peak 1-minute rate is the largest count over whole 60 s windows from the origin, per
    60 s (the last, partial window is left out unless the trace is shorter than a minute: then
    its one window). Mean rates of a trace with no span (one timestamp) are NaN.
    """
    n = len(trace)
    span = trace.span_s
    minutes = aggregate(trace, 60.0)
    full = int(span // 60.0)
    counts = minutes.requests[:full] if full >= 1 else minutes.requests
    tok_min = (minutes.context_tokens + minutes.generated_tokens)[: max(full, 1)]
    window_s = 60.0
    codes = classify_tokens_array(trace.context_tokens, trace.generated_tokens, thresholds)
    share = np.bincount(codes, minlength=3) / n if n else np.full(3, math.nan)
    total = float(trace.total_tokens.sum())
    return {
        "source": trace.source,
        "start_timestamp": trace.start_timestamp.isoformat() if trace.start_timestamp else None,
        "requests": n,
        "span_s": span,
        "mean_rate_req_per_s": n / span if span > 0 else math.nan,
        "peak_1min_rate_req_per_s": float(counts.max()) / window_s if n else math.nan,
        "context_tokens": _percentiles(trace.context_tokens),
        "generated_tokens": _percentiles(trace.generated_tokens),
        "total_tokens_per_s": total / span if span > 0 else math.nan,
        "peak_1min_total_tokens_per_s": float(tok_min.max()) / window_s if n else math.nan,
        "class_shares": {"S": float(share[0]), "M": float(share[1]), "L": float(share[2])},
    }
