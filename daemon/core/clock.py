"""One daemon, two clocks.

The daemon is plain asyncio code: it reads time with :meth:`Clock.now_s` and waits with
``await clock.sleep(s)``. Live, that is the ordinary event loop (monotonic wall time). For a dry
run the very same code runs on :class:`VirtualTimeLoop`, an event loop whose time only advances
when nothing is ready to run: every ``sleep`` returns at once in wall time, in exact virtual-time
order, so a simulated day takes seconds and is deterministic.
"""

from __future__ import annotations

import asyncio
import selectors
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")


class SimulationDeadlock(RuntimeError):
    """Every task waits on something that no timer will ever resolve."""


class Clock:
    """Time as the daemon sees it: seconds since the daemon started, on the running loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        if loop is None:
            try:
                loop = asyncio.get_running_loop()
            except RuntimeError:
                loop = None
        self._loop = loop
        self._t0: float | None = None
        if loop is not None:
            self._t0 = 0.0 if isinstance(loop, VirtualTimeLoop) else loop.time()

    def _get_loop(self) -> asyncio.AbstractEventLoop:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        return self._loop

    def now_s(self) -> float:
        loop = self._get_loop()
        if self._t0 is None:
            self._t0 = 0.0 if isinstance(loop, VirtualTimeLoop) else loop.time()
        return loop.time() - self._t0

    @property
    def virtual(self) -> bool:
        return isinstance(self._get_loop(), VirtualTimeLoop)

    def wall_time(self) -> float:
        """Unix time for logs: real time live, start + virtual seconds in a simulation."""
        loop = self._get_loop()
        if isinstance(loop, VirtualTimeLoop):
            return loop.epoch_s + loop.time()
        return time.time()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))

    async def sleep_until(self, t_s: float) -> None:
        await asyncio.sleep(max(0.0, t_s - self.now_s()))


class _VirtualSelector(selectors.BaseSelector):
    """A selector with no I/O: a blocking select advances virtual time instead of waiting."""

    def __init__(self) -> None:
        self._map: dict[int, selectors.SelectorKey] = {}
        self.loop: VirtualTimeLoop | None = None

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        fd = fileobj if isinstance(fileobj, int) else fileobj.fileno()
        key = selectors.SelectorKey(fileobj, fd, events, data)
        self._map[fd] = key
        return key

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        fd = fileobj if isinstance(fileobj, int) else fileobj.fileno()
        return self._map.pop(fd)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        self.unregister(fileobj)
        return self.register(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        assert self.loop is not None
        if timeout is None:
            raise SimulationDeadlock(
                "virtual-time loop has no timer and nothing ready: every task is waiting forever"
            )
        if timeout > 0:
            self.loop._vtime += timeout
        return []

    def get_map(self) -> dict[int, selectors.SelectorKey]:  # type: ignore[override]
        return self._map

    def close(self) -> None:
        self._map.clear()


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop on virtual time. No real I/O may be awaited on it."""

    def __init__(self, epoch_s: float = 0.0) -> None:
        self._vtime = 0.0
        self.epoch_s = epoch_s
        sel = _VirtualSelector()
        super().__init__(selector=sel)
        sel.loop = self

    def time(self) -> float:
        return self._vtime


def run_virtual(coro: Coroutine[Any, Any, T], epoch_s: float = 0.0) -> T:
    """Run ``coro`` to completion on a fresh :class:`VirtualTimeLoop`."""
    loop = VirtualTimeLoop(epoch_s=epoch_s)
    try:
        return loop.run_until_complete(coro)
    finally:
        try:
            pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
            for t in pending:
                t.cancel()
            if pending:
                loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
        finally:
            loop.close()
