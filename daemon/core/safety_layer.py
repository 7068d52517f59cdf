"""The telemetry tick and safe mode as the daemon runs them (every ``telemetry_s``).

Each tick advances the job path, reads every GPU's temperature, gives each pool its DVFS
temperature offset (the hottest of its GPUs against the thermal bound), runs the queue boost and
guard (``queue_layer.py``) and trips safe mode when a GPU of a server that is on passes
``limits.gpu_hard_max_c`` (:func:`daemon.controllers.thermal_trip.hard_limit_trip`) or the GPU
telemetry fails. Safe mode drives cooling to its safe setpoint, caps every pool at the lowest
clock and clears the queue boost for ``limits.safe_mode_hold_s``: thermal limits outrank every
optimizer and every override. It is logged once when entered and once when it ends.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from adapters.gpu.base import GpuError
from daemon.controllers.queue_boost import BoostState
from daemon.controllers.thermal_trip import hard_limit_trip

if TYPE_CHECKING:
    from daemon.core.service import Daemon


def read_gpu_temperatures_c(d: Daemon) -> np.ndarray:
    """Every GPU's temperature (°C), in GPU index order; raises :class:`GpuError`."""
    temps_fn = getattr(d.a.gpu, "temperatures_c", None)  # fast path (simulated rack)
    if temps_fn is not None:
        return np.asarray(temps_fn())
    return np.array([g.read().temperature_c for g in d._gpus])


async def telemetry_tick(d: Daemon, now: float) -> None:
    """One telemetry tick at daemon time ``now`` (s)."""
    d.jobs.tick(now)
    try:
        temps = read_gpu_temperatures_c(d)
    except GpuError as e:
        d._record(
            "safety", {}, {"safe_mode": True}, feasible=False, reason=f"GPU telemetry failed: {e}"
        )
        d._enter_safe_mode(now, "GPU telemetry failed")
        return
    temps_list = temps.tolist()
    for p in d.jobs.pools.values():
        t_max = max(temps_list[g] for g in p.gpu_indices)
        p.temp_offset_k = d.dvfs.temp_offset_k(p.tp, p.clock_mhz, t_max)
    if d.status.safe_mode and now >= d._safe_until_s:
        d.status.safe_mode = False
        d._record("safety", {}, {"safe_mode": False}, reason="temperatures back in range")
    await d._queue_guard(now)
    trip = hard_limit_trip(
        temps, np.array(d.active_servers), d.gpus_per_server, d.cfg.limits.gpu_hard_max_c
    )
    if trip is not None:
        d._enter_safe_mode(now, trip)


def enter_safe_mode(d: Daemon, now: float, reason: str) -> None:
    """Safe cooling setpoint, every pool at the lowest clock, no queue boost, for
    ``limits.safe_mode_hold_s`` from ``now`` (s); a repeated trip extends the hold."""
    first = now >= d._safe_until_s
    d._safe_until_s = now + d.cfg.limits.safe_mode_hold_s
    d.status.safe_mode = True
    d._boost = BoostState()
    d.jobs.set_clock_floor(None)  # thermal limits outrank the queue boost
    d._apply_cooling(d.cfg.limits.supply_min_c, d.cfg.limits.airflow_max_m3s, reason)
    low = d.clock_map.applied_mhz[0]
    for p in d.jobs.pools.values():  # cap every pool at the lowest clock while hot
        if p.clock_mhz > low:
            p.clock_mhz = low
            d._set_pool_clock(p, low)
    if first:
        d._record("safety", {}, {"safe_mode": True, "until_s": d._safe_until_s}, reason=reason)
