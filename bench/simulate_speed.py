"""Speed of the dry run: ``coolserve simulate`` on the default workload, policy by policy.

Runs what ``coolserve simulate --hours H`` runs (default synthetic day, measured classifier
confusion, the daemon on the simulated rack in virtual time) for each policy in turn, one
process, single-threaded BLAS/torch, and reports wall and CPU seconds per policy. Issue 4's
target: a 24 h day in <= 30 s wall per policy on the 2-core dev machine (idle).

    .venv/bin/python bench/simulate_speed.py --hours 24 --json
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

TARGET_WALL_S_PER_DAY = 30.0


def main(argv: list[str] | None = None) -> int:
    from daemon.highs_banner import silence_highs_banner

    silence_highs_banner()  # HiGHS's banner would come before the JSON line
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--hours", type=float, default=24.0, help="simulated hours (default 24)")
    ap.add_argument("--policies", default="baseline,coolserve", help="comma-separated names")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line")
    args = ap.parse_args(argv)
    if not (math.isfinite(args.hours) and args.hours > 0):
        ap.error("--hours must be a finite number > 0")
    from daemon.core.policy import ALL_NAMES

    names = [n.strip() for n in args.policies.split(",") if n.strip()]
    bad = [n for n in names if n not in ALL_NAMES]
    if bad or not names:
        ap.error(
            f"--policies: unknown policy {', '.join(bad) or '(none)'}; "
            f"choose from {', '.join(ALL_NAMES)}"
        )

    from daemon.classify.confusion import measured_confusion
    from daemon.config import load_config
    from daemon.profile import profile_for_config
    from daemon.sim.compare import default_workload, resolve_policies
    from daemon.sim.run import SimOptions, run_policy

    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass

    cfg = load_config(environ={})
    profile = profile_for_config(cfg)
    t_setup = time.perf_counter()
    work = default_workload(cfg, profile, args.hours, args.seed)
    confusion = measured_confusion(cfg.classifier)
    policies = resolve_policies(names, cfg, profile, work.trace)
    setup_s = time.perf_counter() - t_setup
    wall: dict[str, float] = {}
    cpu: dict[str, float] = {}
    metrics: dict[str, dict[str, float]] = {}
    for p in policies:
        opts = SimOptions(seed=args.seed, confusion=confusion, history=work.history)
        t0, c0 = time.perf_counter(), time.process_time()
        res = run_policy(cfg, p, work.trace, opts, profile)
        wall[p.name] = time.perf_counter() - t0
        cpu[p.name] = time.process_time() - c0
        m = res.metrics
        metrics[p.name] = {
            k: m[k]
            for k in ("compute_energy_wh", "cooling_energy_wh", "slo_attainment", "latency_p99_s")
        }
        if not args.json:
            print(f"{p.name:12s} wall {wall[p.name]:7.1f} s  cpu {cpu[p.name]:7.1f} s", flush=True)
    total = sum(wall.values())
    sim_s = args.hours * 3600.0
    scale = 24.0 / args.hours
    out = {
        "sim_hours": args.hours,
        "wall_s": total,
        "sim_seconds_per_wall_second": sim_s * len(wall) / total if total > 0 else float("inf"),
        "per_policy_wall_s": wall,
        "per_policy_cpu_s": cpu,
        "per_policy_wall_s_per_day": {k: v * scale for k, v in wall.items()},
        "target_wall_s_per_day": TARGET_WALL_S_PER_DAY,
        "meets_target": all(v * scale <= TARGET_WALL_S_PER_DAY for v in wall.values()),
        "requests": len(work.trace),
        "workload_setup_s": setup_s,
        "load_avg_1m": os.getloadavg()[0],
        "metrics": metrics,
    }
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
