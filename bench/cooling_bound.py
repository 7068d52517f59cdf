"""How much cooling energy can any controller save against the PID baseline at steady load?

At a fixed rack load (every GPU at ``--gpu-power-w``, all servers on), a grid over the RCU
supply temperature and airflow finds, in the steady state of the zonal model
(``simplant.thermal.ZonalRack.steady_state``), the cheapest setpoint whose hottest cold zone
stays at or below each inlet bound. The PID baseline's point is its fixed airflow
(``pid.fixed_airflow_m3s``) with the supply that brings the return air to its setpoint
(``pid.return_setpoint_c``), capped at ``limits.cold_max_c`` - ``pid.inlet_margin_c`` as the
PID's output is. The ratio bounds the saving of any cooling controller that holds the MPC's
inlet margin (``mpc.temp_margin_c``) at that load; the hard-limit row drops the margin.
Default load: the baseline day's mean GPU power (150.3 W, ``coolserve simulate``).

    .venv/bin/python bench/cooling_bound.py --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _pid_supply(rack, cfg, power_w: float) -> float:
    """The PID's steady supply (deg C): return air at its setpoint, within its output range."""
    pid, lim = cfg.pid, cfg.limits
    lo, hi = lim.supply_min_c, lim.cold_max_c - pid.inlet_margin_c
    air = pid.fixed_airflow_m3s
    if rack.steady_state(hi, air, power_w).return_c <= pid.return_setpoint_c:
        return hi  # return below the setpoint even at the warmest allowed supply: saturated
    for _ in range(50):  # return rises with supply: bisection
        mid = 0.5 * (lo + hi)
        if rack.steady_state(mid, air, power_w).return_c <= pid.return_setpoint_c:
            lo = mid
        else:
            hi = mid
    return lo


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gpu-power-w", type=float, default=150.3)
    ap.add_argument("--supply-step-c", type=float, default=0.1)
    ap.add_argument("--airflow-step-m3s", type=float, default=0.02)
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line")
    args = ap.parse_args(argv)
    from daemon.config import config_from_mapping
    from simplant.thermal import ZonalRack

    cfg = config_from_mapping({})
    lim = cfg.limits
    rack = ZonalRack(cfg.plant)
    t0 = time.monotonic()
    p = args.gpu_power_w
    pid_air = cfg.pid.fixed_airflow_m3s
    pid_sup = _pid_supply(rack, cfg, p)
    pid_ss = rack.steady_state(pid_sup, pid_air, p)
    pid_w = pid_ss.cooling_power_w
    margin = cfg.mpc.temp_margin_c
    sup = np.arange(lim.supply_min_c, lim.supply_max_c + 1e-9, args.supply_step_c)
    air = np.arange(lim.airflow_min_m3s, lim.airflow_max_m3s + 1e-9, args.airflow_step_m3s)
    grid = [(s, a, rack.steady_state(float(s), float(a), p)) for a in air for s in sup]
    bounds = []
    for cold in (lim.cold_max_c - margin, lim.cold_max_c):
        ok = [(g.cooling_power_w, s, a) for s, a, g in grid if g.cold_c.max() <= cold]
        w, s, a = min(ok)
        bounds.append(
            {
                "cold_bound_c": cold,
                "supply_c": round(float(s), 3),
                "airflow_m3s": round(float(a), 3),
                "cooling_w": float(w),
                "saving_vs_pid_pct": 100.0 * (1.0 - w / pid_w),
            }
        )
    result = {
        "gpu_power_w": p,
        "pid": {
            "supply_c": pid_sup,
            "airflow_m3s": pid_air,
            "cooling_w": pid_w,
            "return_c": pid_ss.return_c,
            "cold_max_c": float(pid_ss.cold_c.max()),
        },
        "best": bounds,
        "max_saving_vs_pid_pct": bounds[0]["saving_vs_pid_pct"],
        "max_saving_at_hard_limit_pct": bounds[1]["saving_vs_pid_pct"],
        "grid_points": len(grid),
        "wall_s": time.monotonic() - t0,
    }
    if not args.json:
        for b in bounds:
            print(
                f"cold <= {b['cold_bound_c']:.1f} C: {b['supply_c']:.1f} C / {b['airflow_m3s']:.2f}"
                f" m3/s, {b['cooling_w']:.0f} W = {b['saving_vs_pid_pct']:.1f} % below the PID's "
                f"{pid_w:.0f} W"
            )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
