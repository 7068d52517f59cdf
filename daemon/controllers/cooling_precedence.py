"""Which cooling setpoint is written: safety, then the operator's overrides, then the limits (pure).

The cooling controller (MPC, PID or static) proposes a setpoint; what reaches the cooling unit
is decided here, in this order: while safe mode holds, the safe setpoint (coldest supply, most
airflow), whatever is overridden; otherwise each overridden value replaces the proposed one;
the result is always clipped to the actuator limits. Thermal limits outrank every optimizer and
every override.
"""

from __future__ import annotations

from daemon.config import LimitsConfig


def setpoint_to_write(
    supply_c: float,
    airflow_m3s: float,
    limits: LimitsConfig,
    *,
    safe_mode: bool,
    override_supply_c: float | None = None,
    override_airflow_m3s: float | None = None,
) -> tuple[float, float]:
    """(supply °C, airflow m³/s) to write, from the controller's proposal."""
    if safe_mode:
        supply_c, airflow_m3s = limits.supply_min_c, limits.airflow_max_m3s
    else:
        if override_supply_c is not None:
            supply_c = override_supply_c
        if override_airflow_m3s is not None:
            airflow_m3s = override_airflow_m3s
    supply_c = min(max(float(supply_c), limits.supply_min_c), limits.supply_max_c)
    airflow_m3s = min(max(float(airflow_m3s), limits.airflow_min_m3s), limits.airflow_max_m3s)
    return supply_c, airflow_m3s
