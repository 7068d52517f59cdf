"""Smart switch: placement plans onto concrete GPUs, checked by replaying them step by step."""

from __future__ import annotations

import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from adapters.serving.base import PoolSpec
from daemon.controllers.smart_switch import SwitchPlan, plan_switch

GPS = 8


def pool(pid: str, tp: int, first: int) -> PoolSpec:
    return PoolSpec(pid, tp, tuple(range(first, first + tp)), first // GPS)


def replay(current: list[PoolSpec], plan: SwitchPlan) -> dict[str, PoolSpec]:
    """Execute the plan on a GPU map; fail on any double booking or bad step."""
    running = {p.pool_id: p for p in current}
    owner: dict[int, str] = {}
    for p in current:
        for g in p.gpu_indices:
            assert g not in owner, "test setup overlaps"
            owner[g] = p.pool_id
    for step in plan.steps:
        p = step.pool
        if step.kind == "drain_stop":
            assert p.pool_id in running, f"stopping a pool that does not run: {p}"
            for g in running.pop(p.pool_id).gpu_indices:
                del owner[g]
        else:
            assert step.kind == "start"
            assert p.pool_id not in running, f"pool id reused while running: {p.pool_id}"
            for g in p.gpu_indices:
                assert g not in owner, f"GPU {g} busy with {owner.get(g)} when starting {p}"
                owner[g] = p.pool_id
            running[p.pool_id] = p
    assert sorted(running.values(), key=lambda q: q.gpu_indices) == plan.final_pools
    return running


def assert_aligned(pools: list[PoolSpec], active: set[int]) -> None:
    for p in pools:
        first = p.gpu_indices[0]
        assert p.gpu_indices == tuple(range(first, first + p.tp))
        assert (first % GPS) % p.tp == 0 and first // GPS == p.server
        assert (first + p.tp - 1) // GPS == p.server
        assert p.server in active


def test_keeps_what_it_can_and_stages_the_rest():
    cur = [pool("a", 4, 0), pool("b", 4, 4)]
    plan = plan_switch(cur, {4: 1, 2: 2}, [0], GPS)
    replay(cur, plan)
    assert len(plan.keep) == 1 and plan.keep[0].tp == 4
    assert [s.kind for s in plan.steps] == ["drain_stop", "start", "start"]
    assert plan.final_counts == {4: 1, 2: 2}
    assert_aligned(plan.final_pools, {0})


def test_no_change_means_no_steps():
    cur = [pool("a", 8, 0), pool("b", 4, 8), pool("c", 2, 12), pool("d", 2, 14)]
    plan = plan_switch(cur, {8: 1, 4: 1, 2: 2}, [0, 1], GPS)
    assert plan.steps == [] and plan.keep == cur and plan.feasible


def test_new_pools_prefer_idle_gpus_and_old_ones_drain_last():
    cur = [pool("big", 8, 0)]
    plan = plan_switch(cur, {4: 2}, [0, 1], GPS)
    replay(cur, plan)
    assert [s.kind for s in plan.steps] == ["start", "start", "drain_stop"]
    assert {p.server for p in plan.starts} == {1}


def test_staged_plan_when_every_gpu_is_busy():
    cur = [pool("big", 8, 0)]
    plan = plan_switch(cur, {4: 2}, [0], GPS)
    replay(cur, plan)
    assert [(s.kind, s.pool.tp) for s in plan.steps] == [
        ("drain_stop", 8),
        ("start", 4),
        ("start", 4),
    ]
    assert "staged" in plan.reason


def test_large_pool_displaces_a_surplus_pool_not_a_needed_one():
    # Server 0: TP2; server 1: TP2 + TP4. Target keeps one TP2, the TP4 and adds a TP8: the TP8
    # must take server 0 (its TP2 is surplus), not server 1 (the TP4 is needed).
    cur = [pool("x", 2, 0), pool("y", 2, 8), pool("z", 4, 12)]
    plan = plan_switch(cur, {2: 1, 4: 1, 8: 1}, [0, 1], GPS)
    replay(cur, plan)
    assert {p.pool_id for p in plan.keep} == {"y", "z"}
    assert [(s.kind, s.pool.pool_id) for s in plan.steps] == [
        ("drain_stop", "x"),
        ("start", "tp8-s0-g0"),
    ]


def test_server_deactivation_moves_pools_to_active_servers():
    cur = [pool("a", 4, 0), pool("b", 4, 8), pool("c", 2, 12)]
    plan = plan_switch(cur, {4: 2}, [0], GPS)
    replay(cur, plan)
    assert [p.pool_id for p in plan.keep] == ["a"]
    assert {p.pool_id for p in plan.stops} == {"b", "c"}
    assert_aligned(plan.final_pools, {0})
    # Starts come first (server 0 has idle GPUs 4-7), the pools on server 1 drain afterwards.
    assert plan.steps[0].kind == "start"


def test_malformed_pools_are_replaced_by_aligned_ones():
    cur = [PoolSpec("odd", 4, (2, 3, 4, 5), 0)]
    plan = plan_switch(cur, {4: 1}, [0], GPS)
    replay(cur, plan)
    assert plan.keep == []
    # Both aligned blocks overlap it: drain it first, then start on the lower block.
    assert plan.final_pools == [pool("tp4-s0-g0", 4, 0)]
    assert [s.kind for s in plan.steps] == ["drain_stop", "start"]
    cur2 = [PoolSpec("odd", 4, (2, 3, 4, 5), 0)]
    plan2 = plan_switch(cur2, {4: 1}, [0, 1], GPS)
    assert [s.kind for s in plan2.steps] == ["start", "drain_stop"]
    assert plan2.final_pools == [pool("tp4-s1-g0", 4, 8)]


def test_unplaceable_target_is_reported():
    plan = plan_switch([], {8: 2}, [0], GPS)
    assert not plan.feasible and plan.unplaced == {8: 1}
    assert plan.final_counts == {8: 1}
    assert "could not place" in plan.reason


def test_tuples_and_deterministic_regardless_of_input_order():
    cur = [("p1", 2, (0, 1)), ("p2", 2, (2, 3)), ("p3", 4, (8, 9, 10, 11)), ("p4", 2, (14, 15))]
    a = plan_switch(cur, {4: 2, 2: 1}, [0, 1], GPS)
    b = plan_switch(list(reversed(cur)), {2: 1, 4: 2}, [1, 0], GPS)
    assert a == b
    specs = [PoolSpec(pid, tp, tuple(g), g[0] // GPS) for pid, tp, g in cur]
    replay(specs, a)


def test_new_pool_ids_never_collide_with_running_ones():
    cur = [PoolSpec("tp4-s0-g0", 2, (0, 1), 0)]
    plan = plan_switch(cur, {4: 1}, [0], GPS)
    replay(cur, plan)
    assert plan.final_pools[0].pool_id != "tp4-s0-g0"


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="duplicate"):
        plan_switch([pool("a", 2, 0), pool("a", 2, 2)], {2: 1}, [0], GPS)
    with pytest.raises(ValueError, match="outside"):
        plan_switch([], {2: 1}, [3], GPS, n_servers=2)


@st.composite
def scenarios(draw):
    n_servers = draw(st.integers(1, 4))
    rng = random.Random(draw(st.integers(0, 10_000)))
    cur: list[PoolSpec] = []
    for s in range(n_servers):
        off = 0
        while off < GPS:
            tp = rng.choice([2, 4, 8, 0])
            if tp == 0 or off % tp or off + tp > GPS:
                off += 2
                continue
            cur.append(pool(f"old{len(cur)}", tp, s * GPS + off))
            off += tp
    active = sorted(draw(st.sets(st.integers(0, n_servers - 1), min_size=1)))
    free = len(active) * GPS
    target: dict[int, int] = {}
    for tp in (8, 4, 2):
        n = draw(st.integers(0, free // tp))
        target[tp] = n
        free -= n * tp
    return cur, target, active


@settings(max_examples=150, deadline=None)
@given(scenarios())
def test_any_plan_is_safe_aligned_and_reaches_the_target(sc):
    cur, target, active = sc
    plan = plan_switch(cur, target, active, GPS)
    replay(cur, plan)
    assert plan.feasible
    assert {m: n for m, n in plan.final_counts.items() if n} == {
        m: n for m, n in target.items() if n
    }
    assert_aligned(plan.final_pools, set(active))
    kept = {p.pool_id for p in plan.keep}
    assert kept <= {p.pool_id for p in cur}
    assert all(p.pool_id not in kept for p in plan.stops)
    for m in target:
        running_m = sum(1 for p in cur if p.tp == m and p.server in active)
        kept_m = sum(1 for p in plan.keep if p.tp == m)
        assert kept_m <= min(running_m, target[m])
    assert plan_switch(cur, target, active, GPS) == plan


@settings(max_examples=100, deadline=None)
@given(scenarios())
def test_scale_out_keeps_every_running_pool(sc):
    cur, _, active = sc
    on_active = [p for p in cur if p.server in active]
    counts: dict[int, int] = {}
    for p in on_active:
        counts[p.tp] = counts.get(p.tp, 0) + 1
    assert plan_switch(on_active, counts, active, GPS).steps == []
    # Adding one TP2 pool where a pair of GPUs is idle starts exactly that pool, nothing else.
    busy = {g for p in on_active for g in p.gpu_indices}
    if any(s * GPS + o not in busy for s in active for o in range(0, GPS, 2)):
        plan = plan_switch(on_active, {**counts, 2: counts.get(2, 0) + 1}, active, GPS)
        assert [s.kind for s in plan.steps] == ["start"] and len(plan.keep) == len(on_active)


def test_stops_serving_flags_a_plan_that_drains_every_pool_before_a_start():
    from daemon.controllers.smart_switch import stops_serving

    one_tp8 = [("a", 8, range(8))]
    plan = plan_switch(one_tp8, {2: 1, 4: 1}, [0], 8)  # needs the TP8's GPUs: drain first
    assert plan.steps[0].kind == "drain_stop" and stops_serving(plan, one_tp8)
    two = [("a", 8, range(8)), ("b", 8, range(8, 16))]
    plan2 = plan_switch(two, {8: 1, 2: 1, 4: 1}, [0, 1], 8)  # the other server's pool serves
    assert plan2.steps and not stops_serving(plan2, two)
    idle = [("a", 4, range(4))]
    plan3 = plan_switch(idle, {4: 1, 2: 2}, [0], 8)  # starts on idle GPUs
    assert plan3.steps and not stops_serving(plan3, idle)
    assert not stops_serving(plan_switch([], {8: 1}, [0], 8), [])  # nothing serves yet


def test_without_drains_of_keeps_a_pinned_pool_and_what_needs_its_gpus():
    from daemon.controllers.smart_switch import without_drains_of

    cur = [("q", 2, (0, 1)), ("r", 4, (4, 5, 6, 7)), ("b", 8, range(8, 16))]
    plan = plan_switch(cur, {8: 2}, [0, 1], 8)  # TP2 + TP4 on server 0 -> a TP8 there
    kinds = [(s.kind, s.pool.pool_id) for s in plan.steps]
    assert ("drain_stop", "q") in kinds and ("drain_stop", "r") in kinds
    kept = without_drains_of(plan, {"r"})  # r holds a long queue
    assert not kept.starts and not kept.stops  # the TP8 needs r's GPUs; q only made room for it
    assert {p.pool_id for p in kept.final_pools} == {"q", "r", "b"}
    # sizing releases server 1: its TP8 "b" drains at the end; pinned, it stays, q and r too
    plan2 = plan_switch(cur, {2: 1, 4: 1}, [0], 8)
    assert [p.pool_id for p in plan2.stops] == ["b"]
    kept2 = without_drains_of(plan2, {"b"})
    assert not kept2.steps and {p.pool_id for p in kept2.final_pools} == {"q", "r", "b"}
    assert without_drains_of(plan, set()) is plan
