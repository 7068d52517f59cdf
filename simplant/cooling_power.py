"""Cooling power of the RCU: COP of the cold source and fan power (paper eqs. 5-8).

All functions accept floats or numpy arrays (elementwise), so the MPC can evaluate a horizon
in one call.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from simplant.params import CoolingPowerParams


def cop(supply_c: ArrayLike, p: CoolingPowerParams) -> np.ndarray | float:
    """Coefficient of performance at supply temperature ``supply_c`` (deg C), dimensionless.

    COP(T) = a2*T^2 + a1*T + a0 (Moore et al., USENIX ATC 2005): 2.68 at 18, 3.77 at 22 deg C.
    """
    t = np.asarray(supply_c, dtype=float)
    out = (p.cop_a2 * t + p.cop_a1) * t + p.cop_a0
    return float(out) if out.ndim == 0 else out


def fan_power_w(airflow_m3s: ArrayLike, p: CoolingPowerParams) -> np.ndarray | float:
    """RCU fan power (W) at airflow ``airflow_m3s``.

    ``cubic``: k*Phi^3 (fan affinity laws); ``quadratic``: d0 + d1*Phi + d2*Phi^2 (the paper's
    form; fitted to the cubic on [0.9, 3] m^3/s and meaningful only there). Never negative.
    """
    f = np.asarray(airflow_m3s, dtype=float)
    if p.fan_model == "cubic":
        out = p.fan_cubic_w_per_m3s3 * f * f * f
    else:
        out = p.fan_quad_d0_w + (p.fan_quad_d1_w_per_m3s + p.fan_quad_d2_w_per_m3s2 * f) * f
        out = np.maximum(out, 0.0)
    return float(out) if out.ndim == 0 else out


def cooling_power_w(
    q_load_w: ArrayLike, supply_c: ArrayLike, airflow_m3s: ArrayLike, p: CoolingPowerParams
) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """Total cooling power (W) = source Q_load/COP + fan; returns ``(total, source, fan)``.

    A negative load (return colder than supply, only in transients) costs no source power: a
    chiller does not generate power from it.
    """
    q = np.maximum(np.asarray(q_load_w, dtype=float), 0.0)
    c = np.asarray(cop(supply_c, p), dtype=float)
    if np.any(c <= 0.0):
        raise ValueError(f"COP must be positive at supply {supply_c} deg C; check cop_a* params")
    source = q / c
    fan = np.asarray(fan_power_w(airflow_m3s, p), dtype=float)
    total = source + fan
    if total.ndim == 0:
        return float(total), float(source), float(fan)
    return total, source, np.broadcast_to(fan, total.shape).copy()
