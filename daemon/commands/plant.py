"""``coolserve plant steady``: the simulated rack's steady state at fixed cooling inputs."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from daemon.config import CoolserveConfig, load_config


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="the simulated rack (zonal thermal model)")
    psub = p.add_subparsers(dest="plant_command", metavar="ACTION")
    psub.required = True
    s = psub.add_parser("steady", help="steady state at a supply temperature, airflow and load")
    s.add_argument("--supply-c", type=float, required=True, help="RCU supply temperature (deg C)")
    s.add_argument("--airflow-m3s", type=float, required=True, help="RCU airflow (m^3/s)")
    s.add_argument("--gpu-power-w", type=float, required=True, help="power of every GPU (W)")
    s.add_argument(
        "--servers-on",
        type=int,
        default=None,
        metavar="K",
        help="number of powered-on servers, nearest the RCU first (default: all)",
    )
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=run_steady)


def _check_inputs(args: argparse.Namespace, cfg: CoolserveConfig) -> None:
    from daemon.cli import CommandError

    lim, n = cfg.limits, cfg.plant.rack.n_servers
    pmax = cfg.plant.gpu_power.max_power_w
    checks = [
        ("--supply-c", args.supply_c, lim.supply_min_c, lim.supply_max_c, "limits.supply_*_c"),
        (
            "--airflow-m3s",
            args.airflow_m3s,
            lim.airflow_min_m3s,
            lim.airflow_max_m3s,
            "limits.airflow_*_m3s",
        ),
        ("--gpu-power-w", args.gpu_power_w, 0.0, pmax, "0 .. plant.gpu_power.max_power_w"),
    ]
    for flag, value, lo, hi, source in checks:
        if not (np.isfinite(value) and lo <= value <= hi):
            raise CommandError(
                f"{flag} {value} is outside the allowed range [{lo}, {hi}] ({source})"
            )
    if args.servers_on is not None and not 0 <= args.servers_on <= n:
        raise CommandError(
            f"--servers-on {args.servers_on} must be in 0..{n} (plant.rack.n_servers)"
        )


def steady_report(
    cfg: CoolserveConfig,
    supply_c: float,
    airflow_m3s: float,
    gpu_power_w: float,
    servers_on: int | None = None,
) -> dict[str, Any]:
    """The steady state as a JSON-ready dict (temperatures deg C, powers W)."""
    from simplant.thermal import ZonalRack

    rack = ZonalRack(cfg.plant)
    n = rack.n_servers
    k = n if servers_on is None else servers_on
    on = np.arange(n) < k
    ss = rack.steady_state(supply_c, airflow_m3s, gpu_power_w, on)
    powered = ss.gpu_c[on] if k > 0 else ss.gpu_c
    servers = [
        {
            "index": i,
            "on": bool(on[i]),
            "cold_c": float(ss.cold_c[i]),
            "exhaust_c": float(ss.exhaust_c[i]),
            "hot_c": float(ss.hot_c[i]),
            "gpu_mean_c": float(ss.gpu_c[i].mean()),
            "gpu_max_c": float(ss.gpu_c[i].max()),
        }
        for i in range(n)
    ]
    return {
        "supply_c": supply_c,
        "airflow_m3s": airflow_m3s,
        "gpu_power_w": gpu_power_w,
        "servers_on": k,
        "servers": servers,
        "return_c": ss.return_c,
        "cold_max_c": float(ss.cold_c.max()),
        "gpu_temp_c": float(powered.mean()),
        "gpu_temp_max_c": float(powered.max()),
        "heat_generated_w": ss.heat_generated_w,
        "q_load_w": ss.q_load_w,
        "source_power_w": ss.source_power_w,
        "fan_power_w": ss.fan_power_w,
        "cooling_power_w": ss.cooling_power_w,
        "fan_model": cfg.plant.cooling_power.fan_model,
    }


def run_steady(args: argparse.Namespace) -> int:
    from daemon.cli import print_json

    cfg = load_config(args.config)
    _check_inputs(args, cfg)
    rep = steady_report(cfg, args.supply_c, args.airflow_m3s, args.gpu_power_w, args.servers_on)
    if args.json:
        print_json(rep)
        return 0
    print(
        f"steady state: supply {rep['supply_c']:.1f} C, airflow {rep['airflow_m3s']:.2f} m3/s, "
        f"GPU {rep['gpu_power_w']:.0f} W, {rep['servers_on']} of {len(rep['servers'])} servers on"
    )
    print(f"{'server':>6} {'on':>3} {'cold C':>7} {'exhaust C':>9} {'hot C':>7} {'GPU max C':>9}")
    for s in rep["servers"]:
        print(
            f"{s['index']:>6} {'y' if s['on'] else 'n':>3} {s['cold_c']:>7.2f} "
            f"{s['exhaust_c']:>9.2f} {s['hot_c']:>7.2f} {s['gpu_max_c']:>9.2f}"
        )
    print(f"return air          {rep['return_c']:8.2f} C")
    print(f"GPU mean / max      {rep['gpu_temp_c']:8.2f} / {rep['gpu_temp_max_c']:.2f} C")
    print(f"heat generated      {rep['heat_generated_w']:8.0f} W")
    print(f"heat removed Q_load {rep['q_load_w']:8.0f} W")
    print(
        f"cooling power       {rep['cooling_power_w']:8.0f} W "
        f"(source {rep['source_power_w']:.0f} W + fan {rep['fan_power_w']:.0f} W)"
    )
    return 0
