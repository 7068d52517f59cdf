"""Cooling MPC: constraints hold in closed loop, infeasibility, warm start, mismatch, slew."""

from __future__ import annotations

import numpy as np
import pytest

import daemon.controllers.mpc as mpc_mod
from daemon.config import LimitsConfig, MpcConfig
from daemon.controllers.mpc import CoolingMpc
from simplant.params import GpuThermalParams, PlantParams, RackGeometry
from simplant.thermal import ZonalRack

LIM = LimitsConfig()
# The controller at a 30 s period (the closed loops below decide every 30 s), with the
# default actuator rates (2 K and 0.5 m^3/s per 30 s).
_AT_30_S = {"sample_s": 30.0, "supply_slew_c_per_step": 2.0, "airflow_slew_m3s_per_step": 0.5}
CFG = MpcConfig(**_AT_30_S)
N, G = 10, 8


def _mpc(**cfg) -> CoolingMpc:
    return CoolingMpc(ZonalRack(PlantParams()), LIM, MpcConfig(**{**_AT_30_S, **cfg}))


def _settled(rack: ZonalRack, supply: float, airflow: float, power: float):
    ss = rack.steady_state(supply, airflow, power)
    state = rack.initial_state()
    state.server_c[:] = ss.exhaust_c
    state.gpu_c[:] = ss.gpu_c
    return state


def _closed_loop(plant: ZonalRack, mpc: CoolingMpc, load, t_end: int) -> dict:
    """Plant at 1 s, MPC every 30 s with a perfect forecast of the next two samples."""
    state = _settled(plant, 22.0, 2.0, load(0))
    u = (22.0, 2.0)
    worst = {"cold": -np.inf, "return": -np.inf, "gpu": -np.inf}
    decisions = []
    for t in range(t_end):
        if t % 30 == 0:
            fc = np.stack([np.full((N, G), load(t + 30 * k)) for k in range(CFG.horizon_steps)])
            d = mpc.decide(
                state,
                fc,
                None,
                u,
                measured=plant.zones(state, *u, None),
                elapsed_s=30.0 if t else None,
                applied_power_w=load(t - 1),
            )
            decisions.append(d)
            if t:
                assert abs(d.supply_c - u[0]) <= CFG.supply_slew_c_per_step + 1e-6 or d.safe_mode
                assert abs(d.airflow_m3s - u[1]) <= CFG.airflow_slew_m3s_per_step + 1e-6 or (
                    d.safe_mode
                )
            u = (d.supply_c, d.airflow_m3s)
        z = plant.zones(state, *u, None)
        worst["cold"] = max(worst["cold"], float(z.cold_c.max()))
        worst["return"] = max(worst["return"], z.return_c)
        worst["gpu"] = max(worst["gpu"], float(state.gpu_c.max()))
        state = plant.step(state, *u, load(t), None, 1.0)
    return {"worst": worst, "decisions": decisions}


def _step_load(t: float) -> float:
    return 70.0 if t < 600 else 220.0


def test_constraints_hold_in_closed_loop_on_a_load_step() -> None:
    plant = ZonalRack(PlantParams())
    out = _closed_loop(plant, _mpc(), _step_load, 1500)
    w = out["worst"]
    assert w["cold"] <= LIM.cold_max_c
    assert w["return"] <= LIM.return_max_c
    assert w["gpu"] <= LIM.gpu_max_c
    assert all(d.feasible for d in out["decisions"])
    # Economic behaviour: warm supply at low load, colder once the GPUs are hot.
    supply = [d.supply_c for d in out["decisions"]]  # one per 30 s
    assert min(supply[5:18]) > 25.0
    assert max(supply[-10:]) < 23.5
    # The forecast is used: the supply drops one sample before the step reaches the plant.
    assert supply[19] < supply[18] - 1.0


def test_mismatched_model_still_keeps_limits() -> None:
    """Plant recirculates more, decays faster and runs hotter GPUs than the MPC's model."""
    plant = ZonalRack(
        PlantParams(
            rack=RackGeometry(recirculation_frac=0.08, supply_distance_decay=0.2),
            gpu_thermal=GpuThermalParams(resistance_k_per_w=0.092),
        )
    )
    mpc = _mpc()
    out = _closed_loop(plant, mpc, _step_load, 1500)
    w = out["worst"]
    assert w["cold"] <= LIM.cold_max_c
    assert w["gpu"] <= LIM.gpu_max_c
    assert np.all(mpc.gpu_bias_c > 0.0)  # learned that the plant's GPUs run hotter


def test_mismatch_without_correction_is_what_the_correction_fixes() -> None:
    """Without measured zones and GPU bias updates the same mismatch breaks the GPU limit."""
    plant = ZonalRack(
        PlantParams(gpu_thermal=GpuThermalParams(resistance_k_per_w=0.095, offset_k=12.5))
    )
    mpc = _mpc(gpu_bias_gain=0.0)
    state = _settled(plant, 22.0, 2.0, 220.0)
    u = (22.0, 2.0)
    for t in range(1200):
        if t % 30 == 0:
            d = mpc.decide(state, 220.0, None, u)
            u = (d.supply_c, d.airflow_m3s)
        state = plant.step(state, *u, 220.0, None, 1.0)
    assert state.gpu_c.max() > LIM.gpu_max_c


def test_infeasible_load_returns_safe_setpoint_with_reason() -> None:
    mpc = _mpc()
    rack = mpc.model
    state = _settled(rack, 22.0, 2.0, 300.0)
    d = mpc.decide(state, 300.0, None, (22.0, 2.0))
    assert not d.feasible and d.safe_mode
    assert d.supply_c == LIM.supply_min_c
    assert d.airflow_m3s == LIM.airflow_max_m3s
    assert "infeasible" in d.reason and "GPU" in d.reason
    assert d.predicted_gpu_max_c > LIM.gpu_max_c - CFG.temp_margin_c


def test_solver_error_returns_safe_setpoint(monkeypatch) -> None:
    def boom(*a, **k):
        raise ValueError("synthetic failure")

    monkeypatch.setattr(mpc_mod, "minimize", boom)
    mpc = _mpc()
    d = mpc.decide(_settled(mpc.model, 22.0, 2.0, 150.0), 150.0, None, (22.0, 2.0))
    assert d.safe_mode and not d.feasible
    assert "synthetic failure" in d.reason
    assert (d.supply_c, d.airflow_m3s) == (LIM.supply_min_c, LIM.airflow_max_m3s)


def test_solver_returning_infeasible_point_falls_back_safely(monkeypatch) -> None:
    class Res:
        success = False
        message = "synthetic: iteration limit"
        nit = 7

        def __init__(self, z):
            self.x = z

    def bad(fun, x0, **kw):
        return Res(np.tile([1.0, 0.0], CFG.horizon_steps))  # warmest supply, least air

    monkeypatch.setattr(mpc_mod, "minimize", bad)
    mpc = _mpc()
    d = mpc.decide(_settled(mpc.model, 22.0, 2.0, 220.0), 220.0, None, None)
    assert d.safe_mode and "synthetic" in d.reason and d.iterations == 7


def _run_decisions(reset_each_time: bool) -> tuple[list[int], list[tuple[float, float]]]:
    mpc = _mpc()
    plant = mpc.model
    state = _settled(plant, 22.0, 2.0, 180.0)
    u = (22.0, 2.0)
    iters, us = [], []
    for t in range(900):
        if t % 30 == 0:
            if reset_each_time:
                mpc.reset()
            d = mpc.decide(state, 180.0, None, u)
            assert d.feasible
            iters.append(d.iterations)
            u = (d.supply_c, d.airflow_m3s)
            us.append(u)
        state = plant.step(state, *u, 180.0, None, 1.0)
    return iters, us


def test_warm_start_reuses_previous_plan() -> None:
    warm_iters, warm_u = _run_decisions(reset_each_time=False)
    cold_iters, cold_u = _run_decisions(reset_each_time=True)
    assert sum(warm_iters) < sum(cold_iters)
    np.testing.assert_allclose(np.array(warm_u), np.array(cold_u), atol=0.05)


def test_slew_limits_bound_the_first_move() -> None:
    mpc = _mpc()
    state = _settled(mpc.model, 20.0, 2.8, 70.0)
    d = mpc.decide(state, 70.0, None, (20.0, 2.8))
    assert d.feasible
    assert abs(d.supply_c - 20.0) <= CFG.supply_slew_c_per_step + 1e-6
    assert abs(d.airflow_m3s - 2.8) <= CFG.airflow_slew_m3s_per_step + 1e-6
    # The optimizer uses the room it has: warmer and less air at low load.
    assert d.supply_c > 21.5 and d.airflow_m3s < 2.4
    for (s0, a0), (s1, a1) in zip(d.plan, d.plan[1:], strict=False):
        assert abs(s1 - s0) <= CFG.supply_slew_c_per_step + 1e-6
        assert abs(a1 - a0) <= CFG.airflow_slew_m3s_per_step + 1e-6


def test_optimum_is_cheaper_than_the_safe_setpoint() -> None:
    mpc = _mpc()
    state = _settled(mpc.model, 22.0, 2.0, 150.0)
    d = mpc.decide(state, 150.0, None, None)
    safe = mpc.model.steady_state(LIM.supply_min_c, LIM.airflow_max_m3s, 150.0)
    assert d.feasible
    assert d.predicted_cooling_power_w < 0.8 * safe.cooling_power_w
    assert d.reason.startswith("optimal")


def test_forecast_shapes_and_server_mask() -> None:
    mpc = _mpc()
    state = _settled(mpc.model, 22.0, 2.0, 100.0)
    p = np.full((N, G), 100.0)
    for fc in (100.0, p, p[None], np.stack([p, p, p])):
        assert mpc.decide(state, fc, None, None).feasible
    with pytest.raises(ValueError, match="gpu_power_forecast_w"):
        mpc.decide(state, np.zeros((N, G + 1)), None, None)
    # Hot forecast only on servers that are off: their GPUs dissipate nothing.
    hot = np.full((N, G), 100.0)
    hot[5:] = 400.0
    on = np.arange(N) < 5
    assert mpc.decide(state, hot, on, None).feasible


def test_measured_return_alone_shifts_the_return_prediction() -> None:
    mpc = _mpc()
    state = _settled(mpc.model, 22.0, 2.0, 150.0)
    u = (22.0, 2.0)
    ret = mpc.model.zones(state, *u).return_c
    plain = mpc.decide(state, 150.0, None, u)
    mpc.reset()
    biased = mpc.decide(state, 150.0, None, u, measured_return_c=ret + 2.0)
    assert biased.predicted_return_max_c == pytest.approx(
        plain.predicted_return_max_c + 2.0, abs=0.5
    )
    mpc.reset()
    hot = mpc.decide(state, 150.0, None, u, measured_return_c=LIM.return_max_c + 5.0)
    assert hot.safe_mode and "return" in hot.reason


def test_server_mask_may_change_over_the_horizon() -> None:
    """Servers 5-9 switch off after the first sample: their forecast power no longer counts."""
    mpc = _mpc()
    state = _settled(mpc.model, 22.0, 2.0, 100.0)
    fc = np.full((2, N, G), 100.0)
    fc[1, 5:] = 400.0
    on = np.ones((2, N), dtype=bool)
    assert mpc.decide(state, fc, on, None).safe_mode  # 400 W GPUs cannot stay below 55 C
    on[1, 5:] = False
    mpc.reset()
    assert mpc.decide(state, fc, on, None).feasible
    with pytest.raises(ValueError, match="server_on"):
        mpc.decide(state, fc, np.ones((2, N + 1), dtype=bool), None)
