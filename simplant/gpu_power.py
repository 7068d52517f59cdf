"""GPU power P_GPU(f, U) = a3*f*U + a2*f + a1*U + a0 and its least-squares fit to Tables I-II.

``f`` is the applied graphics clock in MHz, ``U`` the GPU utilization in [0, 1]: the fraction of
time the GPU executes work (NVML ``utilization.gpu``; the serving model's busy fraction).

How the tables become fit rows (reasons in ``docs/gpu-and-serving-model.md``):

* Table II: power per GPU, U = 1 (a pool serving a request stream is never idle), clock =
  min(requested, ``hw_max_clock_mhz``) because a V100-SXM2 cannot run above 1530 MHz.
* Table I: power per pool / TP = per GPU at the assumed clock ``table_i_clock_mhz`` (the paper
  gives none; default: the V100 default application clock); the utilization of each TP column is
  unknown, so it is a fitted parameter in [0, 1] (one per TP degree).
* Idle anchors: U = 0 means an idle GPU, ``idle_power_w`` at the lowest and highest table clocks
  (an estimate: nvidia-smi shows 39-45 W for an idle V100-SXM2 in P0). Without them the U scale
  has a free offset and a2, a0 are not identifiable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from simplant.paper_tables import TABLE_I, TABLE_II, TableI, TableII
from simplant.params import GpuPowerParams


def gpu_power_w(
    clock_mhz: np.ndarray | float,
    utilization: np.ndarray | float,
    p: GpuPowerParams,
    *,
    clamp: bool = True,
) -> np.ndarray:
    """Per-GPU power (W), vectorized; clamped to [min_power_w, max_power_w] unless not ``clamp``."""
    f = np.asarray(clock_mhz, dtype=float)
    # np.minimum/np.maximum rather than np.clip: the same values, less call overhead per step
    u = np.minimum(np.maximum(np.asarray(utilization, dtype=float), 0.0), 1.0)
    out = p.a3_w_per_mhz * f * u + p.a2_w_per_mhz * f + p.a1_w * u + p.a0_w
    if clamp:
        out = np.minimum(np.maximum(out, p.min_power_w), p.max_power_w)
    return out


@dataclass(frozen=True)
class FitRow:
    table: str  # "I", "II" or "idle"
    label: str  # e.g. "TP2 195k", "3047 tokens @1800"
    clock_mhz: float  # clock used in the fit (applied, not requested)
    utilization: float
    measured_w: float  # per GPU
    fitted_w: float

    @property
    def residual_w(self) -> float:
        return self.fitted_w - self.measured_w


@dataclass(frozen=True)
class FitReport:
    rows: tuple[FitRow, ...]
    table_i_utilization: dict[int, float]  # fitted U per TP degree

    def _res(self, table: str | None) -> np.ndarray:
        return np.array([r.residual_w for r in self.rows if table is None or r.table == table])

    def rmse_w(self, table: str | None = None) -> float:
        r = self._res(table)
        return float(np.sqrt(np.mean(r**2)))

    def max_abs_err_w(self, table: str | None = None) -> float:
        return float(np.max(np.abs(self._res(table))))

    @property
    def residuals_w(self) -> np.ndarray:
        return self._res(None)


@dataclass(frozen=True)
class FitSettings:
    hw_max_clock_mhz: float = 1530.0
    table_i_clock_mhz: float = 1312.0
    idle_power_w: float = 40.0
    idle_weight: float = 1.0


def _rows(t1: TableI, t2: TableII, s: FitSettings) -> tuple[list[tuple], int]:
    """(table, label, f, u_fixed or None, tp_index or -1, measured_w, weight)."""
    rows: list[tuple] = []
    f2 = np.minimum(t2.clocks_mhz, s.hw_max_clock_mhz)
    for i, f_req in enumerate(t2.clocks_mhz):
        for j, n in enumerate(t2.total_tokens):
            label = f"{n} tokens @{int(f_req)}"
            rows.append(("II", label, float(f2[i]), 1.0, -1, float(t2.gpu_power_w[i, j]), 1.0))
    per_gpu = t1.gpu_power_w
    for i, n in enumerate(t1.total_tokens):
        for k, tp in enumerate(t1.tps):
            label = f"TP{tp} {int(n // 1000)}k"
            rows.append(("I", label, s.table_i_clock_mhz, None, k, float(per_gpu[i, k]), 1.0))
    f_lo, f_hi = float(f2.min()), float(f2.max())
    for f in (f_lo, f_hi):
        rows.append(("idle", f"idle @{int(f)}", f, 0.0, -1, s.idle_power_w, s.idle_weight))
    return rows, len(t1.tps)


def fit_gpu_power(
    base: GpuPowerParams | None = None,
    settings: FitSettings | None = None,
    table_i: TableI = TABLE_I,
    table_ii: TableII = TABLE_II,
) -> tuple[GpuPowerParams, FitReport]:
    """Least-squares fit of a0..a3 (and Table I's per-TP utilization) to the paper's tables."""
    base = base or GpuPowerParams()
    s = settings or FitSettings()
    rows, n_tp = _rows(table_i, table_ii, s)
    f = np.array([r[2] for r in rows])
    u_fixed = np.array([np.nan if r[3] is None else r[3] for r in rows])
    tp_idx = np.array([r[4] for r in rows])
    meas = np.array([r[5] for r in rows])
    w = np.sqrt(np.array([r[6] for r in rows]))
    free = np.isnan(u_fixed)

    def util(x: np.ndarray) -> np.ndarray:
        u = u_fixed.copy()
        u[free] = x[4 + tp_idx[free]]
        return u

    def resid(x: np.ndarray) -> np.ndarray:
        a3, a2, a1, a0 = x[:4]
        u = util(x)
        return w * (a3 * f * u + a2 * f + a1 * u + a0 - meas)

    x0 = np.r_[0.1, 0.0, 0.0, 40.0, np.full(n_tp, 0.3)]
    lo = np.r_[-np.inf, -np.inf, -np.inf, -np.inf, np.zeros(n_tp)]
    hi = np.r_[np.inf, np.inf, np.inf, np.inf, np.ones(n_tp)]
    sol = least_squares(resid, x0, bounds=(lo, hi), method="trf", x_scale="jac")
    a3, a2, a1, a0 = (float(v) for v in sol.x[:4])
    params = base.model_copy(
        update={"a3_w_per_mhz": a3, "a2_w_per_mhz": a2, "a1_w": a1, "a0_w": a0}
    )
    u = util(sol.x)
    fitted = a3 * f * u + a2 * f + a1 * u + a0
    report = FitReport(
        rows=tuple(
            FitRow(r[0], r[1], float(f[i]), float(u[i]), float(meas[i]), float(fitted[i]))
            for i, r in enumerate(rows)
        ),
        table_i_utilization={tp: float(sol.x[4 + k]) for k, tp in enumerate(table_i.tps)},
    )
    return params, report
