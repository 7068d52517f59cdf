"""The paper's measured tables as data (V100-SXM2-16GB, Llama-2-7B, vLLM).

* Table I (``tab:tp_metrics``): per TP degree and total-token level, mean latency, GPU
  temperature and power. The power grows ~2x per TP doubling (145 / 299 / 598 W), so it is the
  **sum over the pool's GPUs** (about 73 W per GPU); the clock is not stated.
* Table II (``tab:freq_metrics``): TP2 at five requested clocks for three workloads (3047, 2373,
  935 total tokens): latency, power, temperature. The power (68-220 W) is read **per GPU**: per
  pool it would be 34-110 W per GPU, below what a V100 draws while it decodes.
* Table III: the job-class thresholds live in :mod:`daemon.job_classes` (single source).
* Table V (``tab:tp_schedule_main``): the TP pool counts per five-minute window.

The reading of each table is documented in ``docs/gpu-and-serving-model.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.job_classes import DEFAULT_THRESHOLDS, JobClass

TP_DEGREES: tuple[int, ...] = (2, 4, 8)


@dataclass(frozen=True)
class TableI:
    """Arrays of shape (rows, 3); columns are TP2, TP4, TP8."""

    total_tokens: np.ndarray  # (rows,)
    latency_s: np.ndarray
    temp_c: np.ndarray
    pool_power_w: np.ndarray  # per pool (sum over its GPUs)
    tps: tuple[int, ...] = TP_DEGREES

    @property
    def gpu_power_w(self) -> np.ndarray:
        """Per-GPU power: pool power divided by the TP degree."""
        return self.pool_power_w / np.asarray(self.tps, dtype=float)


def _ro(a: list) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    arr.setflags(write=False)
    return arr


TABLE_I = TableI(
    total_tokens=_ro([195_000, 179_000, 177_000, 168_000, 150_000]),
    latency_s=_ro(
        [
            [0.473, 0.395, 0.365],
            [0.435, 0.384, 0.355],
            [0.423, 0.378, 0.355],
            [0.368, 0.355, 0.344],
            [0.355, 0.279, 0.233],
        ]
    ),
    temp_c=_ro(
        [
            [54.7, 50.8, 47.4],
            [54.1, 50.0, 47.0],
            [53.6, 49.6, 46.6],
            [53.4, 49.5, 46.6],
            [53.2, 49.0, 46.6],
        ]
    ),
    pool_power_w=_ro(
        [
            [145, 299, 598],
            [145, 298, 597],
            [145, 298, 596],
            [145, 297, 596],
            [140, 289, 581],
        ]
    ),
)


@dataclass(frozen=True)
class TableII:
    """TP2 rows at each requested clock; arrays of shape (clocks, 3), columns per workload."""

    clocks_mhz: np.ndarray  # requested clocks (1600/1800 exceed the V100's 1530 MHz)
    total_tokens: tuple[int, ...]
    job_class: tuple[JobClass, ...]  # the class each workload stands for in the profile
    latency_s: np.ndarray
    gpu_power_w: np.ndarray  # per GPU
    temp_c: np.ndarray
    tp: int = 2

    def column(self, cls: JobClass) -> int:
        return self.job_class.index(JobClass(cls))


TABLE_II = TableII(
    clocks_mhz=_ro([1000, 1200, 1400, 1600, 1800]),
    total_tokens=(3047, 2373, 935),
    job_class=(JobClass.L, JobClass.M, JobClass.S),
    latency_s=_ro(
        [
            [4.169, 3.673, 3.546],
            [3.811, 3.641, 3.487],
            [3.780, 3.623, 3.466],
            [3.732, 3.620, 3.465],
            [3.712, 3.615, 3.463],
        ]
    ),
    gpu_power_w=_ro(
        [
            [87.71, 68.90, 67.17],
            [169.41, 152.78, 77.66],
            [204.46, 187.50, 163.87],
            [209.13, 193.97, 164.17],
            [219.99, 194.85, 156.58],
        ]
    ),
    temp_c=_ro(
        [
            [42, 42, 40],
            [43, 43, 40],
            [45, 44, 43],
            [46, 45, 43],
            [47, 45, 43],
        ]
    ),
)

# Table III: the class thresholds (context < 256 & generated < 100 -> S, ...).
TABLE_III = DEFAULT_THRESHOLDS

# Table V: pools per TP degree in the twelve five-minute windows W1..W12 of the real run.
TABLE_V_SCHEDULE: dict[int, tuple[int, ...]] = {
    2: (0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 2),
    4: (0, 0, 0, 1, 1, 2, 2, 2, 1, 1, 0, 0),
    8: (1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0),
}

# Table VI: baseline (one TP8 pool, fixed clock) vs controlled, real 1-hour run.
TABLE_VI: dict[str, tuple[float, float]] = {
    "computing_energy_wh_per_gpu": (54.8, 41.6),
    "cooling_energy_wh_per_gpu": (291.0, 202.2),
    "temp_c": (50.1, 41.6),
    "latency_s": (2.31, 2.28),
}

# The paper's DVFS clock set F (eq. 10).
PAPER_CLOCKS_MHZ: tuple[int, ...] = (1000, 1200, 1400, 1600, 1800)
