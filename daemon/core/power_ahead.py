"""GPU power ahead: what the cooling MPC plans with while pools are starting (pure).

A pool that is starting (vLLM loading its weights) draws little power, and minutes later,
serving, as much as the pools already serving. Held over the MPC's horizon, the measured power
would hide that step: on the default day's start the rack's GPU power went 3.3 → 6.6 kW within
two minutes of five servers waking and the cold zones overshot the MPC's target by 0.16 K.
The daemon knows which pools are starting, so the MPC plans their GPUs at the mean power of the
GPUs of the pools already serving (never below their own measured power).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def power_ahead_w(
    measured_w: np.ndarray,
    starting_gpus: Iterable[Sequence[int]],
    serving_gpus: Iterable[Sequence[int]],
) -> np.ndarray | None:
    """(N, G) planned GPU power (W), or None when nothing is starting or nothing serves yet.

    ``measured_w``: (N, G) measured power; ``starting_gpus`` / ``serving_gpus``: the flat GPU
    indices of each starting / serving pool."""
    start = [g for pool in starting_gpus for g in pool]
    if not start:
        return None
    serve = [g for pool in serving_gpus for g in pool]
    if not serve:
        return None  # no serving pool to learn the level from: plan with the measurement
    flat = np.asarray(measured_w, dtype=float).reshape(-1)
    level = float(flat[serve].mean())
    out = flat.copy()
    idx = np.asarray(start, dtype=np.int64)
    out[idx] = np.maximum(out[idx], level)
    return out.reshape(np.shape(measured_w))
