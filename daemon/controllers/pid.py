"""PID baseline (paper appendix): return-air temperature drives the RCU supply setpoint.

Sign convention: error e = return - setpoint (K). A return above its setpoint makes the supply
colder: supply = bias - (Kp*e + I + Kd*de/dt), I = integral of Ki*e dt. Gains are per second:
Kp in K/K, Ki in 1/s, Kd in s; ``dt_s`` is an argument (no clock here). The derivative acts on
the measurement (no kick when the setpoint changes). The supply is clamped to the supply limits
and, since the cold zones are warmer than the supply by the recirculated share, to at most
``limits.cold_max_c - pid.inlet_margin_c``. Anti-windup by conditional integration:
the integral moves at most up to the value that brings the output to the limit it is pushed
towards (never further into saturation), and it is bounded to the span of the output range.
Airflow is fixed (``pid.fixed_airflow_m3s``, clamped to the airflow limits).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from daemon.config import LimitsConfig, PidConfig


@dataclass(frozen=True, slots=True)
class PidDecision:
    supply_c: float
    airflow_m3s: float
    reason: str
    error_c: float
    p_term_c: float
    i_term_c: float
    d_term_c: float
    saturated: bool


class PidController:
    """Return-air PID; state (integral, last measurement) lives in the instance."""

    def __init__(self, cfg: PidConfig, limits: LimitsConfig) -> None:
        self.cfg = cfg
        self.limits = limits
        lo = limits.supply_min_c
        hi = max(lo, min(limits.supply_max_c, limits.cold_max_c - cfg.inlet_margin_c))
        self.supply_min_c, self.supply_max_c = lo, hi
        bias = cfg.bias_supply_c if cfg.bias_supply_c is not None else 0.5 * (lo + hi)
        self.bias_c = min(max(bias, lo), hi)
        self.airflow_m3s = min(
            max(cfg.fixed_airflow_m3s, limits.airflow_min_m3s), limits.airflow_max_m3s
        )
        self._i_limit_c = hi - lo
        self.reset()

    def reset(self) -> None:
        """Forget the integral and the derivative history."""
        self.integral_c = 0.0
        self._last_return_c: float | None = None

    def update(self, return_c: float, dt_s: float) -> PidDecision:
        """One control step with the measured return temperature ``return_c`` (deg C)."""
        if not math.isfinite(return_c):
            raise ValueError(f"return_c must be finite, got {return_c}")
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        cfg, lo, hi = self.cfg, self.supply_min_c, self.supply_max_c
        e = return_c - cfg.return_setpoint_c
        d_meas = 0.0 if self._last_return_c is None else (return_c - self._last_return_c) / dt_s
        self._last_return_c = return_c
        p_term = cfg.kp * e
        d_term = cfg.kd_s * d_meas
        # Conditional integration: integrate, but never past the point where the output
        # reaches a limit in the direction the error pushes it (the clamp could not follow).
        i_new = self.integral_c + cfg.ki_per_s * e * dt_s
        i_new = min(max(i_new, -self._i_limit_c), self._i_limit_c)
        if i_new < self.integral_c:  # pushing the output up (warmer supply)
            i_at_hi = self.bias_c - p_term - d_term - hi
            i_new = min(self.integral_c, max(i_new, i_at_hi))
        elif i_new > self.integral_c:  # pushing the output down (colder supply)
            i_at_lo = self.bias_c - p_term - d_term - lo
            i_new = max(self.integral_c, min(i_new, i_at_lo))
        self.integral_c = i_new
        raw = self.bias_c - (p_term + self.integral_c + d_term)
        supply = min(max(raw, lo), hi)
        saturated = supply != raw
        if saturated:
            side = "coldest" if supply == lo else "warmest"
            reason = (
                f"return {return_c:.2f} C vs setpoint {cfg.return_setpoint_c:.2f} C: "
                f"supply clamped at {side} {supply:.2f} C"
            )
        else:
            reason = f"return {return_c:.2f} C vs setpoint {cfg.return_setpoint_c:.2f} C"
        return PidDecision(
            supply_c=supply,
            airflow_m3s=self.airflow_m3s,
            reason=reason,
            error_c=e,
            p_term_c=p_term,
            i_term_c=self.integral_c,
            d_term_c=d_term,
            saturated=saturated,
        )
