"""Scale-in stabilisation of the TP window and of sizing (daemon/controllers/scale_in.py)."""

import math
from collections import deque

from daemon.controllers.scale_in import remember_demand, stabilized_demand


def test_plans_for_the_highest_demand_within_the_window():
    recent = [(0.0, 50.0), (300.0, 80.0), (600.0, 60.0)]
    assert stabilized_demand(recent, 900.0, 40.0, 900.0) == 80.0
    # the 80 planned at 300 s leaves the window after 1200 s; 60 (at 600 s) is the highest left
    assert stabilized_demand(recent, 1201.0, 40.0, 900.0) == 60.0
    assert stabilized_demand(recent, 1501.0, 40.0, 900.0) == 40.0


def test_scale_out_is_never_delayed():
    recent = [(0.0, 50.0), (300.0, 80.0)]
    assert stabilized_demand(recent, 600.0, 120.0, 900.0) == 120.0


def test_ignores_non_finite_and_future_entries():
    recent = [(0.0, math.nan), (100.0, math.inf), (900.0, 500.0)]
    assert stabilized_demand(recent, 600.0, 10.0, 900.0) == 10.0


def test_an_unknown_demand_is_remembered_as_the_capacity_planned_for_it():
    """A cold start plans everything while the forecast is unknown; the first forecast then
    cut 10 TP8 pools to 6 GPUs in one window (Azure code trace: p99 41.8 s against 6.6 s)."""
    from daemon.controllers.scale_in import ScaleInStabiliser

    s = ScaleInStabiliser(1800.0)
    planned, _ = s.plan(0.0, math.nan, unknown_tokens=1000.0)
    assert math.isnan(planned)
    assert s.plan(300.0, 100.0)[0] == 1000.0  # held at what the cold start planned for
    assert s.plan(1801.0, 100.0)[0] == 100.0  # until the stabilisation period has passed
    bare = ScaleInStabiliser(1800.0)
    bare.plan(0.0, math.nan)  # no capacity given: nothing remembered, as before
    assert bare.plan(300.0, 100.0)[0] == 100.0
    off = ScaleInStabiliser(0.0)
    assert off.plan(300.0, 100.0, unknown_tokens=1000.0)[0] == 100.0


def test_remember_drops_old_entries():
    q: deque = deque()
    for t in (0.0, 300.0, 600.0, 900.0, 1200.0):
        remember_demand(q, t, t, 600.0)
    assert [t for t, _ in q] == [600.0, 900.0, 1200.0]


def _assert_stabilised(tmp_path, section: str, layer: str, own_key: str, min_records: int) -> None:
    """A 2-h day with ``section.scale_in_stabilization_s`` 1800: every ``layer`` record plans
    for the highest ``own_key`` of the last 1800 s, and the held ones say so in their reason."""
    from tests.daemon_day import run_coolserve

    stab = 1800.0
    _, records = run_coolserve(tmp_path, 2.0, {section: {"scale_in_stabilization_s": stab}})
    rows = [r for r in records if r["layer"] == layer and own_key in r["inputs"]]
    assert len(rows) >= min_records
    seen: list[tuple[float, float]] = []
    for r in rows:
        t, own = r["t_s"], r["inputs"][own_key]
        seen.append((t, own))
        assert r["inputs"]["planned_tokens"] == max(x for ts, x in seen if t - stab <= ts <= t)
    # some decision's own demand was below what it planned for, i.e. the rule did hold capacity
    held = [r for r in rows if r["inputs"]["planned_tokens"] > r["inputs"][own_key]]
    assert held and all("scale-in stabilisation" in r["reason"] for r in held)


def test_daemon_plans_each_window_for_the_stabilised_demand(tmp_path):
    _assert_stabilised(tmp_path, "tp", "tp_window", "window_tokens", 20)


def test_sizing_sizes_for_the_stabilised_demand(tmp_path):
    _assert_stabilised(tmp_path, "sizing", "sizing", "own_tokens", 4)


def test_stabilisation_off_by_zero(tmp_path):
    from tests.daemon_day import run_coolserve

    off = {"tp": {"scale_in_stabilization_s": 0}, "sizing": {"scale_in_stabilization_s": 0}}
    _, records = run_coolserve(tmp_path, 0.5, off)
    windows = [r for r in records if r["layer"] == "tp_window" and "planned_tokens" in r["inputs"]]
    assert windows and all("window_tokens" not in r["inputs"] for r in windows)
    sizing = [r for r in records if r["layer"] == "sizing" and "own_tokens" in r["inputs"]]
    assert sizing and all(
        r["inputs"]["planned_tokens"] == r["inputs"]["own_tokens"] for r in sizing
    )
