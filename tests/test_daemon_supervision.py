"""The daemon's layer loops are supervised: a failing loop goes to safe mode and restarts."""

from __future__ import annotations

from daemon.config import config_from_mapping
from daemon.core.cooling_layer import MpcLayer


def test_a_failing_layer_loop_goes_safe_and_restarts(tmp_path, monkeypatch) -> None:
    """A bug in a loop (here the cooling decision raises once) must not leave the setpoints
    where they were: safe mode, a logged safety decision, then the loop runs again."""
    from daemon.core.decision_log import read_decisions
    from daemon.core.policy import COOLSERVE
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload
    from daemon.sim.run import SimOptions, run_policy

    calls = {"n": 0}
    real = MpcLayer.decide

    def flaky(self, obs, dt_s):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("boom")
        return real(self, obs, dt_s)

    monkeypatch.setattr(MpcLayer, "decide", flaky)
    cfg = config_from_mapping({})
    prof = load_default_profile()
    work = default_workload(cfg, prof, 0.25, 0)
    log = tmp_path / "d.jsonl"
    opts = SimOptions(seed=0, decision_log_path=str(log), history=work.history)
    res = run_policy(cfg, COOLSERVE, work.trace, opts, prof)
    recs = list(read_decisions(log))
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


def test_supervisor_survives_a_failing_safe_mode(monkeypatch, tmp_path) -> None:
    """If entering safe mode fails too, every control is restored (fail_safe) and the loop
    still restarts."""
    from daemon.core.decision_log import read_decisions
    from daemon.core.policy import COOLSERVE
    from daemon.core.service import Daemon
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload
    from daemon.sim.run import SimOptions, run_policy

    calls = {"n": 0}
    real = MpcLayer.decide

    def flaky(self, obs, dt_s):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("boom")
        return real(self, obs, dt_s)

    def broken_safe_mode(self, now, reason):
        raise ValueError("safe mode broken")

    monkeypatch.setattr(MpcLayer, "decide", flaky)
    monkeypatch.setattr(Daemon, "_enter_safe_mode", broken_safe_mode)
    cfg = config_from_mapping({})
    prof = load_default_profile()
    work = default_workload(cfg, prof, 0.25, 0)
    log = tmp_path / "d.jsonl"
    opts = SimOptions(seed=0, decision_log_path=str(log), history=work.history)
    run_policy(cfg, COOLSERVE, work.trace, opts, prof)
    recs = list(read_decisions(log))
    restored = [r for r in recs if r["reason"] == "cooling loop failed; safe mode failed"]
    assert restored and restored[0]["output"]["restored"] is True
    assert calls["n"] > 3  # the loop ran again
