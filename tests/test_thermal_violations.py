"""``thermal_violations`` counts 30 s samples with any violation, not the kinds summed."""

from __future__ import annotations

from daemon.config import config_from_mapping
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload, resolve_policies, run_policies
from simplant.world import Violations

# warm supply and little airflow: the GPU and the cold-zone limits are both passed at most samples
HOT = {
    "limits": {
        "supply_min_c": 25.0,
        "supply_max_c": 25.5,
        "airflow_min_m3s": 0.9,
        "airflow_max_m3s": 1.0,
        "cold_max_c": 26.0,
    }
}


def test_a_sample_with_two_kinds_is_one_violating_sample() -> None:
    v = Violations()
    v.count(gpu=True, cold=True, return_=False)
    v.count(gpu=False, cold=False, return_=False)
    v.count(gpu=False, cold=True, return_=True)
    assert (v.gpu, v.cold, v.return_, v.samples) == (1, 2, 1, 2)


def test_thermal_violations_never_exceed_the_samples() -> None:
    """Before: gpu + cold + return, 52 from 31 samples on this quarter hour."""
    cfg = config_from_mapping(HOT)
    prof = load_default_profile()
    work = default_workload(cfg, prof, 0.25, 0)
    (res,) = run_policies(cfg, resolve_policies(["baseline"], cfg, prof, work.trace), work)
    n, kinds = res.metrics["thermal_violations"], res.metrics["thermal_violations_by_kind"]
    assert kinds["gpu"] > 0 and kinds["cold"] > 0  # both kinds occur, mostly together
    assert max(kinds.values()) <= n <= len(res.samples)
    assert n < sum(kinds.values())
