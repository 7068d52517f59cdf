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


def _table(*points):
    """Grid-table rows (cooling W, GPU mean, GPU max, cold max, return) of feasible points."""
    return np.array([(w, g, g + 1.0, 25.0, 30.0) for w, g in points])


def test_joint_bound_picks_the_cheapest_mix_that_meets_the_day_mean():
    lim = config_from_mapping({}).limits
    # sample A: 10 W at 45 C or 20 W at 43 C; sample B: 10 W at 44 C or 30 W at 42 C.
    # Day mean <= 43.5 C: cooling A more (A2 + B1, 15 W, 43.5 C) beats B (A1 + B2, 20 W).
    tables = [_table((10, 45), (20, 43)), _table((10, 44), (30, 42))]
    j = cooling_bound._joint_bound(tables, lim, 26.5, 0.5, 43.5)
    assert j["mean_cooling_w"] == 15.0 and j["gpu_mean_c"] == 43.5
    assert abs(j["dual_cooling_w"] - 15.0) < 1e-6  # the Lagrangian bound is tight here
    # a loose target costs nothing extra (price 0), an unreachable one is reported as such
    assert cooling_bound._joint_bound(tables, lim, 26.5, 0.5, 50.0)["mean_cooling_w"] == 10.0
    assert (
        cooling_bound._joint_bound(tables, lim, 26.5, 0.5, 42.0)["gpu_mean_unreachable_c"] == 42.5
    )


def test_joint_bound_drops_points_over_a_limit():
    lim = config_from_mapping({}).limits
    hot = np.array([(5.0, 40.0, 41.0, 26.9, 30.0)])  # cheap and cool GPUs, but cold zone 26.9 C
    tables = [np.concatenate([_table((10, 45), (20, 43)), hot])]
    assert cooling_bound._joint_bound(tables, lim, 26.5, 0.5, 44.0)["mean_cooling_w"] == 20.0
    assert cooling_bound._joint_bound(tables, lim, 27.0, 0.5, 44.0)["mean_cooling_w"] == 5.0
    # a sample with no feasible point at all
    assert cooling_bound._joint_bound([hot], lim, 26.5, 0.5, 44.0) == {"infeasible_samples": 1}


def test_joint_bound_splits_identical_samples_at_the_critical_price():
    lim = config_from_mapping({}).limits
    # two identical samples, target halfway: the price moves both to 43 C (20 W); one is then
    # moved back, meeting the mean at 44 C for 15 W, which the dual bound confirms optimal
    tables = [_table((10, 45), (20, 43))] * 2
    j = cooling_bound._joint_bound(tables, lim, 26.5, 0.5, 44.0)
    assert j["mean_cooling_w"] == 15.0 and j["gpu_mean_c"] == 44.0
    assert abs(j["dual_cooling_w"] - 15.0) < 1e-6


def test_along_with_a_gpu_mean_reports_the_joint_bound(capsys):
    import json

    args = "--along coolserve-pid --hours 0.1 --stride 4 --gpu-mean-max-c 40 --json"
    cooling_bound.main(args.split())
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    j = out["joint_gpu_mean"]["margin"]
    # holding the GPUs cooler costs more than the limits alone, and the dual bounds the choice
    assert j["gpu_mean_c"] <= 40.0 + 1e-9
    assert j["dual_cooling_w"] <= j["mean_cooling_w"] + 1e-6
    assert j["mean_cooling_w"] > j["coarse_grid_no_gpu_mean_w"]
    assert j["max_saving_pct"] >= j["feasible_choice_saving_pct"]
