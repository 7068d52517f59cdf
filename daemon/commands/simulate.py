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
    p.add_argument("--hours", type=float, default=24.0, help="simulated hours (default 24)")
    p.add_argument("--trace", metavar="FILE", help="Azure-format CSV trace to replay instead")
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
        default=0.6,
        help="synthetic day: peak demand as a share of the rack's TP8 capacity",
    )
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: cores)")
    p.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    p.add_argument("--quiet", action="store_true", help="no progress bar or table")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from daemon.cli import CommandError, print_json
    from daemon.config import load_config
    from daemon.sim.compare import (
        Workload,
        default_workload,
        load_profile_for,
        resolve_policies,
        run_policies,
        summarize,
    )

    t0 = time.perf_counter()
    cfg = load_config(args.config)
    profile = load_profile_for(cfg)
    names = (
        list(ALL_NAMES)
        if args.policies == "all"
        else [n.strip() for n in args.policies.split(",") if n.strip()]
    )
    bad = [n for n in names if n not in ALL_NAMES]
    if bad or not names:
        raise CommandError(
            f"unknown policy {', '.join(bad) or '(none)'}; choose from {', '.join(ALL_NAMES)}"
        )
    if not args.hours > 0:
        raise CommandError("--hours must be > 0")
    if args.trace:
        from simplant.traces import TraceError, read_azure_csv

        try:
            trace = read_azure_csv(args.trace)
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
        work = default_workload(cfg, profile, args.hours, args.seed, args.peak_frac)
    from daemon.classify.confusion import measured_confusion

    confusion = measured_confusion(cfg.classifier)
    policies = resolve_policies(names, cfg, profile, work.trace)
    log_dir = None
    if args.report:
        import os

        os.makedirs(args.report, exist_ok=True)
        log_dir = args.report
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
    summary["wall_s"] = time.perf_counter() - t0  # simulation time; rewritten after the report
    if args.report:
        from daemon.sim.report import write_report

        write_report(args.report, cfg, results, summary, profile)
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
