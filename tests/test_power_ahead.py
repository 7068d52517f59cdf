"""The GPU power the cooling MPC plans with while pools are starting."""

from __future__ import annotations

import numpy as np

from daemon.config import config_from_mapping
from daemon.core.cooling_layer import MpcLayer, Observation
from daemon.core.power_ahead import power_ahead_w
from simplant.params import PlantParams
from simplant.thermal import ZonalRack
from tests.daemon_day import run_coolserve

N, G = 10, 8


def test_starting_pools_are_planned_at_the_serving_pools_level():
    p = np.full((2, 4), 40.0)
    p[0, :2] = [200.0, 220.0]  # a serving TP2 pool on GPUs 0-1
    p[1, 3] = 250.0  # a starting GPU that already draws more than the level keeps its own
    out = power_ahead_w(p, [(4, 5), (7,)], [(0, 1)])
    assert out is not None and out.shape == (2, 4)
    assert out.reshape(-1).tolist() == [200, 220, 40, 40, 210, 210, 40, 250]
    assert p[0, 0] == 200.0 and p[1, 0] == 40.0  # the measurement is not changed
    assert power_ahead_w(p, [], [(0, 1)]) is None  # nothing starting: plan with the measurement
    assert power_ahead_w(p, [(4,)], []) is None  # nothing serving yet: no level to learn from


def _obs(plant, power, ahead):
    on = np.ones(N, dtype=bool)
    state = plant.initial_state()
    return Observation(
        return_c=float(plant.zones(state, 22.0, 2.0, on).return_c),
        supply_c=22.0,
        airflow_m3s=2.0,
        gpu_c=state.gpu_c.copy(),
        gpu_power_w=power,
        server_on=on,
        gpu_power_ahead_w=ahead,
    )


def test_the_mpc_plans_with_the_power_ahead():
    cfg = config_from_mapping({"mpc": {"gpu_target_c": None}})
    plant = ZonalRack(PlantParams())
    low = np.full((N, G), 60.0)
    high = np.full((N, G), 220.0)
    held = MpcLayer(cfg).decide(_obs(plant, low, None), 60.0)
    ahead = MpcLayer(cfg).decide(_obs(plant, low, high), 60.0)
    same = MpcLayer(cfg).decide(_obs(plant, high, None), 60.0)
    # planning for the step ahead moves towards the setpoints of that power (colder supply,
    # more air) where the measured power held would not (the state still carries the low
    # power's heat, so it does not land on them exactly)
    assert ahead.supply_c < held.supply_c and ahead.airflow_m3s > held.airflow_m3s
    assert same.supply_c < held.supply_c and same.airflow_m3s > held.airflow_m3s


def test_the_day_starts_without_overshooting_the_cold_zone_target(tmp_path):
    # five servers wake at once and their pools ramp from loading to serving within two
    # minutes; planned with the measured power held, the hottest cold zone reached 26.66 C
    # against the MPC's 26.5 C (27 C less its 0.5 K margin)
    res, _ = run_coolserve(tmp_path, 0.1, {"mpc": {"gpu_target_c": None}})
    assert max(s.max_cold_c for s in res.samples) <= 26.52
