"""A JobPath with one fixed clock for every job and ready TP8 pools (tests)."""

from __future__ import annotations

from typing import Any

from daemon.core.job_path import JobPath


def ready_path(
    pools: dict[str, tuple[int, ...]], clock_mhz: int = 997, capacity: float = 100.0, **fields: Any
) -> tuple[JobPath, list[tuple[str, int]]]:
    """``pools``: pool id -> GPU indices, each a ready TP8 pool of ``capacity`` tokens/s; every
    job needs ``clock_mhz``; no hold or hysteresis. Returns the path and the (pool, MHz) clocks
    it applied. ``fields`` set further JobPath fields (lanes, priority mode)."""
    applied: list[tuple[str, int]] = []
    jp = JobPath(
        decide_clock=lambda tp, c, off: clock_mhz,
        set_pool_clock=lambda p, mhz: applied.append((p.pool_id, mhz)),
        min_hold_s=0.0,
        hysteresis_mhz=0.0,
        idle_clock_mhz=clock_mhz,
        **fields,
    )
    for pid, gpus in pools.items():
        jp.add_pool(pid, 8, gpus, capacity)
        jp.set_ready(pid, 0.0)
    return jp, applied
