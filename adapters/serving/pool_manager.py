"""Execute smart-switch plans on a serving backend without dropping a request.

A plan (``daemon.controllers.smart_switch.SwitchPlan``: ordered ``PlanStep(kind, pool)`` with
kind ``"start"`` or ``"drain_stop"``) is run step by step; consecutive steps of the same kind run
concurrently. A start launches the pool, waits until it is healthy and only then adds it to
dispatch. A drain-stop first takes the pool out of dispatch, waits until the proxy has no
request in flight on it and the server reports none running or waiting, then stops it. Requests
already admitted to a draining pool finish there; new ones go to the other pools, so a switch
drops nothing as long as one pool stays up. A start that fails aborts the rest of the plan (no
pool is stopped on behalf of a pool that never came up) and is reported in the result.

The manager also follows the backend's state changes (a crashed pool leaves dispatch, its
restart brings it back).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from adapters.serving.base import PoolSpec, PoolState, PoolStatus, ServingBackend, ServingError
from daemon.proxy.router import PoolRoute

log = logging.getLogger("coolserve.serving")


class PoolRouting(Protocol):
    """What the manager needs from the router (``daemon.proxy.router.DispatchRouter``)."""

    def add_pool(self, route: PoolRoute, accepting: bool = True) -> None: ...

    def set_accepting(self, pool_id: str, accepting: bool) -> None: ...

    def remove_pool(self, pool_id: str) -> None: ...

    def in_flight(self, pool_id: str) -> int: ...


class PlanStepLike(Protocol):
    kind: str  # "start" | "drain_stop"
    pool: PoolSpec


class SwitchPlanLike(Protocol):
    steps: Sequence[PlanStepLike]
    feasible: bool


@dataclass(slots=True)
class PlanResult:
    ok: bool
    started: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    error: str | None = None
    duration_s: float = 0.0


def _groups(steps: Iterable[PlanStepLike]) -> list[tuple[str, list[PoolSpec]]]:
    out: list[tuple[str, list[PoolSpec]]] = []
    for s in steps:
        if s.kind not in ("start", "drain_stop"):
            raise ServingError(f"unknown plan step kind {s.kind!r}")
        if out and out[-1][0] == s.kind:
            out[-1][1].append(s.pool)
        else:
            out.append((s.kind, [s.pool]))
    return out


class PoolManager:
    """Runs pools on ``backend`` and keeps ``router`` in step with them."""

    def __init__(
        self,
        backend: ServingBackend,
        router: PoolRouting,
        serving_cfg: Any = None,
        *,
        health_timeout_s: float | None = None,
        drain_timeout_s: float | None = None,
        capacity_for: Callable[[PoolSpec], float] | None = None,
        poll_s: float = 0.05,
    ) -> None:
        self.backend = backend
        self.router = router
        self.health_timeout_s = health_timeout_s or getattr(serving_cfg, "health_timeout_s", 300.0)
        self.drain_timeout_s = drain_timeout_s or getattr(serving_cfg, "drain_timeout_s", 600.0)
        self.capacity_for = capacity_for or (lambda spec: float(spec.tp))
        self.poll_s = poll_s
        self._routed: set[str] = set()  # pools known to the router
        self._draining: set[str] = set()
        listeners = getattr(backend, "listeners", None)
        if isinstance(listeners, list):
            listeners.append(self._on_state)

    def _route(self, status: PoolStatus) -> PoolRoute:
        spec = status.spec
        return PoolRoute(
            spec.pool_id, status.base_url, spec.tp, self.capacity_for(spec), spec.gpu_indices
        )

    def _on_state(self, status: PoolStatus) -> None:
        pid = status.spec.pool_id
        if pid not in self._routed or pid in self._draining:
            return
        if status.state is PoolState.READY:
            log.info("pool %s ready again (restarts %d)", pid, status.restarts)
            self.router.set_accepting(pid, True)
        elif status.state in (PoolState.FAILED, PoolState.STARTING):
            log.warning("pool %s left dispatch: %s", pid, status.state.value)
            self.router.set_accepting(pid, False)

    async def start_pools(self, specs: Sequence[PoolSpec]) -> list[PoolStatus]:
        """Start pools together; each joins dispatch once healthy. Raises if any fails."""
        for spec in specs:
            await self.backend.start_pool(spec)
        results = await asyncio.gather(
            *(self.backend.wait_ready(s.pool_id, self.health_timeout_s) for s in specs),
            return_exceptions=True,
        )
        errors = []
        ready = []
        for spec, res in zip(specs, results, strict=True):
            if isinstance(res, BaseException):
                errors.append(f"{spec.pool_id}: {res}")
                with contextlib.suppress(ServingError):
                    await self.backend.drain_and_stop(spec.pool_id, 0.0)
            else:
                self.router.add_pool(self._route(res), accepting=True)
                self._routed.add(spec.pool_id)
                ready.append(res)
        if errors:
            raise ServingError("pool start failed: " + "; ".join(errors))
        return ready

    async def drain_stop(self, pool_id: str) -> None:
        """Take the pool out of dispatch, wait for its requests, stop it."""
        t_end = time.monotonic() + self.drain_timeout_s
        self._draining.add(pool_id)
        try:
            if pool_id in self._routed:
                self.router.set_accepting(pool_id, False)
                while self.router.in_flight(pool_id) > 0 and time.monotonic() < t_end:
                    await asyncio.sleep(self.poll_s)
                left = self.router.in_flight(pool_id)
                if left:
                    log.warning("pool %s: drain timed out with %d in flight", pool_id, left)
            await self.backend.drain_and_stop(pool_id, max(0.0, t_end - time.monotonic()))
        finally:
            self._draining.discard(pool_id)
            if pool_id in self._routed:
                self.router.remove_pool(pool_id)
                self._routed.discard(pool_id)

    async def execute(self, plan: SwitchPlanLike) -> PlanResult:
        """Run a switch plan in order (see the module docstring)."""
        t0 = time.monotonic()
        res = PlanResult(ok=True)
        if not getattr(plan, "feasible", True):
            res.ok = False
            res.error = f"plan is not feasible: {getattr(plan, 'reason', '')}".rstrip(": ")
            return res
        try:
            for kind, specs in _groups(plan.steps):
                if kind == "start":
                    await self.start_pools(specs)
                    res.started += [s.pool_id for s in specs]
                else:
                    await asyncio.gather(*(self.drain_stop(s.pool_id) for s in specs))
                    res.stopped += [s.pool_id for s in specs]
        except ServingError as e:
            res.ok = False
            res.error = str(e)
        res.duration_s = time.monotonic() - t0
        return res

    async def close(self) -> None:
        for pid in list(self._routed):
            with contextlib.suppress(ServingError):
                await self.drain_stop(pid)
        await self.backend.close()


def backend_from_config(serving_cfg: Any) -> ServingBackend:
    """The backend named by ``serving.backend``: ``sim`` (HTTP sim pools) or ``vllm``."""
    kind = getattr(serving_cfg, "backend", "sim")
    if kind == "vllm":
        from adapters.serving.vllm_process import VllmProcessBackend

        return VllmProcessBackend.from_config(serving_cfg)
    if kind == "sim":
        from adapters.serving.sim_server import SimServerBackend

        return SimServerBackend(model=serving_cfg.served_model_name)
    raise ServingError(f"unknown serving.backend {kind!r}")
