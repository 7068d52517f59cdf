"""Named policies and the comparison figures derived from them."""

from __future__ import annotations

import dataclasses

import pytest

from daemon.core.policy import ALL_NAMES, COOLSERVE, policy_by_name
from daemon.sim.compare import summarize
from daemon.sim.run import PolicyResult


def _result(name: str, compute_wh: float, cooling_wh: float) -> PolicyResult:
    m = {
        "compute_energy_wh": compute_wh,
        "cooling_energy_wh": cooling_wh,
        "mean_gpu_temp_c": 45.0,
        "latency_p50_s": 4.0,
    }
    return PolicyResult(name, m, [], [], {}, [], 1.0)


def test_coolserve_pid_differs_from_coolserve_only_in_cooling() -> None:
    p = policy_by_name("coolserve-pid")
    assert p.cooling == "pid" and "coolserve-pid" in ALL_NAMES
    same = {f.name for f in dataclasses.fields(p)} - {"name", "cooling"}
    assert all(getattr(p, k) == getattr(COOLSERVE, k) for k in same)
    with pytest.raises(ValueError, match="unknown policy"):
        policy_by_name("coolserve-mpc")


def test_mpc_vs_pid_is_reported_both_ways() -> None:
    out = summarize(
        [
            _result("baseline", 400.0, 100.0),
            _result("mpc-only", 400.0, 80.0),
            _result("coolserve", 250.0, 60.0),
            _result("coolserve-pid", 250.0, 75.0),
        ],
        n_gpus=80,
    )
    assert out["mpc_vs_pid_cooling_energy_pct"] == pytest.approx(20.0)
    assert out["mpc_vs_pid_under_hierarchy_pct"] == pytest.approx(20.0)
    only = summarize([_result("baseline", 400.0, 100.0), _result("coolserve", 250.0, 60.0)], 80)
    assert "mpc_vs_pid_under_hierarchy_pct" not in only
