"""The TP window layer as the daemon runs it: demand, thermal limits, MILP, placement plan.

Demand for the window is the forecast, but never less than what the last window actually served
(a forecast that lags a ramp must not shrink the pools under a load already there). The thermal
constraint's utilisation limits come from the simplant steady-state model at the cooling unit's
strongest setpoint (coldest supply, most airflow): the window layer asks whether the cooling
layer *can* keep a mix under the GPU limit; the MPC then enforces it (docs/tp-and-sizing.md).
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from typing import TYPE_CHECKING, Any

import numpy as np

from adapters.serving.base import PoolSpec
from daemon.controllers.smart_switch import (
    expected_drain_s,
    plan_switch,
    stops_serving,
    without_drains_of,
)
from daemon.controllers.tp_select import decide_tp_window_from_config, modes_from_profile
from daemon.controllers.tp_thermal import clocked_gpu_power, thermal_modes
from daemon.core.policy import whole_server_mix
from daemon.core.sizing_layer import rack_server_capacity_tokens_per_s
from simplant.gpu_power import gpu_power_w
from simplant.thermal import ZonalRack

if TYPE_CHECKING:
    from daemon.core.service import Daemon

# per daemon (weakly held, so a later daemon never sees a dead one's limits): its rack model and
# the thermal modes per set of servers on
_cache: weakref.WeakKeyDictionary[Daemon, tuple[ZonalRack, dict[tuple[int, ...], Any]]] = (
    weakref.WeakKeyDictionary()
)


def _thermal_modes(d: Daemon, servers: list[int]):
    if d not in _cache:
        _cache[d] = (ZonalRack(d.cfg.plant), {})
    rack, by_servers = _cache[d]
    key = tuple(servers)
    hit = by_servers.get(key)
    if hit is not None:
        return hit
    on = np.zeros(d.n_servers, dtype=bool)
    on[servers] = True
    base = [
        dataclasses.replace(m, capacity_tokens_per_s=d.capacity_tokens_per_s[m.tp])
        for m in modes_from_profile(d.profile, tps=d.cfg.tp.modes)
    ]
    gp = d.cfg.plant.gpu_power
    ref = d.default_clock_mhz
    power = {m.tp: clocked_gpu_power(lambda f, u: float(gpu_power_w(f, u, gp)), ref) for m in base}
    lim = d.cfg.limits
    modes = thermal_modes(
        base, rack, lim.supply_min_c, lim.airflow_max_m3s, on, lim.gpu_max_c, power
    )
    by_servers[key] = modes
    return modes


def static_counts(d: Daemon, servers: list[int]) -> dict[int, int]:
    """Pool counts per TP degree of a static-TP policy on ``servers``: its whole-rack counts,
    else its per-server mix (resolved for the rack, :func:`whole_server_mix`) on each server."""
    if d.policy.static_counts is not None:
        return {m: d.policy.static_counts.get(m, 0) for m in d.cfg.tp.modes}
    per = d.policy.static_pools_per_server
    if per is None:
        per = whole_server_mix(d.cfg.tp.modes, d.profile.tps, d.gpus_per_server)
    return {m: per.get(m, 0) * len(servers) for m in d.cfg.tp.modes}


def _keep_undrainable(d: Daemon, now_s: float, plan: Any, info, out) -> Any:
    """``plan`` without the drains that would not finish within ``serving.drain_timeout_s`` at
    the rate each pool has finished jobs since it became ready (:func:`expected_drain_s`; an
    average: after idle hours it overstates the drain, with long jobs queued it understates
    it; a rate over the last window was tried and did worse on the idle scenario, see
    docs/tp-and-sizing.md): such a drain held the switch for the whole timeout at every window
    (a dry-run pool then serves on; a vLLM pool is stopped with its queue). The pool moves at a
    later window, once its queue is shorter, or at once when the plan's added
    capacity needs its GPUs and no server is left to add (a lone or full rack: under sustained
    overload its queue would only grow)."""
    timeout_s = d.cfg.serving.drain_timeout_s
    slow: dict[str, float] = {}
    for p in plan.stops:
        e = d.jobs.pools.get(p.pool_id)
        if e is None or not e.ready:
            continue
        est = expected_drain_s(e.in_flight, e.finished, now_s - e.ready_s)
        if est is not None and est > timeout_s:
            slow[p.pool_id] = est
    if not slow:
        return plan
    kept_plan = without_drains_of(plan, set(slow))
    full = sum(d._target_servers) >= d.n_servers or d.policy.sizing != "forecast"
    if full and _adds_capacity(d, plan) and not _adds_capacity(d, kept_plan):
        info["reason"] = (
            f"{info['reason']}; draining {', '.join(sorted(slow))} although its queue may "
            "outlast serving.drain_timeout_s: the added capacity needs its GPUs and no server "
            "is left to add"
        )
        return plan
    kept = ", ".join(f"{i} ({slow[i]:.0f} s)" for i in sorted(slow))
    info["reason"] = (
        f"{info['reason']}; kept {kept}: its queue would outlast serving.drain_timeout_s "
        f"({timeout_s:g} s) at the rate it finishes jobs"
    )
    out["kept_undrainable"] = sorted(slow)
    return kept_plan


def _adds_capacity(d: Daemon, plan: Any) -> bool:
    """Whether ``plan``'s pools serve more tokens/s than the pools it stops and keeps now."""
    cap = d.capacity_tokens_per_s
    before = sum(cap[p.tp] for p in plan.keep) + sum(cap[p.tp] for p in plan.stops)
    return sum(cap[p.tp] for p in plan.final_pools) > before


def decide_window(
    d: Daemon, now_s: float, servers: list[int], current: list[PoolSpec], initial: bool
) -> tuple[Any, dict[str, Any]]:
    """Decide the window's pool mix and the plan that gets there (None: nothing to do)."""
    cur_counts = {m: sum(1 for p in current if p.tp == m) for m in d.cfg.tp.modes}
    inputs: dict[str, Any] = {"servers": len(servers), "current": cur_counts}
    if d.policy.tp == "static":
        target = static_counts(d, servers)
        info: dict[str, Any] = {"reason": "static pool mix"}
        feasible = True
    else:
        window = d.cfg.tp.window_s
        tokens, source = d.forecast(now_s, window)
        demand = d.demand_tokens(now_s, window, tokens)
        if d.tp_scale_in.enabled and math.isfinite(demand):
            inputs["window_tokens"] = demand
        full = len(servers) * rack_server_capacity_tokens_per_s(d.cfg, d.profile) * window
        demand, held = d.tp_scale_in.plan(now_s, demand, unknown_tokens=full)
        inputs.update(forecast_tokens=tokens, planned_tokens=demand, source=source)
        modes = _thermal_modes(d, servers)
        inputs["u_max"] = {m.tp: round(m.u_max, 4) for m in modes}
        budget = len(servers) * d.gpus_per_server
        idle_w = d.cfg.plant.gpu_power.min_power_w
        dec = decide_tp_window_from_config(
            demand if math.isfinite(demand) else 1e30,
            modes,
            budget,
            {} if initial else cur_counts,
            d.cfg.tp,
            idle_w,
        )
        target = dict(dec.counts)
        feasible = dec.target.feasible
        info = {
            "reason": dec.reason + held,
            "switch": dec.switch,
            "target": dict(dec.target.counts),
            "saving_j": dec.saving_j,
            "cost_j": dec.cost_j,
        }
    plan = plan_switch(
        current=current,
        target_counts=target,
        active_servers=servers,
        gpus_per_server=d.gpus_per_server,
        n_servers=d.n_servers,
    )
    out = {"counts": target, **{k: v for k, v in info.items() if k != "reason"}}
    if not plan.feasible:
        feasible = False
        info["reason"] = f"{info['reason']}; placement: {plan.reason}"
    if not initial:
        plan = _keep_undrainable(d, now_s, plan, info, out)
    changed = bool(plan.steps)
    ready = [p for p in current if (e := d.jobs.pools.get(p.pool_id)) is not None and e.ready]
    if changed and not initial and stops_serving(plan, ready) and not _adds_capacity(d, plan):
        # a switch that saves energy never leaves the rack serving nothing; one that adds
        # capacity the demand needs (TP2 -> TP8 on a lone server) pays the restart gap
        changed = False
        info["reason"] = (
            f"{info['reason']}; switch not taken: it would drain every serving pool before its "
            "successor is up (no idle GPUs to start it on) and adds no capacity"
        )
        out["not_taken"] = "stops_serving"
    out["steps"] = len(plan.steps) if changed else 0
    return (plan if changed else None), {
        "inputs": inputs,
        "output": out,
        "feasible": feasible,
        "reason": info["reason"],
    }
