"""PoolManager: switch plans on simulated HTTP pools under continuous load, zero drops."""

from __future__ import annotations

import asyncio
import json

import aiohttp
import pytest

from adapters.serving.base import PoolSpec, PoolState, ServingError
from adapters.serving.metrics_scrape import parse_vllm_metrics
from adapters.serving.pool_manager import PoolManager, _groups
from adapters.serving.sim_server import FixedTiming, SimServerBackend
from daemon.controllers.smart_switch import PlanStep, SwitchPlan
from daemon.proxy import DispatchRouter, create_app
from daemon.proxy.server import ServerHandle

MODEL = "tiny"


def plan(*steps: tuple[str, PoolSpec]) -> SwitchPlan:
    return SwitchPlan(steps=[PlanStep(k, p) for k, p in steps], keep=[], final_pools=[])


@pytest.fixture
async def env():
    backend = SimServerBackend(MODEL, timing_for=lambda spec: FixedTiming(0.0, 0.004))
    router = DispatchRouter()
    mgr = PoolManager(backend, router, health_timeout_s=10, drain_timeout_s=20)
    records: list = []
    app = create_app(router, [MODEL], recorder=records.append)
    proxy = await ServerHandle(app).start()
    mgr.records = records  # type: ignore[attr-defined]
    yield backend, router, mgr, proxy.url
    await proxy.stop(force=True)
    await app.shutdown()
    await mgr.close()


async def _load(url: str, stop: asyncio.Event, results: list, conc: int = 6) -> None:
    body = {"model": MODEL, "prompt": "hello", "max_tokens": 12, "stream": True}

    async def worker(s: aiohttp.ClientSession) -> None:
        while not stop.is_set():
            async with s.post(url + "/v1/completions", json=body) as r:
                raw = await r.read()
                ok = r.status == 200 and raw.endswith(b"data: [DONE]\n\n") and b'"error"' not in raw
                results.append((ok, r.headers.get("x-coolserve-pool"), r.status))

    async with aiohttp.ClientSession() as s:
        await asyncio.gather(*(worker(s) for _ in range(conc)))


async def test_switch_tp1_to_tp2_under_load_drops_nothing(env):
    backend, router, mgr, url = env
    old = PoolSpec("tp1-a", 1, (0,))
    new = PoolSpec("tp2-b", 2, (1, 2))
    res = await mgr.execute(plan(("start", old)))
    assert res.ok and router.accepting() == ["tp1-a"]
    stop = asyncio.Event()
    results: list = []
    load = asyncio.create_task(_load(url, stop, results))
    await asyncio.sleep(0.3)
    backend.startup_s = 0.3  # the new pool takes a while to come up, under load
    res = await mgr.execute(plan(("start", new), ("drain_stop", old)))
    assert res.ok, res.error
    assert res.started == ["tp2-b"] and res.stopped == ["tp1-a"]
    await asyncio.sleep(0.3)
    stop.set()
    await load
    await asyncio.sleep(0.05)  # let the proxy record the last responses
    assert results and all(ok for ok, _, _ in results), [r for r in results if not r[0]][:3]
    assert len(mgr.records) == len(results)
    assert not any(r.retried or not r.ok for r in mgr.records)  # no failure was masked by a retry
    pools = [p for _, p, _ in results]
    assert "tp1-a" in pools and "tp2-b" in pools
    first_new = pools.index("tp2-b")
    assert pools[-1] == "tp2-b" and "tp1-a" not in pools[first_new + 12 :]
    assert [p.spec.pool_id for p in backend.pools()] == ["tp2-b"]
    assert [r.pool_id for r in router.routes()] == ["tp2-b"]


async def test_drain_waits_for_in_flight_requests(env):
    backend, router, mgr, url = env
    a = PoolSpec("a", 1, (0,))
    await mgr.start_pools([a])
    backend.apps["a"].config.timing = FixedTiming(0.0, 0.02)  # a slow 40-token stream
    body = {"model": MODEL, "prompt": "x", "max_tokens": 40, "stream": True}
    async with aiohttp.ClientSession() as s:
        req = asyncio.create_task(s.post(url + "/v1/completions", json=body))
        while router.in_flight("a") == 0:
            await asyncio.sleep(0.005)
        drain = asyncio.create_task(mgr.drain_stop("a"))
        await asyncio.sleep(0.1)
        assert not drain.done()  # still streaming
        r = await req
        raw = await r.read()
        await drain
    assert raw.endswith(b"data: [DONE]\n\n") and raw.count(b'"text"') == 40
    assert backend.pools() == [] and router.routes() == []


async def test_failed_start_aborts_plan_and_keeps_old_pool(env):
    backend, router, mgr, _ = env
    old = PoolSpec("old", 1, (0,))
    await mgr.start_pools([old])
    mgr.health_timeout_s = 0.2
    backend.startup_s = 5.0  # never ready in time
    res = await mgr.execute(plan(("start", PoolSpec("new", 2, (1, 2))), ("drain_stop", old)))
    assert not res.ok and "new" in (res.error or "")
    assert router.accepting() == ["old"] and [p.spec.pool_id for p in backend.pools()] == ["old"]


async def test_infeasible_plan_is_refused(env):
    _, _, mgr, _ = env
    p = SwitchPlan(steps=[], keep=[], final_pools=[], feasible=False, reason="too hot")
    res = await mgr.execute(p)
    assert not res.ok and "too hot" in res.error


def test_groups_batch_consecutive_steps_and_reject_unknown_kinds():
    a, b, c = (PoolSpec(n, 1, (i,)) for i, n in enumerate("abc"))
    g = _groups(plan(("start", a), ("start", b), ("drain_stop", c)).steps)
    assert [(k, [s.pool_id for s in specs]) for k, specs in g] == [
        ("start", ["a", "b"]),
        ("drain_stop", ["c"]),
    ]

    class Bad:
        kind = "explode"
        pool = a

    with pytest.raises(ServingError):
        _groups([Bad()])


async def test_crash_state_takes_pool_out_of_dispatch_and_ready_brings_it_back(env):
    backend, router, mgr, _ = env
    await mgr.start_pools([PoolSpec("a", 1, (0,)), PoolSpec("b", 1, (1,))])
    backend._set("a", PoolState.FAILED)
    assert router.accepting() == ["b"]
    backend._set("a", PoolState.READY)
    assert sorted(router.accepting()) == ["a", "b"]


async def test_scrape_reads_vllm_names(env):
    backend, _, mgr, url = env
    await mgr.start_pools([PoolSpec("a", 1, (0,))])
    async with aiohttp.ClientSession() as s:
        body = {"model": MODEL, "prompt": "abcdabcd", "max_tokens": 5}
        async with s.post(url + "/v1/completions", json=body) as r:
            assert json.loads(await r.read())["usage"]["completion_tokens"] == 5
    st = await backend.scrape("a")
    assert (st.running, st.generation_tokens_total, st.prompt_tokens_total) == (0, 5, 2)


def test_parse_vllm_metrics_sums_engines_and_reads_old_kv_name():
    text = """# HELP vllm:num_requests_running x
# TYPE vllm:num_requests_running gauge
vllm:num_requests_running{engine="0",model_name="m"} 3.0
vllm:num_requests_running{engine="1",model_name="m"} 2.0
# TYPE vllm:num_requests_waiting gauge
vllm:num_requests_waiting{engine="0",model_name="m"} 1.0
# TYPE vllm:gpu_cache_usage_perc gauge
vllm:gpu_cache_usage_perc{engine="0",model_name="m"} 0.25
vllm:gpu_cache_usage_perc{engine="1",model_name="m"} 0.5
# TYPE vllm:prompt_tokens counter
vllm:prompt_tokens_total{engine="0",model_name="m"} 100.0
vllm:prompt_tokens_created{engine="0",model_name="m"} 1.7e9
# TYPE vllm:generation_tokens_total counter
vllm:generation_tokens_total{engine="0",model_name="m"} 40.0
"""
    st = parse_vllm_metrics(text)
    assert (st.running, st.waiting, st.kv_cache_usage_frac) == (5.0, 1.0, 0.5)
    assert (st.prompt_tokens_total, st.generation_tokens_total) == (100.0, 40.0)
    with pytest.raises(ServingError):
        parse_vllm_metrics("vllm:x{ 1 2 3")


async def test_executes_a_real_smart_switch_plan_under_load(env):
    from daemon.controllers.smart_switch import plan_switch

    backend, router, mgr, url = env
    first = plan_switch([], {2: 2}, active_servers=[0], gpus_per_server=8, n_servers=1)
    res = await mgr.execute(first)
    assert res.ok and len(res.started) == 2 and sorted(router.accepting()) == sorted(res.started)
    current = [p.spec for p in backend.pools()]
    plan = plan_switch(current, {4: 1, 2: 1}, active_servers=[0], gpus_per_server=8, n_servers=1)
    assert plan.feasible and plan.starts
    stop = asyncio.Event()
    results: list = []
    load = asyncio.create_task(_load(url, stop, results))
    await asyncio.sleep(0.2)
    res = await mgr.execute(plan)
    await asyncio.sleep(0.2)
    stop.set()
    await load
    assert res.ok, res.error
    assert results and all(ok for ok, _, _ in results)
    assert sorted((p.spec.tp, p.spec.gpu_indices) for p in backend.pools()) == sorted(
        (p.tp, p.gpu_indices) for p in plan.final_pools
    )
    assert sorted(r.pool_id for r in router.routes()) == sorted(p.pool_id for p in plan.final_pools)
