"""Speed of the simulated rack: 24 h of the default rack at a 1 s step, time-varying inputs.

Inputs: per-GPU power every second (diurnal envelope x per-GPU noise), supply temperature and
airflow set by a controller every ``--setpoint-period-s`` (default 30 s, the MPC/PID sample time),
servers switched every 30 min. Each simulated second runs ``ZonalRack.step`` and, as the daemon
does, ``ZonalRack.zones`` (return air for the cooling controller). Single-threaded BLAS.

    .venv/bin/python bench/plant_speed.py --json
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

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from simplant.params import PlantParams  # noqa: E402
from simplant.thermal import ZonalRack  # noqa: E402


def _inputs(rack: ZonalRack, seconds: int, setpoint_period_s: int, seed: int):
    rng = np.random.default_rng(seed)
    n, g = rack.n_servers, rack.gpus_per_server
    t = np.arange(seconds)
    envelope = 0.55 + 0.35 * np.sin(2 * np.pi * (t / 86400.0 - 0.3))  # diurnal load in [0.2, 0.9]
    noise = rng.uniform(0.8, 1.2, (seconds, n, g))
    power_w = 40.0 + 230.0 * envelope[:, None, None] * noise
    k = np.arange(seconds // setpoint_period_s + 1)
    supply_c = 22.0 + 3.0 * np.sin(k / 17.0) + rng.uniform(-0.5, 0.5, k.size)
    airflow_m3s = 2.0 + 0.8 * np.sin(k / 23.0) + rng.uniform(-0.1, 0.1, k.size)
    n_on = np.clip(np.round(2 + 8 * envelope[::1800] + 0.5), 1, n).astype(int)
    masks = [np.arange(n) < m for m in n_on]
    return power_w, supply_c, airflow_m3s, masks


def run(seconds: int, setpoint_period_s: int, with_zones: bool, seed: int = 0) -> dict:
    rack = ZonalRack(PlantParams())
    power_w, supply_c, airflow_m3s, masks = _inputs(rack, seconds, setpoint_period_s, seed)
    state = rack.initial_state()
    ret_sum = 0.0
    t0, c0 = time.perf_counter(), time.process_time()
    for s in range(seconds):
        k = s // setpoint_period_s
        on = masks[s // 1800]
        if with_zones:
            ret_sum += rack.zones(state, supply_c[k], airflow_m3s[k], on).return_c
        state = rack.step(state, supply_c[k], airflow_m3s[k], power_w[s], on, 1.0)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0
    if not np.all(np.isfinite(state.gpu_c)):
        raise RuntimeError("simulation diverged")
    return {
        "sim_seconds": seconds,
        "wall_s": wall,
        "sim_seconds_per_wall_second": seconds / wall,
        "us_per_step": wall / seconds * 1e6,
        "cpu_s": cpu,
        "sim_seconds_per_cpu_second": seconds / cpu if cpu > 0 else float("inf"),
        "final_gpu_max_c": float(state.gpu_c.max()),
        "mean_return_c": ret_sum / seconds if with_zones else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=24.0)
    ap.add_argument("--setpoint-period-s", type=int, default=30)
    ap.add_argument("--json", action="store_true", help="print one JSON object as the last line")
    args = ap.parse_args()
    if not (math.isfinite(args.hours) and args.hours * 3600 >= 1):
        ap.error(f"--hours must be finite and cover one 1-s step at least, got {args.hours}")
    if args.setpoint_period_s < 1:
        ap.error(f"--setpoint-period-s must be >= 1, got {args.setpoint_period_s}")
    seconds = int(args.hours * 3600)
    main_run = run(seconds, args.setpoint_period_s, with_zones=True)
    step_only = run(seconds, args.setpoint_period_s, with_zones=False)
    # Worst case: the airflow (hence the zone operator) changes every second.
    worst = run(min(seconds, 6 * 3600), 1, with_zones=True)
    out = {
        "sim_seconds_per_wall_second": main_run["sim_seconds_per_wall_second"],
        "sim_seconds_per_cpu_second": main_run["sim_seconds_per_cpu_second"],
        "target": 20000.0,
        "meets_target": main_run["sim_seconds_per_wall_second"] >= 20000.0,
        "sim_hours": args.hours,
        "dt_s": 1.0,
        "n_servers": 10,
        "gpus_per_server": 8,
        "setpoint_period_s": args.setpoint_period_s,
        "step_and_zones": main_run,
        "step_only": step_only,
        "airflow_changing_every_second": worst,
    }
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
