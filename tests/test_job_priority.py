"""Job priority: the pure rule, the serving model's priority queue, the daemon and the proxy."""

from __future__ import annotations

import contextlib
import json

import aiohttp
import numpy as np
import pytest

from adapters.serving.base import PoolSpec
from adapters.serving.sim_server import FixedTiming, SimPoolApp, SimPoolConfig
from adapters.serving.vllm_process import VllmProcessBackend, _Pool
from daemon.config import config_from_mapping
from daemon.controllers.job_priority import MAX_PRIORITY, job_priorities, job_priority
from daemon.core.job_path import JobPath
from daemon.core.policy import NAMED
from daemon.job_classes import JobClass
from daemon.proxy import PoolRoute, create_app
from daemon.proxy.jobpath_router import JobPathRouter
from daemon.proxy.parse import COMPLETIONS, parse_request, upstream_body
from daemon.proxy.server import ServerHandle
from simplant.params import ServingParams
from simplant.serving_model import PoolBank, ServingModel
from tests.job_paths import ready_path


def test_priority_modes():
    prompts = np.array([900, 10, 5000, 10])
    classes = np.array([0, 2, 2, 1])
    assert job_priorities(prompts, classes, "fcfs").tolist() == [0, 0, 0, 0]
    assert job_priorities(prompts, classes, "shortest_prompt").tolist() == [900, 10, 5000, 10]
    assert job_priorities(prompts, classes, "class").tolist() == [0, 2, 2, 1]
    ctp = job_priorities(prompts, classes, "class_then_prompt")
    assert np.argsort(ctp, kind="stable").tolist() == [0, 3, 1, 2]  # S; M; L by prompt
    assert job_priority(10, 1, "shortest_prompt") == 10
    # clamped into vLLM's int range, never negative
    assert job_priority(-5, 0, "shortest_prompt") == 0
    assert 0 < job_priority(10**12, 9, "class_then_prompt") <= MAX_PRIORITY
    with pytest.raises(ValueError, match="unknown job priority mode"):
        job_priorities(prompts, classes, "lifo")  # type: ignore[arg-type]


def _finish_order(priorities: list[float], many: bool) -> list[int]:
    """One pool that runs one job at a time; all jobs queued at t = 0."""
    bank = PoolBank(ServingModel(ServingParams(max_num_seqs=1)), 1)
    bank.set_pool(0, 8, True)
    n = len(priorities)
    if many:
        ids = np.arange(n)
        bank.admit_many(0, ids, np.zeros(n), np.full(n, 100), np.full(n, 20), np.array(priorities))
    else:
        for j, p in enumerate(priorities):
            bank.admit(0, j, 0.0, 100, 20, p)
    order: list[int] = []
    t = 0.0
    while len(order) < n and t < 100:
        r = bank.advance(t, 0.5, np.array([1312.0]))
        order += r.job_ids[np.argsort(r.finish_s, kind="stable")].tolist()
        t += 0.5
    return order


@pytest.mark.parametrize("many", [False, True])
def test_pool_starts_lower_priority_first_fcfs_among_equals(many):
    assert _finish_order([0, 0, 0, 0], many) == [0, 1, 2, 3]  # vLLM's default: FCFS
    assert _finish_order([5, 1, 1, 0], many) == [3, 1, 2, 0]
    # a job arriving later with a lower value overtakes the queue, not the running job
    bank = PoolBank(ServingModel(ServingParams(max_num_seqs=1)), 1)
    bank.set_pool(0, 8, True)
    for j in range(3):
        bank.admit(0, j, 0.0, 100, 40, 10)
    order = bank.advance(0.0, 0.05, np.array([1312.0])).job_ids.tolist()
    bank.admit(0, 3, 0.05, 100, 40, 0)
    t = 0.05
    while len(order) < 4:
        order += bank.advance(t, 0.05, np.array([1312.0])).job_ids.tolist()
        t += 0.05
    assert order == [0, 3, 1, 2]


def test_short_prompt_prefilled_first_in_a_shared_step():
    def ttft(prio: list[float]) -> dict[int, float]:
        bank = PoolBank(ServingModel(), 1)
        bank.set_pool(0, 8, True)
        bank.admit(0, 0, 0.0, 3000, 1, prio[0])  # a long prompt, first in line
        bank.admit(0, 1, 0.0, 50, 1, prio[1])
        out: dict[int, float] = {}
        t = 0.0
        while len(out) < 2:
            r = bank.advance(t, 1.0, np.array([1312.0]))
            out.update(zip(r.job_ids.tolist(), r.ttft_s.tolist(), strict=True))
            t += 1.0
        return out

    fcfs, sjf = ttft([0, 0]), ttft([3000, 50])
    assert sjf[1] < fcfs[1] and sjf[0] > fcfs[0]


def _path(mode: str) -> JobPath:
    return ready_path({"a": tuple(range(8))}, 1000, 1.0, priority_mode=mode)[0]


def test_job_path_gives_each_admission_its_priority():
    p = _path("shortest_prompt")
    assert p.admit(1, JobClass.S, 0.0, prompt_tokens=321).priority == 321
    assert p.priorities(np.array([5, 7]), np.array([0, 2])).tolist() == [5, 7]
    assert _path("fcfs").admit(1, JobClass.S, 0.0, prompt_tokens=321).priority == 0


def test_aging_bounds_how_long_later_jobs_overtake():
    # a = 100 tokens/s: a 4,000-token prompt at t = 0 is overtaken by a 10-token prompt that
    # arrives within (4000 - 10) / 100 = 39.9 s, not by one that arrives later
    prompts, classes = np.array([4000, 10, 10]), np.zeros(3, dtype=int)
    pr = job_priorities(prompts, classes, "shortest_prompt", np.array([0.0, 39.0, 40.5]), 100.0)
    assert pr.tolist() == [4000, 3910, 4060]
    assert np.argsort(pr, kind="stable").tolist() == [1, 0, 2]
    # without aging the arrival time plays no part; with it every mode but FCFS moves
    late = np.array([0.0, 1e6, 2e6])
    assert job_priorities(prompts, classes, "shortest_prompt", late).tolist() == [4000, 10, 10]
    assert job_priority(3, 2, "class", 2.0, 0.5) == 3
    assert job_priority(3, 2, "fcfs", 2.0, 0.5) == 0
    with pytest.raises(ValueError, match="arrival times"):
        job_priorities(prompts, classes, "shortest_prompt", None, 1.0)
    # the path ages by its clock's time of admission
    p = _path("shortest_prompt")
    p.priority_aging_per_s = 10.0
    assert p.admit(1, JobClass.S, 100.0, prompt_tokens=321).priority == 1321
    assert p.priorities(np.array([5]), np.array([0]), np.array([2.0])).tolist() == [25]


def test_policies_and_config():
    on = {n for n, p in NAMED.items() if p.job_priority}
    assert on == {"coolserve", "oracle", "coolserve-pid"}  # the paper's baselines stay FCFS
    assert config_from_mapping({}).priority.mode == "shortest_prompt"
    assert config_from_mapping({}).priority.aging_per_s == 0.0
    with pytest.raises(Exception, match="aging_per_s"):
        config_from_mapping({"priority": {"aging_per_s": -1}})
    with pytest.raises(Exception, match="priority"):
        config_from_mapping({"priority": {"mode": "random"}})


def _req(body: dict):
    return parse_request(json.dumps(body).encode(), COMPLETIONS)


def test_upstream_body_sets_priority():
    r = _req({"model": "m", "prompt": "hi", "max_tokens": 3})
    assert upstream_body(r) == r.raw and upstream_body(r, None) == r.raw
    spliced = upstream_body(r, 42)
    assert json.loads(spliced) == {"priority": 42, "model": "m", "prompt": "hi", "max_tokens": 3}
    own = _req({"model": "m", "prompt": "hi", "priority": -3})
    assert json.loads(upstream_body(own, 42))["priority"] == -3  # the client's, by default
    assert json.loads(upstream_body(own, 42, honor_client_priority=False))["priority"] == 42
    s = json.loads(upstream_body(_req({"model": "m", "prompt": "hi", "stream": True}), 7))
    assert s["priority"] == 7 and s["stream_options"] == {"include_usage": True}


async def _post(url: str, body: dict) -> tuple[int, bytes]:
    async with aiohttp.ClientSession() as s, s.post(url, json=body) as r:
        return r.status, await r.read()


@contextlib.asynccontextmanager
async def _proxy_to_sim_pool(path: JobPath, policy: str, now_s: float):
    """The proxy over ``path`` in front of one simulated pool with vLLM's ``policy``; yields
    (the pool app, the proxy's URL)."""
    pool = SimPoolApp(
        SimPoolConfig(model="tiny", timing=FixedTiming(0.0, 0.0), scheduling_policy=policy)
    )
    ph = await ServerHandle(pool).start()
    router = JobPathRouter(path, now_s=lambda: now_s)
    router.path.remove_pool("a")
    router.add_pool(PoolRoute("a", ph.url, 8, 1.0, tuple(range(8))))
    app = create_app(router, ["tiny"])
    h = await ServerHandle(app).start()
    try:
        yield pool, h.url
    finally:
        await h.stop(force=True)
        await app.shutdown()
        await ph.stop(force=True)


@pytest.mark.parametrize("policy", ["priority", "fcfs"])
async def test_proxy_sends_the_priority_to_the_pool(policy):
    async with _proxy_to_sim_pool(_path("shortest_prompt"), policy, 0.0) as (pool, url):
        st, body = await _post(url + "/v1/completions", {"model": "tiny", "prompt": "x" * 400})
        if policy == "priority":
            assert st == 200 and pool.counters.last_priority == 100  # ~400 chars / 4 per token
        else:  # without priority scheduling: refused, as vLLM's API documents; a clear 400
            assert st == 400 and b"--scheduling-policy priority" in body


async def test_proxy_sends_the_aged_priority():
    # wall-clock seconds, as the live proxy's clock gives them: priority = tokens + a x now
    path = _path("shortest_prompt")
    path.priority_aging_per_s = 100.0
    async with _proxy_to_sim_pool(path, "priority", 1_797_000_000.25) as (pool, url):
        st, _ = await _post(url + "/v1/completions", {"model": "tiny", "prompt": "x" * 400})
        assert st == 200 and pool.counters.last_priority == 100 + 179_700_000_025


def test_vllm_command_asks_for_priority_scheduling(tmp_path):
    p = _Pool(PoolSpec("p1", 2, (0, 1)), 9003, 3, None, tmp_path / "p1.log")  # type: ignore[arg-type]
    be = VllmProcessBackend(
        model="m", served_model_name="m", log_dir=tmp_path, scheduling_policy="priority"
    )
    cmd = be.command_for(p)
    assert cmd[-2:] == ["--scheduling-policy", "priority"]
    own = VllmProcessBackend(
        model="m",
        served_model_name="m",
        log_dir=tmp_path,
        extra_args=("--scheduling-policy=fcfs",),
        scheduling_policy="priority",
    )
    assert own.command_for(p).count("--scheduling-policy=fcfs") == 1
    assert not any(a == "--scheduling-policy" for a in own.command_for(p))
    plain = VllmProcessBackend(model="m", served_model_name="m", log_dir=tmp_path)
    assert "--scheduling-policy" not in plain.command_for(p)


@pytest.mark.parametrize(("mode", "policy"), [("shortest_prompt", "priority"), ("fcfs", "fcfs")])
def test_composed_servers_run_the_matching_scheduling_policy(mode, policy):
    from daemon.compose import _serving

    cfg = config_from_mapping({"priority": {"mode": mode}, "serving": {"backend": "vllm"}})
    assert _serving(cfg, None, dry_run=False).scheduling_policy == policy
    sim = config_from_mapping({"priority": {"mode": mode}})
    assert _serving(sim, None, dry_run=False).scheduling_policy == policy


def test_dry_run_sends_coolserves_priorities_to_the_pools(monkeypatch):
    from daemon.core.policy import BASELINE, COOLSERVE
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload
    from daemon.sim.run import SimOptions, run_policy

    seen: list[np.ndarray] = []
    when: list[tuple[np.ndarray, np.ndarray]] = []  # (arrival seen, prompt tokens)
    orig = PoolBank.admit_many

    def spy(self, pool_idx, job_ids, arrival_s, ctx, gen, priority=None):
        seen.append(np.zeros(len(job_ids)) if priority is None else np.asarray(priority))
        when.append((np.asarray(arrival_s, dtype=float), np.asarray(ctx)))
        return orig(self, pool_idx, job_ids, arrival_s, ctx, gen, priority)

    monkeypatch.setattr(PoolBank, "admit_many", spy)
    cfg = config_from_mapping({})
    prof = load_default_profile()
    tr = default_workload(cfg, prof, 0.25, 0).trace
    run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0), prof)
    got = np.concatenate(seen)
    assert got.size == len(tr) and np.array_equal(np.sort(got), np.sort(tr.context_tokens))
    seen.clear()
    run_policy(cfg, BASELINE, tr, SimOptions(seed=0), prof)
    assert not np.concatenate(seen).any()  # the baseline is vLLM's FCFS
    # with aging, each job's priority is its prompt plus the aging of when it was seen
    seen.clear()
    when.clear()
    aged = config_from_mapping({"priority": {"aging_per_s": 1000.0}})
    run_policy(aged, COOLSERVE, tr, SimOptions(seed=0), prof)
    got = np.concatenate(seen)
    arrival, ctx = (np.concatenate(x) for x in zip(*when, strict=True))
    assert np.array_equal(got, ctx + np.rint(1000.0 * arrival))
    assert arrival.max() > 0.2 * 3600  # jobs of the whole quarter hour, aged by their arrival


def test_vllm_command_adds_no_policy_for_fcfs_or_a_custom_wrapper(tmp_path):
    """The flag was added under fcfs too and to a wrapper run without the standard args, which
    then failed on an option it did not know (audit)."""
    import sys

    p = _Pool(PoolSpec("p1", 2, (0, 1)), 9003, 3, None, tmp_path / "p1.log")  # type: ignore[arg-type]
    fcfs = VllmProcessBackend(
        model="m", served_model_name="m", log_dir=tmp_path, scheduling_policy="fcfs"
    )
    assert "--scheduling-policy" not in fcfs.command_for(p)
    wrapper = VllmProcessBackend(
        model="m",
        served_model_name="m",
        log_dir=tmp_path,
        launch_command=("/opt/serve.sh",),
        append_standard_args=False,
        scheduling_policy="priority",
    )
    assert wrapper.command_for(p) == ["/opt/serve.sh"]
    # a bare ``python`` is the daemon's interpreter: a systemd unit has no venv on its PATH
    default = VllmProcessBackend(model="m", served_model_name="m", log_dir=tmp_path)
    assert default.command_for(p)[:3] == [
        sys.executable,
        "-m",
        "vllm.entrypoints.openai.api_server",
    ]
