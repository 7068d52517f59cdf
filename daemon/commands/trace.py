"""``coolserve trace stats|synth``: summarize a request trace or write the synthetic day."""

from __future__ import annotations

import argparse
import math
from typing import Any

from simplant.traces import Trace, TraceError, read_azure_csv, read_csv, summarize, write_azure_csv
from simplant.workload import MIXES, synthetic_day


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("trace", help="summarize a request trace or write a synthetic one")
    tsub = p.add_subparsers(dest="trace_action", metavar="ACTION")
    tsub.required = True

    st = tsub.add_parser(
        "stats", help="span, rates, token percentiles and S/M/L shares of a trace file"
    )
    st.add_argument("file", nargs="?", metavar="FILE", help="trace CSV file")
    st.add_argument("--format", choices=["azure", "csv"], default="azure")
    st.add_argument("--time-col", default="TIMESTAMP")
    st.add_argument("--context-col", default="ContextTokens")
    st.add_argument("--generated-col", default="GeneratedTokens")
    st.add_argument(
        "--time-format",
        default="iso",
        help="iso, seconds, milliseconds or a strptime pattern (with --format csv)",
    )
    st.add_argument(
        "--sort", action="store_true", help="sort unsorted rows by time instead of rejecting them"
    )
    st.add_argument(
        "--synthetic", action="store_true", help="summarize the built-in synthetic day instead"
    )
    _synth_args(st)
    st.add_argument("--json", action="store_true", help="print one JSON object")
    st.set_defaults(func=run_stats)

    sy = tsub.add_parser("synth", help="write the built-in synthetic workload as an Azure CSV")
    _synth_args(sy)
    sy.add_argument("--out", required=True, metavar="FILE.csv")
    sy.add_argument("--json", action="store_true", help="print a summary as one JSON object")
    sy.set_defaults(func=run_synth)


# the column mapping of --format csv, and its defaults (refused with --format azure)
_CSV_ONLY = {
    "time_col": "TIMESTAMP",
    "context_col": "ContextTokens",
    "generated_col": "GeneratedTokens",
    "time_format": "iso",
}


def _synth_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--hours", type=float, default=24.0)
    p.add_argument(
        "--peak-tokens-per-s",
        type=float,
        default=20_000.0,
        help="expected total tokens/s of the busiest 30-minute slot (default 20000)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mix", choices=list(MIXES), default="azure-2023")
    p.add_argument("--envelope", choices=["m-small", "flat"], default="m-small")
    p.add_argument("--start-hour", type=float, default=0.0, help="time of day of the start (h)")


def check_hours_and_seed(args: argparse.Namespace) -> None:
    """``--hours`` in (0, MAX_HOURS] and ``--seed`` >= 0 (a synthetic day's), naming the flag."""
    from daemon.cli import CommandError
    from simplant.workload import MAX_HOURS

    if not 0 < args.hours <= MAX_HOURS:
        raise CommandError(f"--hours must be > 0 and at most {MAX_HOURS:g}; got {args.hours:g}")
    if args.seed < 0:
        raise CommandError(f"--seed must be >= 0; got {args.seed}")


def _synth(args: argparse.Namespace) -> Trace:
    from daemon.cli import CommandError

    check_hours_and_seed(args)
    if not 0 < args.peak_tokens_per_s < math.inf:
        raise CommandError(f"--peak-tokens-per-s must be > 0; got {args.peak_tokens_per_s:g}")
    if not math.isfinite(args.start_hour):
        raise CommandError(f"--start-hour must be finite; got {args.start_hour:g}")
    try:
        return synthetic_day(
            hours=args.hours,
            peak_total_tokens_per_s=args.peak_tokens_per_s,
            seed=args.seed,
            envelope=args.envelope,
            mix=args.mix,
            start_tod_h=args.start_hour,
        )
    except ValueError as e:
        raise CommandError(str(e)) from None


def _load(args: argparse.Namespace) -> Trace:
    from daemon.cli import CommandError

    if args.synthetic == bool(args.file):
        raise CommandError("trace stats needs exactly one of FILE or --synthetic")
    if args.synthetic:
        return _synth(args)
    order = "sort" if args.sort else "error"
    if args.format == "azure":
        given = [
            f"--{k.replace('_', '-')}"
            for k, default in _CSV_ONLY.items()
            if getattr(args, k) != default
        ]
        if given:
            raise CommandError(
                f"{', '.join(given)} apply with --format csv (the Azure format has fixed "
                "columns and ISO timestamps)"
            )
    try:
        if args.format == "azure":
            return read_azure_csv(args.file, on_unsorted=order)
        return read_csv(
            args.file,
            args.time_col,
            args.context_col,
            args.generated_col,
            time_format=args.time_format,
            on_unsorted=order,
        )
    except (TraceError, ValueError) as e:
        raise CommandError(str(e)) from None


def _clean(obj: Any) -> Any:
    """NaN -> None so the JSON is standard."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _num(v: float | None, spec: str) -> str:
    """``v`` formatted, or n/a for a value the trace does not define (None after _clean)."""
    return "n/a" if v is None else format(v, spec)


def _print_text(s: dict[str, Any]) -> None:
    print(f"source      {s['source']}")
    print(f"requests    {s['requests']}  over {s['span_s']:.1f} s")
    print(
        f"rate        mean {_num(s['mean_rate_req_per_s'], '.3f')} req/s, "
        f"peak 1-min {_num(s['peak_1min_rate_req_per_s'], '.3f')} req/s"
    )
    print(
        f"tokens/s    mean {_num(s['total_tokens_per_s'], '.1f')}, "
        f"peak 1-min {_num(s['peak_1min_total_tokens_per_s'], '.1f')}"
    )
    for k in ("context_tokens", "generated_tokens"):
        q = s[k]
        print(
            f"{k:<17} p50 {_num(q['p50'], '.0f')}  p90 {_num(q['p90'], '.0f')}  "
            f"p99 {_num(q['p99'], '.0f')}"
        )
    c = s["class_shares"]
    print(f"classes     S {_num(c['S'], '.3f')}  M {_num(c['M'], '.3f')}  L {_num(c['L'], '.3f')}")


def run_stats(args: argparse.Namespace) -> int:
    from daemon.cli import print_json
    from daemon.config import load_config

    cfg = load_config(args.config)
    s = _clean(summarize(_load(args), cfg.classes))
    if args.json:
        print_json(s)
    else:
        _print_text(s)
    return 0


def run_synth(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError, print_json

    trace = _synth(args)
    try:
        write_azure_csv(trace, args.out)
    except OSError as e:
        raise CommandError(f"cannot write {args.out}: {e.strerror}") from None
    summary = {"out": args.out, "requests": len(trace), "span_s": trace.span_s}
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {summary['requests']} requests over {summary['span_s']:.1f} s to {args.out}")
    return 0
