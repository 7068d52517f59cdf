"""When the GPUs' temperatures put the daemon into safe mode (pure).

Safe mode (lowest clocks, coldest supply and most airflow, held for ``limits.safe_mode_hold_s``)
starts when any GPU of a powered-on server is above ``limits.gpu_hard_max_c``. GPUs of servers
in standby are not counted: they carry no jobs and lowering clocks would not cool them.
"""

from __future__ import annotations

import numpy as np


def hottest_on_gpu_c(temps_c: np.ndarray, server_on: np.ndarray, gpus_per_server: int) -> float:
    """Hottest temperature (°C) among the GPUs of powered-on servers; -inf if none is on.

    ``temps_c`` has one entry per GPU, server-major; ``server_on`` one bool per server."""
    on = np.repeat(np.asarray(server_on, dtype=bool), gpus_per_server)
    return float(np.asarray(temps_c)[on].max()) if on.any() else -np.inf


def hard_limit_trip(
    temps_c: np.ndarray, server_on: np.ndarray, gpus_per_server: int, hard_max_c: float
) -> str | None:
    """Why safe mode must start now (a powered-on GPU above ``hard_max_c``), or None."""
    hot = hottest_on_gpu_c(temps_c, server_on, gpus_per_server)
    if hot > hard_max_c:
        return f"GPU at {hot:.1f} C > hard limit {hard_max_c}"
    return None
