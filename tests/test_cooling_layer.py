"""The daemon's MPC layer: the GPU operating target on the mean or on every GPU, its fallbacks."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.config import config_from_mapping
from daemon.core.cooling_layer import MpcLayer, Observation
from simplant.params import PlantParams
from simplant.thermal import ZonalRack
from tests.daemon_day import run_coolserve

N, G = 10, 8


def _settled_state(plant: ZonalRack, u: tuple[float, float], power, on=None):
    """The rack settled at setpoints ``u`` and GPU powers ``power``."""
    ss = plant.steady_state(*u, power, on)
    state = plant.initial_state()
    state.server_c[:] = ss.exhaust_c
    state.gpu_c[:] = ss.gpu_c
    return state


def _observation(plant: ZonalRack, state, u, power, on, plan=None) -> Observation:
    """What the daemon observes of ``state`` at applied setpoints ``u``."""
    return Observation(
        return_c=float(plant.zones(state, *u, on).return_c),
        supply_c=u[0],
        airflow_m3s=u[1],
        gpu_c=state.gpu_c.copy(),
        gpu_power_w=power,
        server_on=on,
        plan_server_on=plan,
    )


def _settle(layer: MpcLayer, power: np.ndarray, steps: int = 40):
    """Closed loop: the plant steps 60 s at each decision's setpoint; returns the last
    decision and the plant's steady state at it."""
    plant = ZonalRack(PlantParams())
    on = np.ones(N, dtype=bool)
    u = (22.0, 2.0)
    state = _settled_state(plant, u, power)
    for _ in range(steps):
        d = layer.decide(_observation(plant, state, u, power, on), 60.0)
        u = (d.supply_c, d.airflow_m3s)
        state = plant.step(state, *u, power, on, 60.0)
    return d, plant.steady_state(*u, power)


@pytest.mark.parametrize("kind", ["mean", "hottest"])
def test_target_holds_its_level(kind: str) -> None:
    cfg = config_from_mapping({"mpc": {"gpu_target_of": kind, "gpu_target_c": 44.0}})
    power = np.full((N, G), 80.0)
    power[:4] = 125.0  # four hot servers
    d, ss = _settle(MpcLayer(cfg), power)
    level = 44.0 - cfg.mpc.temp_margin_c
    got = float(np.mean(ss.gpu_c)) if kind == "mean" else float(np.max(ss.gpu_c))
    assert got == pytest.approx(level, abs=0.3)
    assert d.reason.startswith("mean GPU target 44 C" if kind == "mean" else "GPU target 44 C")


def test_mean_target_cools_less_than_the_hottest_target() -> None:
    power = np.full((N, G), 80.0)
    power[:4] = 125.0
    cooling = {}
    for kind in ("mean", "hottest"):
        cfg = config_from_mapping({"mpc": {"gpu_target_of": kind, "gpu_target_c": 44.0}})
        cooling[kind] = _settle(MpcLayer(cfg), power)[1]
    assert np.mean(cooling["mean"].gpu_c) > np.mean(cooling["hottest"].gpu_c) + 0.3
    assert cooling["mean"].cooling_power_w < cooling["hottest"].cooling_power_w


def test_unattainable_mean_target_falls_back_to_the_hard_limits() -> None:
    cfg = config_from_mapping({"mpc": {"gpu_target_of": "mean", "gpu_target_c": 30.0}})
    power = np.full((N, G), 150.0)
    d, ss = _settle(MpcLayer(cfg), power, steps=3)
    assert d.feasible
    assert np.max(ss.gpu_c) <= cfg.limits.gpu_max_c
    assert d.reason.startswith("GPU target unattainable at this load")


def test_daemon_plans_cooling_for_servers_before_waking_them(tmp_path) -> None:
    """The air flows change the moment a server wakes: the cooling unit gets setpoints planned
    for the new set of servers first (same time, logged before the servers are on)."""
    # no GPU target: the MPC rides the cold-aisle limit
    res, recs = run_coolserve(tmp_path, 1.0, {"mpc": {"gpu_target_c": None}})
    pre = [i for i, r in enumerate(recs) if r["reason"].startswith("before waking servers")]
    assert pre, "no server woke in the first hour"
    for i in pre:
        before, now, after = recs[i - 1], recs[i], recs[i + 1]
        assert now["layer"] == "cooling"
        assert before["layer"] == "sizing" and before["t_s"] == now["t_s"]
        # then the servers wake, and the rack change triggers the regular re-decision at once
        assert after["layer"] == "cooling" and after["t_s"] == now["t_s"]
        assert not after["reason"].startswith("before waking")
    assert res.metrics["thermal_violations"] == 0


def test_planning_for_waking_servers_keeps_safe_setpoints_and_replans_unsafe_ones() -> None:
    cfg = config_from_mapping({"mpc": {"gpu_target_c": None}})
    power = np.full((N, G), 120.0)
    power[8:] = 0.0  # two servers in standby
    on = np.ones(N, dtype=bool)
    on[8:] = False
    plant = ZonalRack(PlantParams())
    waking = on.copy()
    waking[8] = True
    for u, expect_same in (((20.0, 2.5), True), ((26.4, 0.95), False)):
        layer = MpcLayer(cfg)
        layer.prev = u
        state = _settled_state(plant, u, power, on)
        layer.state = state.copy()
        z0 = plant.zones(state, *u, waking)
        unsafe = float(np.max(np.asarray(z0.cold_c)[waking])) > (
            cfg.limits.cold_max_c - cfg.mpc.temp_margin_c
        )
        assert unsafe != expect_same
        d = layer.decide(_observation(plant, state, u, power, on, waking), 1.0)
        z = plant.zones(state, d.supply_c, d.airflow_m3s, waking)
        assert float(np.max(np.asarray(z.cold_c)[waking])) <= cfg.limits.cold_max_c
        if expect_same:
            assert (d.supply_c, d.airflow_m3s) == u and "as they are" in d.reason
        else:
            assert (d.supply_c, d.airflow_m3s) != u


def test_planning_for_waking_servers_leaves_the_observer_alone() -> None:
    cfg = config_from_mapping({"mpc": {"gpu_target_c": None}})
    power = np.full((N, G), 120.0)
    on = np.ones(N, dtype=bool)
    on[8:] = False
    plant = ZonalRack(PlantParams())
    u = (26.4, 0.95)  # rides the cold-aisle limit: waking a server needs new setpoints
    state = _settled_state(plant, u, power, on)
    layer = MpcLayer(cfg)
    layer.prev, layer.state = u, state.copy()
    waking = on.copy()
    waking[8] = True
    obs = _observation(plant, state, u, power, on, waking)
    bias = layer.mpc.gpu_bias_c.copy()
    d = layer.decide(obs, 30.0)
    assert (d.supply_c, d.airflow_m3s) != u  # re-planned for the woken server
    np.testing.assert_array_equal(layer.state.server_c, state.server_c)  # observer not stepped
    np.testing.assert_array_equal(layer.mpc.gpu_bias_c, bias)
    assert layer.prev == (d.supply_c, d.airflow_m3s)  # the applied setpoint: origin of slews
