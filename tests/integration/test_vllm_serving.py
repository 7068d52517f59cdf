"""Real vLLM (CPU build) behind the proxy: the live serving path end to end.

Builds the cached vLLM venv when missing (tests/vllm_env.py), makes a tiny random Llama, and runs
up to three vLLM servers (TP1, TP1, then TP2) supervised by ``VllmProcessBackend``. The caller
is the real ``openai`` client with its own retries off, so every failure shows.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import time
from pathlib import Path

import openai
import pytest
import pytest_asyncio

from adapters.serving.base import PoolSpec, PoolState
from adapters.serving.pool_manager import PoolManager
from adapters.serving.vllm_process import VllmProcessBackend
from daemon.controllers.smart_switch import PlanStep, SwitchPlan
from daemon.proxy import DispatchRouter, create_app
from daemon.proxy.server import ServerHandle
from tests.ports import free_base_port
from tests.vllm_env import VLLM_CPU_ARGS, ensure_vllm_venv, make_tiny_llama, vllm_cpu_env

pytestmark = [pytest.mark.slow, pytest.mark.asyncio(loop_scope="module")]
MODEL = "tiny"
START_TIMEOUT_S = 420.0


class Stack:
    def __init__(self, backend, router, manager, app, proxy) -> None:
        self.backend: VllmProcessBackend = backend
        self.router: DispatchRouter = router
        self.manager: PoolManager = manager
        self.app = app
        self.proxy: ServerHandle = proxy
        self.records: list = []
        self.client = openai.AsyncOpenAI(
            base_url=proxy.url + "/v1", api_key="unused", max_retries=0, timeout=120.0
        )


@pytest.fixture(scope="module")
def vllm_python(tmp_path_factory) -> Path:
    log = tmp_path_factory.mktemp("vllm-build") / "build.log"
    try:
        return ensure_vllm_venv(log)
    except RuntimeError as e:
        tail = log.read_text()[-3000:] if log.exists() else ""
        pytest.fail(f"cannot build the vLLM venv: {e}\n{tail}")


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory) -> Path:
    return make_tiny_llama(tmp_path_factory.mktemp("tiny-llama"))


@pytest_asyncio.fixture(scope="module", loop_scope="module")
async def stack(vllm_python, tiny_model, tmp_path_factory):
    logs = tmp_path_factory.mktemp("vllm-logs")
    backend = VllmProcessBackend(
        model=str(tiny_model),
        served_model_name=MODEL,
        launch_command=(str(vllm_python), "-m", "vllm.entrypoints.openai.api_server"),
        extra_args=VLLM_CPU_ARGS,
        env_by_tp={1: vllm_cpu_env(1), 2: vllm_cpu_env(2)},
        base_port=free_base_port(),
        log_dir=logs,
        health_timeout_s=START_TIMEOUT_S,
        health_interval_s=1.0,
        restart_backoff_s=0.5,
        max_restarts=3,
        stop_timeout_s=20.0,
        scheduling_policy="priority",  # what coolserve's default priority.mode launches
    )
    router = DispatchRouter(exclude_for_s=2.0)
    manager = PoolManager(backend, router, health_timeout_s=START_TIMEOUT_S, drain_timeout_s=120)
    records: list = []
    app = create_app(router, [MODEL], recorder=records.append)
    proxy = await ServerHandle(app).start()
    s = Stack(backend, router, manager, app, proxy)
    s.records = records
    try:
        await manager.start_pools([PoolSpec("a", 1, (0,)), PoolSpec("b", 1, (1,))])
    except Exception:
        for st in backend.pools():
            print(
                f"--- {st.spec.pool_id} log ---\n"
                + backend.log_path(st.spec.pool_id).read_text()[-3000:]
            )
        # stop the servers that did start: nothing may outlive a failed fixture
        await proxy.stop(force=True)
        await app.shutdown()
        await manager.close()
        await s.client.close()
        raise
    yield s
    await proxy.stop(force=True)
    await app.shutdown()
    await manager.close()
    await s.client.close()


async def test_completions_and_chat_through_the_proxy(stack: Stack):
    c = stack.client
    r = await c.completions.create(
        model=MODEL, prompt="def hello", max_tokens=8, extra_body={"ignore_eos": True}
    )
    assert r.usage.completion_tokens == 8 and r.choices[0].finish_reason == "length"
    text = ""
    n_chunks = 0
    stream = await c.completions.create(
        model=MODEL, prompt="import os", max_tokens=6, stream=True, extra_body={"ignore_eos": True}
    )
    async for ch in stream:
        assert not getattr(ch, "usage", None)  # the usage chunk the proxy asked for is stripped
        n_chunks += 1
        text += ch.choices[0].text
    # vLLM's detokenizer may hold back a partial UTF-8 token and send it with the next one (the
    # tiny model samples random byte tokens), so chunks <= tokens; the usage count is exact.
    assert 1 <= n_chunks <= 6 and text
    assert stack.records[-1].generated_tokens == 6 and stack.records[-1].usage_reported
    msgs = [{"role": "user", "content": "hello there"}]
    cr = await c.chat.completions.create(
        model=MODEL, messages=msgs, max_tokens=5, extra_body={"ignore_eos": True}
    )
    assert cr.usage.completion_tokens == 5 and cr.choices[0].message.role == "assistant"
    cs = await c.chat.completions.create(
        model=MODEL,
        messages=msgs,
        max_tokens=5,
        stream=True,
        stream_options={"include_usage": True},
        extra_body={"ignore_eos": True},
    )
    usage = None
    content = ""
    async for ch in cs:
        if ch.usage:
            usage = ch.usage
        elif ch.choices:
            content += ch.choices[0].delta.content or ""
    assert usage is not None and usage.completion_tokens == 5 and content
    recs = stack.records[-4:]
    assert [r.generated_tokens for r in recs] == [8, 6, 5, 5]
    assert all(r.ok and r.usage_reported and r.pool_id in ("a", "b") for r in recs)
    assert all(r.ttft_s is not None and r.ttft_s <= r.e2e_s for r in recs)
    with pytest.raises(openai.NotFoundError):
        await c.completions.create(model="nope", prompt="x", max_tokens=1)
    with pytest.raises(openai.BadRequestError):
        await c.chat.completions.create(model=MODEL, messages=[], max_tokens=1)
    n = len(stack.records)
    with pytest.raises(openai.BadRequestError) as e:  # vLLM's own 400, passed through
        await c.completions.create(model=MODEL, prompt="x " * 5000, max_tokens=1)
    assert "context" in str(e.value).lower() or "length" in str(e.value).lower()
    assert stack.records[n].status == 400 and not stack.records[n].retried


class _PriorityRouter:
    """The stack's router with a request priority on every admission, as the daemon's job path
    gives it (daemon/controllers/job_priority.py)."""

    def __init__(self, inner: DispatchRouter, priority: int) -> None:
        self.inner, self.priority = inner, priority

    def admit(self, job):
        return dataclasses.replace(self.inner.admit(job), priority=self.priority)

    def __getattr__(self, name: str):
        return getattr(self.inner, name)


async def test_priority_requests_are_served_by_vllm_with_priority_scheduling(stack: Stack):
    app = create_app(_PriorityRouter(stack.router, 37), [MODEL])
    h = await ServerHandle(app).start()
    client = openai.AsyncOpenAI(base_url=h.url + "/v1", api_key="x", max_retries=0, timeout=120)
    try:
        for stream in (False, True):
            r = await client.completions.create(
                model=MODEL, prompt="def f", max_tokens=4, stream=stream,
                extra_body={"ignore_eos": True},
            )  # fmt: skip
            if stream:
                n = 0
                async for ch in r:
                    n += len(ch.choices)
                assert n >= 1
            else:
                assert r.usage.completion_tokens == 4
        # a client's own priority is kept (priority.honor_client_priority) and accepted too
        r = await client.completions.create(
            model=MODEL, prompt="x", max_tokens=2, extra_body={"ignore_eos": True, "priority": -1}
        )
        assert r.usage.completion_tokens == 2
    finally:
        await client.close()
        await h.stop(force=True)
        await app.shutdown()


async def _generated_total(stack: Stack) -> float:
    return sum([(await stack.backend.scrape(p)).generation_tokens_total for p in ("a", "b")])


async def test_metrics_scrape_of_a_real_server(stack: Stack):
    before = await _generated_total(stack)
    for _ in range(4):  # four requests: the dispatcher spreads them over both pools
        await stack.client.completions.create(
            model=MODEL, prompt="x", max_tokens=7, extra_body={"ignore_eos": True}
        )
    deadline = time.monotonic() + 10.0
    while (after := await _generated_total(stack)) - before < 28 and time.monotonic() < deadline:
        await asyncio.sleep(0.2)  # counters are published once per engine step
    assert after - before >= 28
    for p in ("a", "b"):
        st = await stack.backend.scrape(p)
        assert st.running == 0 and st.waiting == 0 and 0.0 <= st.kv_cache_usage_frac <= 1.0


async def _load(stack: Stack, stop: asyncio.Event, out: list, stream: bool, workers: int = 3):
    async def one() -> None:
        while not stop.is_set():
            try:
                if stream:
                    s = await stack.client.completions.create(
                        model=MODEL, prompt="for i in", max_tokens=8, stream=True,
                        stream_options={"include_usage": True}, extra_body={"ignore_eos": True},
                    )  # fmt: skip
                    n_text, usage = 0, None
                    async for ch in s:  # vLLM may merge tokens into one chunk under load
                        n_text += sum(1 for c in ch.choices if c.text)
                        usage = ch.usage or usage
                    ok = n_text > 0 and usage is not None and usage.completion_tokens == 8
                    out.append(("ok" if ok else f"bad stream {n_text} {usage}", time.monotonic()))
                else:
                    r = await stack.client.completions.create(
                        model=MODEL, prompt="for i in", max_tokens=8,
                        extra_body={"ignore_eos": True},
                    )  # fmt: skip
                    ok = r.usage.completion_tokens == 8
                    out.append(("ok" if ok else "short", time.monotonic()))
            except Exception as e:  # every failure counts
                out.append((f"{type(e).__name__}: {e}", time.monotonic()))
                await asyncio.sleep(0.05)

    await asyncio.gather(*(one() for _ in range(workers)))


async def test_killed_server_is_restarted_while_the_other_pool_serves(stack: Stack):
    be = stack.backend
    ready_at: list[float] = []  # when the backend reported "a" ready again

    def on_state(st) -> None:
        if st.spec.pool_id == "a" and st.state is PoolState.READY:
            ready_at.append(time.monotonic())

    be.listeners.append(on_state)
    stop = asyncio.Event()
    out: list = []
    load = asyncio.create_task(_load(stack, stop, out, stream=False))
    await asyncio.sleep(2.0)
    n_before = len(stack.records)
    pid = be.pid_of("a")
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    t_kill = time.monotonic()
    st = next(p for p in be.pools() if p.spec.pool_id == "a")
    t_end = t_kill + START_TIMEOUT_S
    while not (st.state is PoolState.READY and st.restarts == 1) and time.monotonic() < t_end:
        await asyncio.sleep(0.5)
    assert st.state is PoolState.READY and st.restarts == 1, st.last_error
    assert "a" in stack.router.accepting()
    # requests reach the restarted pool again
    t_ready = ready_at[0]
    while time.monotonic() < t_ready + 60:
        if any(r.pool_id == "a" and r.ok and r.arrival_s > t_ready for r in stack.records):
            break
        await asyncio.sleep(0.2)
    stop.set()
    await load
    failures = [o for o in out if o[0] != "ok"]
    assert not failures, failures[:5]
    during = [r for r in stack.records[n_before:] if t_kill < r.arrival_s < t_ready]
    bad = [r for r in during if not (r.ok and r.pool_id == "b")]
    assert during and not bad, bad[:3]  # b served meanwhile
    assert any(r.pool_id == "a" and r.arrival_s > t_ready for r in stack.records)
    assert be.pid_of("a") not in (None, pid)
    assert "launch 2" in be.log_path("a").read_text()
    be.listeners.remove(on_state)


async def test_switch_tp1_to_tp2_under_continuous_load(stack: Stack):
    a, b = (next(p.spec for p in stack.backend.pools() if p.spec.pool_id == x) for x in "ab")
    c = PoolSpec("c", 2, (2, 3))
    plan = SwitchPlan(
        steps=[PlanStep("start", c), PlanStep("drain_stop", a), PlanStep("drain_stop", b)],
        keep=[],
        final_pools=[c],
    )
    stop = asyncio.Event()
    out: list = []
    n0 = len(stack.records)
    load = asyncio.create_task(_load(stack, stop, out, stream=True))
    await asyncio.sleep(1.0)
    res = await stack.manager.execute(plan)
    t_switched = time.monotonic()
    assert res.ok, res.error
    await asyncio.sleep(2.0)
    stop.set()
    await load
    failures = [o for o in out if o[0] != "ok"]
    assert not failures, failures[:5]
    recs = stack.records[n0:]
    assert recs and all(r.ok and not r.retried for r in recs)
    assert {r.pool_id for r in recs} >= {"c"} and {r.pool_id for r in recs} & {"a", "b"}
    assert all(r.pool_id == "c" for r in recs if r.arrival_s > t_switched)
    assert [p.spec.pool_id for p in stack.backend.pools()] == ["c"]
    assert [p.spec.tp for p in stack.backend.pools()] == [2]
    r = await stack.client.completions.create(
        model=MODEL, prompt="x", max_tokens=4, extra_body={"ignore_eos": True}
    )
    assert r.usage.completion_tokens == 4
