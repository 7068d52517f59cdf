"""The thermal constraint of eq. 8 as per-mode utilisation limits u_max,m (linear in Y).

theta_GPU,w(Y, L, theta_c) <= theta_max is not linear in the pool counts Y. It becomes linear
under two facts: (1) the dispatcher spreads load over pools in proportion to their (thermally
derated) capacity, so a TP_m pool runs at utilisation u_m = u_max,m * L / sum_k u_max,k C_k Y_k;
(2) a GPU's steady-state temperature rises monotonically with its power, and its power with its
utilisation. So for each mode we find, from the steady-state model, the largest utilisation
u_max,m at which the hottest GPU stays <= theta_max, and require sum_m u_max,m C_m Y_m >= L.

u_max,m is computed conservatively: every GPU of every active server is assumed to draw the
power of a TP_m pool GPU at that utilisation (pools fill the budget; GPUs outside pools draw
less), and the limit is the hottest GPU of the rack (the far servers get the least supply air).
The derivation is in ``docs/tp-and-sizing.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from daemon.controllers.tp_select import ModeProfile
from simplant.params import GpuPowerParams, GpuThermalParams

# Temperature (deg C) of the hottest GPU when every active GPU draws this power (W).
HottestGpuFn = Callable[[float], float]
# Per-GPU power (W) of a pool GPU at pool utilisation u in [0, 1].
GpuPowerAtUtilFn = Callable[[float], float]


class _SteadyState(Protocol):
    gpu_c: np.ndarray


class _SteadyStateModel(Protocol):
    n_servers: int
    gpus_per_server: int

    def steady_state(
        self,
        supply_c: float,
        airflow_m3s: float,
        gpu_power_w: ArrayLike,
        server_on: ArrayLike | None = None,
    ) -> _SteadyState: ...


def linear_pool_gpu_power(mode: ModeProfile) -> GpuPowerAtUtilFn:
    """Profile-based GPU power: idle + (busy - idle) * u, split evenly over the pool's GPUs."""
    idle_w = mode.idle_power_w / mode.tp
    span_w = (mode.busy_power_w - mode.idle_power_w) / mode.tp
    return lambda u: idle_w + span_w * u


def clocked_gpu_power(
    power_w: Callable[[float, float], float], clock_mhz: float
) -> GpuPowerAtUtilFn:
    """GPU power from a P_GPU(f_mhz, U) model (e.g. simplant's fit) at a pool's clock."""
    return lambda u: float(power_w(clock_mhz, u))


def plant_gpu_power(params: GpuPowerParams, clock_mhz: float) -> GpuPowerAtUtilFn:
    """simplant's fitted P_GPU(f, U) (``simplant.gpu_power.gpu_power_w``) at a pool's clock."""
    from simplant.gpu_power import gpu_power_w

    return lambda u: float(gpu_power_w(clock_mhz, u, params))


def rack_hottest_gpu(
    rack: _SteadyStateModel,
    supply_c: float,
    airflow_m3s: float,
    server_on: ArrayLike,
) -> HottestGpuFn:
    """Hottest steady-state GPU of the active servers of a ``simplant.thermal.ZonalRack``.

    ``server_on``: (N,) booleans, the servers sizing keeps on. Off servers draw standby power.
    With no server on the limit is vacuous (u_max = 1).
    """
    on = np.asarray(server_on, dtype=bool)
    if on.shape != (rack.n_servers,):
        raise ValueError(f"server_on must have shape ({rack.n_servers},), got {on.shape}")
    if not on.any():
        return lambda gpu_power_w: -math.inf  # no GPU on: nothing can overheat

    def hottest_c(gpu_power_w: float) -> float:
        p = np.where(on[:, None], gpu_power_w, 0.0) * np.ones((1, rack.gpus_per_server))
        ss = rack.steady_state(supply_c, airflow_m3s, p, on)
        return float(np.max(np.asarray(ss.gpu_c)[on]))

    return hottest_c


def cold_zone_hottest_gpu(cold_zone_c: float, gpu_thermal: GpuThermalParams) -> HottestGpuFn:
    """GPU steady state against a measured cold-zone temperature: theta_c + R * P + offset.

    Cheaper than the rack model but blind to the cold zone warming with the load; use it when
    only a cold-aisle reading is at hand.
    """
    r = gpu_thermal.resistance_k_per_w
    off = gpu_thermal.offset_k
    return lambda p: cold_zone_c + r * p + off


def max_utilisation(
    gpu_power_at_util: GpuPowerAtUtilFn,
    hottest_gpu_c: HottestGpuFn,
    theta_max_c: float,
    tol: float = 1e-4,
) -> float:
    """Largest u in [0, 1] with hottest_gpu_c(gpu_power_at_util(u)) <= theta_max_c (bisection).

    Returns 0 when even an idle pool is too hot, 1 when a fully busy pool stays cool enough.
    Both functions must be non-decreasing.
    """

    def temp(u: float) -> float:
        return hottest_gpu_c(gpu_power_at_util(u))

    if temp(1.0) <= theta_max_c:
        return 1.0
    if temp(0.0) > theta_max_c:
        return 0.0
    lo, hi = 0.0, 1.0
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if temp(mid) <= theta_max_c:
            lo = mid
        else:
            hi = mid
    return lo


def utilisation_limits(
    modes: Sequence[ModeProfile],
    hottest_gpu_c: HottestGpuFn,
    theta_max_c: float,
    gpu_power_at_util: Mapping[int, GpuPowerAtUtilFn] | None = None,
) -> dict[int, float]:
    """u_max,m for each mode; GPU power from ``gpu_power_at_util[m]`` or the profile (linear)."""
    out: dict[int, float] = {}
    for mode in modes:
        power = (
            gpu_power_at_util[mode.tp]
            if gpu_power_at_util is not None
            else linear_pool_gpu_power(mode)
        )
        out[mode.tp] = max_utilisation(power, hottest_gpu_c, theta_max_c)
    return out


def with_thermal_limits(
    modes: Sequence[ModeProfile], limits: Mapping[int, float]
) -> list[ModeProfile]:
    """Copies of ``modes`` carrying ``u_max = limits[tp]`` (the MILP's thermal constraint)."""
    return [dataclasses.replace(m, u_max=float(limits[m.tp])) for m in modes]


def thermal_modes(
    modes: Sequence[ModeProfile],
    rack: _SteadyStateModel,
    supply_c: float,
    airflow_m3s: float,
    server_on: ArrayLike,
    theta_max_c: float,
    gpu_power_at_util: Mapping[int, GpuPowerAtUtilFn] | None = None,
) -> list[ModeProfile]:
    """``modes`` with u_max from the rack's steady state at the current cooling setpoints."""
    hottest = rack_hottest_gpu(rack, supply_c, airflow_m3s, server_on)
    return with_thermal_limits(
        modes, utilisation_limits(modes, hottest, theta_max_c, gpu_power_at_util)
    )
