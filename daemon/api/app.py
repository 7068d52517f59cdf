"""The FastAPI app: status, decisions, overrides, health, metrics. Its lifespan runs the daemon.

``create_api(runtime)`` serves a :class:`daemon.live.LiveRuntime`; with ``manage_lifecycle`` (the
default) the app's lifespan calls ``runtime.start()`` on start-up and ``runtime.stop()`` on
shutdown, so uvicorn's start and stop are the daemon's.

Routes (JSON unless noted): ``GET /status``, ``GET /decisions?layer=&n=``,
``GET|PUT|DELETE /overrides``, ``DELETE /overrides/{field}``, ``GET /healthz``,
``GET /metrics`` (Prometheus text format). Errors are ``{"error": ..., "detail": [...]}`` with
422 for invalid input (each detail names the field and its allowed range).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import TYPE_CHECKING, Any

from fastapi import Body, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from daemon.api import overrides as ov
from daemon.metrics import CONTENT_TYPE

if TYPE_CHECKING:
    from daemon.live import LiveRuntime

ROUTES = (
    "GET /status",
    "GET /decisions",
    "GET|PUT|DELETE /overrides",
    "DELETE /overrides/{field}",
    "GET /healthz",
    "GET /metrics",
)


def status_of(runtime: LiveRuntime) -> dict[str, Any]:
    d = runtime.daemon
    st = d.status
    serving = {s.spec.pool_id: s for s in d.a.serving.pools()}
    pools = []
    for p in list(d.jobs.pools.values()):
        s = serving.get(p.pool_id)
        pools.append(
            {
                "pool_id": p.pool_id,
                "tp": p.tp,
                "gpus": list(p.gpu_indices),
                "server": p.gpu_indices[0] // d.gpus_per_server if p.gpu_indices else None,
                "ready": p.ready,
                "draining": p.draining,
                "clock_mhz": p.clock_mhz,
                "in_flight": p.in_flight,
                "lane": d.jobs.split.lane_of_pool(p.pool_id) if d.jobs.split else None,
                "capacity_tokens_per_s": p.capacity_tokens_per_s,
                "state": s.state.value if s else None,
                "base_url": s.base_url if s else None,
                "restarts": s.restarts if s else 0,
                "last_error": s.last_error if s else None,
            }
        )
    serving_errors = [
        {"pool_id": pid, "state": s.state.value, "error": s.last_error}
        for pid, s in serving.items()
        if s.last_error
    ]
    return {
        "started": st.started,
        "stopped": runtime.stopped,
        "dry_run": runtime.dry_run,
        "policy": {
            "name": d.policy.name,
            "sizing": d.policy.sizing,
            "tp": d.policy.tp,
            "dvfs": d.policy.dvfs,
            "cooling": d.policy.cooling,
        },
        "adapters": runtime.names,
        "safe_mode": d.safe_mode_holds(),
        "loop_failures": dict(st.loop_failures),
        "switching": st.switching,
        "active_servers": st.active_servers,
        "n_servers": d.n_servers,
        "servers_on": [i for i, on in enumerate(d.active_servers) if on],
        "pools": pools,
        "setpoints": {"supply_c": st.supply_c, "airflow_m3s": st.airflow_m3s},
        "cooling_unit_error": st.cooling_unit_error,
        "forecast_source": st.forecast_source,
        "forecast": _forecast_status(d),
        "overrides": ov.current(d),
        "jobs": {"admitted": d.jobs.admitted, "finished": d.jobs.finished},
        "lanes": {
            "enabled": d.jobs.lane_threshold_tokens is not None,
            "threshold_tokens": d.jobs.lane_threshold_tokens,
            "long_work_share": d.jobs.lane_long_share,
            "measured_long_share": d.jobs.measured_long_share(),
            "long_pools": list(d.jobs.split.long_pools) if d.jobs.split else [],
            "short_pools": list(d.jobs.split.short_pools) if d.jobs.split else [],
        },
        "job_priority": d.jobs.priority_mode,
        "job_priority_aging_per_s": d.jobs.priority_aging_per_s,
        "clock_floor_mhz": d.jobs.clock_floor_mhz,
        "proxy_url": runtime.proxy_url,
        "uptime_s": runtime.uptime_s(),
        "decision_counts": dict(d.decisions.counts),
        "serving_errors": serving_errors,
    }


def _forecast_status(d: Any) -> dict[str, Any] | None:
    """The forecaster's own account (active source, reason, model note), when it gives one."""
    status = getattr(d.forecast, "status", None)
    if not callable(status):
        return None
    try:
        return status(d.clock.now_s())
    except Exception as e:  # a status view never fails the whole /status
        return {"error": f"{type(e).__name__}: {e}"}


def _json_safe(v: Any) -> Any:
    """``v`` with non-finite floats as strings ("nan", "inf": JSON has no such numbers) and
    anything else JSON cannot hold as its ``str``."""
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    if v is None or isinstance(v, (str, int, bool)):
        return v
    return str(v)


def _error(status: int, error: str, detail: list[dict[str, Any]]) -> JSONResponse:
    return JSONResponse({"error": error, "detail": _json_safe(detail)}, status_code=status)


def _validation_detail(request: Request, e: dict[str, Any]) -> dict[str, Any]:
    """One request-validation error as ``{"field", "msg", "value"}``, in the operator's terms
    for the common mistakes (a body that is not JSON, or not sent as JSON)."""
    loc = [str(p) for p in e.get("loc", ()) if p not in ("body", "query", "path")]
    kind = e.get("type", "")
    if kind == "json_invalid":
        pos = e.get("loc", ("body", "?"))[-1]
        why = (e.get("ctx") or {}).get("error", "")
        return {"field": "(body)", "msg": f"body is not valid JSON: {why} at character {pos}"}
    content_type = request.headers.get("content-type", "")
    if e.get("loc", ())[:1] == ("body",) and "json" not in content_type and not loc:
        return {
            "field": "(body)",
            "msg": "send the body as JSON with the header Content-Type: application/json "
            f"(got {content_type or 'no content type'})",
        }
    return {"field": ".".join(loc) or "(body)", "msg": e.get("msg", ""), "value": e.get("input")}


def create_api(
    runtime: LiveRuntime,
    *,
    manage_lifecycle: bool = True,
    background_start: bool = False,
    on_started: Callable[[], None] | None = None,
    on_start_failed: Callable[[BaseException], None] | None = None,
) -> FastAPI:
    """The API app. ``background_start``: the lifespan returns at once and the runtime starts
    in a task (``/healthz`` answers 503 "starting" meanwhile, e.g. while vLLM loads weights);
    a failed start calls ``on_start_failed`` (the command then shuts the server down)."""

    def _done(task: asyncio.Task) -> None:
        if task.cancelled():
            return
        exc = task.exception()
        if exc is None:
            if on_started is not None:
                on_started()
        elif on_start_failed is not None:
            on_start_failed(exc)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        task: asyncio.Task | None = None
        if manage_lifecycle:
            if background_start:
                task = asyncio.create_task(runtime.start(), name="coolserve-start")
                task.add_done_callback(_done)
            else:
                await runtime.start()
                if on_started is not None:
                    on_started()
        try:
            yield
        finally:
            if task is not None and not task.done():
                task.cancel()
            if task is not None:
                with contextlib.suppress(BaseException):
                    await task
            if manage_lifecycle:
                await runtime.stop()

    app = FastAPI(title="coolserve", version="0.1.0", lifespan=lifespan)
    app.state.runtime = runtime

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        detail = [_validation_detail(request, e) for e in exc.errors()]
        return _error(422, "invalid request", detail)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        """404 / 405 (and any other HTTP error) in the same body as every other error."""
        if exc.status_code in (204, 304) or exc.status_code < 400:
            return Response(status_code=exc.status_code, headers=exc.headers)
        msg = str(exc.detail)
        if exc.status_code == 404:
            msg = f"no route {request.url.path}; routes: {', '.join(ROUTES)}"
        elif exc.status_code == 405:
            msg = f"{request.method} is not allowed on {request.url.path}"
        resp = _error(
            exc.status_code, str(exc.detail).lower(), [{"field": request.url.path, "msg": msg}]
        )
        for k, v in (exc.headers or {}).items():
            resp.headers[k] = v
        return resp

    @app.get("/healthz")
    async def healthz() -> JSONResponse:
        d = runtime.daemon
        ok = d.status.started and not runtime.stopped
        body = {"ok": ok, "safe_mode": d.safe_mode_holds()}
        if not ok:
            body["reason"] = "stopped" if runtime.stopped else "starting"
        return JSONResponse(body, status_code=200 if ok else 503)

    @app.get("/status")
    async def status() -> dict[str, Any]:
        return status_of(runtime)

    @app.get("/decisions")
    async def decisions(
        layer: str | None = Query(None, description="only this layer (sizing, tp_window, ...)"),
        n: int = Query(100, ge=1, le=10_000, description="newest n records"),
    ) -> dict[str, Any]:
        log = runtime.daemon.decisions
        items = [json.loads(d.to_json()) for d in log.tail(layer, n)]
        out = {"layer": layer, "n": len(items), "layers": sorted(log.counts), "decisions": items}
        if layer is not None and layer not in log.counts:  # a typo, or none logged yet
            logged = ", ".join(out["layers"])
            out["note"] = f"no {layer!r} decisions so far; layers logged: {logged}"
        return out

    @app.get("/overrides")
    async def get_overrides() -> dict[str, Any]:
        return ov.describe(runtime.daemon)

    @app.put("/overrides", response_model=None)
    async def put_overrides(
        body: ov.OverridesBody = Body(...),
    ) -> dict[str, Any] | JSONResponse:
        values = {k: getattr(body, k) for k in body.model_fields_set}
        if not values:
            return _error(
                422,
                "invalid override",
                [{"field": "(body)", "msg": f"give at least one of {', '.join(ov.FIELDS)}"}],
            )
        errors = ov.validate_overrides(runtime.daemon, values)
        if errors:
            return _error(422, "invalid override", [e.to_dict() for e in errors])
        ov.apply_overrides(runtime.daemon, values, reason="PUT /overrides")
        return ov.describe(runtime.daemon)

    @app.delete("/overrides")
    async def clear_overrides() -> dict[str, Any]:
        ov.apply_overrides(
            runtime.daemon, dict.fromkeys(ov.FIELDS), reason="DELETE /overrides (all cleared)"
        )
        return ov.describe(runtime.daemon)

    @app.delete("/overrides/{name}", response_model=None)
    async def clear_override(name: str) -> dict[str, Any] | JSONResponse:
        if name not in ov.FIELDS:
            return _error(
                404, "unknown override", [{"field": name, "msg": f"one of {', '.join(ov.FIELDS)}"}]
            )
        ov.apply_overrides(runtime.daemon, {name: None}, reason=f"DELETE /overrides/{name}")
        return ov.describe(runtime.daemon)

    @app.get("/metrics")
    def metrics() -> Response:  # sync: runs in the threadpool (adapter reads may block)
        return Response(runtime.metrics.render(), media_type=CONTENT_TYPE)

    return app
