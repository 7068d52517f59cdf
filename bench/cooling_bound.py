"""How much cooling energy can any controller save against the PID baseline at steady load?

At a fixed rack load (every GPU at ``--gpu-power-w``, all servers on), a grid over the RCU
supply temperature and airflow finds, in the steady state of the zonal model
(``simplant.thermal.ZonalRack.steady_state``), the cheapest setpoint whose hottest cold zone
stays at or below each inlet bound. The PID baseline's point is its fixed airflow
(``pid.fixed_airflow_m3s``) with the supply that brings the return air to its setpoint
(``pid.return_setpoint_c``), capped at ``limits.cold_max_c`` - ``pid.inlet_margin_c`` as the
PID's output is. The ratio bounds the saving of any cooling controller that holds the MPC's
inlet margin (``mpc.temp_margin_c``) at that load; a second row lets the cold zones reach the
PID's own hottest cold zone (equal inlet safety), the hard-limit row drops the margin.
Default load: the baseline day's mean GPU power (150.3 W, ``coolserve simulate``).

``--along POLICY`` instead runs that policy through the default day (``coolserve simulate``'s
workload and seed) and, at every ``--stride``-th 30-s sample, finds the cheapest steady-state
setpoint for the GPU powers and powered-on servers of that moment (coarse grid, then a 10x finer
one around its best point) under every limit less the MPC's margin (cold zones, return air and
every powered-on GPU; no GPU operating target), with the cold zones up to the policy's own
hottest cold zone of the day (equal inlet safety), and without the margin. Compared with the
policy's own cooling power at the same samples, it bounds what any cooling controller could save
under that IT power: ``--along coolserve-pid`` is the MPC-vs-PID comparison inside the hierarchy.

    .venv/bin/python bench/cooling_bound.py --json
    .venv/bin/python bench/cooling_bound.py --along coolserve-pid --json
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


def _cheapest_w(rack, lim, power_w, on, cold_c: float, margin_c: float, coarse) -> float:
    """Cheapest steady-state cooling power (W) with the powered-on servers' cold zones <= cold_c
    and their GPUs and the return air <= their limits less margin_c; inf if no grid point is.
    A coarse grid, then a 10x finer one around its best point."""

    def ok_w(s: float, a: float) -> float:
        g = rack.steady_state(s, a, power_w, on)
        if (
            g.cold_c[on].max() <= cold_c
            and g.gpu_c[on].max() <= lim.gpu_max_c - margin_c
            and g.return_c <= lim.return_max_c - margin_c
        ):
            return float(g.cooling_power_w)
        return float("inf")

    sup, air = coarse
    best = min((ok_w(float(s), float(a)), float(s), float(a)) for a in air for s in sup)
    if not np.isfinite(best[0]):
        return best[0]
    ds, da = sup[1] - sup[0], air[1] - air[0]
    fs = np.clip(best[1] + np.linspace(-ds, ds, 21), sup[0], sup[-1])
    fa = np.clip(best[2] + np.linspace(-da, da, 21), air[0], air[-1])
    return min(best[0], min(ok_w(float(s), float(a)) for a in fa for s in fs))


def _along(args) -> dict:
    """The per-sample steady-state bound along one policy's simulated day."""
    from daemon.classify.confusion import measured_confusion
    from daemon.config import config_from_mapping
    from daemon.sim.compare import default_workload, load_profile_for, resolve_policies
    from daemon.sim.run import SimOptions, run_policy
    from simplant.thermal import ZonalRack

    cfg = config_from_mapping({})
    lim, margin = cfg.limits, cfg.mpc.temp_margin_c
    profile = load_profile_for(cfg)
    work = default_workload(cfg, profile, args.hours, args.seed)
    (policy,) = resolve_policies([args.along], cfg, profile, work.trace)
    seen: list[tuple[np.ndarray, np.ndarray, float]] = []
    count = [0]

    def record(world) -> None:
        if count[0] % args.stride == 0:
            n, g = world.n_servers, world.gpus_per_server
            p = world.gpu_power_w.reshape(n, g).copy()
            seen.append((p, world.server_on.copy(), float(world.cooling_power_w)))
        count[0] += 1

    t0 = time.monotonic()
    opts = SimOptions(
        seed=args.seed,
        confusion=measured_confusion(cfg.classifier),
        history=work.history,
        on_sample=record,
    )
    res = run_policy(cfg, policy, work.trace, opts, profile)
    sim_s = time.monotonic() - t0
    peak_cold_c = max(s.max_cold_c for s in res.samples)
    rack = ZonalRack(cfg.plant)
    coarse = (
        np.arange(lim.supply_min_c, lim.supply_max_c + 1e-9, args.supply_step_c),
        np.arange(lim.airflow_min_m3s, lim.airflow_max_m3s + 1e-9, args.airflow_step_m3s),
    )
    own = np.array([c for _, _, c in seen])
    rows = {}
    for label, cold_c, margin_c in (
        ("margin", lim.cold_max_c - margin, margin),
        ("policy_peak_cold", peak_cold_c, margin),
        ("hard_limit", lim.cold_max_c, 0.0),
    ):
        best = np.array(
            [_cheapest_w(rack, lim, p, on, cold_c, margin_c, coarse) for p, on, _ in seen]
        )
        ok = np.isfinite(best)
        rows[label] = {
            "cold_bound_c": cold_c,
            "infeasible_samples": int((~ok).sum()),
            "mean_cooling_w": float(best[ok].mean()),
            "max_saving_pct": 100.0 * (1.0 - best[ok].sum() / own[ok].sum()),
        }
    return {
        "along": args.along,
        "samples": len(seen),
        "stride": args.stride,
        "policy_cooling_kwh": res.metrics["cooling_energy_wh"] / 1e3,
        "policy_mean_cooling_w_at_samples": float(own.mean()),
        "policy_mean_gpu_temp_c": res.metrics["mean_gpu_temp_c"],
        "policy_peak_cold_c": peak_cold_c,
        "bound": rows,
        "max_saving_vs_policy_pct": rows["margin"]["max_saving_pct"],
        "max_saving_at_policy_peak_cold_pct": rows["policy_peak_cold"]["max_saving_pct"],
        "max_saving_at_hard_limit_pct": rows["hard_limit"]["max_saving_pct"],
        "sim_s": sim_s,
        "wall_s": time.monotonic() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gpu-power-w", type=float, default=150.3)
    ap.add_argument("--supply-step-c", type=float, default=None, help="0.1 (0.25 with --along)")
    ap.add_argument("--airflow-step-m3s", type=float, default=None, help="0.02 (0.05, --along)")
    ap.add_argument("--along", default=None, help="policy whose simulated day to bound")
    ap.add_argument("--stride", type=int, default=8, help="--along: every n-th 30-s sample")
    ap.add_argument("--hours", type=float, default=24.0, help="--along: simulated hours")
    ap.add_argument("--seed", type=int, default=0, help="--along: workload seed")
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line")
    args = ap.parse_args(argv)
    if args.along is not None:
        args.supply_step_c = args.supply_step_c or 0.25
        args.airflow_step_m3s = args.airflow_step_m3s or 0.05
        result = _along(args)
        if not args.json:
            for label, b in result["bound"].items():
                print(
                    f"{label}: {b['mean_cooling_w']:.0f} W mean, {b['max_saving_pct']:.1f} % below"
                    f" {args.along}'s {result['policy_mean_cooling_w_at_samples']:.0f} W"
                )
        print(json.dumps(result))
        return 0
    args.supply_step_c = args.supply_step_c or 0.1
    args.airflow_step_m3s = args.airflow_step_m3s or 0.02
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
    pid_cold_c = float(pid_ss.cold_c.max())
    for cold in (lim.cold_max_c - margin, pid_cold_c, lim.cold_max_c):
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
        "max_saving_at_pid_cold_pct": bounds[1]["saving_vs_pid_pct"],
        "max_saving_at_hard_limit_pct": bounds[2]["saving_vs_pid_pct"],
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
