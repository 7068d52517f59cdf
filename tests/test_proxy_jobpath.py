"""JobPathRouter: the proxy's JobRouter protocol over the core's JobPath (real clocks)."""

from __future__ import annotations

import json

import aiohttp
import pytest

from adapters.serving.sim_server import FixedTiming, SimPoolApp, SimPoolConfig
from daemon.core.job_path import JobPath
from daemon.job_classes import JobClass
from daemon.proxy import JobInfo, JobRouter, NoPoolAvailable, PoolRoute, create_app
from daemon.proxy.jobpath_router import JobPathRouter
from daemon.proxy.router import retry_job
from daemon.proxy.server import ServerHandle

MHZ = {JobClass.S: 900, JobClass.M: 1200, JobClass.L: 1500}


class Clock:
    t = 0.0

    def __call__(self) -> float:
        return self.t


def make(clock: Clock) -> tuple[JobPathRouter, list]:
    applied: list = []
    path = JobPath(
        decide_clock=lambda tp, c, off: MHZ[c],
        set_pool_clock=lambda entry, mhz: applied.append((entry.pool_id, entry.gpu_indices, mhz)),
        min_hold_s=0.0,
        hysteresis_mhz=0.0,
        idle_clock_mhz=600,
    )
    return JobPathRouter(path, now_s=clock, exclude_for_s=5.0), applied


def job(i: int, cls: JobClass = JobClass.S) -> JobInfo:
    return JobInfo(f"j{i}", "m", "completions", True, 10, 16, cls, (1.0, 0.0, 0.0), 0.0)


def test_protocol_shares_clocks_and_growth():
    clock = Clock()
    r, applied = make(clock)
    assert isinstance(r, JobRouter)
    r.add_pool(PoolRoute("a", "http://a", 2, 1.0, (0, 1)))
    r.add_pool(PoolRoute("b", "http://b", 2, 3.0, (2, 3)))
    pools = [r.admit(job(k)).pool_id for k in range(8)]
    assert pools.count("a") == 2 and pools.count("b") == 6
    adm = r.admit(job(100))
    assert adm.clock_mhz == 900 and adm.base_url == f"http://{adm.pool_id}"
    r.progress("j100", 150)  # outgrew S: the pool clock goes up at once
    assert applied[-1][2] == 1200 and applied[-1][1] in ((0, 1), (2, 3))
    for k in [*range(8), 100]:
        r.finish(f"j{k}", 1.0, 10, 16, True)
    assert r.in_flight("a") == r.in_flight("b") == 0


def test_exclusion_retry_and_draining():
    clock = Clock()
    r, _ = make(clock)
    r.add_pool(PoolRoute("a", "http://a", 1, 1.0))
    r.add_pool(PoolRoute("b", "http://b", 1, 1.0))
    first = r.admit(job(0))
    r.finish("j0", 0.0, 0, 0, False)
    r.exclude(first.pool_id)
    again = r.admit(retry_job(job(0), first.pool_id))
    assert again.pool_id != first.pool_id
    assert {r.admit(job(k)).pool_id for k in range(1, 5)} == {again.pool_id}
    clock.t = 6.0
    assert first.pool_id in {r.admit(job(k)).pool_id for k in range(5, 9)}
    r.set_accepting("a", False)
    r.set_accepting("b", False)
    with pytest.raises(NoPoolAvailable):
        r.admit(job(99))
    r.remove_pool("a")
    assert r.in_flight("a") == 0


async def test_proxy_on_jobpath_records_the_clock():
    clock = Clock()
    r, applied = make(clock)
    sim = SimPoolApp(SimPoolConfig(model="tiny", timing=FixedTiming(0.0, 0.0)))
    async with ServerHandle(sim) as up:
        r.add_pool(PoolRoute("a", up.url, 1, 1.0, (0,)))
        records: list = []
        app = create_app(r, ["tiny"], recorder=records.append)
        async with ServerHandle(app) as px, aiohttp.ClientSession() as s:
            body = {"model": "tiny", "prompt": "x", "max_tokens": 3}
            async with s.post(px.url + "/v1/completions", json=body) as resp:
                assert json.loads(await resp.read())["usage"]["completion_tokens"] == 3
        await app.shutdown()
    assert records[0].clock_mhz == 900 and records[0].pool_id == "a"
    assert ("a", (0,), 900) in applied and r.in_flight("a") == 0


def test_prompt_lanes_route_by_prompt_tokens_and_learn_the_share():
    import dataclasses

    clock = Clock()
    r, _ = make(clock)
    r.path.lane_threshold_tokens = 1024
    r.path.lane_long_share = 0.5
    for i, name in enumerate("abcd"):
        r.add_pool(PoolRoute(name, f"http://{name}", 2, 1.0, (2 * i, 2 * i + 1)))
    split = r.path.split
    assert split is not None and split.long_pools == ("a", "b")
    long_job = dataclasses.replace(job(1), prompt_tokens=3000)
    short_pools = {r.admit(job(10 + k)).pool_id for k in range(6)}
    long_pools = {r.admit(dataclasses.replace(long_job, job_id=f"L{k}")).pool_id for k in range(6)}
    assert short_pools == {"c", "d"} and long_pools == {"a", "b"}
    for k in range(6):  # finished jobs feed the lanes' measured work shares
        r.finish(f"L{k}", 1.0, 3000, 100, True)
        r.finish(f"j{10 + k}", 1.0, 10, 16, True)
    w = r.path.lane_gen_token_weight
    assert r.path.measured_long_share() == pytest.approx(
        (3000 + w * 100) / (3000 + w * 100 + 10 + w * 16)
    )
