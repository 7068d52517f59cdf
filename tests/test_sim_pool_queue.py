"""The HTTP simulated pool's scheduler: at most max_num_seqs run, the rest wait (and say so in
/metrics), in arrival or priority order; a client that leaves while waiting frees its place."""

from __future__ import annotations

import asyncio

import aiohttp
import numpy as np
import pytest

from adapters.serving.metrics_scrape import parse_vllm_metrics
from adapters.serving.sim_server import FixedTiming, SimPoolApp, SimPoolConfig
from daemon.proxy.server import ServerHandle


async def _pool(max_num_seqs: int | None, policy: str = "fcfs", token_s: float = 0.02):
    app = SimPoolApp(
        SimPoolConfig(
            model="m",
            timing=FixedTiming(0.0, token_s),
            scheduling_policy=policy,
            max_num_seqs=max_num_seqs,
        )
    )
    return app, await ServerHandle(app).start()


async def _complete(session, url: str, done: list[int], tag: int, **body) -> int:
    payload = {"model": "m", "prompt": "x", "max_tokens": 5, **body}
    async with session.post(url + "/v1/completions", json=payload) as r:
        await r.read()
        done.append(tag)
        return r.status


async def _wait_for(cond, timeout_s: float = 5.0) -> None:
    for _ in range(int(timeout_s / 0.005)):
        if cond():
            return
        await asyncio.sleep(0.005)
    raise AssertionError("condition not reached")


async def test_requests_beyond_max_num_seqs_wait_and_are_reported_waiting() -> None:
    app, h = await _pool(2)
    done: list[int] = []
    try:
        async with aiohttp.ClientSession() as s:
            tasks = [asyncio.create_task(_complete(s, h.url, done, i)) for i in range(5)]
            await _wait_for(lambda: app.counters.running + app.counters.waiting == 5)
            assert (app.counters.running, app.counters.waiting) == (2, 3)
            stats = parse_vllm_metrics(app.metrics_text())
            assert (stats.running, stats.waiting) == (2.0, 3.0)
            assert await asyncio.gather(*tasks) == [200] * 5
        assert (app.counters.running, app.counters.waiting) == (0, 0)
    finally:
        await h.stop(force=True)


async def test_without_a_limit_every_request_runs_at_once() -> None:
    app, h = await _pool(None)
    done: list[int] = []
    try:
        async with aiohttp.ClientSession() as s:
            tasks = [asyncio.create_task(_complete(s, h.url, done, i)) for i in range(5)]
            await _wait_for(lambda: app.counters.running == 5)
            assert app.counters.waiting == 0
            await asyncio.gather(*tasks)
    finally:
        await h.stop(force=True)


@pytest.mark.parametrize(("policy", "expected"), [("fcfs", [1, 2, 3]), ("priority", [3, 2, 1])])
async def test_waiting_requests_start_in_the_schedulers_order(policy, expected) -> None:
    app, h = await _pool(1, policy)
    done: list[int] = []
    try:
        async with aiohttp.ClientSession() as s:
            first = asyncio.create_task(_complete(s, h.url, done, 0))
            await _wait_for(lambda: app.counters.running == 1)
            tasks = []
            for tag, prio in ((1, 5), (2, 3), (3, 1)):  # lower value first under "priority"
                extra = {"priority": prio} if policy == "priority" else {}
                tasks.append(asyncio.create_task(_complete(s, h.url, done, tag, **extra)))
                await _wait_for(lambda n=tag: app.counters.waiting == n)
            await asyncio.gather(first, *tasks)
        assert done == [0, *expected]
    finally:
        await h.stop(force=True)


async def test_a_client_that_leaves_while_waiting_frees_its_place() -> None:
    app, h = await _pool(1, token_s=0.05)
    done: list[int] = []
    try:
        async with aiohttp.ClientSession() as s:
            first = asyncio.create_task(_complete(s, h.url, done, 0))
            await _wait_for(lambda: app.counters.running == 1)
            leaver = asyncio.create_task(_complete(s, h.url, done, 1))
            await _wait_for(lambda: app.counters.waiting == 1)
            leaver.cancel()  # the client disconnects while queued
            await _wait_for(lambda: app.counters.waiting == 0)
            third = asyncio.create_task(_complete(s, h.url, done, 2))
            assert await asyncio.gather(first, third) == [200, 200]
        assert done == [0, 2] and app.counters.cancelled_total == 1
        assert (app.counters.running, app.counters.waiting) == (0, 0)
    finally:
        await h.stop(force=True)


def test_composed_sim_pools_run_at_the_clock_dvfs_sets_on_their_simulated_gpus() -> None:
    from adapters.serving.base import PoolSpec
    from daemon.compose import compose
    from daemon.config import config_from_mapping

    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": 2}}}))
    assert comp.names == {"gpu": "sim", "cooling": "sim", "serving": "sim"}
    timing = comp.adapters.serving.timing_for(PoolSpec("p", 2, (8, 9), 1))
    gpu8 = comp.adapters.gpu.gpus()[8]
    per_token_s = {}
    for mhz in (1530, 997):
        gpu8.set_locked_clocks_mhz(mhz, mhz)  # what the daemon's DVFS writes
        per_token_s[mhz] = (timing.ttft_s(1000, 8), timing.token_s(1000, 8))
    assert per_token_s[997][0] > per_token_s[1530][0] * 1.2  # prefill follows the clock
    assert per_token_s[997][1] > per_token_s[1530][1]  # and so does decode, a little


async def test_composed_sim_pools_load_the_simulated_rack_while_they_serve() -> None:
    """serving.backend sim on simulated GPUs: a pool's GPUs draw serving power while it runs a
    request and fall back to idle power when it is done (the plant, MPC and metrics see it)."""
    from adapters.serving.base import PoolSpec
    from daemon.compose import compose
    from daemon.config import config_from_mapping

    comp = compose(config_from_mapping({"plant": {"rack": {"n_servers": 2}}}))
    serving, world = comp.adapters.serving, comp.world
    spec = PoolSpec("p", 2, (8, 9), 1)
    await serving.start_pool(spec)
    status = await serving.wait_ready("p", 10.0)
    world.step(1.0)
    idle = world.gpu_power_w[[8, 9]].copy()
    async with aiohttp.ClientSession() as s:
        body = {"model": comp.cfg.serving.served_model_name, "prompt": "x", "max_tokens": 60}
        req = asyncio.create_task(s.post(status.base_url + "/v1/completions", json=body))
        await _wait_for(lambda: serving.apps["p"].counters.running == 1)
        world.step(1.0)
        busy = world.gpu_power_w[[8, 9]].copy()
        others = world.gpu_power_w[[10, 11]].copy()
        resp = await req
        assert resp.status == 200
        resp.release()
    world.step(1.0)
    after = world.gpu_power_w[[8, 9]].copy()
    await serving.close()
    assert (busy > idle + 20.0).all() and (others < busy).all()
    assert np.allclose(after, idle)


async def test_a_request_past_the_context_length_is_a_400_as_vllm_answers() -> None:
    """Was silently cut to max_model_len: a 4,095-token reply to max_tokens 1e20."""
    app, h = await _pool(None, token_s=0.0)
    try:
        async with aiohttp.ClientSession() as s:
            url = h.url + "/v1/completions"
            for max_tokens in (10**20, 4096):
                body = {"model": "m", "prompt": "x", "max_tokens": max_tokens}
                async with s.post(url, json=body) as r:
                    err = (await r.json())["error"]
                    assert r.status == 400 and err["param"] == "max_tokens"
                    assert "maximum context length is 4096 tokens" in err["message"]
            body = {"model": "m", "prompt": "x", "max_tokens": 4000}
            async with s.post(url, json=body) as r:
                assert r.status == 200
        assert app.counters.requests_total == 1
    finally:
        await h.stop(force=True)


async def test_sim_pools_take_the_configured_base_port_and_free_their_slot() -> None:
    import socket

    from adapters.serving.base import PoolSpec, ServingError
    from adapters.serving.sim_server import SimServerBackend
    from tests.ports import free_base_port

    base = free_base_port(3)
    be = SimServerBackend("m", base_port=base, timing_for=lambda spec: FixedTiming(0.0, 0.0))
    try:
        a = await be.start_pool(PoolSpec("a", 2, (0, 1), 0))
        b = await be.start_pool(PoolSpec("b", 2, (2, 3), 0))
        assert (a.base_url, b.base_url) == (
            f"http://127.0.0.1:{base}",
            f"http://127.0.0.1:{base + 1}",
        )
        await be.drain_and_stop("a", 1.0)
        c = await be.start_pool(PoolSpec("c", 2, (0, 1), 0))
        assert c.base_url.endswith(f":{base}")  # a's slot, freed
        with socket.socket() as taken:  # the next slot's port is held by something else
            taken.bind(("127.0.0.1", base + 2))
            why = f"pool d: cannot listen on 127.0.0.1:{base + 2}"
            with pytest.raises(ServingError, match=why):
                await be.start_pool(PoolSpec("d", 2, (4, 5), 0))
    finally:
        await be.close()


def test_a_drained_pool_stops_without_leaving_its_lifespan_task_pending(caplog) -> None:
    """Each stop forced uvicorn out, so the app's lifespan task was left pending: 'Task was
    destroyed but it is pending!' and a GeneratorExit traceback at every pool stop (audit)."""
    import gc
    import logging

    from adapters.serving.base import PoolSpec
    from adapters.serving.sim_server import SimServerBackend

    async def main() -> None:
        be = SimServerBackend("m", timing_for=lambda spec: FixedTiming(0.0, 0.001))
        for i in range(2):
            st = await be.start_pool(PoolSpec(f"p{i}", 2, (0, 1), 0))
            await be.wait_ready(f"p{i}", 5.0)
            async with aiohttp.ClientSession() as s:
                body = {"model": "m", "prompt": "x", "max_tokens": 3}
                async with s.post(st.base_url + "/v1/completions", json=body) as r:
                    assert r.status == 200
            await be.drain_and_stop(f"p{i}", 2.0)
            gc.collect()

    with caplog.at_level(logging.ERROR):
        asyncio.run(main())
        gc.collect()
    assert not [r for r in caplog.records if "destroyed but it is pending" in r.getMessage()]
    assert not [r for r in caplog.records if "lifespan" in r.getMessage()]
