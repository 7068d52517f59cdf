"""The cooling bound of bench/cooling_bound.py and the dry run's per-sample hook it reads."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from daemon.config import config_from_mapping
from daemon.core.policy import BASELINE
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload
from daemon.sim.run import SimOptions, run_policy
from simplant.thermal import ZonalRack

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import cooling_bound


def test_on_sample_sees_the_world_once_per_sample():
    cfg = config_from_mapping({})
    prof = load_default_profile()
    tr = default_workload(cfg, prof, 0.1, 0).trace
    seen = []

    def record(world) -> None:
        seen.append((world.now_s, float(world.gpu_power_w.sum()), world.server_on.copy()))

    res = run_policy(cfg, BASELINE, tr, SimOptions(seed=0, on_sample=record), prof)
    assert len(seen) == len(res.samples) > 0
    assert [t for t, _, _ in seen] == [s.t_s for s in res.samples]
    # the GPU power it sees is the one the sample's compute power is made of
    base = cfg.plant.rack.server_base_power_w * cfg.plant.rack.n_servers
    for (_, gpu_w, on), s in zip(seen, res.samples, strict=True):
        assert on.all() and abs(gpu_w + base - s.compute_power_w) < 1e-6


def test_cheapest_setpoint_meets_the_bound_and_a_looser_bound_costs_less():
    cfg = config_from_mapping({})
    lim, rack = cfg.limits, ZonalRack(cfg.plant)
    p = np.full((rack.n_servers, rack.gpus_per_server), 150.3)
    on = np.ones(rack.n_servers, dtype=bool)
    coarse = (
        np.arange(lim.supply_min_c, lim.supply_max_c + 1e-9, 0.25),
        np.arange(lim.airflow_min_m3s, lim.airflow_max_m3s + 1e-9, 0.05),
    )
    tight = cooling_bound._cheapest_w(rack, lim, p, on, 26.5, 0.5, coarse)
    loose = cooling_bound._cheapest_w(rack, lim, p, on, 27.0, 0.0, coarse)
    assert np.isfinite(tight) and loose < tight
    # the bench's fine single-load grid (0.1 K, 0.02 m3/s) finds 3,894 W at 26.5 C: the
    # coarse-then-fine search must not be worse than that grid by more than its resolution
    assert abs(tight - 3893.75) < 15.0
    # the fixed-airflow PID point at 2.5 m3/s costs more than the bound
    pid = rack.steady_state(26.26, 2.5, p, on)
    assert pid.cooling_power_w > tight
    # a cold-zone bound below the coldest supply cannot be met
    assert cooling_bound._cheapest_w(rack, lim, p, on, 10.0, 0.5, coarse) == float("inf")
