"""In-process simulated serving pools on :class:`simplant.world.SimWorld` (for the dry run).

Pools take ``startup_s`` of (virtual) time to become ready, like a vLLM server loading weights;
drained pools stop once their in-flight jobs have finished. Jobs are submitted directly (no HTTP):
the dry run's driver plays the proxy's part.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import TYPE_CHECKING

import numpy as np

from adapters.serving.base import (
    PoolSpec,
    PoolState,
    PoolStats,
    PoolStatus,
    ServingBackend,
    ServingError,
)

if TYPE_CHECKING:
    from simplant.world import SimWorld


class SimServingBackend(ServingBackend):
    def __init__(self, world: SimWorld, startup_s: float, poll_s: float = 1.0) -> None:
        self._world = world
        self.startup_s = startup_s
        self._poll_s = poll_s
        self._status: dict[str, PoolStatus] = {}
        self._slot: dict[str, int] = {}
        self._free_slots = list(range(world.max_pools - 1, -1, -1))
        self._ready_events: dict[str, asyncio.Event] = {}
        self.started = 0
        self.stopped = 0

    def slot_of(self, pool_id: str) -> int:
        return self._slot[pool_id]

    async def start_pool(self, spec: PoolSpec) -> PoolStatus:
        if spec.pool_id in self._status and self._status[spec.pool_id].state != PoolState.STOPPED:
            raise ServingError(f"pool {spec.pool_id} already exists")
        busy = {
            g
            for s in self._status.values()
            if s.state != PoolState.STOPPED
            for g in s.spec.gpu_indices
        }
        clash = busy.intersection(spec.gpu_indices)
        if clash:
            raise ServingError(f"pool {spec.pool_id}: GPUs {sorted(clash)} already hold a pool")
        if not self._free_slots:
            raise ServingError("no free pool slot in the simulated rack")
        slot = self._free_slots.pop()
        self._slot[spec.pool_id] = slot
        st = PoolStatus(spec=spec, state=PoolState.STARTING, base_url=f"sim://{spec.pool_id}")
        self._status[spec.pool_id] = st
        ev = asyncio.Event()
        self._ready_events[spec.pool_id] = ev
        self._world.bind_pool(slot, spec.gpu_indices, spec.tp, starting=self.startup_s > 0)
        self.started += 1
        if self.startup_s <= 0:
            self._make_ready(spec.pool_id)
        else:
            asyncio.get_running_loop().call_later(self.startup_s, self._make_ready, spec.pool_id)
        return st

    def _make_ready(self, pool_id: str) -> None:
        st = self._status.get(pool_id)
        if st is None or st.state != PoolState.STARTING:
            return
        st.state = PoolState.READY
        self._world.pool_ready(self._slot[pool_id], st.spec.tp)
        self._ready_events[pool_id].set()

    async def wait_ready(self, pool_id: str, timeout_s: float) -> PoolStatus:
        st = self._status.get(pool_id)
        if st is None:
            raise ServingError(f"unknown pool {pool_id}")
        try:
            await asyncio.wait_for(self._ready_events[pool_id].wait(), timeout_s)
        except TimeoutError:
            raise ServingError(f"pool {pool_id} not ready after {timeout_s:.0f} s") from None
        return st

    async def drain_and_stop(self, pool_id: str, timeout_s: float) -> None:
        st = self._status.get(pool_id)
        if st is None or st.state == PoolState.STOPPED:
            return
        st.state = PoolState.DRAINING
        waited = 0.0
        while st.in_flight > 0 and waited < timeout_s:
            await asyncio.sleep(self._poll_s)
            waited += self._poll_s
        if st.in_flight > 0:
            raise ServingError(
                f"pool {pool_id} still has {st.in_flight} jobs after {timeout_s:.0f} s drain"
            )
        slot = self._slot.pop(pool_id)
        self._world.unbind_pool(slot, st.spec.tp)
        self._free_slots.append(slot)
        st.state = PoolState.STOPPED
        self.stopped += 1

    def pools(self) -> list[PoolStatus]:
        return [s for s in self._status.values() if s.state != PoolState.STOPPED]

    async def scrape(self, pool_id: str) -> PoolStats:
        self._status[pool_id]
        slot = self._slot.get(pool_id)
        w = self._world
        if slot is None:
            return PoolStats()
        return PoolStats(running=float(w.slot_running[slot]), waiting=float(w.slot_waiting[slot]))

    # --- the dry run's request path -------------------------------------------------------
    def submit(
        self, pool_id: str, job_id: int, now_s: float, ctx: int, gen: int, priority: int = 0
    ) -> None:
        st = self._status[pool_id]
        if st.state not in (PoolState.READY, PoolState.DRAINING):
            raise ServingError(f"pool {pool_id} is {st.state.value}, cannot take jobs")
        st.in_flight += 1
        self._world.bank.admit(self._slot[pool_id], job_id, now_s, ctx, gen, priority)

    def submit_many(
        self,
        counts: dict[str, int],
        slots: np.ndarray,
        job_ids: np.ndarray,
        arrival_s: np.ndarray,
        ctx: np.ndarray,
        gen: np.ndarray,
        priority: np.ndarray | None = None,
    ) -> None:
        """Jobs of several pools at once (``slots`` from :meth:`slot_of`), in arrival order;
        ``priority``: vLLM's request priority of each job (None: all 0, FCFS)."""
        for pool_id, n in counts.items():
            st = self._status[pool_id]
            if st.state not in (PoolState.READY, PoolState.DRAINING):
                raise ServingError(f"pool {pool_id} is {st.state.value}, cannot take jobs")
            st.in_flight += n
        self._world.bank.admit_many(slots, job_ids, arrival_s, ctx, gen, priority)

    def jobs_done(self, pool_id: str, n: int) -> None:
        st = self._status.get(pool_id)
        if st is not None:
            st.in_flight -= n

    def job_done(self, pool_id: str) -> None:
        st = self._status.get(pool_id)
        if st is not None:
            st.in_flight -= 1

    async def close(self) -> None:
        for pid in list(self._slot):
            with contextlib.suppress(ServingError):
                await self.drain_and_stop(pid, timeout_s=0.0)
