"""Decision times of the pure controllers, side by side in one run.

Prints ``dvfs_fast_p50_us``, ``dvfs_fast_p99_us``, ``dvfs_milp_p50_ms``, ``tp_milp_p50_ms``,
``tp_milp_p99_ms``, ``mpc_step_p50_ms``, ``mpc_step_p99_ms`` (and a few extras) as one JSON
object on the last line with ``--json``. Targets: DVFS fast path p99 <= 50 us, TP MILP p99 <= 1 s,
MPC step (10-server rack) p99 <= 200 ms.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from adapters.gpu.sim import v100_graphics_clocks_mhz
from daemon.config import load_config
from daemon.controllers.clock_map import build_clock_map
from daemon.controllers.dvfs import decide_clock_milp
from daemon.controllers.tp_select import modes_from_profile, select_tp
from daemon.job_classes import CLASSES
from daemon.profile import load_default_profile


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def bench_dvfs(n: int, n_milp: int, rng: np.random.Generator) -> dict[str, float]:
    prof = load_default_profile()
    cmap = build_clock_map(prof.clocks_mhz, v100_graphics_clocks_mhz())
    tables = []
    for tp in prof.tps:
        for c in CLASSES:
            t = prof.dvfs_table(tp, c)
            tables.append(
                (cmap.dvfs_table(t.latency_s, t.power_w, t.temp_c), prof.latency_bound_s[c])
            )
    offsets = rng.uniform(-5, 10, n)
    picks = rng.integers(0, len(tables), n)
    fast = []
    clock = time.perf_counter_ns
    for i in range(n):
        table, bound = tables[picks[i]]
        off = float(offsets[i])
        t0 = clock()
        table.decide(bound, 55.0, off)
        fast.append((clock() - t0) / 1e3)
    milp = []
    for i in range(n_milp):
        table, bound = tables[picks[i]]
        t0 = time.perf_counter()
        decide_clock_milp(
            table.clocks_mhz,
            table.latency_s,
            table.power_w,
            table.temp_c,
            latency_max_s=bound,
            temp_max_c=55.0,
            temp_offset_c=float(offsets[i]),
        )
        milp.append((time.perf_counter() - t0) * 1e3)
    return {
        "dvfs_fast_p50_us": _pct(fast, 50),
        "dvfs_fast_p99_us": _pct(fast, 99),
        "dvfs_milp_p50_ms": _pct(milp, 50),
        "dvfs_milp_p99_ms": _pct(milp, 99),
    }


def bench_tp(n: int, rng: np.random.Generator) -> dict[str, float]:
    cfg = load_config(environ={})
    prof = load_default_profile()
    modes = modes_from_profile(prof, tps=cfg.tp.modes)
    cap8 = prof.pool(8).capacity_tokens_per_s * cfg.tp.window_s
    times = []
    for _ in range(n):
        demand = float(rng.uniform(0.05, 9.0)) * cap8
        budget = int(rng.integers(1, 11)) * 8
        t0 = time.perf_counter()
        select_tp(demand, modes, budget, window_s=cfg.tp.window_s, solver=cfg.tp.solver)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"tp_milp_p50_ms": _pct(times, 50), "tp_milp_p99_ms": _pct(times, 99)}


def bench_mpc(n: int, rng: np.random.Generator) -> dict[str, float]:
    from daemon.controllers.mpc import CoolingMpc
    from simplant.thermal import ZonalRack

    cfg = load_config(environ={})
    r = cfg.plant.rack
    plant = ZonalRack(cfg.plant)
    model = ZonalRack(cfg.plant)
    mpc = CoolingMpc(model, cfg.limits, cfg.mpc)
    state = plant.initial_state()
    on = np.ones(r.n_servers, dtype=bool)
    u = (cfg.limits.supply_min_c, cfg.limits.airflow_max_m3s)
    times = []
    for _ in range(n):
        p = rng.uniform(60, 220) * np.ones((r.n_servers, r.gpus_per_server))
        state = plant.step(state, u[0], u[1], p, on, cfg.mpc.sample_s)
        t0 = time.perf_counter()
        d = mpc.decide(state, p, on, u)
        times.append((time.perf_counter() - t0) * 1e3)
        u = (d.supply_c, d.airflow_m3s)
    return {"mpc_step_p50_ms": _pct(times, 50), "mpc_step_p99_ms": _pct(times, 99)}


def main() -> int:
    from daemon.highs_banner import silence_highs_banner

    silence_highs_banner()  # HiGHS's banner would come before the JSON line
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--n", type=int, default=20000, help="DVFS fast-path decisions")
    ap.add_argument("--n-milp", type=int, default=100, help="DVFS MILP solves")
    ap.add_argument("--n-tp", type=int, default=100, help="TP MILP solves")
    ap.add_argument("--n-mpc", type=int, default=100, help="MPC steps")
    args = ap.parse_args()
    for flag in ("n", "n_milp", "n_tp", "n_mpc"):
        if getattr(args, flag) < 1:
            ap.error(f"--{flag.replace('_', '-')} must be >= 1, got {getattr(args, flag)}")
    rng = np.random.default_rng(0)
    out: dict[str, float] = {}
    out.update(bench_dvfs(args.n, args.n_milp, rng))
    out.update(bench_tp(args.n_tp, rng))
    out.update(bench_mpc(args.n_mpc, rng))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>20}: {v:10.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
