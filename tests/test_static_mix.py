"""Static-TP policies (baseline, dvfs-only, mpc-only): the per-server pool mix fits tp.modes."""

from __future__ import annotations

import pytest

from daemon.config import ConfigError, config_from_mapping
from daemon.core.policy import BASELINE, whole_server_mix, with_static_mix
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload, resolve_policies, run_policies

PROFILED = (2, 4, 8)


def test_whole_server_mix_is_the_largest_allowed_degree_filling_the_server() -> None:
    assert whole_server_mix((2, 4, 8), PROFILED, 8) == {8: 1}  # the default rack
    assert whole_server_mix((2,), PROFILED, 8) == {2: 4}
    assert whole_server_mix((4,), PROFILED, 4) == {4: 1}
    assert whole_server_mix((2, 4), PROFILED, 2) == {2: 1}  # 4 does not divide the server
    assert whole_server_mix((1, 2), PROFILED, 8) == {2: 4}  # TP1 is not profiled


def test_no_possible_static_mix_is_refused_naming_tp_modes() -> None:
    with pytest.raises(ConfigError, match=r"tp\.modes \[1\]"):
        whole_server_mix((1,), PROFILED, 8)


def test_a_given_static_mix_outside_tp_modes_is_refused_not_filtered_to_nothing() -> None:
    with pytest.raises(ConfigError, match=r"tp\.modes \[2\]"):
        with_static_mix(BASELINE.with_(static_pools_per_server={8: 1}), (2,), PROFILED, 8)
    assert with_static_mix(BASELINE, (2,), PROFILED, 8).static_pools_per_server == {2: 4}


def test_baseline_serves_with_tp_modes_2() -> None:
    """Before: {8: 1} per server filtered through tp.modes [2] became zero pools, so the
    baseline dropped every request while billing the energy that savings are taken against."""
    cfg = config_from_mapping({"tp": {"modes": [2]}})
    prof = load_default_profile()
    work = default_workload(cfg, prof, 0.05, 0)
    (pol,) = resolve_policies(["baseline"], cfg, prof, work.trace)
    assert pol.static_pools_per_server == {2: 4}
    (res,) = run_policies(cfg, [pol], work, seed=0, workers=1)
    assert res.metrics["requests"] > 0
    assert res.metrics["dropped_requests"] == 0
