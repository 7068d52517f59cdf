"""best-static, the offline single configuration: it says so when nothing keeps the limits."""

from __future__ import annotations

from daemon.config import config_from_mapping
from daemon.profile import load_default_profile
from daemon.sim.best_static import derive_best_static
from daemon.sim.compare import default_workload


def _derive(limits: dict):
    cfg = config_from_mapping({"plant": {"rack": {"n_servers": 2}}, "limits": limits})
    prof = load_default_profile()
    return derive_best_static(cfg, prof, default_workload(cfg, prof, 0.25, 0).trace), cfg


def test_a_feasible_best_static_has_no_note():
    p, cfg = _derive({})
    assert p.note is None
    # a setpoint that keeps the limits was found: not the fallback to the safest one
    assert (p.static_supply_c, p.static_airflow_m3s) != (
        cfg.limits.supply_min_c,
        cfg.limits.airflow_max_m3s,
    )


def test_no_setpoint_within_the_limits_is_noted_not_silent(caplog):
    """limits.gpu_max_c 40: 358 of 361 samples violated and savings were still taken against it
    with no word (audit)."""
    p, cfg = _derive({"gpu_max_c": 40.0})
    assert p.note and "no fixed setpoint keeps every thermal limit" in p.note
    assert (p.static_supply_c, p.static_airflow_m3s) == (
        cfg.limits.supply_min_c,
        cfg.limits.airflow_max_m3s,
    )
    assert any("best-static" in r.getMessage() for r in caplog.records)
