"""The queue guard (decide_queue_guard), its re-plan (queue_layer.run_queue_guard) and deferred
TP re-plans (Daemon._window)."""

from __future__ import annotations

import asyncio

from daemon.config import config_from_mapping
from daemon.controllers.queue_guard import GuardState, decide_queue_guard
from daemon.core.policy import COOLSERVE
from daemon.core.queue_layer import run_queue_guard
from daemon.core.service import Daemon


class _Guarded:
    """Just what run_queue_guard touches: 10 servers, sizing released 6 -> 4 a few minutes ago
    (servers 4 and 5 still on, draining), jobs queueing now and the guard sizing for 6."""

    def __init__(self, sized: int) -> None:
        self.cfg = config_from_mapping({})
        self.policy = COOLSERVE
        self.n_servers = 10
        self.active_servers = [i < 6 for i in range(10)]
        self._target_servers = [i < 4 for i in range(10)]
        self._guard = GuardState(ticks_over=1, boost_until_s=-1.0)
        self.pressure_boost_frac = 0.5
        self._switch_lock = asyncio.Lock()
        self._sized = sized
        self.calls: list[tuple] = []
        self.jobs = type("J", (), {"finished": 0})()

    async def _pool_waiting(self):
        return 400.0, 4

    def _queue_boost(self, now, waiting, n_pools):
        return None

    def _record(self, *a, **k):
        return None

    def _size(self):
        return self._sized

    def _set_active_servers(self, n: int) -> None:
        self.calls.append(("servers", n))
        self.active_servers = [a or i < n for i, a in enumerate(self.active_servers)]
        self._target_servers = [i < n for i in range(10)]

    def _spawn(self, name, fn):
        self.calls.append(("spawn", fn.__name__))

    async def _window(self):  # pragma: no cover - only spawned
        return None

    async def _wake_then_window(self):  # pragma: no cover - only spawned
        return None


def test_guard_raises_the_target_of_servers_that_are_still_on():
    g = _Guarded(sized=6)
    asyncio.run(run_queue_guard(g, 100.0))
    # the re-plan keeps servers 4-5 (still on, no wake needed) instead of letting the window
    # stop their pools for the stale target of 4 (seed-2 day, 02:03: 6 pools cut to 4)
    assert g.calls == [("servers", 6), ("spawn", "_window")]
    assert sum(g._target_servers) == 6


def test_guard_wakes_servers_when_more_are_needed_than_are_on():
    g = _Guarded(sized=8)
    asyncio.run(run_queue_guard(g, 100.0))
    assert g.calls == [("servers", 8), ("spawn", "_wake_then_window")]


def test_guard_never_lowers_the_target():
    g = _Guarded(sized=3)
    asyncio.run(run_queue_guard(g, 100.0))
    assert g.calls == [("spawn", "_window")] and sum(g._target_servers) == 4


class _Windowed:
    """Just what Daemon._window touches; ``_execute`` asks for another re-plan mid-switch, as
    sizing does when its 30-min decision lands while the window loop's switch runs."""

    _window = Daemon._window

    def __init__(self) -> None:
        self._switch_lock = asyncio.Lock()
        self._window_pending = False
        self.n_servers = 2
        self.gpus_per_server = 8
        self._target_servers = [True, True]
        self.active_servers = [True, True]
        self.jobs = type("J", (), {"pools": {}})()
        self.status = type("S", (), {"switching": False, "active_servers": 2, "pools": []})()
        self.clock = type("C", (), {"now_s": staticmethod(lambda: 0.0)})()
        self.records: list[str] = []
        self.executed = 0

    def _record(self, layer, inputs, output, **kw):
        self.records.append(kw.get("reason", ""))

    async def _execute(self, plan, initial):
        self.executed += 1
        if self.executed == 1:
            await self._window()  # arrives while this switch holds the lock

    def _server_standby(self, i, standby):  # pragma: no cover - no server loses its pools here
        return None

    def _update_lanes(self, now):
        return None


def test_a_re_plan_asked_for_during_a_switch_runs_when_it_ends(monkeypatch):
    import daemon.core.tp_layer as tp_layer

    calls: list[int] = []

    def decide(d, now, servers, current, initial):
        calls.append(len(servers))
        return object(), {"inputs": {}, "output": {}, "reason": "plan"}

    monkeypatch.setattr(tp_layer, "decide_window", decide)
    w = _Windowed()
    asyncio.run(w._window())
    assert calls == [2, 2] and w.executed == 2  # the deferred one ran after the first switch
    assert any(r.startswith("deferred") for r in w.records) and not w._window_pending


def _tick(state, waiting, now, switching=False, n_pools=4):
    return decide_queue_guard(
        state, waiting, n_pools, now, waiting_per_pool=8.0, hold_s=300.0, switching=switching
    )


def test_guard_fires_on_the_second_tick_over_the_limit_and_replans_once_per_boost():
    s = GuardState()
    d = _tick(s, 33.0, 0.0)  # limit 4 pools x 8 = 32
    assert (d.limit, d.fired, d.state.ticks_over) == (32.0, False, 1)
    d = _tick(d.state, 33.0, 5.0)
    assert d.fired and d.replan and d.state.boost_until_s == 305.0
    assert d.state.boosted(304.9) and not d.state.boosted(305.0)
    d = _tick(_tick(d.state, 40.0, 10.0).state, 40.0, 15.0)  # fires again inside the boost
    assert d.fired and not d.replan and d.state.boost_until_s == 315.0


def test_guard_needs_ticks_in_a_row_and_waits_out_a_switch():
    d = _tick(_tick(GuardState(), 33.0, 0.0).state, 32.0, 5.0)  # at the limit: not over
    assert not d.fired and d.state.ticks_over == 0
    d = _tick(_tick(GuardState(), 33.0, 0.0).state, 33.0, 5.0, switching=True)
    assert not d.fired and d.state.ticks_over == 2  # fires at the first tick after the switch
    assert _tick(d.state, 33.0, 10.0).replan


def test_guard_without_pools_keeps_its_state():
    s = GuardState(ticks_over=1, boost_until_s=50.0)
    d = _tick(s, 100.0, 0.0, n_pools=0)
    assert d.state == s and not d.fired


def _fire_every_10_s(state, waiting_at, t0, t1):
    """Ticks every 5 s from ``t0`` to ``t1`` with ``waiting_at(t)`` jobs; the decisions."""
    out = []
    t = t0
    while t <= t1:
        d = _tick(state, waiting_at(t), t)
        state = d.state
        out.append((t, d))
        t += 5.0
    return out


def test_a_severe_queue_that_outlasts_its_re_plan_re_plans_and_escalates():
    """Before, the firings kept the boost open and the queue was never re-planned again (a
    single server saturated by short prompts: p99 937 s, bench/stress_workloads.py)."""
    ticks = _fire_every_10_s(GuardState(), lambda t: 3000.0, 0.0, 700.0)  # 4 pools x 8 x 4 < 3000
    replans = [(t, d.escalate) for t, d in ticks if d.replan]
    assert replans == [(5.0, False), (305.0, True), (605.0, True)]


def test_a_queue_that_clears_in_time_or_a_mild_one_is_not_escalated():
    # shrinking by 10 jobs/s from 3000 (200 left 300 s after the re-plan, over 4 x 32 still):
    # at the rate it shrank it clears within another 300 s, so no escalation
    shrinking = _fire_every_10_s(GuardState(), lambda t: max(200.0, 3000.0 - 10.0 * t), 0.0, 600.0)
    assert [t for t, d in shrinking if d.replan] == [5.0]
    mild = _fire_every_10_s(GuardState(), lambda t: 100.0, 0.0, 700.0)  # over 32, under 4 x 32
    assert [t for t, d in mild if d.replan] == [5.0]


def _escalating(g) -> None:
    """What an escalation reads beyond the re-plan: overrides, the profile, the stabiliser."""
    from daemon.controllers.scale_in import ScaleInStabiliser
    from daemon.profile import load_default_profile

    g.overrides = type("O", (), {"servers": None})()
    g.gpus_per_server = 8
    g.profile = load_default_profile()
    g.sizing_scale_in = ScaleInStabiliser(1800.0)


def test_an_escalating_re_plan_adds_servers_beyond_sizing():
    g = _Guarded(sized=3)
    g.n_servers = 10
    g.active_servers = [i < 4 for i in range(10)]
    g._target_servers = list(g.active_servers)
    _escalating(g)
    g._guard = GuardState(
        ticks_over=1, boost_until_s=400.0, replanned_s=0.0, replanned_waiting=400.0
    )

    asyncio.run(run_queue_guard(g, 300.0))  # 400 waiting > 4 x 32: severe, no shorter
    assert g.calls == [("servers", 6), ("spawn", "_wake_then_window")]  # 4 + ceil(4 x 0.5)
    # held by the scale-in stabilisation: the next sizing within 30 min sizes 6 at least
    from daemon.controllers.sizing import size_cluster
    from daemon.core.sizing_layer import server_capacity_tokens

    c8 = server_capacity_tokens(g, 1800.0)
    held, _ = g.sizing_scale_in.plan(1000.0, 0.0)
    dec = size_cluster(
        forecast_tokens_30min=held, c8_tokens_per_30min=c8, n_available=10, headroom_frac=0.45,
        min_servers=1, gpus_per_server=8, current_servers=None, hysteresis_frac=0.05,
    )  # fmt: skip
    assert dec.n_servers == 6


def test_an_escalation_sizes_for_the_capacity_the_queue_shows_is_missing():
    """Arrivals and the queue over what completed since the last re-plan: 1 job/s served and
    arriving, 400 waiting to clear within 300 s -> (1 + 400/300) / 1 = 2.33 x the 4 servers on."""
    d = _tick(
        GuardState(1, 400.0, replanned_s=0.0, replanned_waiting=400.0, replanned_finished=100),
        400.0,
        300.0,
    )
    assert d.escalate and d.capacity_factor is None  # the default finished=0: none measured
    d = decide_queue_guard(
        GuardState(1, 400.0, replanned_s=0.0, replanned_waiting=400.0, replanned_finished=100),
        400.0,
        4,
        300.0,
        waiting_per_pool=8.0,
        hold_s=300.0,
        switching=False,
        finished=400,
    )
    assert d.escalate and abs(d.capacity_factor - (1.0 + 400.0 / 300.0)) < 1e-9
    assert d.state.replanned_finished == 400

    g = _Guarded(sized=3)
    g.active_servers = [i < 4 for i in range(10)]
    g._target_servers = list(g.active_servers)
    _escalating(g)
    g.jobs.finished = 400
    g._guard = GuardState(
        1, 400.0, replanned_s=0.0, replanned_waiting=400.0, replanned_finished=100
    )
    asyncio.run(run_queue_guard(g, 300.0))
    assert g.calls == [("servers", 10), ("spawn", "_wake_then_window")]  # ceil(4 x 2.33) = 10
