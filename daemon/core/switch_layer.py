"""Switch plans executed on the serving backend, and dispatch kept in step with pool health.

The TP window decides a :class:`~daemon.controllers.smart_switch.SwitchPlan`; this layer runs
it: consecutive steps of one kind together; a new pool joins dispatch only once healthy; a pool
that fails to start is stopped (no server left restarting on GPUs that take no traffic) and
ends the plan, so the pools it was to replace keep serving; a drained pool leaves dispatch at
once and stops when its requests are done. Between switches, the backend's state reports take
a pool in service out of dispatch when it crashes or restarts and put it back when it answers
again; a pool the backend gives up on (no restart left) is stopped and the window planned again
at once without it (docs/proxy.md). Every step is a ``switch`` or ``serving`` decision.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import TYPE_CHECKING

from adapters.gpu.base import GpuError
from adapters.serving.base import PoolSpec, PoolState, PoolStatus, ServingError

if TYPE_CHECKING:
    from daemon.controllers.smart_switch import SwitchPlan
    from daemon.core.service import Daemon

log = logging.getLogger("coolserve.daemon")


class PoolSwitcher:
    """Runs switch plans for ``daemon`` and follows its backend's pool state changes."""

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        self.in_service: set[str] = set()  # pools a switch started and made routable
        daemon.a.serving.add_state_listener(self.on_pool_state)

    async def execute(self, plan: SwitchPlan) -> None:
        """Groups of consecutive same-kind steps run concurrently; a failed start ends the plan
        (no drain of capacity whose successor is not up; the next window plans again), and so
        does a pool that did not drain (nothing is started on the GPUs it still holds)."""
        groups: list[list] = []
        for step in plan.steps:
            if groups and groups[-1][0].kind == step.kind:
                groups[-1].append(step)
            else:
                groups.append([step])
        for i, group in enumerate(groups):
            if group[0].kind != "start":
                done = await asyncio.gather(*(self.drain_stop(s.pool.pool_id) for s in group))
                why = "a pool did not drain: it serves on, the rest of the plan is not run"
                key = "not_stopped"
            else:
                done = await asyncio.gather(*(self.start_pool(s.pool) for s in group))
                why = "a pool failed to start: the rest of the plan is not run"
                key = "failed"
            if all(done) or i + 1 == len(groups):
                continue
            self.d._record(
                "switch",
                {key: [s.pool.pool_id for s, ok in zip(group, done, strict=True) if not ok]},
                {
                    "aborted_steps": [
                        f"{s.kind} {s.pool.pool_id}" for g in groups[i + 1 :] for s in g
                    ]
                },
                feasible=False,
                reason=why,
            )
            return

    async def start_pool(self, spec: PoolSpec) -> bool:
        """Start a pool and make it routable once healthy; on failure stop what the backend
        still runs of it and put its GPUs back at the lowest clock. True if it serves."""
        d = self.d
        d.jobs.add_pool(spec.pool_id, spec.tp, spec.gpu_indices, d.capacity_tokens_per_s[spec.tp])
        self._lock_clocks(spec.gpu_indices, d.default_clock_mhz)
        launched = False
        try:
            await d.a.serving.start_pool(spec)
            launched = True
            await d.a.serving.wait_ready(spec.pool_id, d.cfg.serving.health_timeout_s)
        except ServingError as e:
            d.jobs.remove_pool(spec.pool_id)
            stopped = True
            if launched:  # not a pool of that id the backend refused to launch again
                try:
                    await d.a.serving.drain_and_stop(spec.pool_id, 0.0)
                except ServingError as stop_error:
                    stopped = False
                    log.warning("pool %s failed to start and to stop: %s", spec.pool_id, stop_error)
            self._lock_clocks(spec.gpu_indices, d.min_clock_mhz)
            d._record(
                "switch",
                {"pool": spec.pool_id},
                {"started": False, "stopped": stopped},
                feasible=False,
                reason=str(e),
            )
            return False
        d.jobs.set_ready(spec.pool_id, d.clock.now_s())
        self.in_service.add(spec.pool_id)
        d._record(
            "switch",
            {"pool": spec.pool_id, "tp": spec.tp, "gpus": list(spec.gpu_indices)},
            {"started": True},
        )
        return True

    async def drain_stop(self, pool_id: str) -> bool:
        """Out of dispatch at once; stopped once its requests are done (or the drain timeout).
        False when the backend could not stop it: a pool it still runs (a drain that timed out
        with jobs left) goes back into dispatch, its GPUs its own, so nothing is started on
        them and its capacity serves again."""
        d = self.d
        self.in_service.discard(pool_id)
        d.jobs.set_draining(pool_id)
        timeout_s = d.cfg.serving.drain_timeout_s
        if not d.clock.virtual:  # live: also the jobs admitted but not yet at the server
            timeout_s = await self._wait_admitted(pool_id, timeout_s)
        try:
            await d.a.serving.drain_and_stop(pool_id, timeout_s)
        except ServingError as e:
            running = any(
                st.spec.pool_id == pool_id and st.state in (PoolState.DRAINING, PoolState.READY)
                for st in d.a.serving.pools()
            )
            if running and pool_id in d.jobs.pools:
                d.jobs.set_ready(pool_id, d.clock.now_s())
                self.in_service.add(pool_id)
            d._record(
                "switch",
                {"pool": pool_id},
                {"stopped": False, "back_in_dispatch": running},
                feasible=False,
                reason=str(e),
            )
            return False
        pool = d.jobs.pools.get(pool_id)
        d.jobs.remove_pool(pool_id)
        self._lock_clocks(pool.gpu_indices if pool else (), d.min_clock_mhz)
        d._record("switch", {"pool": pool_id}, {"stopped": True})
        return True

    async def _wait_admitted(self, pool_id: str, timeout_s: float) -> float:
        """Wait until no job the daemon admitted to the pool is in flight (a request between
        the proxy's admission and its connection to the server is invisible to the server's own
        drain), at most ``timeout_s``; returns the time left for the server's drain."""
        clock = self.d.clock
        end = clock.now_s() + timeout_s
        pool = self.d.jobs.pools.get(pool_id)
        while pool is not None and pool.in_flight > 0 and clock.now_s() < end:
            await clock.sleep(0.05)
        return max(0.0, end - clock.now_s())

    def on_pool_state(self, status: PoolStatus) -> None:
        """A pool in service crashed, restarts or recovered (the backend's report): out of
        dispatch at once (its requests would fail or wait for a timeout), back when it answers."""
        d, pid = self.d, status.spec.pool_id
        pool = d.jobs.pools.get(pid)
        if pid not in self.in_service or pool is None or pool.draining:
            return  # starting (its switch makes it routable), draining or gone
        state = {"pool": pid, "state": status.state.value, "restarts": status.restarts}
        if status.state is PoolState.FAILED and status.gave_up:
            self._retire(pid, status)
        elif status.state is PoolState.READY and not pool.ready:
            d.jobs.set_ready(pid, d.clock.now_s() if d._has_loop() else 0.0)
            log.warning(
                "pool %s answers again (restarts %d): back in dispatch", pid, status.restarts
            )
            d._record("serving", state, {"routable": True}, reason="pool healthy again")
        elif status.state in (PoolState.FAILED, PoolState.STARTING) and d.jobs.set_unready(pid):
            why = (status.last_error or status.state.value).splitlines()[0]
            log.warning("pool %s %s: out of dispatch: %s", pid, status.state.value, why)
            d._record(
                "serving",
                state,
                {"routable": False, "ready_pools": d.jobs.ready_pool_count()},
                feasible=False,
                reason=f"pool {status.state.value}: {why}",
            )

    def _retire(self, pool_id: str, status: PoolStatus) -> None:
        """The backend restarts the pool no more: it leaves the daemon's pools (its GPUs idle at
        the lowest clock), is stopped in the backend, and the TP window plans again now without
        it (a new pool on the freed GPUs when the demand needs one), instead of counting it."""
        d = self.d
        pool = d.jobs.pools[pool_id]
        self.in_service.discard(pool_id)
        d.jobs.remove_pool(pool_id)
        self._lock_clocks(pool.gpu_indices, d.min_clock_mhz)
        why = (status.last_error or status.state.value).splitlines()[0]
        log.error(
            "pool %s failed for good after %d restarts (%s): stopped, its GPUs planned again",
            pool_id,
            status.restarts,
            why,
        )
        d._record(
            "serving",
            {"pool": pool_id, "state": status.state.value, "restarts": status.restarts},
            {"routable": False, "retired": True, "ready_pools": d.jobs.ready_pool_count()},
            feasible=False,
            reason=f"pool failed for good after {status.restarts} restarts: {why}",
        )
        if d._has_loop():
            d._spawn("replace_pool", lambda: self._replace(pool_id))

    async def _replace(self, pool_id: str) -> None:
        """Stop what the backend still holds of a retired pool, then re-plan the window."""
        try:
            await self.d.a.serving.drain_and_stop(pool_id, 0.0)
        except ServingError as e:
            log.warning("retired pool %s could not be stopped: %s", pool_id, e)
        await self.d._window()

    def _lock_clocks(self, gpu_indices, clock_mhz: int) -> None:
        for g in gpu_indices:
            with contextlib.suppress(GpuError):
                self.d._gpus[g].set_locked_clocks_mhz(clock_mhz, clock_mhz)
