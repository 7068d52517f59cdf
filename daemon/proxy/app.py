"""The proxy: a lean ASGI app on uvicorn, with aiohttp for the upstream leg.

Request path (``/v1/completions``, ``/v1/chat/completions``): read the body (413 over
``max_body_bytes``) -> parse (400) -> model check (404) -> classify (awaited; never blocks the
loop) -> ``router.admit`` (503 + Retry-After) -> upstream POST -> pass the answer through (SSE
chunks forwarded as they arrive, backpressure from ``send``) -> ``router.finish`` and one
:class:`RequestRecord` to the recorder. A failure before the first byte reaches the client is
retried once on another pool; after it, the stream ends with an error event and ``[DONE]``. A
client that disconnects cancels the handler, which closes the upstream connection.

The hot path avoids frameworks on purpose: no per-request objects beyond what is recorded, the
body is decoded once, stream chunks are forwarded as bytes and parsed only where ``"usage"``
appears (to record tokens and strip the usage chunk the client did not ask for).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import aiohttp

from daemon.job_classes import combine_class, generated_class
from daemon.proxy.classifier import ClassifyRequest, LengthClassifier, RequestClassifier
from daemon.proxy.errors import (
    ProxyError,
    bad_gateway,
    error_body,
    not_found,
    sse_error_event,
    too_large,
    unavailable,
)
from daemon.proxy.parse import (
    CHAT,
    COMPLETIONS,
    IMAGE_TOKENS_EST,
    ParsedRequest,
    parse_request,
    upstream_body,
)
from daemon.proxy.records import Recorder, RequestRecord
from daemon.proxy.router import Admission, JobInfo, JobRouter, NoPoolAvailable, retry_job

log = logging.getLogger("coolserve.proxy")

_JSON = (b"content-type", b"application/json")
_SSE_HEADERS = [
    (b"content-type", b"text/event-stream; charset=utf-8"),
    (b"cache-control", b"no-cache"),
]
_TAIL_FLUSH_BYTES = 64 * 1024  # forward a partial event anyway past this size
_DECODER = json.JSONDecoder()
_ROUTES = {"/v1/completions": COMPLETIONS, "/v1/chat/completions": CHAT}
# Connection-level failures: the pool could not be reached (it is excluded for a while).
_CONN_ERRORS = (aiohttp.ClientConnectionError, ConnectionError)
# The pool could not be reached at all (refused, unreachable, connect timeout): it is down.
# Other connection errors happen on a connection that was up (the server closed or reset it):
# the pool may be fine, so it is not excluded and a retry may go back to it.
_CONNECT_ERRORS = (aiohttp.ClientConnectorError,)
_DROPPED_ERRORS = (*_CONN_ERRORS, aiohttp.ClientPayloadError)  # a connection that was up broke


# A body over proxy.max_body_bytes is read on and thrown away (up to this much more) before the
# 413 goes out: a client that sends its whole body before reading the answer (aiohttp, chunked
# curl) otherwise sees the connection reset, or the status without its body.
_DISCARD_BYTES = 64 * 1024 * 1024


async def _discard_body(receive: Callable, last: dict[str, Any] | None, budget: int) -> None:
    """Receive and drop the rest of a request body (``last``: the message read last, if any),
    at most ``budget`` bytes; stops at its end or a disconnect."""
    msg = last
    while budget > 0 and (msg is None or msg.get("more_body", False)):
        msg = await receive()
        if msg["type"] == "http.disconnect":
            return
        budget -= len(msg.get("body", b""))


class _UpstreamStatus(Exception):
    """An upstream 5xx before the first byte (retried once)."""

    def __init__(self, status: int, body: bytes, content_type: bytes) -> None:
        super().__init__(f"upstream status {status}")
        self.status = status
        self.body = body
        self.content_type = content_type


@dataclass(slots=True)
class _Conn:
    """The client connection's flags, shared with the disconnect watcher."""

    done: bool = False  # final body message about to be sent: ignore disconnects
    disconnected: bool = False


@dataclass(slots=True)
class _State:
    """Per-request bookkeeping (one object per request)."""

    req: ParsedRequest
    job: JobInfo
    arrival_s: float
    conn: _Conn
    adm: Admission | None = None
    started: bool = False  # response start sent to the client
    ttft_s: float | None = None
    usage: dict[str, Any] | None = None
    events: int = 0
    status: int = 200
    error: str | None = None
    retried: bool = False
    admitted: bool = False  # admitted and not yet finished with the router
    closed: bool = False  # recorded


def _usage_from(data: bytes, start: int) -> dict[str, Any] | None:
    """Decode the JSON value after ``"usage":`` at ``start`` (the index of the key)."""
    i = data.find(b":", start) + 1
    n = len(data)
    while i < n and data[i] in b" \t\r\n":
        i += 1
    if i >= n or data[i] != 0x7B:  # not "{": null or garbage
        return None
    try:
        val, _ = _DECODER.raw_decode(data.decode("utf-8", "replace"), i)
    except ValueError:
        return None
    return val if isinstance(val, dict) else None


def _int(d: dict[str, Any] | None, key: str) -> int | None:
    if not d:
        return None
    v = d.get(key)
    return v if isinstance(v, int) else None


class ProxyApp:
    """The ASGI application. Create with :func:`create_app`."""

    def __init__(
        self,
        router: JobRouter,
        models: Sequence[str],
        *,
        classifier: RequestClassifier | None = None,
        recorder: Recorder | None = None,
        max_body_bytes: int = 4 * 1024 * 1024,
        upstream_timeout_s: float = 600.0,
        connect_timeout_s: float = 5.0,
        upstream_keepalive_s: float = 4.0,
        retry_after_s: int = 5,
        progress_every: int = 16,
        honor_client_priority: bool = True,
        classify_timeout_s: float = 1.0,
        expected_gen_tokens: int = 128,
        image_tokens_est: int = IMAGE_TOKENS_EST,
        now_s: Callable[[], float] = time.monotonic,
    ) -> None:
        self.router = router
        self.models = tuple(models)
        self._model_set = frozenset(self.models)
        self.classifier: RequestClassifier = classifier or LengthClassifier()
        # A classifier that does not answer within classify_timeout_s (a wedged worker thread)
        # is answered for by the length rule: classification never holds a request up.
        self.classify_timeout_s = classify_timeout_s
        self._length_rule = LengthClassifier(expected_gen_tokens=expected_gen_tokens)
        self.classify_timeouts = 0
        self.recorder = recorder
        self.max_body_bytes = max_body_bytes
        self.upstream_timeout_s = upstream_timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.upstream_keepalive_s = upstream_keepalive_s
        self.retry_after_s = retry_after_s
        self.progress_every = max(1, progress_every)
        self.image_tokens_est = image_tokens_est
        self.honor_client_priority = honor_client_priority
        self._now_s = now_s
        self._session: aiohttp.ClientSession | None = None
        self._ids = itertools.count(1)
        self._id_prefix = f"cs-{os.getpid():x}-{int(time.time()) & 0xFFFFFF:x}"
        self.active = 0  # requests being handled
        self.cut_requests = False  # set by a forced stop before it cancels the open requests
        self._models_body = json.dumps(
            {
                "object": "list",
                "data": [
                    {
                        "id": m,
                        "object": "model",
                        "created": int(time.time()),
                        "owned_by": "coolserve",
                    }
                    for m in self.models
                ],
            },
            separators=(",", ":"),
        ).encode()

    # --- lifecycle ---
    async def startup(self) -> None:
        if self._session is None or self._session.closed:
            self._session = aiohttp.ClientSession(
                connector=aiohttp.TCPConnector(
                    limit=0, ttl_dns_cache=300, keepalive_timeout=self.upstream_keepalive_s
                ),
                timeout=aiohttp.ClientTimeout(
                    total=None,
                    sock_connect=self.connect_timeout_s,
                    sock_read=self.upstream_timeout_s,
                ),
                auto_decompress=False,
                cookie_jar=aiohttp.DummyCookieJar(),
                skip_auto_headers=("User-Agent",),
                headers={"Content-Type": "application/json"},
            )

    async def shutdown(self) -> None:
        if self._session is not None:
            await self._session.close()
            self._session = None

    # --- ASGI ---
    async def __call__(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:
        kind = scope["type"]
        if kind == "http":
            await self._http(scope, receive, send)
        elif kind == "lifespan":
            while True:
                try:
                    msg = await receive()
                except asyncio.CancelledError:  # forced server exit
                    return
                if msg["type"] == "lifespan.startup":
                    await self.startup()
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await self.shutdown()
                    await send({"type": "lifespan.shutdown.complete"})
                    return

    async def _http(self, scope: dict[str, Any], receive: Callable, send: Callable) -> None:
        path = scope["path"]
        method = scope["method"]
        endpoint = _ROUTES.get(path)
        self.active += 1
        try:
            if endpoint is not None:
                if method != "POST":
                    raise ProxyError(
                        405, f"method {method} not allowed on {path}", "MethodNotAllowed"
                    )
                await self._generate(scope, receive, send, endpoint)
            elif path == "/health":
                # readiness: 503 while no pool could take a request (routers that can tell)
                ready = getattr(self.router, "ready_pools", None)
                if ready is not None and ready() == 0:
                    raise unavailable("no serving pool is up", self.retry_after_s)
                await _send_simple(send, 200, b"", [])
            elif path == "/health/live":  # liveness: the proxy process answers
                await _send_simple(send, 200, b"", [])
            elif path == "/v1/models":
                await _send_simple(send, 200, self._models_body, [_JSON])
            else:
                raise not_found(f"no route {path}")
        except ProxyError as e:
            await _send_simple(send, e.status, e.body(), [_JSON, *e.headers])
        except asyncio.CancelledError:
            if not self.cut_requests:
                raise
            # a forced stop (a second signal) cut it, as asked: no traceback from the server
        except Exception:  # never let a request crash the server; answer 500 if still possible
            log.exception("proxy: unhandled error on %s %s", method, path)
            with contextlib.suppress(Exception):
                await _send_simple(
                    send,
                    500,
                    error_body(500, "internal proxy error", "InternalServerError"),
                    [_JSON],
                )
        finally:
            self.active -= 1

    async def _read_body(self, scope: dict[str, Any], receive: Callable) -> bytes:
        limit = self.max_body_bytes
        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    raise ProxyError(400, "invalid Content-Length", "BadRequestError") from None
                if declared > limit:
                    await _discard_body(receive, None, _DISCARD_BYTES)
                    raise too_large(limit)
                break
        msg = await receive()
        body = msg.get("body", b"")
        if not msg.get("more_body", False):
            if len(body) > limit:
                raise too_large(limit)
            return body
        parts = [body]
        size = len(body)
        while True:
            if msg["type"] == "http.disconnect":
                raise asyncio.CancelledError
            if size > limit:
                await _discard_body(receive, msg, _DISCARD_BYTES)
                raise too_large(limit)
            if not msg.get("more_body", False):
                return b"".join(parts)
            msg = await receive()
            chunk = msg.get("body", b"")
            size += len(chunk)
            parts.append(chunk)

    async def _generate(
        self, scope: dict[str, Any], receive: Callable, send: Callable, endpoint: str
    ) -> None:
        arrival = self._now_s()
        try:
            raw = await self._read_body(scope, receive)
        except asyncio.CancelledError:
            return  # client went away while sending its body
        req = parse_request(raw, endpoint, self.image_tokens_est)
        if req.model not in self._model_set:
            raise not_found(f"The model `{req.model}` does not exist.", param="model")
        conn = _Conn()
        st: _State | None = None
        watcher = asyncio.ensure_future(self._watch(receive, asyncio.current_task(), conn))
        try:
            creq = ClassifyRequest(
                endpoint,
                req.model,
                req.prompt_text,
                req.prompt_tokens_est,
                req.max_tokens,
                req.client_id,
                req.body,
            )
            pred = await self._classify(creq)
            job = JobInfo(
                job_id=f"{self._id_prefix}-{next(self._ids)}",
                model=req.model,
                endpoint=endpoint,
                stream=req.stream,
                prompt_tokens=req.prompt_tokens_est,
                max_tokens=req.max_tokens,
                job_class=pred.job_class,
                class_probs=pred.probs,
                arrival_s=arrival,
                client_id=req.client_id,
            )
            st = _State(req, job, arrival, conn)
            await self._relay(st, send, self._upstream_headers(scope))
        except asyncio.CancelledError:
            if not conn.disconnected:
                raise  # server shutdown: propagate
            t = asyncio.current_task()
            if t is not None:
                t.uncancel()
            if st is not None:  # admitted or about to be: finish and record below
                st.error = st.error or "client_disconnected"
                st.status = 499 if not st.started else st.status
        finally:
            if not watcher.done():
                watcher.cancel()
            if st is not None and not st.closed:
                st.error = st.error or "proxy_error"
                self._close_job(st, ok=False)

    @staticmethod
    async def _watch(receive: Callable, task: asyncio.Task | None, conn: _Conn) -> None:
        """Cancel the handler when the client disconnects before the response is complete."""
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                if not conn.done and task is not None:
                    conn.disconnected = True
                    task.cancel()
                return

    @staticmethod
    def _upstream_headers(scope: dict[str, Any]) -> dict[str, str] | None:
        """Extra upstream headers (the session sends Content-Type): the client's credentials."""
        for name, value in scope["headers"]:
            if name == b"authorization":
                return {"Authorization": value.decode("latin-1")}
        return None

    # --- upstream ---
    async def _relay(self, st: _State, send: Callable, headers: dict[str, str] | None) -> None:
        if self._session is None:
            await self.startup()
        session = self._session
        assert session is not None
        bodies: dict[int | None, bytes] = {}  # by the admission's priority
        path = "/v1/chat/completions" if st.req.endpoint == CHAT else "/v1/completions"
        first_failure: Exception | None = None
        job = st.job
        same_pool_ok = False  # the retry may go back to the pool that failed
        for attempt in (0, 1):
            try:
                adm = self.router.admit(job)
            except NoPoolAvailable as e:
                if first_failure is not None and same_pool_ok and job.exclude_pools:
                    job = st.job  # no other pool: back to the same one, on a new connection
                    same_pool_ok = False
                    try:
                        adm = self.router.admit(job)
                    except NoPoolAvailable:
                        await self._answer_failure(st, send, first_failure)
                        return
                elif first_failure is not None:
                    await self._answer_failure(st, send, first_failure)
                    return
                else:
                    raise unavailable(
                        str(e) or "no serving pool is up", self.retry_after_s
                    ) from None
            st.adm = adm
            st.job = job
            st.admitted = True
            body = bodies.get(adm.priority)
            if body is None:
                body = bodies[adm.priority] = upstream_body(
                    st.req, adm.priority, self.honor_client_priority
                )
            try:
                async with session.post(adm.base_url + path, data=body, headers=headers) as resp:
                    if resp.status != 200:
                        data = await resp.read()
                        ctype = resp.headers.get("Content-Type", "application/json").encode()
                        if resp.status >= 500:
                            raise _UpstreamStatus(resp.status, data, ctype)
                        st.status = resp.status
                        st.error = f"upstream_status_{resp.status}"
                        st.conn.done = True
                        await _send_simple(send, resp.status, data, [(b"content-type", ctype)])
                        self._close_job(st, ok=False)
                        return
                    if st.req.stream:
                        await self._stream(st, resp, send)
                    else:
                        await self._whole(st, resp, send)
                    return
            except (aiohttp.ClientError, TimeoutError, _UpstreamStatus, OSError) as e:
                if st.started:
                    raise  # only _stream sends, and it handles its own errors
                self.router.finish(job.job_id, self._now_s(), 0, 0, False)
                st.admitted = False
                if isinstance(e, _CONNECT_ERRORS):
                    self.router.exclude(adm.pool_id)
                if attempt == 0:
                    first_failure = e
                    st.retried = True
                    same_pool_ok = isinstance(e, _DROPPED_ERRORS) and not isinstance(
                        e, _CONNECT_ERRORS
                    )
                    job = retry_job(job, adm.pool_id)
                    continue
                await self._answer_failure(st, send, e)
                return

    async def _answer_failure(self, st: _State, send: Callable, e: Exception) -> None:
        """Answer a request whose every attempt failed before the first byte."""
        st.conn.done = True
        if isinstance(e, _UpstreamStatus):
            st.status = e.status
            st.error = f"upstream_status_{e.status}"
            await _send_simple(send, e.status, e.body, [(b"content-type", e.content_type)])
        else:
            err = bad_gateway(f"upstream pool failed: {type(e).__name__}: {e}".rstrip(": "))
            st.status = err.status
            st.error = f"upstream_{type(e).__name__}"
            await _send_simple(send, err.status, err.body(), [_JSON])
        self._close_job(st, ok=False)

    async def _whole(self, st: _State, resp: aiohttp.ClientResponse, send: Callable) -> None:
        data = await resp.read()
        k = data.rfind(b'"usage"')
        if k >= 0:
            st.usage = _usage_from(data, k)
        now = self._now_s()
        st.ttft_s = now - st.arrival_s
        self.router.first_token(st.job.job_id, now)
        st.conn.done = True
        ctype = resp.headers.get("Content-Type", "application/json").encode()
        await _send_simple(send, 200, data, [(b"content-type", ctype), self._pool_header(st)])
        self._close_job(st, ok=True)

    def _pool_header(self, st: _State) -> tuple[bytes, bytes]:
        return (b"x-coolserve-pool", st.adm.pool_id.encode() if st.adm else b"")

    async def _start_stream(self, st: _State, send: Callable) -> None:
        st.started = True
        now = self._now_s()
        st.ttft_s = now - st.arrival_s
        self.router.first_token(st.job.job_id, now)
        await send(
            {
                "type": "http.response.start",
                "status": 200,
                "headers": [*_SSE_HEADERS, self._pool_header(st)],
            }
        )

    def _take_usage(self, chunk: bytes, st: _State) -> bytes:
        """Record the usage event(s) in ``chunk`` (whole events); drop them if not asked for."""
        keep = []
        for ev in chunk.split(b"\n\n"):
            if not ev:
                continue
            k = ev.find(b'"usage"')
            if k >= 0:
                u = _usage_from(ev, k)
                if u is not None:
                    st.usage = u
                    if not st.req.client_wants_usage and (
                        b'"choices":[]' in ev or b'"choices": []' in ev
                    ):
                        continue
            keep.append(ev + b"\n\n")
        return b"".join(keep)

    async def _stream(self, st: _State, resp: aiohttp.ClientResponse, send: Callable) -> None:
        tail = b""
        every = self.progress_every
        next_progress = every
        job_id = st.job.job_id
        readany = resp.content.readany
        done_seen = False  # a stream is whole only with the server's ``data: [DONE]``
        try:
            while True:
                data = await readany()
                if not data:
                    break
                if tail:
                    data = tail + data
                    tail = b""
                cut = data.rfind(b"\n\n") + 2
                if cut < 2:
                    if len(data) < _TAIL_FLUSH_BYTES:
                        tail = data
                        continue
                    cut = len(data)
                elif cut < len(data):
                    tail = data[cut:]
                    data = data[:cut]
                if b'"usage"' in data:
                    data = self._take_usage(data, st)
                if b'{"error"' in data:  # the pool's own in-stream error event
                    st.error = "upstream_error_event"
                st.events += data.count(b"\n\n")
                if not done_seen and b"data: [DONE]" in data:
                    done_seen = True
                if not st.started:
                    await self._start_stream(st, send)
                if data:
                    await send({"type": "http.response.body", "body": data, "more_body": True})
                if st.events >= next_progress:
                    # all sequences' events (n > 1, a batch of prompts): an upper bound on the
                    # longest one, so no job runs below the clock its longest output needs
                    self.router.progress(job_id, st.events)
                    next_progress = st.events + every
        except (aiohttp.ClientError, TimeoutError, OSError) as e:
            if not st.started:
                raise
            resp.close()
            st.error = f"upstream_{type(e).__name__}_mid_stream"
            st.conn.done = True
            await send(
                {
                    "type": "http.response.body",
                    "body": sse_error_event(
                        502,
                        f"upstream pool failed mid-stream: {type(e).__name__}",
                        "BadGatewayError",
                    ),
                    "more_body": False,
                }
            )
            self._close_job(st, ok=False)
            return
        except asyncio.CancelledError:
            resp.close()  # make sure the upstream sees the disconnect
            raise
        if not st.started:
            await self._start_stream(st, send)
        st.conn.done = True
        if not done_seen and b"data: [DONE]" not in tail:
            # the pool closed the connection cleanly but mid-answer (killed, restarted): the
            # client gets an error event, not a truncated answer that looks complete
            st.error = st.error or "upstream_closed_before_done"
            if tail and not tail.endswith(b"\n\n"):
                tail += b"\n\n"
            tail += sse_error_event(
                502, "upstream pool closed the stream before [DONE]", "BadGatewayError"
            )
        await send({"type": "http.response.body", "body": tail, "more_body": False})
        self._close_job(st, ok=st.error is None)

    # --- bookkeeping ---
    def _close_job(self, st: _State, ok: bool) -> None:
        """Finish the job with the router (if still admitted) and record it, exactly once."""
        if st.closed:
            return
        st.closed = True
        prompt, gen = self._tokens(st)
        if st.admitted:
            st.admitted = False
            self.router.finish(st.job.job_id, self._now_s(), prompt, gen, ok)
        cut = st.req.max_tokens is not None and gen >= st.req.max_tokens  # true length unknown
        # several sequences (n > 1, a batch): usage sums them, so no one length is known
        learn = st.req.sequences == 1 and not cut
        if ok and st.req.client_id is not None and st.usage is not None and learn:
            observe = getattr(self.classifier, "observe", None)
            if observe is not None:
                try:
                    observe(st.req.client_id, gen)
                except Exception:
                    log.exception("proxy: classifier.observe failed")
        self._record(st, ok)

    async def _classify(self, creq: ClassifyRequest) -> Any:
        """The classifier's prediction, or the length rule's when it takes longer than
        ``classify_timeout_s`` (counted in ``classify_timeouts``, logged at the 1st, 10th,
        100th ... time)."""
        try:
            return await asyncio.wait_for(self.classifier.classify(creq), self.classify_timeout_s)
        except TimeoutError:
            self.classify_timeouts += 1
            n = self.classify_timeouts
            if n & (n - 1) == 0 or n % 1000 == 0:
                log.warning(
                    "proxy: the classifier did not answer within %g s (%d times so far); the "
                    "length rule classifies meanwhile",
                    self.classify_timeout_s,
                    n,
                )
            return self._length_rule.predict(creq)

    def _tokens(self, st: _State) -> tuple[int, int]:
        p = _int(st.usage, "prompt_tokens")
        g = _int(st.usage, "completion_tokens")
        if p is None:
            p = st.req.prompt_tokens_est
        if g is None:
            g = st.events
        return p, g

    def _record(self, st: _State, ok: bool) -> None:
        if self.recorder is None:
            return
        prompt, gen = self._tokens(st)
        now = self._now_s()
        jc = st.adm.job_class if st.adm else None
        if jc is not None:  # the class at the end: grown by what the job generated
            jc = max(jc, combine_class(st.job.prompt_tokens, generated_class(gen)))
        rec = RequestRecord(
            job_id=st.job.job_id,
            endpoint=st.req.endpoint,
            model=st.req.model,
            stream=st.req.stream,
            status=st.status,
            ok=ok,
            job_class=jc,
            predicted_class=st.job.job_class,
            pool_id=st.adm.pool_id if st.adm else None,
            prompt_tokens=prompt,
            generated_tokens=gen,
            usage_reported=st.usage is not None,
            ttft_s=st.ttft_s,
            e2e_s=now - st.arrival_s,
            arrival_s=st.arrival_s,
            retried=st.retried,
            clock_mhz=st.adm.clock_mhz if st.adm else None,
            error=st.error,
        )
        try:
            self.recorder(rec)
        except Exception:
            log.exception("proxy: recorder failed")


async def _send_simple(
    send: Callable, status: int, body: bytes, headers: list[tuple[bytes, bytes]]
) -> None:
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


def create_app(
    router: JobRouter,
    models: Sequence[str],
    *,
    classifier: RequestClassifier | None = None,
    recorder: Recorder | None = None,
    config: Any = None,
    **kwargs: Any,
) -> ProxyApp:
    """Build the proxy app; ``config`` is a ``ProxyConfig`` whose limits override the defaults."""
    if config is not None:
        kwargs.setdefault("max_body_bytes", config.max_body_bytes)
        kwargs.setdefault("upstream_timeout_s", config.upstream_timeout_s)
        kwargs.setdefault("retry_after_s", config.retry_after_s)
        for name in (
            "connect_timeout_s",
            "upstream_keepalive_s",
            "progress_every",
            "classify_timeout_s",
            "expected_gen_tokens",
            "image_tokens_est",
        ):
            if hasattr(config, name):
                kwargs.setdefault(name, getattr(config, name))
        if classifier is None and hasattr(config, "expected_gen_tokens"):
            classifier = LengthClassifier(expected_gen_tokens=config.expected_gen_tokens)
    return ProxyApp(router, models, classifier=classifier, recorder=recorder, **kwargs)
