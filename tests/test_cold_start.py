"""A daemon started without any demand history (a first live start under load)."""

from __future__ import annotations

from daemon.config import config_from_mapping
from daemon.core.decision_log import read_decisions
from daemon.core.policy import COOLSERVE
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload
from daemon.sim.run import SimOptions, run_policy


def test_cold_start_keeps_every_server_until_demand_is_observed(tmp_path):
    cfg = config_from_mapping({})
    prof = load_default_profile()
    tr = default_workload(cfg, prof, 0.25, 0).trace  # no history given to the daemon
    log = tmp_path / "d.jsonl"
    res = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, decision_log_path=str(log)), prof)
    first = next(iter(read_decisions(log, "sizing")))
    assert first["output"]["n_servers"] == cfg.plant.rack.n_servers
    assert "no forecast yet" in first["reason"] and first["inputs"]["source"] == "unknown"
    m = res.metrics
    # (with the old 1000 tokens/s prior: 1 server for 30 min, 38,947 of 40,213 requests
    # unfinished and p50 184 s)
    assert m["dropped_requests"] == 0 and m["latency_p50_s"] < 10.0


def test_a_configured_prior_is_planned_for():
    from daemon.core.demand import DemandHistory
    from daemon.core.forecast_source import HistoryForecaster

    cfg = config_from_mapping({"forecaster": {"prior_tokens_per_s": 5000.0}})
    f = HistoryForecaster(cfg, DemandHistory(step_s=600.0))
    tokens, source = f(0.0, 1800.0)
    assert source == "prior" and tokens == 5000.0 * 1800.0


def test_queue_guard_reads_the_rate_over_the_span_observed(tmp_path):
    # A configured prior far below the load sizes one server; the guard's re-plan 10 s later
    # must see the observed rate, not that rate diluted over a whole 5-min window (0.91 servers).
    cfg = config_from_mapping({"forecaster": {"prior_tokens_per_s": 1000.0}})
    prof = load_default_profile()
    tr = default_workload(cfg, prof, 0.25, 0).trace
    log = tmp_path / "d.jsonl"
    run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, decision_log_path=str(log)), prof)
    sizing = list(read_decisions(log, "sizing"))
    assert sizing[0]["output"]["n_servers"] == 1
    assert sizing[1]["t_s"] <= 30.0 and sizing[1]["output"]["n_servers"] >= 8


def test_a_servers_override_wins_before_any_forecast_exists():
    """The no-forecast branch returned every server whatever the operator had set."""
    import asyncio
    import math

    from daemon.compose import compose
    from daemon.config import config_from_mapping
    from daemon.core.sizing_layer import decide_servers
    from tests.runtimes import dry_runtime

    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": 4}}}), dry_run=True)
    try:
        d = dry_runtime(comp, tokens_per_s=math.inf).daemon  # forecast: unknown
        assert decide_servers(d) == 4
        d.overrides.servers = 2
        assert decide_servers(d) == 2
        rec = d.decisions.last("sizing")
        assert rec.output["n_servers"] == 2 and "operator override: 2 servers" in rec.reason
    finally:
        asyncio.run(comp.aclose())


def test_the_backlog_after_the_day_is_reported_not_billed():
    """A burst at the end of the day: its tail is spent after the billed day (audit: +10.7 % of
    coolserve's energy on a burst trace went unreported)."""
    import numpy as np

    from simplant.traces import Trace

    cfg = config_from_mapping({"plant": {"rack": {"n_servers": 1}}})
    prof = load_default_profile()
    n = 3000  # all in the last 10 s of a 10-min day
    arrival = np.sort(590.0 + 10.0 * np.random.default_rng(0).random(n))
    tr = Trace(arrival, np.full(n, 500), np.full(n, 300), "test burst")
    res = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0), prof)  # the day ends at 605 s
    m = res.metrics
    assert m["backlog_tail_s"] > 10.0 and m["backlog_tail_energy_wh"] > 0.0
    quiet = Trace(np.array([1.0]), np.array([10]), np.array([5]), "test quiet")
    q = run_policy(cfg, COOLSERVE, quiet, SimOptions(seed=0), prof).metrics
    assert q["backlog_tail_s"] == 0.0 and q["backlog_tail_energy_wh"] == 0.0
