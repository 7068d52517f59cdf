"""The TP layer: thermal limits cached per daemon (never handed to another daemon), and the
window's switch rules (lone servers, queues that would outlast the drain, ready pools)."""

from __future__ import annotations

import asyncio
import contextlib
import gc
from collections.abc import Iterator

from adapters.serving.base import PoolSpec
from daemon.compose import compose
from daemon.config import CoolserveConfig, config_from_mapping, load_config
from daemon.controllers.smart_switch import PlanStep, SwitchPlan
from daemon.core import tp_layer
from daemon.profile import load_default_profile
from tests.runtimes import dry_runtime

PROFILE = load_default_profile()


@contextlib.contextmanager
def _dry_daemon(n_servers: int) -> Iterator:
    """The daemon of a dry-run composition of ``n_servers`` (not started)."""
    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": n_servers}}}), dry_run=True)
    try:
        yield dry_runtime(comp).daemon
    finally:
        asyncio.run(comp.aclose())


class _Daemon:
    """Just what the thermal-mode cache reads of a daemon."""

    def __init__(self, cfg: CoolserveConfig, capacity_scale: float) -> None:
        self.cfg = cfg
        self.n_servers = self.cfg.plant.rack.n_servers
        self.profile = PROFILE
        self.default_clock_mhz = 1312
        self.capacity_tokens_per_s = {
            tp: PROFILE.pool(tp).capacity_tokens_per_s * capacity_scale for tp in PROFILE.tps
        }


def _limits(d: _Daemon) -> dict[int, tuple[float, float]]:
    servers = list(range(d.n_servers))
    return {m.tp: (m.u_max, m.capacity_tokens_per_s) for m in tp_layer._thermal_modes(d, servers)}


def _cfg(gpu_max_c: float) -> CoolserveConfig:
    return load_config(environ={"COOLSERVE__LIMITS__GPU_MAX_C": str(gpu_max_c)})


def test_daemons_never_share_limits_even_at_one_address(monkeypatch) -> None:
    # every object at one address, as when a new daemon takes a dead one's memory (the cache
    # once keyed by id(daemon) then returned the dead daemon's limits and capacities)
    monkeypatch.setattr(tp_layer, "id", lambda _obj: 1, raising=False)
    hot = _limits(_Daemon(_cfg(50.0), 0.5))
    cool = _limits(_Daemon(_cfg(42.0), 1.0))
    assert cool != hot
    monkeypatch.undo()
    assert cool == _limits(_Daemon(_cfg(42.0), 1.0))


def test_a_daemons_cache_goes_with_it() -> None:
    d = _Daemon(_cfg(50.0), 1.0)
    d.marker = marker = object()
    _limits(d)
    assert d in tp_layer._cache
    del d
    gc.collect()  # the cache holds its daemons weakly: the entry is gone, nothing leaks
    assert not any(getattr(k, "marker", None) is marker for k in list(tp_layer._cache.keys()))


def test_a_lone_servers_switch_is_taken_when_it_adds_capacity_not_when_it_saves(
    monkeypatch,
) -> None:
    """One server: TP8 -> TP2 + TP4 (a saving) stopped the only pool for 60 s at a time; the
    way back up, TP2 -> TP8 (capacity the demand needs), must still be taken (review)."""
    with _dry_daemon(1) as d:
        tp8 = PoolSpec("big", 8, tuple(range(8)), 0)
        tp2, tp4 = PoolSpec("s2", 2, (0, 1), 0), PoolSpec("s4", 4, (4, 5, 6, 7), 0)

        def decide(current, steps, final):
            for p in current:
                d.jobs.add_pool(p.pool_id, p.tp, p.gpu_indices, d.capacity_tokens_per_s[p.tp])
                d.jobs.set_ready(p.pool_id, 0.0)
            plan = SwitchPlan(steps, [], final)
            monkeypatch.setattr(tp_layer, "plan_switch", lambda **kw: plan)
            out = tp_layer.decide_window(d, 0.0, [0], current, initial=False)
            for p in current:
                d.jobs.remove_pool(p.pool_id)
            return out

        down = [PlanStep("drain_stop", tp8), PlanStep("start", tp2), PlanStep("start", tp4)]
        plan, info = decide([tp8], down, [tp2, tp4])
        assert plan is None and info["output"]["not_taken"] == "stops_serving"
        up = [PlanStep("drain_stop", tp2), PlanStep("start", tp8)]
        plan, info = decide([tp2], up, [tp8])
        assert plan is not None and "not_taken" not in info["output"]


def test_the_window_keeps_a_pool_whose_queue_would_outlast_the_drain_timeout(monkeypatch) -> None:
    """After an idle stretch a TP4 pool held 13,708 jobs and finished ~5 a second: its drain
    timed out (600 s, holding the switch lock) at every window. A pool whose queue would
    outlast serving.drain_timeout_s at its own rate is kept; a short queue still drains."""
    from daemon.controllers.smart_switch import expected_drain_s

    assert expected_drain_s(13708, 5000, 1000.0) == 13708 * 1000.0 / 5000
    assert expected_drain_s(10, 0, 1000.0) is None and expected_drain_s(0, 0, 0.0) == 0.0

    with _dry_daemon(2) as d:
        q = PoolSpec("q", 4, (4, 5, 6, 7), 0)
        other = PoolSpec("o", 8, tuple(range(8, 16)), 1)
        for p in (q, other):
            d.jobs.add_pool(p.pool_id, p.tp, p.gpu_indices, d.capacity_tokens_per_s[p.tp])
            d.jobs.set_ready(p.pool_id, 0.0)
        new = PoolSpec("n", 8, tuple(range(8)), 0)
        plan = SwitchPlan(
            [PlanStep("drain_stop", q), PlanStep("start", new)], [other], [new, other]
        )
        monkeypatch.setattr(tp_layer, "plan_switch", lambda **kw: plan)
        e = d.jobs.pools["q"]
        d._target_servers = [True, False]  # a server is left to add: the guard can add capacity

        def window(in_flight: int, finished: int, now_s: float):
            e.in_flight, e.finished = in_flight, finished
            return tp_layer.decide_window(d, now_s, [0, 1], [q, other], initial=False)

        out, info = window(13708, 5000, 1000.0)  # over 1000 s: 5 jobs/s, 2742 s to drain
        assert out is None and info["output"]["kept_undrainable"] == ["q"]
        assert "its queue would outlast serving.drain_timeout_s (600 s)" in info["reason"]
        out, info = window(100, 5000, 1000.0)  # 20 s at that rate: drained
        assert out is not None and "kept_undrainable" not in info["output"]
        # a full rack: the added capacity needs q's GPUs and no server is left to add (review: a
        # lone server under sustained overload was kept on its small pool for good)
        d._target_servers = [True, True]
        out, info = window(13708, 5000, 1000.0)
        assert out is not None and "no server is left to add" in info["reason"]


def test_a_pool_that_is_not_ready_does_not_count_as_serving(monkeypatch) -> None:
    """A restarting pool cannot take the drained pool's requests: the plan that drains the
    only ready one (and adds nothing) is refused (review: the filter was untested)."""
    with _dry_daemon(2) as d:
        big = PoolSpec("big", 8, tuple(range(8)), 0)
        down = PoolSpec("restarting", 8, tuple(range(8, 16)), 1)
        small = PoolSpec("s2", 2, (0, 1), 0)
        for p in (big, down):
            d.jobs.add_pool(p.pool_id, p.tp, p.gpu_indices, d.capacity_tokens_per_s[p.tp])
        d.jobs.set_ready("big", 0.0)  # "restarting" is not ready
        plan = SwitchPlan(
            [PlanStep("drain_stop", big), PlanStep("start", small)], [down], [small, down]
        )
        monkeypatch.setattr(tp_layer, "plan_switch", lambda **kw: plan)
        out, info = tp_layer.decide_window(d, 0.0, [0, 1], [big, down], initial=False)
        assert out is None and info["output"]["not_taken"] == "stops_serving"
        d.jobs.set_ready("restarting", 0.0)  # now it serves: the switch may run
        out, info = tp_layer.decide_window(d, 0.0, [0, 1], [big, down], initial=False)
        assert out is not None
