"""``best-static``: the single static configuration, chosen offline, that meets the day's peak.

An honest stronger baseline than the paper's: it knows the whole day's workload in advance and
picks, once, (1) the pool mix and servers that cover the busiest 5-minute window with the TP
MILP's headroom and thermal limits, (2) the one clock that every job class meets its latency
bound at on those pools, and (3) the fixed cooling setpoints with the lowest steady-state cooling
power that keep every thermal limit at the peak's heat. It then never changes anything.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from adapters.gpu.sim import V100_DEFAULT_MHZ, v100_graphics_clocks_mhz
from daemon.config import CoolserveConfig
from daemon.controllers.clock_map import build_clock_map
from daemon.controllers.tp_select import modes_from_profile, select_tp
from daemon.controllers.tp_thermal import clocked_gpu_power, thermal_modes
from daemon.core.dvfs_runtime import DvfsRuntime
from daemon.core.policy import Policy
from daemon.job_classes import CLASSES
from daemon.profile import Profile
from simplant.gpu_power import gpu_power_w
from simplant.thermal import ZonalRack
from simplant.traces import Trace

log = logging.getLogger("coolserve.sim")


def peak_window_tokens(trace: Trace, window_s: float) -> float:
    """Total tokens of the busiest window of the trace (offline knowledge)."""
    if len(trace) == 0:
        return 0.0
    b = np.floor(trace.arrival_s / window_s).astype(np.int64)
    return float(np.bincount(b, weights=trace.total_tokens).max())


def derive_best_static(cfg: CoolserveConfig, profile: Profile, trace: Trace) -> Policy:
    r = cfg.plant.rack
    lim = cfg.limits
    window = cfg.tp.window_s
    peak = peak_window_tokens(trace, window)
    rack = ZonalRack(cfg.plant)
    all_on = np.ones(r.n_servers, dtype=bool)
    gp = cfg.plant.gpu_power
    base = modes_from_profile(profile, tps=cfg.tp.modes)
    power = {
        m.tp: clocked_gpu_power(lambda f, u: float(gpu_power_w(f, u, gp)), V100_DEFAULT_MHZ)
        for m in base
    }
    modes = thermal_modes(
        base, rack, lim.supply_min_c, lim.airflow_max_m3s, all_on, lim.gpu_max_c, power
    )
    dec = select_tp(
        peak,
        modes,
        r.n_servers * r.gpus_per_server,
        window_s=window,
        headroom_frac=cfg.tp.capacity_headroom_frac,
        idle_gpu_power_w=gp.min_power_w,
        solver=cfg.tp.solver,
    )
    counts = {m: int(dec.counts.get(m, 0)) for m in cfg.tp.modes}
    gpus = sum(m * k for m, k in counts.items())
    servers = max(1, min(r.n_servers, math.ceil(gpus / r.gpus_per_server)))
    # one clock: the highest any class needs on any pool of the mix
    cmap = build_clock_map(profile.clocks_mhz, v100_graphics_clocks_mhz())
    dvfs = DvfsRuntime(profile, cmap, lim.gpu_max_c)
    clock = max(dvfs.clock_for(m, c, 0.0) for m, k in counts.items() if k for c in CLASSES)
    # fixed setpoints: cheapest steady state at the peak heat that keeps every limit
    on = np.arange(r.n_servers) < servers
    u_peak = min(1.0, peak / max(dec.capacity_tokens, 1e-9))
    p_gpu = float(gpu_power_w(clock, u_peak, gp))
    heat = np.where(on[:, None], p_gpu, 0.0) * np.ones((1, r.gpus_per_server))
    best = (lim.supply_min_c, lim.airflow_max_m3s)  # the safest, if nothing keeps the limits
    best_w = math.inf
    for supply in np.arange(lim.supply_min_c, lim.supply_max_c + 1e-9, 0.5):
        for flow in np.linspace(lim.airflow_min_m3s, lim.airflow_max_m3s, 22):
            ss = rack.steady_state(float(supply), float(flow), heat, on)
            ok = (
                float(np.max(np.asarray(ss.gpu_c)[on])) <= lim.gpu_max_c - 1.0
                and float(np.max(np.asarray(ss.cold_c)[on])) <= lim.cold_max_c - 0.5
                and ss.return_c <= lim.return_max_c
            )
            if ok and ss.cooling_power_w < best_w:
                best_w, best = ss.cooling_power_w, (float(supply), float(flow))
    note = None
    if not math.isfinite(best_w):  # (a peak over the MILP's headroom is normal: not noted)
        note = (
            "no fixed setpoint keeps every thermal limit at the peak's heat "
            f"(limits.gpu_max_c {lim.gpu_max_c:g} C, cold_max_c {lim.cold_max_c:g} C): it runs "
            "at the coldest supply and most airflow and violates them; comparisons against it "
            "are against a configuration that breaks the limits"
        )
        log.warning("best-static: %s", note)
    return Policy(
        "best-static",
        note=note,
        sizing="static",
        static_servers=servers,
        tp="static",
        static_counts=counts,
        dvfs="fixed",
        fixed_clock_mhz=int(clock),
        cooling="static",
        static_supply_c=best[0],
        static_airflow_m3s=best[1],
    )
