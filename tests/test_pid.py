"""PID baseline: sign convention, per-second gains, clamping, anti-windup, closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.config import LimitsConfig, PidConfig
from daemon.controllers.pid import PidController
from simplant.params import PlantParams
from simplant.thermal import ZonalRack

LIM = LimitsConfig()


def _pid(**kw) -> PidController:
    return PidController(PidConfig(**kw), LIM)


def test_sign_convention_hot_return_means_colder_supply() -> None:
    pid = _pid(kd_s=0.0)
    hot = pid.update(34.0, 30.0)
    assert hot.error_c == pytest.approx(2.0)
    assert hot.supply_c < pid.bias_c
    pid.reset()
    cold = pid.update(30.0, 30.0)
    assert cold.supply_c > pid.bias_c


def test_bias_defaults_to_middle_of_output_range_and_airflow_is_fixed() -> None:
    pid = _pid()
    # Output range: supply_min .. min(supply_max, cold_max - inlet_margin) = 18 .. 26.5.
    assert pid.supply_max_c == pytest.approx(26.5)
    assert pid.bias_c == pytest.approx(22.25)
    d = pid.update(32.0, 30.0)
    assert d.supply_c == pytest.approx(22.25)
    assert d.airflow_m3s == PidConfig().fixed_airflow_m3s
    assert _pid(fixed_airflow_m3s=10.0).airflow_m3s == LIM.airflow_max_m3s


def test_gains_are_per_second() -> None:
    """Same error for the same time gives the same integral whatever the sample time."""
    a, b = _pid(kp=0.0, kd_s=0.0, ki_per_s=0.01), _pid(kp=0.0, kd_s=0.0, ki_per_s=0.01)
    for _ in range(60):
        da = a.update(33.0, 1.0)
    for _ in range(2):
        db = b.update(33.0, 30.0)
    assert da.i_term_c == pytest.approx(0.01 * 1.0 * 60.0)
    assert db.i_term_c == pytest.approx(da.i_term_c)
    assert db.supply_c == pytest.approx(da.supply_c)


def test_derivative_acts_on_measurement_rate_per_second() -> None:
    pid = _pid(kp=0.0, ki_per_s=0.0, kd_s=10.0)
    pid.update(32.0, 5.0)
    d = pid.update(32.5, 5.0)  # +0.1 K/s
    assert d.d_term_c == pytest.approx(1.0)
    assert d.supply_c == pytest.approx(pid.bias_c - 1.0)


def test_output_is_clamped_to_supply_limits() -> None:
    pid = _pid()
    for r in (100.0, -50.0, 32.0, 45.0, 20.0):
        d = pid.update(r, 30.0)
        assert LIM.supply_min_c <= d.supply_c <= pid.supply_max_c
    pid.reset()
    d = pid.update(60.0, 30.0)
    assert d.supply_c == LIM.supply_min_c and d.saturated
    assert "coldest" in d.reason


def test_anti_windup_bounds_integral_and_recovers_fast() -> None:
    pid = _pid(kp=1.0, ki_per_s=0.03, kd_s=0.0)
    # One hour with the return 5 K below its setpoint: output pinned at the warmest supply.
    for _ in range(120):
        d = pid.update(27.0, 30.0)
        assert d.supply_c == pid.supply_max_c
    # A naive integrator would hold 0.03 * -5 * 3600 = -540 K; conditional integration stops
    # as soon as the output saturates (here at most one sample's worth).
    assert abs(pid.integral_c) <= 0.03 * 5.0 * 30.0 + 1e-12
    # Return jumps 2 K above setpoint: the supply leaves saturation at the very next sample.
    d = pid.update(34.0, 30.0)
    assert d.supply_c < pid.supply_max_c
    assert not d.saturated


def test_integral_is_bounded_to_the_supply_span() -> None:
    pid = _pid(kp=0.0, ki_per_s=1.0, kd_s=0.0, bias_supply_c=18.0)
    for _ in range(50):
        pid.update(32.5, 30.0)  # pushes colder; output already at its minimum
    assert abs(pid.integral_c) <= pid.supply_max_c - LIM.supply_min_c


def test_supply_stays_below_the_inlet_limit_at_low_load() -> None:
    """At low load the return is below setpoint and the output pins high, but never so high
    that recirculation pushes a cold zone over limits.cold_max_c."""
    rack = ZonalRack(PlantParams())
    pid = _pid()
    state, supply = rack.initial_state(), pid.bias_c
    for t in range(3600):
        z = rack.zones(state, supply, pid.airflow_m3s, None)
        assert z.cold_c.max() <= LIM.cold_max_c
        if t % 30 == 0:
            supply = pid.update(z.return_c, 30.0).supply_c
        state = rack.step(state, supply, pid.airflow_m3s, 60.0, None, 1.0)
    assert supply == pid.supply_max_c


def test_invalid_inputs() -> None:
    pid = _pid()
    with pytest.raises(ValueError, match="dt_s"):
        pid.update(30.0, 0.0)
    with pytest.raises(ValueError, match="return_c"):
        pid.update(float("nan"), 30.0)


def _closed_loop(cfg: PidConfig) -> tuple[np.ndarray, np.ndarray]:
    rack = ZonalRack(PlantParams())
    pid = PidController(cfg, LIM)
    state, supply = rack.initial_state(), pid.bias_c
    rets, sups = [], []
    for t in range(5400):
        power = 220.0 if t < 2700 else 150.0
        z = rack.zones(state, supply, pid.airflow_m3s, None)
        if t % 30 == 0:
            supply = pid.update(z.return_c, 30.0).supply_c
            sups.append(supply)
        rets.append(z.return_c)
        state = rack.step(state, supply, pid.airflow_m3s, power, None, 1.0)
    return np.array(rets), np.array(sups)


def test_default_gains_track_the_setpoint_without_oscillating() -> None:
    rets, sups = _closed_loop(PidConfig())
    assert np.abs(rets[2400:2700] - 32.0).max() < 0.05
    assert np.abs(rets[5100:] - 32.0).max() < 0.05
    assert np.abs(np.diff(sups[-10:])).max() < 0.01


def test_paper_gains_limit_cycle_on_this_plant() -> None:
    """Documents why the defaults differ from the paper's Kp 4.5, Ki 0.18, Kd 0.1."""
    rets, sups = _closed_loop(PidConfig(kp=4.5, ki_per_s=0.18, kd_s=0.1))
    assert np.abs(np.diff(sups[-20:])).min() > 0.5  # alternates every sample
    assert rets[5100:].max() - rets[5100:].min() > 0.2
