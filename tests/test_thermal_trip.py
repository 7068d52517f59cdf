"""When GPU temperatures start safe mode (controllers/thermal_trip.py)."""

from __future__ import annotations

import math

import numpy as np

from daemon.controllers.thermal_trip import hard_limit_trip, hottest_on_gpu_c

# 3 servers x 2 GPUs, server-major
TEMPS = np.array([60.0, 61.0, 70.0, 91.0, 95.0, 55.0])


def test_hottest_counts_only_gpus_of_powered_on_servers() -> None:
    assert hottest_on_gpu_c(TEMPS, np.array([True, True, False]), 2) == 91.0
    assert hottest_on_gpu_c(TEMPS, np.array([True, False, False]), 2) == 61.0
    assert hottest_on_gpu_c(TEMPS, np.array([False, False, False]), 2) == -math.inf


def test_a_powered_on_gpu_above_the_hard_limit_trips_with_its_reason() -> None:
    assert hard_limit_trip(TEMPS, np.array([True, True, False]), 2, 90.0) == (
        "GPU at 91.0 C > hard limit 90.0"
    )


def test_at_the_limit_or_hot_only_in_standby_does_not_trip() -> None:
    assert hard_limit_trip(TEMPS, np.array([True, True, False]), 2, 91.0) is None
    assert hard_limit_trip(TEMPS, np.array([True, False, False]), 2, 90.0) is None
    assert hard_limit_trip(TEMPS, np.array([False, False, False]), 2, 0.0) is None
