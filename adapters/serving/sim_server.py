"""A simulated pool: an OpenAI-compatible server whose timing follows a serving model.

Serves ``/v1/completions`` and ``/v1/chat/completions`` (streaming with per-token delays and
the usage chunk, or whole), ``/v1/models``, ``/health`` and ``/metrics`` (vLLM metric names), so
the proxy, the pool manager and the scraper can be exercised without vLLM. Each request
generates ``max_tokens`` tokens (``default_max_tokens`` when unset).

Timing: :class:`FixedTiming` (constant TTFT and inter-token delay: fast tests, the proxy bench),
or :class:`ModelTiming` (prefill and decode steps of ``simplant.serving_model``), scaled by
``time_scale`` (0: no delays at all). With ``max_num_seqs`` at most that many requests run at
once and the rest wait, as in vLLM's scheduler (FIFO, or lowest priority value first with
``scheduling_policy="priority"``), and ``/metrics`` reports them as waiting.
Failure injection for tests: :meth:`SimPoolApp.inject`.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from adapters.serving.base import (
    PoolSpec,
    PoolState,
    PoolStats,
    PoolStatus,
    ServingBackend,
    ServingError,
)
from adapters.serving.metrics_scrape import parse_vllm_metrics
from daemon.proxy.errors import ProxyError, bad_request, not_found
from daemon.proxy.parse import CHAT, COMPLETIONS, parse_request
from daemon.proxy.server import ServerHandle


class SimTiming(Protocol):
    def ttft_s(self, prompt_tokens: int, running: int) -> float: ...

    def token_s(self, prompt_tokens: int, running: int) -> float: ...


@dataclass(frozen=True, slots=True)
class FixedTiming:
    first_token_s: float = 0.0
    inter_token_s: float = 0.002

    def ttft_s(self, prompt_tokens: int, running: int) -> float:
        return self.first_token_s

    def token_s(self, prompt_tokens: int, running: int) -> float:
        return self.inter_token_s


class ModelTiming:
    """Latency of a TP pool at a clock from the simplant serving model (Llama-2-7B on V100).

    TTFT = the prefill step of the prompt; each further token = one decode step of a batch of
    the requests running now, with their mean KV occupancy (prompt + ``kv_gen_tokens``).
    ``clock_mhz``: a fixed clock, or a callable read at every step (the pool's GPUs' clock now,
    e.g. the simulated GPUs the daemon sets).
    """

    def __init__(
        self,
        tp: int = 1,
        clock_mhz: float | Callable[[], float] = 1530.0,
        kv_gen_tokens: float = 64.0,
    ) -> None:
        from simplant.serving_model import ServingModel

        self.tp = tp
        self._clock = clock_mhz
        self.kv_gen_tokens = kv_gen_tokens
        self.model = ServingModel()

    @property
    def clock_mhz(self) -> float:
        c = self._clock
        return float(c() if callable(c) else c)

    def ttft_s(self, prompt_tokens: int, running: int) -> float:
        return float(self.model.prefill_s(self.tp, self.clock_mhz, prompt_tokens))

    def token_s(self, prompt_tokens: int, running: int) -> float:
        b = running + 1
        kv = b * (prompt_tokens + self.kv_gen_tokens)
        return float(self.model.decode_step_s(self.tp, self.clock_mhz, b, kv))


@dataclass(slots=True)
class SimCounters:
    running: int = 0
    waiting: int = 0  # requests queued for a slot (max_num_seqs reached)
    requests_total: int = 0
    success_total: int = 0
    cancelled_total: int = 0  # requests whose client went away (the proxy cancelled them)
    failed_total: int = 0  # injected failures
    prompt_tokens_total: int = 0
    generation_tokens_total: int = 0
    stream_events_sent: int = 0  # SSE token events handed to the server (backpressure tests)
    last_priority: int | None = None  # the ``priority`` of the last request (None: not sent)


@dataclass(slots=True)
class SimPoolConfig:
    model: str = "llama-2-7b"
    timing: SimTiming = field(default_factory=FixedTiming)
    time_scale: float = 1.0
    default_max_tokens: int = 16
    max_model_len: int = 4096
    engine: str = "0"
    token_pad_bytes: int = 0  # extra characters per token text (large-stream tests)
    # vLLM's --scheduling-policy: with "fcfs" a request priority other than 0 is refused, as
    # vLLM documents; with "priority" waiting requests start lowest priority value first.
    scheduling_policy: str = "fcfs"
    # vLLM's --max-num-seqs: requests beyond it wait (vllm:num_requests_waiting) until one
    # running ends, in arrival order (or priority order); None: every request runs at once.
    max_num_seqs: int | None = None


_JSON = [(b"content-type", b"application/json")]
_SSE = [(b"content-type", b"text/event-stream; charset=utf-8"), (b"cache-control", b"no-cache")]
FAIL_MODES = ("status_500", "drop_before_first_byte", "drop_mid_stream", "end_mid_stream", "hang")


class SimPoolApp:
    """The ASGI app of one simulated pool."""

    def __init__(
        self,
        config: SimPoolConfig | None = None,
        on_running: Callable[[int], None] | None = None,
    ) -> None:
        self.config = config or SimPoolConfig()
        self.on_running = on_running  # called with the running count whenever it changes
        self.counters = SimCounters()
        self._ids = itertools.count(1)
        self._faults: deque[str] = deque()
        self.healthy = True
        # waiting requests: (priority, arrival seq, future), the scheduler's order
        self._queue: list[tuple[int, int, asyncio.Future[None]]] = []
        self._arrivals = itertools.count()

    def inject(self, *modes: str) -> None:
        """Make the next requests fail, one mode per request (see ``FAIL_MODES``)."""
        for m in modes:
            if m not in FAIL_MODES:
                raise ValueError(f"unknown fail mode {m!r}; expected one of {FAIL_MODES}")
        self._faults.extend(modes)

    async def __call__(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:
        if scope["type"] == "lifespan":
            while True:
                try:
                    msg = await receive()
                except asyncio.CancelledError:  # forced server exit
                    return
                if msg["type"] == "lifespan.startup":
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        if scope["type"] != "http":
            return
        path = scope["path"]
        try:
            if path == "/v1/completions":
                await self._generate(receive, send, COMPLETIONS)
            elif path == "/v1/chat/completions":
                await self._generate(receive, send, CHAT)
            elif path == "/health":
                await _simple(send, 200 if self.healthy else 503, b"", [])
            elif path == "/metrics":
                await _simple(
                    send, 200, self.metrics_text().encode(), [(b"content-type", b"text/plain")]
                )
            elif path == "/v1/models":
                body = {"object": "list", "data": [{"id": self.config.model, "object": "model"}]}
                await _simple(send, 200, json.dumps(body).encode(), _JSON)
            else:
                raise not_found(f"no route {path}")
        except ProxyError as e:
            await _simple(send, e.status, e.body(), _JSON)

    async def _read(self, receive: Callable) -> bytes:
        parts = []
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                raise asyncio.CancelledError
            parts.append(msg.get("body", b""))
            if not msg.get("more_body", False):
                return b"".join(parts)

    async def _generate(self, receive: Callable, send: Callable, endpoint: str) -> None:
        cfg = self.config
        raw = await self._read(receive)
        req = parse_request(raw, endpoint)
        if req.model != cfg.model:
            raise not_found(f"The model `{req.model}` does not exist.")
        prio = req.body.get("priority")
        if prio is not None:
            if not isinstance(prio, int) or isinstance(prio, bool):
                raise bad_request("'priority' must be an integer", param="priority")
            if prio != 0 and cfg.scheduling_policy != "priority":
                raise bad_request(
                    f"Got priority {prio} but priority scheduling is not enabled "
                    "(start the server with --scheduling-policy priority)",
                    param="priority",
                )
        if req.sequences > 1:  # vLLM generates them all; this model times one sequence
            raise bad_request(
                "the simulated pool generates one sequence per request: n must be 1 and "
                "'prompt' a single prompt",
                param="n",
            )
        if req.max_tokens == 0:  # as vLLM answers
            raise bad_request("max_tokens must be at least 1, got 0.", param="max_tokens")
        self.counters.last_priority = prio
        fault = self._faults.popleft() if self._faults else None
        if fault == "status_500":
            self.counters.failed_total += 1
            raise ProxyError(500, "injected failure", "InternalServerError")
        if fault == "drop_before_first_byte":
            self.counters.failed_total += 1  # headers, then the connection drops
            await send({"type": "http.response.start", "status": 200, "headers": _SSE})
            raise ConnectionAbortedError("injected: drop before first byte")
        n_prompt = req.prompt_tokens_est
        if n_prompt >= cfg.max_model_len or (
            req.max_tokens is not None and n_prompt + req.max_tokens > cfg.max_model_len
        ):  # as vLLM answers: a 400, never a silently shortened reply
            asked = "" if req.max_tokens is None else f" and {req.max_tokens} in the completion"
            raise bad_request(
                f"This model's maximum context length is {cfg.max_model_len} tokens. However, "
                f"you requested {n_prompt} tokens in the prompt{asked}. Please reduce the "
                "length of the prompt or completion.",
                param="max_tokens" if req.max_tokens is not None else "messages",
            )
        n_gen = req.max_tokens if req.max_tokens is not None else cfg.default_max_tokens
        n_gen = max(0, min(n_gen, cfg.max_model_len - n_prompt))
        c = self.counters
        c.requests_total += 1
        task = asyncio.current_task()
        state = {"done": False, "cancelled": False}

        async def watch() -> None:
            msg = await receive()
            if msg["type"] == "http.disconnect" and not state["done"] and task is not None:
                state["cancelled"] = True
                task.cancel()

        watcher = asyncio.ensure_future(watch())
        admitted = False
        try:
            await self._admit(prio or 0)
            admitted = True
            if req.stream:
                await self._stream(req, send, n_gen, fault, state)
            else:
                await self._whole(req, send, n_gen, state)
            c.success_total += 1
            c.prompt_tokens_total += req.prompt_tokens_est
            c.generation_tokens_total += n_gen
        except asyncio.CancelledError:
            if not state["cancelled"]:
                raise
            if task is not None:
                task.uncancel()
            c.cancelled_total += 1
        finally:
            if admitted:
                self._release()
            if not watcher.done():
                watcher.cancel()

    async def _admit(self, priority: int) -> None:
        """Wait for a running slot (``max_num_seqs``), in the scheduler's order."""
        c, limit = self.counters, self.config.max_num_seqs
        if limit is None or (c.running < limit and not self._queue):
            c.running += 1
            self._running_changed()
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        key = priority if self.config.scheduling_policy == "priority" else 0
        heapq.heappush(self._queue, (key, next(self._arrivals), fut))
        c.waiting += 1
        try:
            await fut  # _start_next counted it running
        except asyncio.CancelledError:
            if fut.done() and not fut.cancelled():  # started just as its client left
                self._release()
            else:
                fut.cancel()  # _start_next skips it
                c.waiting -= 1
            raise

    def _running_changed(self) -> None:
        if self.on_running is not None:
            self.on_running(self.counters.running)

    def _release(self) -> None:
        """A running request ended: its slot goes to the next waiting one."""
        self.counters.running -= 1
        self._start_next()
        self._running_changed()

    def _start_next(self) -> None:
        """A slot freed: start the first waiting request whose client is still there."""
        limit = self.config.max_num_seqs
        c = self.counters
        while self._queue and (limit is None or c.running < limit):
            _, _, fut = heapq.heappop(self._queue)
            if fut.cancelled():
                continue
            c.waiting -= 1
            c.running += 1
            fut.set_result(None)

    async def _sleep(self, s: float) -> None:
        d = s * self.config.time_scale
        if d > 0:
            await asyncio.sleep(d)

    def _ids_for(self, endpoint: str) -> tuple[str, str, int]:
        kind = "chatcmpl" if endpoint == CHAT else "cmpl"
        return f"{kind}-sim{next(self._ids)}", self.config.model, int(time.time())

    async def _whole(self, req: Any, send: Callable, n_gen: int, state: dict) -> None:
        timing = self.config.timing
        running = self.counters.running - 1
        await self._sleep(timing.ttft_s(req.prompt_tokens_est, running))
        if n_gen > 1:
            await self._sleep(timing.token_s(req.prompt_tokens_est, running) * (n_gen - 1))
        text = "".join(f" t{i}" for i in range(n_gen))
        rid, model, created = self._ids_for(req.endpoint)
        usage = _usage(req.prompt_tokens_est, n_gen)
        if req.endpoint == CHAT:
            choice = {
                "index": 0,
                "message": {"role": "assistant", "content": text},
                "logprobs": None,
                "finish_reason": "length",
            }
            obj = "chat.completion"
        else:
            choice = {"index": 0, "text": text, "logprobs": None, "finish_reason": "length"}
            obj = "text_completion"
        body = {
            "id": rid,
            "object": obj,
            "created": created,
            "model": model,
            "choices": [choice],
            "usage": usage,
        }
        state["done"] = True
        await _simple(send, 200, json.dumps(body, separators=(",", ":")).encode(), _JSON)

    async def _stream(
        self, req: Any, send: Callable, n_gen: int, fault: str | None, state: dict
    ) -> None:
        timing = self.config.timing
        rid, model, created = self._ids_for(req.endpoint)
        chat = req.endpoint == CHAT
        obj = "chat.completion.chunk" if chat else "text_completion"
        head = f'data: {{"id":"{rid}","object":"{obj}","created":{created},"model":"{model}",'
        head_b = head.encode()
        pad = b"x" * self.config.token_pad_bytes
        await send({"type": "http.response.start", "status": 200, "headers": _SSE})
        running = self.counters.running - 1
        await self._sleep(timing.ttft_s(req.prompt_tokens_est, running))
        if chat:
            first = b'"choices":[{"index":0,"delta":{"role":"assistant","content":""},'
            await _body(send, head_b + first + b'"logprobs":null,"finish_reason":null}]}\n\n')
        for i in range(n_gen):
            if i:
                await self._sleep(timing.token_s(req.prompt_tokens_est, running))
            if fault == "drop_mid_stream" and i == n_gen // 2:
                self.counters.failed_total += 1
                raise ConnectionAbortedError("injected: drop mid-stream")
            if fault == "end_mid_stream" and i == n_gen // 2:  # a clean close, no [DONE]
                self.counters.failed_total += 1
                state["done"] = True
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            if fault == "hang" and i == n_gen // 2:
                await asyncio.sleep(3600)
            fin = b'"length"' if i == n_gen - 1 else b"null"
            tok = f" t{i}".encode() + pad
            if chat:
                part = b'"choices":[{"index":0,"delta":{"content":"' + tok + b'"},"logprobs":null,'
            else:
                part = b'"choices":[{"index":0,"text":"' + tok + b'","logprobs":null,'
            await _body(send, head_b + part + b'"finish_reason":' + fin + b"}]}\n\n")
            self.counters.stream_events_sent += 1
        tail = b""
        if req.client_wants_usage:
            usage = json.dumps(_usage(req.prompt_tokens_est, n_gen), separators=(",", ":"))
            tail = head_b + b'"choices":[],"usage":' + usage.encode() + b"}\n\n"
        state["done"] = True
        await send(
            {"type": "http.response.body", "body": tail + b"data: [DONE]\n\n", "more_body": False}
        )

    def metrics_text(self) -> str:
        """Prometheus text in vLLM's metric names."""
        c = self.counters
        lab = f'{{engine="{self.config.engine}",model_name="{self.config.model}"}}'
        rows = [
            ("vllm:num_requests_running", "gauge", c.running),
            ("vllm:num_requests_waiting", "gauge", c.waiting),
            ("vllm:kv_cache_usage_perc", "gauge", min(1.0, c.running / 256.0)),
            ("vllm:prompt_tokens_total", "counter", c.prompt_tokens_total),
            ("vllm:generation_tokens_total", "counter", c.generation_tokens_total),
            ("vllm:request_success_total", "counter", c.success_total),
        ]
        out = []
        for name, kind, v in rows:
            out.append(f"# HELP {name} simulated\n# TYPE {name} {kind}\n{name}{lab} {float(v)}")
        return "\n".join(out) + "\n"


def _usage(prompt: int, gen: int) -> dict[str, int]:
    return {"prompt_tokens": prompt, "total_tokens": prompt + gen, "completion_tokens": gen}


async def _body(send: Callable, data: bytes) -> None:
    await send({"type": "http.response.body", "body": data, "more_body": True})


async def _simple(send: Callable, status: int, body: bytes, headers: list) -> None:
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


async def serve_sim_pool(
    config: SimPoolConfig, host: str = "127.0.0.1", port: int = 0
) -> tuple[SimPoolApp, ServerHandle]:
    """Start a simulated pool in the running loop; returns (app, ServerHandle)."""
    app = SimPoolApp(config)
    handle = await ServerHandle(app, host, port).start()
    return app, handle


__all__ = [
    "FAIL_MODES",
    "FixedTiming",
    "ModelTiming",
    "SimCounters",
    "SimPoolApp",
    "SimPoolConfig",
    "SimServerBackend",
    "SimTiming",
    "serve_sim_pool",
]


class SimServerBackend(ServingBackend):
    """:class:`~adapters.serving.base.ServingBackend` of simulated pools served over HTTP.

    Each pool is a :class:`SimPoolApp` on its own port in this event loop, ready after
    ``startup_s`` (a vLLM server loading its weights); ``timing_for(spec)`` gives its timing
    (default: :class:`ModelTiming` at ``clock_of(spec)`` MHz, read at every step, or at the
    model's fixed clock without ``clock_of``). ``busy_to(spec, u)`` is told the busy fraction of
    the pool's GPUs (1 while it runs a request, 0 when idle or stopped), e.g. for the
    simulated rack's GPU power.
    """

    def __init__(
        self,
        model: str,
        *,
        startup_s: float = 0.0,
        time_scale: float = 1.0,
        timing_for: Callable[[PoolSpec], SimTiming] | None = None,
        host: str = "127.0.0.1",
        scheduling_policy: str = "fcfs",
        max_num_seqs: int | None = None,
        clock_of: Callable[[PoolSpec], float] | None = None,
        busy_to: Callable[[PoolSpec, float], None] | None = None,
        base_port: int | None = None,
    ) -> None:
        self.model = model
        self.base_port = base_port  # pool i on base_port + i, as vLLM pools; None: any free port
        self._slots: dict[str, int] = {}
        self.busy_to = busy_to
        self.scheduling_policy = scheduling_policy
        self.max_num_seqs = max_num_seqs
        self.startup_s = startup_s
        self.time_scale = time_scale
        if timing_for is None:
            # at the pool's GPU clock now when ``clock_of`` is given, else the model's fixed one
            def timing_for(spec: PoolSpec) -> SimTiming:
                if clock_of is None:
                    return ModelTiming(tp=spec.tp)
                return ModelTiming(tp=spec.tp, clock_mhz=lambda: clock_of(spec))

        self.timing_for = timing_for
        self.host = host
        self.listeners: list[Callable[[PoolStatus], None]] = []
        self.apps: dict[str, SimPoolApp] = {}
        self._handles: dict[str, ServerHandle] = {}
        self._status: dict[str, PoolStatus] = {}
        self._tasks: dict[str, asyncio.Task] = {}
        self._ready: dict[str, asyncio.Event] = {}

    def _set(self, pool_id: str, state: PoolState) -> None:
        st = self._status[pool_id]
        st.state = state
        for cb in list(self.listeners):
            cb(st)

    async def start_pool(self, spec: PoolSpec) -> PoolStatus:
        if spec.pool_id in self._status:
            raise ServingError(f"pool {spec.pool_id!r} already exists")
        app = SimPoolApp(
            SimPoolConfig(
                model=self.model,
                timing=self.timing_for(spec),
                time_scale=self.time_scale,
                scheduling_policy=self.scheduling_policy,
                max_num_seqs=self.max_num_seqs,
            ),
            on_running=None if self.busy_to is None else self._busy_reporter(spec),
        )
        used = set(self._slots.values())
        slot = next(i for i in range(len(used) + 1) if i not in used)
        port = 0 if self.base_port is None else self.base_port + slot
        try:
            handle = ServerHandle(app, self.host, port)  # bound now: the URL is known at once
        except OSError as e:
            raise ServingError(
                f"pool {spec.pool_id}: cannot listen on {self.host}:{port}: {e.strerror or e}"
            ) from None
        self._slots[spec.pool_id] = slot
        self.apps[spec.pool_id] = app
        self._handles[spec.pool_id] = handle
        self._status[spec.pool_id] = PoolStatus(spec, PoolState.STARTING, handle.url)
        self._ready[spec.pool_id] = asyncio.Event()

        async def boot() -> None:
            await asyncio.sleep(self.startup_s)
            await handle.start()
            self._set(spec.pool_id, PoolState.READY)
            self._ready[spec.pool_id].set()

        self._tasks[spec.pool_id] = asyncio.create_task(boot())
        return self._status[spec.pool_id]

    def _busy_reporter(self, spec: PoolSpec) -> Callable[[int], None]:
        """The pool's GPUs are busy (U = 1) while it runs a request, idle (0) otherwise."""
        busy_to = self.busy_to
        assert busy_to is not None
        return lambda running: busy_to(spec, 1.0 if running > 0 else 0.0)

    async def wait_ready(self, pool_id: str, timeout_s: float) -> PoolStatus:
        if pool_id not in self._ready:
            raise ServingError(f"unknown pool {pool_id!r}")
        try:
            await asyncio.wait_for(self._ready[pool_id].wait(), timeout_s)
        except TimeoutError:
            raise ServingError(f"pool {pool_id} not ready within {timeout_s} s") from None
        return self._status[pool_id]

    async def drain_and_stop(self, pool_id: str, timeout_s: float) -> None:
        if pool_id not in self._status:
            raise ServingError(f"unknown pool {pool_id!r}")
        app = self.apps[pool_id]
        if self._status[pool_id].state is PoolState.READY:
            self._set(pool_id, PoolState.DRAINING)
        t_end = time.monotonic() + timeout_s
        while app.counters.running > 0 and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
        task = self._tasks.pop(pool_id)
        if not task.done():
            task.cancel()
        # drained: a graceful stop (it ends the app's lifespan; a forced one left that task
        # pending, "Task was destroyed but it is pending!" at every pool stop); else forced
        await self._handles.pop(pool_id).stop(force=app.counters.running > 0)
        if self.busy_to is not None:
            self.busy_to(self._status[pool_id].spec, 0.0)
        self._set(pool_id, PoolState.STOPPED)
        del self._status[pool_id], self._ready[pool_id], self.apps[pool_id]
        self._slots.pop(pool_id, None)

    def pools(self) -> list[PoolStatus]:
        return list(self._status.values())

    async def scrape(self, pool_id: str) -> PoolStats:
        stats = parse_vllm_metrics(self.apps[pool_id].metrics_text())
        self._status[pool_id].stats = stats
        return stats

    async def close(self) -> None:
        for pid in list(self._status):
            await self.drain_and_stop(pid, 5.0)
