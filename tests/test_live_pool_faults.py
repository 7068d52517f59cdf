"""The live daemon when a serving pool fails: a crash, an unreachable pool, a failed start.

The daemon runs on HTTP sim pools (``serving.backend: sim``, not a dry run) in one event loop;
the backend's state listener stands in for the vLLM supervisor's crash / restart reports.
"""

from __future__ import annotations

import asyncio
from typing import Any

from adapters.serving.base import PoolSpec, PoolState, ServingError
from daemon.compose import compose
from daemon.config import config_from_mapping
from daemon.controllers.smart_switch import PlanStep, SwitchPlan
from daemon.core.policy import policy_by_name
from daemon.live import DaemonJobRouter, LiveRuntime

CFG = {"plant": {"rack": {"n_servers": 2}}}


def _forecast(now_s: float, horizon_s: float) -> tuple[float, str]:
    return 500.0 * horizon_s, "test-constant"


def _run(body) -> Any:
    """Start a live runtime (no proxy), run ``await body(rt)``, stop it; returns body's result."""

    async def main():
        comp = compose(config_from_mapping(CFG))
        assert comp.names["serving"] == "sim"
        rt = LiveRuntime(
            comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast, run_proxy=False
        )
        await rt.start()
        try:
            return await body(rt)
        finally:
            await rt.stop()

    return asyncio.run(main())


def _in_service(rt: LiveRuntime) -> list[str]:
    return sorted(p.pool_id for p in rt.daemon.jobs.pools.values() if p.ready)


def _first_spec(rt: LiveRuntime) -> PoolSpec:
    """The spec of the first pool in service."""
    old = rt.daemon.jobs.pools[_in_service(rt)[0]]
    return PoolSpec(old.pool_id, old.tp, old.gpu_indices, old.gpu_indices[0] // 8)


def _run_plan(d, steps: list, final: list) -> Any:
    """Execute a hand-made switch plan of ``steps`` ending in ``final`` pools."""
    return d._execute(SwitchPlan(steps=steps, keep=[], final_pools=final), initial=False)


def test_a_crashed_pool_leaves_dispatch_and_returns_when_healthy() -> None:
    async def body(rt: LiveRuntime):
        serving, jobs = rt.daemon.a.serving, rt.daemon.jobs
        pools = _in_service(rt)
        assert pools
        pid = pools[0]
        before = jobs.ready_pool_count()
        serving._status[pid].last_error = "exited with status 1\nlog tail"
        serving._set(pid, PoolState.FAILED)  # the supervisor saw it crash
        crashed = (jobs.pools[pid].ready, jobs.ready_pool_count())
        rec = rt.decisions.last("serving")
        serving._set(pid, PoolState.STARTING)  # restarting: still out
        restarting = jobs.pools[pid].ready
        serving._set(pid, PoolState.READY)  # healthy again
        back = (jobs.pools[pid].ready, jobs.ready_pool_count())
        return before, crashed, rec, restarting, back

    before, crashed, rec, restarting, back = _run(body)
    assert crashed == (False, before - 1)
    assert not rec.feasible and rec.output["routable"] is False
    assert rec.reason == "pool failed: exited with status 1"
    assert restarting is False
    assert back == (True, before)


def test_a_pool_the_backend_gives_up_on_is_replaced_on_its_gpus() -> None:
    async def body(rt: LiveRuntime):
        serving, jobs = rt.daemon.a.serving, rt.daemon.jobs
        pid = _in_service(rt)[0]
        gpus = jobs.pools[pid].gpu_indices
        before = jobs.ready_pool_count()
        status = serving._status[pid]
        status.restarts, status.gave_up = 5, True
        status.last_error = "exited with status 1\nlog tail"
        serving._set(pid, PoolState.FAILED)  # the last crash: no restart follows
        retired = (pid in jobs.pools, jobs.ready_pool_count(), rt.decisions.last("serving"))
        for _ in range(200):  # the re-plan runs in its own task
            await asyncio.sleep(0.05)
            if jobs.ready_pool_count() == before:
                break
        on_gpus = [p for p in jobs.pools.values() if p.gpu_indices == gpus]
        return before, retired, on_gpus, rt.decisions.tail("switch", 3)

    before, (still_there, ready, rec), on_gpus, switches = _run(body)
    assert not still_there and ready == before - 1
    assert rec.output["retired"] is True and not rec.feasible
    assert rec.reason == "pool failed for good after 5 restarts: exited with status 1"
    assert len(on_gpus) == 1 and on_gpus[0].ready  # a new server on the freed GPUs
    assert switches[-1].output == {"started": True}


def test_an_unreachable_pool_is_excluded_for_a_while_then_readmitted() -> None:
    async def body(rt: LiveRuntime):
        now = [0.0]
        router = DaemonJobRouter(rt.daemon, exclude_for_s=5.0, now_s=lambda: now[0])
        pid = _in_service(rt)[0]
        n = router.ready_pools()
        router.exclude(pid)  # the proxy could not connect to it
        excluded = (rt.daemon.jobs.pools[pid].ready, router.ready_pools())
        now[0] = 4.9
        still = router.ready_pools()
        now[0] = 5.0
        return n, excluded, still, router.ready_pools()

    n, excluded, still, after = _run(body)
    assert excluded == (False, n - 1) and still == n - 1
    assert after == n  # the backend still reports it ready: back in dispatch


def test_a_pool_that_fails_to_start_is_stopped_and_the_old_pool_keeps_serving(
    monkeypatch,
) -> None:
    async def body(rt: LiveRuntime):
        d = rt.daemon
        serving = d.a.serving
        old_spec = _first_spec(rt)
        old_id = old_spec.pool_id
        new_spec = PoolSpec("tp2-new", 2, old_spec.gpu_indices[:2], old_spec.server)
        ready = serving.wait_ready

        async def crash_new(pool_id: str, timeout_s: float):
            if pool_id == new_spec.pool_id:
                raise ServingError(f"pool {pool_id} crashed while starting: CUDA out of memory")
            return await ready(pool_id, timeout_s)

        monkeypatch.setattr(serving, "wait_ready", crash_new)
        steps = [PlanStep("start", new_spec), PlanStep("drain_stop", old_spec)]
        await _run_plan(d, steps, [new_spec])
        backend_ids = {s.spec.pool_id for s in serving.pools()}
        return old_id, backend_ids, set(d.jobs.pools), d.decisions.tail("switch", 5)

    old_id, backend_ids, job_pools, recs = _run(body)
    assert "tp2-new" not in backend_ids  # the failed start left no server behind
    assert "tp2-new" not in job_pools
    assert old_id in backend_ids and old_id in job_pools  # not drained: its successor never came
    start, abort = recs[-2], recs[-1]
    assert start.output == {"started": False, "stopped": True} and "out of memory" in start.reason
    assert abort.output == {"aborted_steps": [f"drain_stop {old_id}"]}
    assert abort.reason == "a pool failed to start: the rest of the plan is not run"


def test_a_drain_waits_for_jobs_admitted_but_not_yet_at_the_server() -> None:
    """The server's own drain sees only the requests that reached it: a job between the
    proxy's admission and its connection found its pool stopped (the proxy retried it)."""
    from daemon.job_classes import JobClass
    from daemon.proxy.router import JobInfo

    async def body(rt: LiveRuntime):
        d = rt.daemon
        router = DaemonJobRouter(d)
        pid = _in_service(rt)[0]
        job = JobInfo("r1", "m", "completions", False, 10, 5, JobClass.S, (1.0, 0.0, 0.0), 0.0)
        adm = router.admit(job)
        if adm.pool_id != pid:  # admit chose another pool: drain that one
            pid = adm.pool_id
        drain = asyncio.create_task(d.switcher.drain_stop(pid))
        await asyncio.sleep(0.3)
        waited = not drain.done() and pid in {s.spec.pool_id for s in d.a.serving.pools()}
        router.finish("r1", 0.0, 10, 5, ok=True)
        await asyncio.wait_for(drain, 5.0)
        return waited, pid in d.jobs.pools

    waited, still_there = _run(body)
    assert waited and not still_there


def test_a_pool_that_does_not_drain_serves_on_and_nothing_starts_on_its_gpus(monkeypatch) -> None:
    """The dry run's backend raises when jobs remain after the drain timeout: the pool was left
    draining (out of dispatch, its GPUs held) and the next start on those GPUs failed."""

    async def body(rt: LiveRuntime):
        d = rt.daemon
        serving = d.a.serving
        old_spec = _first_spec(rt)
        old_id = old_spec.pool_id
        new_spec = PoolSpec("tp8-new", 8, old_spec.gpu_indices, old_spec.server)

        async def timed_out(pool_id: str, timeout_s: float):
            raise ServingError(f"pool {pool_id} still has 943 jobs after {timeout_s:.0f} s drain")

        monkeypatch.setattr(serving, "drain_and_stop", timed_out)
        steps = [PlanStep("drain_stop", old_spec), PlanStep("start", new_spec)]
        await _run_plan(d, steps, [new_spec])
        return old_id, _in_service(rt), set(d.jobs.pools), d.decisions.tail("switch", 2)

    old_id, in_service, job_pools, recs = _run(body)
    assert old_id in in_service and "tp8-new" not in job_pools  # back in dispatch, no start
    drain, abort = recs
    assert drain.output == {"stopped": False, "back_in_dispatch": True}
    assert abort.output == {"aborted_steps": ["start tp8-new"]}
    assert abort.reason == "a pool did not drain: it serves on, the rest of the plan is not run"


def test_a_start_up_that_plans_no_pool_is_a_start_up_error() -> None:
    """Limits that leave no pool within the thermal constraint: the daemon ran with no pool,
    /healthz 200 and every request 503 (audit)."""
    import pytest

    from daemon.compose import StartupError

    cfg = {**CFG, "limits": {"gpu_max_c": 30.0, "gpu_hard_max_c": 30.0}}

    async def main():
        comp = compose(config_from_mapping(cfg))
        rt = LiveRuntime(
            comp.cfg, policy_by_name("coolserve"), comp, forecast=_forecast, run_proxy=False
        )
        with pytest.raises(StartupError, match="no serving pool was planned at start-up"):
            await rt.start()
        return rt.stopped

    assert asyncio.run(main())
