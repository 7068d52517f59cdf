"""The queue boost and the queue guard as the daemon runs them (every telemetry tick).

Boost (per-job DVFS policies only): with every server on (or sizing unable to add one) and jobs
waiting in the pools, the pure :func:`daemon.controllers.queue_boost.decide_boost` raises every
pool's clock floor one profiled level per trigger, and lowers it once the queues are short
again. The trigger is the expected wait of a job joining the queues (jobs waiting / the rack's
completion rate) or the jobs waiting per pool (``dvfs.boost_trigger``). Safe mode and an
operator clock override clear the floor: thermal limits and the operator outrank the boost.
Each change is a ``queue_boost`` decision.

Guard (forecast sizing or MILP TP policies): jobs waiting beyond
``sizing.queue_guard_waiting_per_pool`` per pool re-plan at once with boosted demand
(:func:`daemon.controllers.queue_guard.decide_queue_guard`); each firing is a ``queue_guard``
decision. A severe queue that outlasts a re-plan by ``tp.window_s`` escalates: the next re-plan
keeps the servers on times the capacity the queue shows is missing (arrivals plus the queue
cleared within a window, over the completions since the last re-plan), at least
``(1 + sizing.queue_guard_boost_frac) x`` and one more; sizing's own answer, from tokens, did
not add it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from adapters.serving.base import ServingError
from daemon.controllers.queue_boost import BoostState, decide_boost, expected_wait_s
from daemon.controllers.queue_guard import decide_queue_guard
from daemon.core.sizing_layer import hold_servers

if TYPE_CHECKING:
    from daemon.core.service import Daemon


def apply_queue_boost(d: Daemon, now: float, waiting: float, n_pools: int) -> None:
    """Raise / lower every pool's clock floor with the queues (``waiting`` jobs in ``n_pools``)."""
    if d._boost_params is None:
        return
    if d.safe_mode_holds() or d.overrides.clock_mhz is not None or not n_pools:
        d._boost = BoostState()
        d.jobs.set_clock_floor(None)
        return
    can_add = d.policy.sizing == "forecast" and sum(d._target_servers) < d.n_servers
    pressure = waiting / n_pools
    if d.cfg.dvfs.boost_trigger == "expected_wait":
        d._completion = d._completion.update(d.jobs.finished, now)
        pressure = expected_wait_s(waiting, d._completion.rate_per_s)
    new = decide_boost(
        d._boost,
        pressure,
        can_add,
        d.clock_map.applied_mhz[0],
        d.clock_map.applied_mhz,  # the profiled levels, not every supported clock
        d._boost_params,
        now,
    )
    if new.floor_mhz != d._boost.floor_mhz:
        d._record(
            "queue_boost",
            {
                "waiting_per_pool": waiting / n_pools,
                "trigger": d.cfg.dvfs.boost_trigger,
                "pressure": pressure if math.isfinite(pressure) else None,
                "can_add_servers": can_add,
            },
            {"floor_mhz": new.floor_mhz, "previous_mhz": d._boost.floor_mhz},
            reason="jobs queueing with every server on"
            if (new.floor_mhz or 0) > (d._boost.floor_mhz or 0)
            else "queues short again",
        )
    d._boost = new
    d.jobs.set_clock_floor(new.floor_mhz)


async def pool_waiting(d: Daemon) -> tuple[float, int]:
    """(jobs waiting in the ready pools, number of those pools) from the serving adapter; a
    pool whose stats cannot be read counts as a pool with none waiting."""
    pools = [p for p in d.jobs.pools.values() if p.ready and not p.draining]
    waiting = 0.0
    for p in pools:
        try:
            waiting += (await d.a.serving.scrape(p.pool_id)).waiting
        except ServingError:
            continue
    return waiting, len(pools)


async def run_queue_guard(d: Daemon, now: float) -> None:
    """One telemetry tick of the queue boost and guard. Jobs piling up in the pools mean the
    plan is short of capacity: the guard (:func:`decide_queue_guard`) boosts the planned demand
    and re-plans at once: sizing first (raising the target of servers, waking any that are
    off before the window runs), then the TP window."""
    waiting, n_pools = await d._pool_waiting()
    d._queue_boost(now, waiting, n_pools)
    if d.policy.sizing != "forecast" and d.policy.tp != "milp":
        return
    g = decide_queue_guard(
        d._guard,
        waiting,
        n_pools,
        now,
        waiting_per_pool=d.cfg.sizing.queue_guard_waiting_per_pool,
        hold_s=d.cfg.tp.window_s,
        switching=d._switch_lock.locked(),
        escalate_factor=d.cfg.sizing.queue_guard_escalate_factor,
        finished=d.jobs.finished,
    )
    d._guard = g.state
    if not g.fired:
        return
    d._record(
        "queue_guard",
        {"waiting": waiting, "limit": g.limit, "pools": n_pools},
        {
            "boost_frac": d.pressure_boost_frac,
            "until_s": g.state.boost_until_s,
            "replan": g.replan,
            "escalate": g.escalate,
        },
        reason="the queue outlasted the last re-plan: re-planning with more servers"
        if g.escalate and d.overrides.servers is None
        else "jobs queueing beyond the guard: re-planning with boosted demand",
    )
    if not g.replan:
        return
    if d.policy.sizing == "forecast":
        n = d._size()
        if g.escalate and d.overrides.servers is None:
            on = sum(d.active_servers)
            # the capacity the queue shows is missing, at least (1 + boost) x, one more at least
            factor = max(1.0 + d.pressure_boost_frac, g.capacity_factor or 0.0)
            more = min(d.n_servers, max(on + 1, math.ceil(on * factor)))
            if more > n:
                d._record(
                    "sizing",
                    {
                        "sized_servers": n,
                        "servers_on": on,
                        "waiting": waiting,
                        "capacity_factor": g.capacity_factor,
                    },
                    {"n_servers": more, "gpu_budget": more * d.gpus_per_server},
                    reason="queue guard escalation: the queue outlasted the last re-plan",
                )
                hold_servers(d, now, more)  # the next sizing keeps them for its period
                n = more
        if n > sum(d._target_servers):
            # raise the target even when those servers are still on (being released): the
            # window that follows plans for the target, and would otherwise stop their pools
            grow = n > sum(d.active_servers)
            d._set_active_servers(n)
            if grow:
                d._spawn("tp_window", d._wake_then_window)
                return
    if d.policy.tp == "milp":
        d._spawn("tp_window", d._window)
