"""Window TP MILP (eq. 8), its thermal limits and the reconfiguration rule."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.config import TpConfig
from daemon.controllers.tp_select import (
    AUTO_SOLVER,
    ModeProfile,
    decide_tp_window,
    decide_tp_window_from_config,
    evaluate_mix,
    modes_from_profile,
    resolve_solver,
    select_tp,
    should_switch,
)
from daemon.controllers.tp_thermal import (
    cold_zone_hottest_gpu,
    linear_pool_gpu_power,
    max_utilisation,
    utilisation_limits,
    with_thermal_limits,
)
from simplant.params import GpuThermalParams, PlantParams

IDLE_GPU_W = 20.0
POOL_W = 1.0  # per-pool overhead in the objective (the default)
# Shipped-like V100 pools: power from Table I (150k-token row: 140 / 289 / 581 W per pool),
# capacity per GPU rising with TP (500 / 625 / 750 tokens/s per GPU).
V100 = [
    ModeProfile(2, 1000.0, 140.0, 60.0),
    ModeProfile(4, 2500.0, 289.0, 120.0),
    ModeProfile(8, 6000.0, 581.0, 240.0),
]
# Usable tokens per 5-min window at 15% headroom: TP2 255k, TP4 637.5k, TP8 1.53M.
TABLE_V = {
    2: [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 2, 2],
    4: [0, 0, 0, 1, 1, 2, 2, 2, 1, 1, 0, 0],
    8: [1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0],
}
# One band centre per Table V column (tokens per window); W6-W8 is a rebound in demand.
TABLE_V_DEMAND = [1.50e6, 1.45e6, 1.40e6, 0.62e6, 0.60e6, 1.25e6, 1.22e6, 1.20e6]
TABLE_V_DEMAND += [0.58e6, 0.55e6, 0.48e6, 0.45e6]


def _select(demand: float, modes=V100, budget: int = 8, solver: str = "auto", **kw):
    return select_tp(demand, modes, budget, idle_gpu_power_w=IDLE_GPU_W, solver=solver, **kw)


def _table(counts_seq: list[dict[int, int]]) -> dict[int, list[int]]:
    return {m: [c.get(m, 0) for c in counts_seq] for m in (2, 4, 8)}


@pytest.mark.parametrize("solver", ["cbc", "highs"])
def test_milp_reproduces_table_v(solver):
    decisions = [_select(d, solver=solver) for d in TABLE_V_DEMAND]
    assert all(d.feasible for d in decisions)
    assert _table([d.counts for d in decisions]) == TABLE_V
    assert all(d.gpus_used <= 8 for d in decisions)


def test_window_loop_reproduces_table_v_without_restart_cost():
    current: dict[int, int] = {8: 1}
    seq = []
    for d in TABLE_V_DEMAND:
        w = decide_tp_window(d, V100, 8, current, reconfig_cost_s=0.0, idle_gpu_power_w=IDLE_GPU_W)
        current = w.counts
        seq.append(current)
    assert _table(seq) == TABLE_V


def test_restart_cost_keeps_tp4_when_two_tp2_save_too_little():
    # W10 -> W11: TP4 (289 + 4*20 W) -> 2 x TP2 (280 + 4*20 W) saves 9 W; starting two TP2
    # pools for 60 s costs 2 * (140 - 40) W * 60 s = 12 kJ > 9 W * 240 s.
    w = decide_tp_window(0.48e6, V100, 8, {4: 1}, reconfig_cost_s=60.0, idle_gpu_power_w=IDLE_GPU_W)
    assert w.target.counts == {2: 2, 4: 0, 8: 0}
    assert not w.switch and w.counts == {2: 0, 4: 1, 8: 0}
    assert w.saving_j == pytest.approx(9.0 * 240.0)
    assert w.cost_j == pytest.approx(2 * 100.0 * 60.0)
    assert "restart cost" in w.reason


def test_decreasing_demand_goes_tp8_then_tp4_then_tp2():
    # Table V's windows with demand sorted high to low: the same columns, TP8 -> TP4 -> TP2.
    mixes = [_select(d).counts for d in sorted(TABLE_V_DEMAND, reverse=True)]
    assert _table(mixes) == {
        2: [0] * 10 + [2, 2],
        4: [0, 0, 0, 2, 2, 2, 1, 1, 1, 1, 0, 0],
        8: [1, 1, 1] + [0] * 9,
    }


def test_fine_demand_sweep_starts_tp8_ends_tp2():
    # A finer sweep also passes through bands where three TP2 pools beat one TP4 (765k > 637.5k
    # tokens for 300 W < 309 W): the MILP is exact, not monotone in the TP degree.
    mixes = [_select(float(d)).counts for d in np.linspace(1.5e6, 0.2e6, 27)]
    assert mixes[0] == {2: 0, 4: 0, 8: 1}
    assert mixes[-1] == {2: 1, 4: 0, 8: 0}
    assert {2: 3, 4: 0, 8: 0} in mixes and {2: 0, 4: 1, 8: 0} in mixes
    gpus = [sum(m * n for m, n in c.items()) for c in mixes]
    assert gpus == sorted(gpus, reverse=True)


def test_modes_from_profile_carries_pools_and_limits():
    from daemon.profile import load_default_profile

    prof = load_default_profile()
    modes = modes_from_profile(prof, u_max={2: 0.5, 4: 0.6, 8: 0.7})
    assert [m.tp for m in modes] == list(prof.tps)
    for m in modes:
        assert m.capacity_tokens_per_s == prof.pool(m.tp).capacity_tokens_per_s
        assert m.busy_power_w == prof.pool(m.tp).busy_power_w
    assert [m.u_max for m in modes] == [0.5, 0.6, 0.7]


def test_shipped_profile_has_the_table_v_shape():
    from daemon.profile import load_default_profile

    modes = modes_from_profile(load_default_profile())
    top = select_tp(0.9 * 300 * modes[-1].capacity_tokens_per_s * 0.85, modes, 8)
    low = select_tp(0.5 * 300 * modes[0].capacity_tokens_per_s * 0.85, modes, 8)
    assert top.counts[8] == 1 and sum(top.counts.values()) == 1
    assert low.counts[2] == 1 and sum(low.counts.values()) == 1


def _brute_force(demand, modes, budget, headroom, idle_w, min_pools):
    tps = [m.tp for m in modes]
    best, best_cap = None, None
    for ys in itertools.product(*[range(budget // t + 1) for t in tps]):
        c = dict(zip(tps, ys, strict=True))
        if sum(t * y for t, y in c.items()) > budget:
            continue
        if budget >= min_pools * min(tps) and sum(ys) < min_pools:
            continue
        ev = evaluate_mix(c, modes, demand, budget, 300.0, headroom, idle_w, True)
        cost = ev.power_w + POOL_W * sum(ys)
        if ev.covers and ev.thermal_ok and (best is None or cost < best[0] - 1e-9):
            best = (cost, c)
        cap = ev.thermal_tokens
        if best_cap is None or cap > best_cap + 1e-6:
            best_cap = cap
    return best, best_cap


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    caps=st.lists(st.floats(200.0, 5000.0), min_size=3, max_size=3),
    powers=st.lists(st.floats(50.0, 900.0), min_size=3, max_size=3),
    umax=st.lists(st.sampled_from([0.0, 0.3, 0.7, 1.0]), min_size=3, max_size=3),
    budget=st.sampled_from([0, 4, 8, 16]),
    frac=st.floats(0.0, 1.3),
    solver=st.sampled_from(["cbc", "highs"]),
)
def test_milp_matches_brute_force(caps, powers, umax, budget, frac, solver):
    modes = [
        ModeProfile(t, c, p, 0.3 * p, u)
        for t, c, p, u in zip((2, 4, 8), caps, powers, umax, strict=True)
    ]
    demand = frac * 0.85 * 300.0 * max(caps) * max(budget, 2) / 2
    d = select_tp(
        demand, modes, budget, idle_gpu_power_w=10.0, solver=solver, pool_overhead_w=POOL_W
    )
    best, best_cap = _brute_force(demand, modes, budget, 0.15, 10.0, 1)
    assert d.feasible == (best is not None)
    ev = evaluate_mix(d.counts, modes, demand, budget, 300.0, 0.15, 10.0, True)
    assert ev.within_budget
    if best is not None:
        assert ev.power_w + POOL_W * sum(d.counts.values()) == pytest.approx(best[0], abs=1e-6)
    else:
        assert ev.thermal_tokens == pytest.approx(best_cap, rel=1e-9, abs=1e-6)
        assert "max-capacity" in d.reason


def test_infeasible_demand_returns_max_capacity_mix():
    d = _select(5e6)
    assert not d.feasible
    assert d.counts == {2: 0, 4: 0, 8: 1}
    assert "exceeds" in d.reason and "max-capacity" in d.reason


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0])
def test_unusable_forecast_is_a_decision_not_an_exception(bad):
    d = _select(bad)
    assert not d.feasible and d.counts[8] == 1
    assert "not a finite" in d.reason


def test_zero_budget_and_zero_demand():
    assert _select(0.0, budget=0).feasible
    assert _select(0.0, budget=0).counts == {2: 0, 4: 0, 8: 0}
    assert not _select(1000.0, budget=0).feasible
    # min_pools keeps one (the cheapest) pool for zero demand; 0 allows an empty mix.
    assert _select(0.0).counts == {2: 1, 4: 0, 8: 0}
    assert _select(0.0, min_pools=0).counts == {2: 0, 4: 0, 8: 0}


def test_power_counts_idle_gpus_of_the_budget():
    d = _select(0.6e6)
    assert d.counts == {2: 0, 4: 1, 8: 0}
    assert d.power_w == pytest.approx(289.0 + 4 * IDLE_GPU_W)
    d2 = select_tp(0.6e6, V100, 8, idle_gpu_power_w=IDLE_GPU_W, count_idle_gpus=False)
    assert d2.power_w == pytest.approx(289.0)


def test_thermal_limit_changes_the_mix():
    hot = with_thermal_limits(V100, {2: 1.0, 4: 1.0, 8: 0.7})
    # 1.4M tokens: TP8 alone at 85% would serve it, but at u_max 0.7 only 1.26M.
    assert _select(1.4e6).counts == {2: 0, 4: 0, 8: 1}
    d = _select(1.4e6, modes=hot, budget=16)
    assert d.feasible and d.counts != {2: 0, 4: 0, 8: 1}
    ev = evaluate_mix(d.counts, hot, 1.4e6, 16, 300.0, 0.15, IDLE_GPU_W)
    assert ev.thermal_ok and ev.covers
    # Within 8 GPUs nothing serves 1.4M; the most thermally safe capacity is 2 x TP4 (1.5M).
    d8 = _select(1.4e6, modes=hot, budget=8)
    assert not d8.feasible and d8.counts == {2: 0, 4: 2, 8: 0}
    cold = with_thermal_limits(V100, {2: 0.3, 4: 0.3, 8: 0.3})
    assert "thermal limit" in _select(1.4e6, modes=cold, budget=8).reason


def test_max_utilisation_inverts_a_linear_model():
    def temp(p: float) -> float:
        return 30.0 + 0.1 * p

    def power(u: float) -> float:
        return 40.0 + 160.0 * u

    assert max_utilisation(power, temp, 50.0) == 1.0
    assert max_utilisation(power, temp, 33.0) == 0.0
    assert max_utilisation(power, temp, 40.0) == pytest.approx(0.375, abs=2e-4)


def test_cold_zone_limits_fall_as_the_cold_zone_warms():
    g = GpuThermalParams()
    # ~72 W per busy V100 GPU: 30 + 12 + 0.09 * P <= 48 allows P <= 66.7 W (u ~ 0.9).
    cool = utilisation_limits(V100, cold_zone_hottest_gpu(30.0, g), 48.0)
    warm = utilisation_limits(V100, cold_zone_hottest_gpu(32.0, g), 48.0)
    for m in (2, 4, 8):
        assert 0.0 < warm[m] < cool[m] < 1.0
        p = linear_pool_gpu_power(V100[[2, 4, 8].index(m)])(warm[m])
        assert 32.0 + g.resistance_k_per_w * p + g.offset_k <= 48.0 + 1e-6
    assert cool[2] == pytest.approx((48.0 - 42.0) / 0.09 / 40.0 - 0.75, abs=1e-3)


def test_rack_steady_state_limits_bind_at_warm_setpoints():
    from daemon.controllers.tp_thermal import rack_hottest_gpu, thermal_modes
    from simplant import thermal

    # Pools drawing ~250 W per GPU when busy: hot enough for the limit to bind.
    modes = [ModeProfile(t, 750.0 * t, 250.0 * t, 60.0 * t) for t in (2, 4, 8)]
    rack = thermal.ZonalRack(PlantParams())
    on = np.ones(rack.n_servers, dtype=bool)
    cool = thermal_modes(modes, rack, 18.0, 3.0, on, 55.0)
    warm = thermal_modes(modes, rack, 27.0, 0.9, on, 55.0)
    assert all(w.u_max < c.u_max for w, c in zip(warm, cool, strict=True))
    hottest = rack_hottest_gpu(rack, 27.0, 0.9, on)
    for m in warm:
        assert hottest(linear_pool_gpu_power(m)(m.u_max)) <= 55.0 + 1e-6
    assert rack_hottest_gpu(rack, 27.0, 0.9, np.zeros(rack.n_servers, bool))(300.0) == -math.inf
    with pytest.raises(ValueError, match="shape"):
        rack_hottest_gpu(rack, 27.0, 0.9, [True])
    demand = 0.8 * 0.85 * 300.0 * 750.0 * 80
    assert select_tp(demand, cool, 80).feasible
    hot_d = select_tp(demand, warm, 80)
    assert not hot_d.feasible and "thermal" in hot_d.reason


def test_should_switch_forced_by_coverage_despite_huge_cost():
    target = _select(1.4e6)
    ok, why = should_switch({4: 1}, target, 300.0, 3000.0, V100, 1.4e6, 8, 0.15, IDLE_GPU_W)
    assert ok and why.startswith("coverage")


def test_should_switch_forced_by_budget_and_thermal():
    target = _select(0.5e6, budget=4)
    ok, why = should_switch({8: 1}, target, 300.0, 3000.0, V100, 0.5e6, 4, 0.15, IDLE_GPU_W)
    assert ok and why.startswith("budget")
    hot = with_thermal_limits(V100, {2: 1.0, 4: 1.0, 8: 0.2})
    target = _select(0.6e6, modes=hot)
    ok, why = should_switch({8: 1}, target, 300.0, 3000.0, hot, 0.6e6, 8, 0.15, IDLE_GPU_W)
    assert ok and why.startswith("thermal")


def test_should_switch_economics():
    target = _select(0.6e6)  # TP4
    same = should_switch({4: 1}, target, 300.0, 60.0, V100, 0.6e6, 8, 0.15, IDLE_GPU_W)
    assert same == (False, "already running the target mix")
    # Dropping a pool starts nothing: any saving wins.
    ok, _ = should_switch({4: 2}, target, 300.0, 600.0, V100, 0.6e6, 8, 0.15, IDLE_GPU_W)
    assert ok
    # TP8 -> TP4: saves 212 W for 240 s (50.9 kJ) against 209 W * 60 s (12.5 kJ).
    ok, why = should_switch({8: 1}, target, 300.0, 60.0, V100, 0.6e6, 8, 0.15, IDLE_GPU_W)
    assert ok and "> restart cost" in why
    # A restart as long as the window leaves no time to save anything.
    ok, _ = should_switch({8: 1}, target, 300.0, 300.0, V100, 0.6e6, 8, 0.15, IDLE_GPU_W)
    assert not ok


def test_pools_of_a_mode_outside_the_profile_are_replaced():
    w = decide_tp_window(0.6e6, V100, 8, {1: 2}, idle_gpu_power_w=IDLE_GPU_W)
    assert w.switch and "not in tp.modes" in w.reason and w.counts == {2: 0, 4: 1, 8: 0}


def test_solver_choice_and_config_entry_point():
    assert resolve_solver("auto") == AUTO_SOLVER
    assert resolve_solver("cbc") == "cbc"
    cfg = TpConfig(capacity_headroom_frac=0.15)  # the knob this case was computed with
    w = decide_tp_window_from_config(0.6e6, V100, 8, {8: 1}, cfg, IDLE_GPU_W)
    assert w.switch and w.counts == {2: 0, 4: 1, 8: 0}
    assert w.target.solver == resolve_solver(cfg.solver)


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="capacity"):
        ModeProfile(2, 0.0, 100.0, 10.0)
    with pytest.raises(ValueError, match="u_max"):
        ModeProfile(2, 10.0, 100.0, 10.0, u_max=1.5)
    with pytest.raises(ValueError, match="twice"):
        select_tp(1.0, [V100[0], V100[0]], 8)
    with pytest.raises(ValueError, match="no profile"):
        evaluate_mix({16: 1}, V100, 1.0, 16, 300.0, 0.15)


def test_solver_error_falls_back_to_the_next_solver(monkeypatch):
    import pulp

    from daemon.controllers import tp_select

    class Broken(pulp.LpSolver):
        def available(self) -> bool:
            return True

        def actualSolve(self, lp, **kwargs):
            lp.assignStatus(pulp.LpStatusNotSolved)
            return pulp.LpStatusNotSolved

    real = tp_select._pulp_solvers
    monkeypatch.setattr(tp_select, "_pulp_solvers", lambda name: [Broken(), *real("cbc")])
    d = _select(0.6e6, solver="highs")
    assert d.counts == {2: 0, 4: 1, 8: 0} and d.solver == "cbc"
    monkeypatch.setattr(tp_select, "_pulp_solvers", lambda name: [Broken()])
    d = _select(0.6e6, solver="highs")
    assert not d.feasible and not d.solved and "solver error" in d.reason
    w = decide_tp_window(0.6e6, V100, 8, {8: 1}, idle_gpu_power_w=IDLE_GPU_W, solver="highs")
    assert not w.switch and w.counts == {2: 0, 4: 0, 8: 1} and "keeping" in w.reason


def test_limits_from_the_plant_power_fit_follow_the_cooling():
    from daemon.controllers.tp_thermal import plant_gpu_power, thermal_modes
    from simplant.thermal import ZonalRack

    plant = PlantParams()
    rack = ZonalRack(plant)
    on = np.ones(rack.n_servers, dtype=bool)
    power = {m.tp: plant_gpu_power(plant.gpu_power, 1312.0) for m in V100}
    limits = [
        [m.u_max for m in thermal_modes(V100, rack, sup, air, on, 50.0, power)]
        for sup, air in [(18.0, 3.0), (24.0, 1.5), (27.0, 0.9)]
    ]
    for m in range(3):
        assert limits[0][m] >= limits[1][m] >= limits[2][m]
    assert limits[2][0] < 1.0


def test_highs_started_multithreaded_elsewhere_still_solves_on_one_thread():
    # Fresh process: another component solves first with HiGHS's default thread count, which
    # makes threads=1 error until the global scheduler is restarted.
    import subprocess
    import sys
    from pathlib import Path

    code = """
import pulp
p = pulp.LpProblem("other", pulp.LpMinimize)
x = p.add_variable("x", 0, 3, cat="Integer")
p += x
p += x >= 1
assert pulp.LpStatus[p.solve(pulp.HiGHS(msg=False))] == "Optimal"
from daemon.controllers.tp_select import ModeProfile, select_tp
modes = [ModeProfile(2, 1000.0, 140.0, 60.0), ModeProfile(4, 2500.0, 289.0, 120.0)]
d = select_tp(0.6e6, modes, 8, idle_gpu_power_w=20.0, solver="highs")
print("RESULT", d.solver, d.counts[4], d.feasible)
q = pulp.LpProblem("other2", pulp.LpMinimize)
z = q.add_variable("z", 0, 3, cat="Integer")
q += z
q += z >= 2
print("OTHER", pulp.LpStatus[q.solve(pulp.HiGHS(msg=False))])
print("ONE", pulp.LpStatus[q.solve(pulp.HiGHS(msg=False, threads=1))])
"""
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "RESULT highs 1 True" in out.stdout
    assert "OTHER Optimal" in out.stdout
    assert "ONE Optimal" in out.stdout  # the scheduler now runs one thread
