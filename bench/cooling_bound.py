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
``--gpu-mean-max-c T`` adds the joint bound: the cheapest choice of one grid setpoint per sample
(the grid as given, not refined) whose time mean of the mean powered-on GPU temperature stays
<= T (e.g. 17 % below the baseline's day mean: issue 4 asks for both that and the MPC-vs-PID
saving), found by bisecting a price per kelvin of that mean; the Lagrangian at that price is a
lower bound on the cooling of any choice on the grid that meets T (``dual_cooling_w``).

    .venv/bin/python bench/cooling_bound.py --json
    .venv/bin/python bench/cooling_bound.py --along coolserve-pid --json
    .venv/bin/python bench/cooling_bound.py --along coolserve-pid --gpu-mean-max-c 43.14 --json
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


def _grid_table(rack, power_w, on, coarse) -> np.ndarray:
    """(K, 5) steady state at every coarse-grid point: cooling power (W), mean and max
    powered-on GPU (deg C), hottest powered-on cold zone (deg C), return air (deg C)."""
    sup, air = coarse
    rows = []
    for a in air:
        for s in sup:
            g = rack.steady_state(float(s), float(a), power_w, on)
            gon = g.gpu_c[on]
            rows.append((g.cooling_power_w, gon.mean(), gon.max(), g.cold_c[on].max(), g.return_c))
    return np.array(rows)


def _joint_bound(
    tables: list[np.ndarray], lim, cold_c: float, margin_c: float, gpu_mean_max_c: float
) -> dict:
    """Cheapest setpoints, one coarse-grid point per sample, under the limits and with the
    time mean of the mean GPU temperature <= ``gpu_mean_max_c``.

    Lagrangian: per sample the point minimising cooling W + price x mean GPU degC, the price
    bisected to the lowest that meets the mean; then, at that price, samples whose choice flips
    between the two sides are moved to the cheaper side as long as the mean stays met (a
    feasible choice: ``mean_cooling_w``). ``dual_cooling_w`` = the Lagrangian at that price,
    a lower bound on the mean cooling of *any* choice on the grid that meets the mean."""
    feas = []
    for t in tables:
        ok = (
            (t[:, 3] <= cold_c)
            & (t[:, 2] <= lim.gpu_max_c - margin_c)
            & (t[:, 4] <= lim.return_max_c - margin_c)
        )
        feas.append(t[ok][:, :2])
    if any(len(f) == 0 for f in feas):
        return {"infeasible_samples": sum(len(f) == 0 for f in feas)}
    target = gpu_mean_max_c

    def choose(price: float) -> np.ndarray:
        return np.array([f[int(np.argmin(f[:, 0] + price * f[:, 1]))] for f in feas])

    coolest = float(np.mean([f[:, 1].min() for f in feas]))
    if coolest > target:
        return {"infeasible_samples": 0, "gpu_mean_unreachable_c": coolest}
    lo, hi = 0.0, 1.0
    c_hi = choose(0.0)
    if c_hi[:, 1].mean() <= target:
        hi = 0.0
    else:
        while choose(hi)[:, 1].mean() > target:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if choose(mid)[:, 1].mean() > target:
                lo = mid
            else:
                hi = mid
        c_hi, c_lo = choose(hi), choose(lo)
        # move flipping samples to their cheaper (warmer) side while the mean stays met
        n = len(feas)
        slack = (target - c_hi[:, 1].mean()) * n
        flip = np.flatnonzero(c_lo[:, 0] < c_hi[:, 0])
        per_k = (c_hi[flip, 0] - c_lo[flip, 0]) / np.maximum(c_lo[flip, 1] - c_hi[flip, 1], 1e-12)
        for i in flip[np.argsort(-per_k)]:
            dg = c_lo[i, 1] - c_hi[i, 1]
            if dg <= slack:
                c_hi[i] = c_lo[i]
                slack -= dg
    chosen = choose(hi)
    dual = float(chosen[:, 0].mean() + hi * (chosen[:, 1].mean() - target))
    return {
        "infeasible_samples": 0,
        "mean_cooling_w": float(c_hi[:, 0].mean()),
        "gpu_mean_c": float(c_hi[:, 1].mean()),
        "dual_cooling_w": dual if hi > 0 else float(c_hi[:, 0].mean()),
        "price_w_per_k": hi,
    }


def _along(args) -> dict:
    """The per-sample steady-state bound along one policy's simulated day."""
    from daemon.classify.confusion import measured_confusion
    from daemon.config import config_from_mapping
    from daemon.profile import profile_for_config
    from daemon.sim.compare import default_workload, resolve_policies
    from daemon.sim.run import SimOptions, run_policy
    from simplant.thermal import ZonalRack

    cfg = config_from_mapping({})
    lim, margin = cfg.limits, cfg.mpc.temp_margin_c
    profile = profile_for_config(cfg)
    work = default_workload(cfg, profile, args.hours, args.seed)
    (policy,) = resolve_policies([args.along], cfg, profile, work.trace)
    seen: list[tuple[np.ndarray, np.ndarray, float]] = []
    # the policy's own setpoint and mean powered-on GPU temperature at each recorded sample
    own_state: list[tuple[float, float, float]] = []
    count = [0]

    def record(world) -> None:
        if count[0] % args.stride == 0:
            n, g = world.n_servers, world.gpus_per_server
            p = world.gpu_power_w.reshape(n, g).copy()
            seen.append((p, world.server_on.copy(), float(world.cooling_power_w)))
            t = world.gpu_temps_c().reshape(n, g)[world.server_on]
            own_state.append((float(world.supply_c), float(world.airflow_m3s), float(t.mean())))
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
    joint = None
    if args.gpu_mean_max_c is not None:
        tables = [_grid_table(rack, p, on, coarse) for p, on, _ in seen]
        joint = {}
        for label, cold_c in (
            ("margin", lim.cold_max_c - margin),
            ("policy_peak_cold", peak_cold_c),
        ):
            j = _joint_bound(tables, lim, cold_c, margin, args.gpu_mean_max_c)
            if "mean_cooling_w" in j:
                # upper bound on the saving (dual), and the saving of the feasible choice
                j["max_saving_pct"] = 100.0 * (1.0 - j["dual_cooling_w"] / own.mean())
                j["feasible_choice_saving_pct"] = 100.0 * (1.0 - j["mean_cooling_w"] / own.mean())
            # the same tables without the GPU mean: how much the coarse grid alone gives away
            j["coarse_grid_no_gpu_mean_w"] = _joint_bound(tables, lim, cold_c, margin, 1e9).get(
                "mean_cooling_w"
            )
            joint[label] = {"cold_bound_c": cold_c, **j}
        joint["gpu_mean_max_c"] = args.gpu_mean_max_c
        # the steady-state model at the policy's own setpoints, against what the run measured
        ss = [
            rack.steady_state(s, a, p, on)
            for (p, on, _), (s, a, _) in zip(seen, own_state, strict=True)
        ]
        joint["policy_gpu_mean_c_at_samples"] = float(np.mean([g for _, _, g in own_state]))
        joint["policy_gpu_mean_c_steady_state"] = float(
            np.mean([x.gpu_c[on].mean() for x, (_, on, _) in zip(ss, seen, strict=True)])
        )
        joint["policy_cooling_w_steady_state"] = float(np.mean([x.cooling_power_w for x in ss]))
        joint["grid"] = "coarse only (no refinement); compare coarse_grid_no_gpu_mean_w with bound"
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
        "joint_gpu_mean": joint,
        "sim_s": sim_s,
        "wall_s": time.monotonic() - t0,
    }


def main(argv: list[str] | None = None) -> int:
    from daemon.highs_banner import silence_highs_banner

    silence_highs_banner()  # HiGHS's banner would come before the JSON line
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--gpu-power-w", type=float, default=150.3)
    ap.add_argument("--supply-step-c", type=float, default=None, help="0.1 (0.25 with --along)")
    ap.add_argument("--airflow-step-m3s", type=float, default=None, help="0.02 (0.05, --along)")
    ap.add_argument("--along", default=None, help="policy whose simulated day to bound")
    ap.add_argument("--stride", type=int, default=8, help="--along: every n-th 30-s sample")
    ap.add_argument("--hours", type=float, default=24.0, help="--along: simulated hours")
    ap.add_argument("--seed", type=int, default=0, help="--along: workload seed")
    ap.add_argument(
        "--gpu-mean-max-c",
        type=float,
        default=None,
        help="--along: also the joint bound with the day's mean GPU temperature <= this",
    )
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
