"""The queue boost as the daemon runs it (every telemetry tick, per-job DVFS policies only).

With every server on (or sizing unable to add one) and jobs waiting in the pools, the pure
:func:`daemon.controllers.queue_boost.decide_boost` raises every pool's clock floor one profiled
level per trigger, and lowers it once the queues are short again. The trigger is the expected
wait of a job joining the queues (jobs waiting / the rack's completion rate) or the jobs waiting
per pool (``dvfs.boost_trigger``). Safe mode and an operator clock override clear the floor:
thermal limits and the operator outrank the boost. Each change is a ``queue_boost`` decision.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from daemon.controllers.queue_boost import BoostState, decide_boost, expected_wait_s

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
