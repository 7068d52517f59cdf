"""The TP layer's thermal limits are cached per daemon, never handed to another daemon."""

from __future__ import annotations

import gc

from daemon.config import CoolserveConfig, load_config
from daemon.core import tp_layer
from daemon.profile import load_default_profile

PROFILE = load_default_profile()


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


def test_the_window_keeps_a_pool_with_a_long_queue_instead_of_draining_it(monkeypatch) -> None:
    """A TP2 pool with 13,708 jobs queued was drained for 600 s at every window after an idle
    stretch (bench/stress_workloads.py idle); over tp.drain_max_waiting it is kept."""
    import asyncio

    from adapters.serving.base import PoolSpec
    from daemon.compose import compose
    from daemon.config import config_from_mapping
    from daemon.controllers.smart_switch import PlanStep, SwitchPlan
    from tests.runtimes import dry_runtime

    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": 1}}}), dry_run=True)
    d = dry_runtime(comp).daemon
    q = PoolSpec("q", 2, (0, 1), 0)
    new = PoolSpec("n", 8, tuple(range(8)), 0)
    other = PoolSpec("o", 4, (4, 5, 6, 7), 0)
    staged = SwitchPlan(
        [PlanStep("drain_stop", q), PlanStep("drain_stop", other), PlanStep("start", new)],
        [],
        [new],
    )
    monkeypatch.setattr(tp_layer, "plan_switch", lambda **kw: staged)
    d.waiting_by_pool = {"q": 13708.0}
    plan, info = tp_layer.decide_window(d, 0.0, [0], [q, other], initial=False)
    assert plan is None and info["output"]["kept_queued"] == ["q"]  # nothing else can move
    assert "kept q (over 64 jobs waiting" in info["reason"]
    d.waiting_by_pool = {"q": 10.0}
    plan, info = tp_layer.decide_window(d, 0.0, [0], [q, other], initial=False)
    assert "kept_queued" not in info["output"]
    asyncio.run(comp.aclose())
