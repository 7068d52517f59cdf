"""``coolserve simulate``: a dry run of the daemon on the built-in simulated rack."""

from __future__ import annotations

import argparse
import sys
import time

from daemon.core.policy import ALL_NAMES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="replay a workload through the simulated rack under several policies",
        description="Replay a day (default: the built-in synthetic diurnal workload) through "
        "the simulated rack under each policy, from the same initial state and workload.",
    )
    p.add_argument(
        "--hours",
        type=float,
        default=24.0,
        help="simulated hours (default 24, at most 744); with --trace: at most this much of the "
        "trace, from its first request (the run covers the trace's span when it is shorter)",
    )
    p.add_argument("--trace", metavar="FILE", help="Azure-format CSV trace to replay instead")
    p.add_argument(
        "--sort", action="store_true", help="--trace: sort unsorted rows by time (else refused)"
    )
    p.add_argument(
        "--policies",
        default="baseline,coolserve",
        help=f"comma-separated, from: {', '.join(ALL_NAMES)}, or 'all'",
    )
    p.add_argument("--report", metavar="DIR", help="write an HTML report (+ PNGs, CSV) here")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--peak-frac",
        type=float,
        default=None,
        help="synthetic day: peak demand as a share of the rack's capacity (servers x a server's "
        "TP8 pools, else its best whole-server mix of tp.modes; default 0.6; not with --trace)",
    )
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: cores)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> None:
    """Refuse flag values the run cannot use, naming the flag (before any work)."""
    from daemon.cli import CommandError
    from daemon.commands.trace import check_hours_and_seed

    check_hours_and_seed(args)
    if args.workers is not None and args.workers < 1:
        raise CommandError(f"--workers must be >= 1; got {args.workers}")
    if args.peak_frac is not None:
        if args.trace:
            raise CommandError("--peak-frac sets the synthetic day's load; not with --trace")
        if not 0 < args.peak_frac <= 10:
            raise CommandError(f"--peak-frac must be > 0 and at most 10; got {args.peak_frac:g}")
    if args.sort and not args.trace:
        raise CommandError("--sort applies with --trace")


def _report_dir(path: str) -> str:
    """Create the report directory and prove it writable; CommandError naming why not."""
    import os
    import tempfile

    from daemon.cli import CommandError

    if os.path.exists(path) and not os.path.isdir(path):
        raise CommandError(f"--report {path}: is a file, not a directory")
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as e:
        why = e.strerror or str(e)
        raise CommandError(f"--report {path}: cannot write there: {why}") from None
    return path


def run(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError, print_json
    from daemon.config import load_config
    from daemon.profile import profile_for_config
    from daemon.sim.compare import (
        Workload,
        default_workload,
        resolve_policies,
        run_policies,
        summarize,
    )

    t0 = time.perf_counter()
    cfg = load_config(args.config)
    profile = profile_for_config(cfg)
    names = (
        list(ALL_NAMES)
        if args.policies == "all"
        else list(dict.fromkeys(n.strip() for n in args.policies.split(",") if n.strip()))
    )  # a name given twice runs once
    bad = [n for n in names if n not in ALL_NAMES]
    if bad or not names:
        raise CommandError(
            f"unknown policy {', '.join(bad) or '(none)'}; choose from {', '.join(ALL_NAMES)}"
        )
    _check_args(args)
    log_dir = _report_dir(args.report) if args.report else None  # before minutes of work
    if args.trace:
        from simplant.traces import TraceError, read_azure_csv

        try:
            trace = read_azure_csv(args.trace, on_unsorted="sort" if args.sort else "error")
        except (OSError, TraceError) as e:
            raise CommandError(str(e)) from None
        if args.hours:
            keep = trace.arrival_s < args.hours * 3600.0
            if not keep.all():
                from simplant.traces import Trace

                trace = Trace(
                    trace.arrival_s[keep],
                    trace.context_tokens[keep],
                    trace.generated_tokens[keep],
                    source=trace.source,
                )
        work = Workload(trace, None, trace.source)
    else:
        peak_frac = 0.6 if args.peak_frac is None else args.peak_frac
        work = default_workload(cfg, profile, args.hours, args.seed, peak_frac)
    from daemon.classify.confusion import measured_confusion

    confusion = measured_confusion(cfg.classifier)
    policies = resolve_policies(names, cfg, profile, work.trace)
    results = run_policies(
        cfg,
        policies,
        work,
        seed=args.seed,
        confusion=confusion,
        workers=args.workers,
        progress=not args.quiet and sys.stderr.isatty(),
        log_dir=log_dir,
    )
    r = cfg.plant.rack
    summary = summarize(results, r.n_servers * r.gpus_per_server)
    summary["workload"] = {"source": work.description, "requests": len(work.trace)}
    summary["policy_definitions"] = {p.name: _describe(p) for p in policies}
    # seconds from the command's start to the report (config, workload, policies); the HTML
    # report shows this one, and wall_s below adds the writing of the report
    summary["wall_s_simulation"] = time.perf_counter() - t0
    if args.report:
        from daemon.sim.report import write_report

        try:
            write_report(args.report, cfg, results, summary, profile)
        except OSError as e:
            raise CommandError(f"--report {args.report}: cannot write the report: {e}") from None
        summary["report"] = args.report
    summary["wall_s"] = time.perf_counter() - t0
    if not args.quiet and not args.json:
        _print_table(summary)
    if args.json:
        print_json(summary)
    return 0


def _describe(p) -> dict:
    d = {k: v for k, v in p.__dict__.items() if k != "name" and v is not None}
    if "static_pools_per_server" in d and p.tp != "static":
        d.pop("static_pools_per_server")
    return d


def _print_table(s: dict) -> None:
    nan = float("nan")
    cols = [
        "compute_energy_wh",
        "cooling_energy_wh",
        "mean_gpu_temp_c",
        "max_gpu_temp_c",
        "latency_p50_s",
        "latency_p99_s",
        "latency_p50_short_prompt_s",
        "latency_p50_long_prompt_s",
        "slo_attainment",
        "thermal_violations",
        "dropped_requests",
    ]
    names = list(s["policies"])
    print(f"{'metric':<28}" + "".join(f"{n:>14}" for n in names))
    for c in cols:
        print(f"{c:<28}" + "".join(f"{s['policies'][n].get(c, nan):>14.4g}" for n in names))
    for n, sv in s.get("savings_vs_baseline", {}).items():
        if isinstance(sv, dict):
            print(f"savings vs baseline [{n}]: " + ", ".join(f"{k} {v:.1f}" for k, v in sv.items()))
    print(f"wall {s['wall_s']:.1f} s")
