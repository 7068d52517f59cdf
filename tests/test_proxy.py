"""The proxy end to end against simulated pools (in one event loop)."""

from __future__ import annotations

import asyncio
import json
import socket

import aiohttp
import pytest

from adapters.serving.sim_server import FixedTiming, SimPoolApp, SimPoolConfig
from daemon.job_classes import JobClass
from daemon.proxy import DispatchRouter, PoolRoute, RequestRecord, create_app
from daemon.proxy.server import ServerHandle

MODEL = "tiny"


class Stack:
    def __init__(self) -> None:
        self.pools: dict[str, SimPoolApp] = {}
        self.handles: list[ServerHandle] = []
        self.records: list[RequestRecord] = []
        self.router = DispatchRouter()
        self.proxy_url = ""
        self.app = None

    async def add_pool(self, pool_id: str, timing: FixedTiming | None = None) -> SimPoolApp:
        app = SimPoolApp(SimPoolConfig(model=MODEL, timing=timing or FixedTiming(0.0, 0.0)))
        h = await ServerHandle(app).start()
        self.handles.append(h)
        self.pools[pool_id] = app
        self.router.add_pool(PoolRoute(pool_id, h.url, tp=1, capacity_tps=1.0))
        return app

    async def start_proxy(self, **kw) -> None:
        self.app = create_app(self.router, [MODEL], recorder=self.records.append, **kw)
        h = await ServerHandle(self.app).start()
        self.handles.append(h)
        self.proxy_url = h.url

    async def close(self) -> None:
        await asyncio.gather(*(h.stop(force=True) for h in self.handles))
        if self.app is not None:
            await self.app.shutdown()


@pytest.fixture
async def stack():
    s = Stack()
    yield s
    await s.close()


async def _post(url: str, body, **kw):
    async with aiohttp.ClientSession() as s:
        data = body if isinstance(body, bytes) else json.dumps(body).encode()
        async with s.post(url, data=data, headers={"Content-Type": "application/json"}, **kw) as r:
            return r.status, dict(r.headers), await r.read()


def _events(raw: bytes) -> list[str]:
    return [e[len("data: ") :] for e in raw.decode().split("\n\n") if e]


async def test_nonstream_completion_passes_through_and_is_recorded(stack):
    await stack.add_pool("a")
    await stack.start_proxy()
    st, hdr, body = await _post(
        stack.proxy_url + "/v1/completions",
        {"model": MODEL, "prompt": "hello world", "max_tokens": 5},
    )
    assert st == 200
    d = json.loads(body)
    assert d["choices"][0]["text"] == " t0 t1 t2 t3 t4"
    assert d["usage"]["completion_tokens"] == 5
    assert hdr["x-coolserve-pool"] == "a"
    (rec,) = stack.records
    assert rec.ok and rec.status == 200 and rec.pool_id == "a" and not rec.stream
    assert rec.generated_tokens == 5 and rec.prompt_tokens == d["usage"]["prompt_tokens"]
    assert rec.usage_reported and rec.job_class == JobClass.S
    assert rec.ttft_s is not None and 0 < rec.ttft_s <= rec.e2e_s
    assert stack.router.in_flight("a") == 0


@pytest.mark.parametrize("wants_usage", [False, True])
async def test_stream_strips_usage_chunk_unless_asked(stack, wants_usage):
    await stack.add_pool("a")
    await stack.start_proxy()
    body = {"model": MODEL, "prompt": "hi", "max_tokens": 4, "stream": True}
    if wants_usage:
        body["stream_options"] = {"include_usage": True}
    st, hdr, raw = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200 and hdr["Content-Type"].startswith("text/event-stream")
    ev = _events(raw)
    assert ev[-1] == "[DONE]"
    chunks = [json.loads(e) for e in ev[:-1]]
    text = "".join(c["choices"][0]["text"] for c in chunks if c["choices"])
    assert text == " t0 t1 t2 t3"
    usage_chunks = [c for c in chunks if c.get("usage")]
    assert len(usage_chunks) == (1 if wants_usage else 0)
    (rec,) = stack.records
    assert rec.ok and rec.stream and rec.usage_reported and rec.generated_tokens == 4


async def test_chat_stream_and_whole(stack):
    await stack.add_pool("a")
    await stack.start_proxy()
    msgs = [{"role": "user", "content": "hello"}]
    st, _, body = await _post(
        stack.proxy_url + "/v1/chat/completions",
        {"model": MODEL, "messages": msgs, "max_tokens": 3},
    )
    assert st == 200 and json.loads(body)["choices"][0]["message"]["content"] == " t0 t1 t2"
    st, _, raw = await _post(
        stack.proxy_url + "/v1/chat/completions",
        {"model": MODEL, "messages": msgs, "max_tokens": 3, "stream": True},
    )
    ev = _events(raw)
    assert ev[-1] == "[DONE]"
    deltas = [json.loads(e)["choices"][0]["delta"] for e in ev[:-1]]
    assert deltas[0]["role"] == "assistant"
    assert "".join(d.get("content", "") for d in deltas) == " t0 t1 t2"
    assert [r.endpoint for r in stack.records] == ["chat", "chat"]
    assert all(r.ok and r.generated_tokens == 3 for r in stack.records)


async def test_models_and_health(stack):
    await stack.add_pool("a")
    await stack.start_proxy()
    async with aiohttp.ClientSession() as s:
        async with s.get(stack.proxy_url + "/v1/models") as r:
            assert r.status == 200
            assert [m["id"] for m in (await r.json())["data"]] == [MODEL]
        async with s.get(stack.proxy_url + "/health") as r:
            assert r.status == 200
        stack.router.set_accepting("a", False)  # draining: nothing could take a request
        async with s.get(stack.proxy_url + "/health") as r:
            assert r.status == 503 and r.headers["Retry-After"]
            assert (await r.json())["error"]["message"] == "no serving pool is up"
        async with s.get(stack.proxy_url + "/health/live") as r:
            assert r.status == 200  # the process itself is alive
        stack.router.set_accepting("a", True)
        async with s.get(stack.proxy_url + "/health") as r:
            assert r.status == 200


def _err(body: bytes) -> dict:
    d = json.loads(body)
    assert set(d) == {"error"}
    assert set(d["error"]) == {"message", "type", "param", "code"}
    return d["error"]


@pytest.mark.parametrize(
    ("body", "status", "etype"),
    [
        (b"{not json", 400, "BadRequestError"),
        (b"[1, 2]", 400, "BadRequestError"),
        (b'{"prompt": "x"}', 400, "BadRequestError"),
        (b'{"model": "tiny"}', 400, "BadRequestError"),
        (b'{"model": "tiny", "prompt": 5}', 400, "BadRequestError"),
        (b'{"model": "tiny", "prompt": "x", "stream": "yes"}', 400, "BadRequestError"),
        (b'{"model": "tiny", "prompt": "x", "max_tokens": -1}', 400, "BadRequestError"),
        (b'{"model": "tiny", "prompt": "x", "max_tokens": 5.5}', 400, "BadRequestError"),
        (b'{"model": "other", "prompt": "x"}', 404, "NotFoundError"),
        (b"\xff\xfe\x00", 400, "BadRequestError"),
        (b"[" * 100_000, 400, "BadRequestError"),
    ],
)
async def test_client_errors_in_vllm_shape(stack, body, status, etype):
    await stack.add_pool("a")
    await stack.start_proxy()
    st, _, raw = await _post(stack.proxy_url + "/v1/completions", body)
    e = _err(raw)
    assert (st, e["code"], e["type"]) == (status, status, etype)
    assert stack.records == []  # rejected before admission


async def test_chat_requires_messages(stack):
    await stack.add_pool("a")
    await stack.start_proxy()
    for bad in (
        {"model": MODEL},
        {"model": MODEL, "messages": []},
        {"model": MODEL, "messages": [1]},
    ):
        st, _, raw = await _post(stack.proxy_url + "/v1/chat/completions", bad)
        assert st == 400 and _err(raw)["param"] == "messages"


async def test_body_over_limit_is_413_by_length_and_by_stream(stack):
    await stack.add_pool("a")
    await stack.start_proxy(max_body_bytes=2048)
    big = json.dumps({"model": MODEL, "prompt": "x" * 5000}).encode()
    st, _, raw = await _post(stack.proxy_url + "/v1/completions", big)
    assert st == 413 and _err(raw)["code"] == 413

    async def chunks():
        for _ in range(10):
            yield b" " * 1000

    url = stack.proxy_url + "/v1/completions"
    async with aiohttp.ClientSession() as s, s.post(url, data=chunks()) as r:  # chunked
        assert r.status == 413
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", {"model": MODEL, "prompt": "ok"})
    assert st == 200


async def test_no_pool_is_503_with_retry_after(stack):
    await stack.start_proxy(retry_after_s=7)
    st, hdr, raw = await _post(stack.proxy_url + "/v1/completions", {"model": MODEL, "prompt": "x"})
    assert (
        st == 503 and hdr["Retry-After"] == "7" and _err(raw)["type"] == "ServiceUnavailableError"
    )


async def test_unknown_route_and_method(stack):
    await stack.start_proxy()
    async with aiohttp.ClientSession() as s:
        async with s.get(stack.proxy_url + "/v1/completions") as r:
            assert r.status == 405
        async with s.get(stack.proxy_url + "/nope") as r:
            assert r.status == 404 and _err(await r.read())["type"] == "NotFoundError"


@pytest.mark.parametrize("fault", ["status_500", "drop_before_first_byte"])
@pytest.mark.parametrize("stream", [False, True])
async def test_failure_before_first_byte_is_retried_on_another_pool(stack, fault, stream):
    a = await stack.add_pool("a")
    b = await stack.add_pool("b")
    await stack.start_proxy()
    a.inject(fault)
    b.inject(fault)
    # the first request goes to a (fails, retried on b which also fails) -> error reaches client
    body = {"model": MODEL, "prompt": "x", "max_tokens": 2, "stream": stream}
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", body)
    assert st in (500, 502)
    assert not stack.records[-1].ok and stack.records[-1].retried
    # a fails once: whichever request lands on a first is retried on b and succeeds
    a.inject(fault)
    for _ in range(2):
        st, _, raw = await _post(stack.proxy_url + "/v1/completions", body)
        assert st == 200 and b"t1" in raw
    recs = stack.records[-2:]
    assert all(r.ok for r in recs)
    assert [r.pool_id for r in recs if r.retried] == ["b"]
    assert stack.router.in_flight("a") == stack.router.in_flight("b") == 0


@pytest.mark.parametrize("stream", [False, True])
async def test_a_dropped_connection_with_one_pool_is_retried_on_it_not_excluded(stack, stream):
    # the server closed a connection that was up (a stale keep-alive, a reset): the pool may be
    # fine, so with no other pool the retry goes back to it, and it stays in dispatch
    a = await stack.add_pool("a")
    await stack.start_proxy()
    a.inject("drop_before_first_byte")
    body = {"model": MODEL, "prompt": "x", "max_tokens": 2, "stream": stream}
    st, hdr, raw = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200 and b"t1" in raw and hdr["x-coolserve-pool"] == "a"
    assert stack.records[-1].ok and stack.records[-1].retried
    assert "a" in stack.router.accepting()
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200 and not stack.records[-1].retried


async def test_upstream_connections_are_dropped_before_the_pools_keep_alive(stack):
    await stack.add_pool("a")
    await stack.start_proxy()
    st, _, _ = await _post(
        stack.proxy_url + "/v1/completions", {"model": MODEL, "prompt": "x", "max_tokens": 1}
    )
    assert st == 200
    connector = stack.app._session.connector
    assert connector._keepalive_timeout == 4.0 < 5.0  # uvicorn's (vLLM's) default keep-alive


async def test_unreachable_pool_is_retried_and_excluded(stack):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead_port = s.getsockname()[1]
    s.close()
    stack.router.add_pool(PoolRoute("dead", f"http://127.0.0.1:{dead_port}", 1, 10.0))
    await stack.add_pool("b")
    await stack.start_proxy()
    for _ in range(4):
        st, hdr, _ = await _post(
            stack.proxy_url + "/v1/completions", {"model": MODEL, "prompt": "x", "max_tokens": 1}
        )
        assert st == 200 and hdr["x-coolserve-pool"] == "b"
    assert stack.records[0].retried
    assert not any(r.retried for r in stack.records[1:])  # excluded after the first failure
    assert "dead" not in stack.router.accepting()


_STREAM_BODY = {"model": MODEL, "prompt": "x", "max_tokens": 8, "stream": True}


async def _faulty_stream(stack, fault: str) -> tuple[list[str], dict]:
    """One stream from pool "a" with ``fault`` injected: its events and the error event's body
    (the stream answers 200 and still ends with [DONE])."""
    a = await stack.add_pool("a")
    await stack.start_proxy()
    a.inject(fault)
    st, _, raw = await _post(stack.proxy_url + "/v1/completions", _STREAM_BODY)
    assert st == 200
    ev = _events(raw)
    assert ev[-1] == "[DONE]"
    err = json.loads(ev[-2])["error"]
    assert err["code"] == 502
    return ev, err


async def test_mid_stream_failure_ends_with_error_event(stack):
    ev, err = await _faulty_stream(stack, "drop_mid_stream")
    assert "mid-stream" in err["message"]
    assert json.loads(ev[0])["choices"][0]["text"] == " t0"
    rec = stack.records[-1]
    assert not rec.ok and rec.error and "mid_stream" in rec.error
    assert stack.router.in_flight("a") == 0


async def test_a_stream_the_pool_closes_before_done_ends_with_an_error_event(stack):
    # half the tokens, then a clean close without [DONE]
    ev, err = await _faulty_stream(stack, "end_mid_stream")
    assert "before [DONE]" in err["message"]
    assert [json.loads(e)["choices"][0]["text"] for e in ev[:-2]] == [" t0", " t1", " t2", " t3"]
    rec = stack.records[-1]
    assert not rec.ok and rec.error == "upstream_closed_before_done"
    # a whole stream is still a success
    st, _, raw = await _post(stack.proxy_url + "/v1/completions", _STREAM_BODY)
    assert st == 200 and _events(raw)[-1] == "[DONE]" and stack.records[-1].ok


async def test_chunks_arrive_before_stream_ends_and_disconnect_cancels_upstream(stack):
    a = await stack.add_pool("a")
    await stack.start_proxy()
    a.inject("hang")  # sends half the tokens, then stalls for an hour
    body = {"model": MODEL, "prompt": "x", "max_tokens": 6, "stream": True}
    url = stack.proxy_url + "/v1/completions"
    async with aiohttp.ClientSession() as s, s.post(url, json=body) as r:
        got = b""
        while got.count(b"\n\n") < 3:
            got += await asyncio.wait_for(r.content.readany(), 5)
        assert b" t2" in got  # passed through while the upstream is still generating
    # client closed: the proxy must cancel the upstream request
    for _ in range(200):
        if a.counters.cancelled_total == 1 and stack.records:
            break
        await asyncio.sleep(0.01)
    assert a.counters.cancelled_total == 1 and a.counters.running == 0
    rec = stack.records[-1]
    assert not rec.ok and rec.error == "client_disconnected"
    assert stack.router.in_flight("a") == 0


async def test_garbage_and_early_disconnects_leave_no_tasks(stack):
    await stack.add_pool("a", FixedTiming(0.0, 0.001))
    await stack.start_proxy(max_body_bytes=4096)
    await asyncio.sleep(0.05)
    baseline = len(asyncio.all_tasks())
    host, port = stack.proxy_url.removeprefix("http://").split(":")
    garbage = [
        b"GARBAGE\r\n\r\n",
        b"POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Length: 99999999\r\n\r\n",
        b'POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Length: 50\r\n\r\n{"mo',
        b"POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Length: abc\r\n\r\n",
        b"POST /v1/chat/completions HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\n"
        b"zz\r\n",
        b"\x00\x01\x02" * 100,
    ]
    for g in garbage:
        r, w = await asyncio.open_connection(host, int(port))
        w.write(g)
        await w.drain()
        await asyncio.sleep(0.01)
        w.close()
    # streams the client abandons right after sending
    req = json.dumps({"model": MODEL, "prompt": "x", "max_tokens": 50, "stream": True}).encode()
    for _ in range(10):
        r, w = await asyncio.open_connection(host, int(port))
        w.write(
            b"POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            + f"Content-Length: {len(req)}\r\n\r\n".encode()
            + req
        )
        await w.drain()
        await r.read(200)
        w.close()
    for _ in range(300):
        await asyncio.sleep(0.01)
        if len(asyncio.all_tasks()) <= baseline and stack.router.in_flight("a") == 0:
            break
    assert len(asyncio.all_tasks()) <= baseline
    assert stack.router.in_flight("a") == 0 and stack.app.active == 0
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", {"model": MODEL, "prompt": "x"})
    assert st == 200  # still serving


async def test_dispatch_follows_capacity_shares(stack):
    await stack.add_pool("a")
    await stack.add_pool("b")
    stack.router.add_pool(PoolRoute("b", stack.handles[1].url, tp=2, capacity_tps=3.0))
    await stack.start_proxy()
    body = {"model": MODEL, "prompt": "x", "max_tokens": 1}
    await asyncio.gather(*[_post(stack.proxy_url + "/v1/completions", body) for _ in range(40)])
    pools = [r.pool_id for r in stack.records]
    assert pools.count("a") == 10 and pools.count("b") == 30


async def test_completed_requests_feed_the_classifier_history(stack):
    from daemon.proxy.classifier import ClassPrediction

    class Spy:
        def __init__(self) -> None:
            self.requests: list = []
            self.observed: list = []

        async def classify(self, req):
            self.requests.append(req)
            return ClassPrediction((0.0, 0.0, 1.0), JobClass.L)

        def observe(self, client_id, generated_tokens):
            self.observed.append((client_id, generated_tokens))

    spy = Spy()
    await stack.add_pool("a")
    await stack.start_proxy(classifier=spy)
    body = {"model": MODEL, "prompt": "hi", "max_tokens": 7, "user": "alice"}
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200
    assert spy.requests[0].client_id == "alice" and spy.requests[0].body["max_tokens"] == 7
    # cut at max_tokens: its true length is unknown, so it is not learned (a client that caps
    # its replies was learned as short, and its long jobs got low clocks)
    assert spy.observed == []
    assert stack.records[-1].predicted_class == JobClass.L == stack.records[-1].job_class
    del body["max_tokens"]  # the pool's own end (16 tokens): learned
    st, _, _ = await _post(stack.proxy_url + "/v1/completions", body)
    assert st == 200 and spy.observed == [("alice", 16)]


async def test_sim_backend_from_config_uses_the_serving_model():
    from adapters.serving.base import PoolSpec
    from adapters.serving.pool_manager import backend_from_config
    from adapters.serving.sim_server import ModelTiming
    from daemon.config import ServingConfig

    be = backend_from_config(ServingConfig(backend="sim", served_model_name=MODEL))
    be.time_scale = 0.05
    await be.start_pool(PoolSpec("p", 2, (0, 1)))
    st = await be.wait_ready("p", 5)
    assert isinstance(be.apps["p"].config.timing, ModelTiming)
    assert be.apps["p"].config.timing.tp == 2
    status, _, raw = await _post(
        st.base_url + "/v1/completions", {"model": MODEL, "prompt": "x", "max_tokens": 3}
    )
    assert status == 200 and json.loads(raw)["usage"]["completion_tokens"] == 3
    await be.close()


async def test_slow_reader_backpressures_the_upstream(stack):
    a = await stack.add_pool("a")  # zero delay: generates as fast as it can send
    a.config.max_model_len = 1_000_000
    a.config.token_pad_bytes = 8000
    await stack.start_proxy()
    n = 20_000  # 160 MB of events: more than every socket and reader buffer together
    body = {"model": MODEL, "prompt": "x", "max_tokens": n, "stream": True}
    url = stack.proxy_url + "/v1/completions"
    async with aiohttp.ClientSession() as s, s.post(url, json=body) as r:
        await r.content.readany()  # the stream is on; now stop reading
        for _ in range(200):
            before = a.counters.stream_events_sent
            await asyncio.sleep(0.2)
            if a.counters.stream_events_sent == before:
                break
        stalled_at = a.counters.stream_events_sent
        assert 0 < stalled_at < n  # the upstream waits for the slow client
        tail = b""
        async for chunk in r.content.iter_any():
            tail = (tail + chunk)[-64:]
    assert a.counters.stream_events_sent == n and tail.endswith(b"data: [DONE]\n\n")
    assert stack.records[-1].ok and stack.records[-1].generated_tokens == n


async def test_disconnect_during_classification_sends_nothing_upstream(stack):
    from daemon.proxy.classifier import ClassPrediction

    class Slow:
        async def classify(self, req):
            await asyncio.sleep(0.3)
            return ClassPrediction((1.0, 0.0, 0.0), JobClass.S)

    a = await stack.add_pool("a")
    await stack.start_proxy(classifier=Slow())
    host, port = stack.proxy_url.removeprefix("http://").split(":")
    req = json.dumps({"model": MODEL, "prompt": "x", "max_tokens": 5}).encode()
    _, w = await asyncio.open_connection(host, int(port))
    w.write(
        b"POST /v1/completions HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        + f"Content-Length: {len(req)}\r\n\r\n".encode()
        + req
    )
    await w.drain()
    await asyncio.sleep(0.05)
    w.close()
    await asyncio.sleep(0.5)
    assert a.counters.requests_total == 0 and stack.records == []
    assert stack.app.active == 0 and stack.router.in_flight("a") == 0


async def test_a_classifier_that_does_not_answer_is_answered_for_by_the_length_rule(stack):
    """A wedged classifier thread held every request forever (audit: 0 of 3 answered)."""
    import threading

    gate = threading.Event()

    class Wedged:
        async def classify(self, req):
            await asyncio.get_running_loop().run_in_executor(None, gate.wait, 30)
            raise AssertionError("never answers in time")

    a = await stack.add_pool("a")
    await stack.start_proxy(classifier=Wedged(), classify_timeout_s=0.2)
    body = {"model": MODEL, "prompt": "x", "max_tokens": 300}
    try:
        results = await asyncio.gather(
            *(_post(stack.proxy_url + "/v1/completions", body) for _ in range(3))
        )
        assert [st for st, _, _ in results] == [200, 200, 200]
        assert a.counters.requests_total == 3 and stack.app.classify_timeouts == 3
        assert {r.job_class for r in stack.records} == {JobClass.M}  # max_tokens 300: M
    finally:
        gate.set()


def test_an_integral_float_max_tokens_is_taken_as_vllm_takes_it():
    """vLLM's pydantic int field takes 50.0; the proxy answered it with a 400 (audit)."""
    from daemon.proxy.parse import COMPLETIONS, parse_request

    req = parse_request(b'{"model": "m", "prompt": "x", "max_tokens": 50.0}', COMPLETIONS)
    assert req.max_tokens == 50 and isinstance(req.max_tokens, int)
