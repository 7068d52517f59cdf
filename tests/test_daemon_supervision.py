"""The daemon's layer loops are supervised: a failing loop goes to safe mode and restarts."""

from __future__ import annotations

import pytest

from daemon.core.cooling_layer import MpcLayer
from tests.daemon_day import run_coolserve


@pytest.fixture
def third_decision_fails(monkeypatch) -> dict[str, int]:
    """The MPC layer's third decision raises RuntimeError("boom"); counts the calls."""
    calls = {"n": 0}
    real = MpcLayer.decide

    def flaky(self, obs, dt_s):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("boom")
        return real(self, obs, dt_s)

    monkeypatch.setattr(MpcLayer, "decide", flaky)
    return calls


def test_a_failing_layer_loop_goes_safe_and_restarts(tmp_path, third_decision_fails) -> None:
    """A bug in a loop (here the cooling decision raises once) must not leave the setpoints
    where they were: safe mode, a logged safety decision, then the loop runs again."""
    calls = third_decision_fails
    res, recs = run_coolserve(tmp_path, 0.25)
    failed = [
        i for i, r in enumerate(recs) if r["reason"] == "cooling loop failed: RuntimeError: boom"
    ]
    assert len(failed) == 1
    i = failed[0]
    assert recs[i]["layer"] == "safety" and recs[i]["output"]["restart_in_s"] == 1.0
    assert any(r["layer"] == "safety" and r["output"].get("safe_mode") for r in recs[i:])
    later = [r for r in recs[i + 1 :] if r["layer"] == "cooling" and r["t_s"] > recs[i]["t_s"]]
    assert later, "the cooling loop did not restart"
    assert calls["n"] > 3
    assert res.metrics["dropped_requests"] == 0


def test_one_off_tasks_do_not_pile_up() -> None:
    """Re-plans spawned by the queue guard are dropped from the task list once done."""
    import asyncio
    import types

    from daemon.core.service import Daemon

    async def supervised(name, fn):
        await fn()

    async def replan() -> None:
        await asyncio.sleep(0)

    async def main() -> int:
        stub = types.SimpleNamespace(_tasks=[], _supervised=supervised)
        for _ in range(50):
            Daemon._spawn(stub, "tp_window", replan)
            await asyncio.sleep(0.001)
        return len(stub._tasks)

    assert asyncio.run(main()) <= 2


def test_supervisor_survives_a_failing_safe_mode(
    monkeypatch, tmp_path, third_decision_fails
) -> None:
    """If entering safe mode fails too, every control is restored (fail_safe) and the loop
    still restarts."""
    from daemon.core.service import Daemon

    def broken_safe_mode(self, now, reason):
        raise ValueError("safe mode broken")

    calls = third_decision_fails
    monkeypatch.setattr(Daemon, "_enter_safe_mode", broken_safe_mode)
    _, recs = run_coolserve(tmp_path, 0.25)
    restored = [r for r in recs if r["reason"] == "cooling loop failed; safe mode failed"]
    assert restored and restored[0]["output"]["restored"] is True
    assert calls["n"] > 3  # the loop ran again


@pytest.mark.parametrize("hold_s", [None, 30.0])
def test_safe_mode_lasts_the_configured_hold(tmp_path, third_decision_fails, hold_s) -> None:
    """Safe mode holds for ``limits.safe_mode_hold_s`` (default 120 s) after its trigger, then
    the next telemetry tick (every 5 s) ends it."""
    config = {} if hold_s is None else {"limits": {"safe_mode_hold_s": hold_s}}
    _, recs = run_coolserve(tmp_path, 0.25, config)
    safety = [r for r in recs if r["layer"] == "safety" and "safe_mode" in r["output"]]
    on = next(r for r in safety if "until_s" in r["output"])  # the record of entering it
    off = next(r for r in safety if r["t_s"] > on["t_s"] and not r["output"]["safe_mode"])
    expected = 120.0 if hold_s is None else hold_s
    assert on["output"]["until_s"] - on["t_s"] == pytest.approx(expected)
    assert expected <= off["t_s"] - on["t_s"] <= expected + 5.0 + 1e-6


def test_clocks_leave_the_lowest_level_when_the_hold_ends_not_at_the_next_tick() -> None:
    """The safe-mode flag is cleared at the next telemetry tick; a job's clock must not wait for
    it once the hold has run out (and must stay lowest while it holds)."""
    import types

    from daemon.core.service import Daemon

    now = {"s": 100.0}
    d = types.SimpleNamespace(
        status=types.SimpleNamespace(safe_mode=True),
        _safe_until_s=150.0,
        clock=types.SimpleNamespace(now_s=lambda: now["s"]),
        clock_map=types.SimpleNamespace(applied_mhz=(997, 1200, 1395)),
        overrides=types.SimpleNamespace(clock_mhz=None),
        policy=types.SimpleNamespace(dvfs="per_job"),
        dvfs=types.SimpleNamespace(clock_for=lambda tp, job_class, offset: 1395),
    )
    d.safe_mode_holds = types.MethodType(Daemon.safe_mode_holds, d)
    assert Daemon._decide_clock(d, 8, "L", 0.0) == 997
    now["s"] = 151.0  # hold over, flag still set until the tick
    assert Daemon._decide_clock(d, 8, "L", 0.0) == 1395
