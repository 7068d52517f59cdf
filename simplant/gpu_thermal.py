"""GPU die temperature: tau * dtheta/dt = -(theta - theta_cold,i) + R * P + offset.

A settling first-order form of the paper's eq. (11), which lacks the -theta term and so never
settles (see docs/plant.md). Every GPU of server i sees that server's cold-zone temperature.
A GPU of a powered-off server dissipates nothing and relaxes to its cold-zone temperature.
"""

from __future__ import annotations

import math

import numpy as np

from simplant.params import GpuThermalParams


def gpu_target_c(
    cold_c: np.ndarray, gpu_power_w: np.ndarray, server_on: np.ndarray, p: GpuThermalParams
) -> np.ndarray:
    """Steady-state GPU temperature (deg C), shape (N, G), for cold zones (N,) and powers (N, G)."""
    on = server_on[:, None]
    return cold_c[:, None] + np.where(on, p.resistance_k_per_w * gpu_power_w + p.offset_k, 0.0)


def gpu_decay(dt_s: float, p: GpuThermalParams) -> float:
    """Exact one-step decay factor exp(-dt/tau) of the GPU state."""
    return math.exp(-dt_s / p.tau_s)


def gpu_step_c(gpu_c: np.ndarray, target_c: np.ndarray, decay: float) -> np.ndarray:
    """Exact update over one step with the target held constant (zero-order hold)."""
    return target_c + (gpu_c - target_c) * decay
