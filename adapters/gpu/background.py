"""GPU clock writes on their own thread, off the daemon's event loop.

The daemon sets a pool's clock on the request path (a job admitted, finished or reclassified),
on the event loop the proxy shares, and a TP8 pool is eight NVML calls. What one
``nvmlDeviceSetGpuLockedClocks`` costs depends on the driver and GPU and is not measured here
(no GPU was lent), so the calls leave the loop. :class:`BackgroundGpuBackend` wraps a backend:

* ``set_locked_clocks_mhz`` / ``reset_locked_clocks`` hand the write to one worker thread and
  return at once; per GPU the newest write wins (an older pending one is dropped, never
  reordered after a newer one);
* a write the worker could not apply is raised, as its typed :class:`GpuError`, by the next
  write to that GPU (the new write is still queued), so a refused clock is never a silent
  success, only a late one;
* reads (``read``, the clock tables, the backend's fast paths) go straight to the inner
  backend: they are reads the telemetry loop already waits for;
* ``close()`` lets the worker apply what is queued (the fail-safe clocks written at stop
  included), stops it, then closes the inner backend, which restores the controls it saved.

Start-up checks (the permission probe) run on the unwrapped backend, so a GPU that refuses
writes still fails at start with its own message.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from adapters.gpu.base import Gpu, GpuBackend, GpuError, WrappedGpu

log = logging.getLogger(__name__)


class ClockWriter:
    """One worker thread applying GPU writes, newest per GPU first-come (insertion order)."""

    def __init__(self, name: str = "coolserve-gpu-writes") -> None:
        self._cond = threading.Condition()
        self._pending: dict[int, Callable[[], None]] = {}  # gpu index -> write; dict order = FIFO
        self._errors: dict[int, GpuError] = {}
        self._busy = False
        self._stop = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, gpu_index: int, write: Callable[[], None]) -> None:
        """Queue ``write`` for ``gpu_index`` (replacing a pending one); raise the GPU's last
        write failure, if any, after queueing."""
        with self._cond:
            if self._stop:
                raise GpuError("GPU clock writer is closed")
            self._pending.pop(gpu_index, None)  # newest wins, and goes to the back
            self._pending[gpu_index] = write
            err = self._errors.pop(gpu_index, None)
            self._cond.notify()
        if err is not None:
            raise err

    def drain(self, timeout_s: float = 10.0) -> bool:
        """Wait until every queued write has run; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and not self._busy, timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Apply what is queued, then stop the worker."""
        if not self.drain(timeout_s):
            log.error("GPU clock writes still queued after %.0f s at close", timeout_s)
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._pending or self._stop)
                if not self._pending:
                    return  # stopping, nothing left
                index = next(iter(self._pending))
                write = self._pending.pop(index)
                self._busy = True
            try:
                write()
            except GpuError as e:
                log.warning("GPU %d: clock write failed: %s", index, e)
                with self._cond:
                    self._errors[index] = e
            except Exception as e:  # not the adapter's typed error: keep it typed for the daemon
                log.exception("GPU %d: clock write failed", index)
                with self._cond:
                    self._errors[index] = GpuError(f"GPU {index}: clock write failed: {e}")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()


class BackgroundGpu(WrappedGpu):
    """A GPU whose clock writes go to a :class:`ClockWriter`; everything else passes through."""

    def __init__(self, inner: Gpu, writer: ClockWriter) -> None:
        super().__init__(inner)
        self._writer = writer

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        inner = self.inner
        self._writer.submit(self.index, lambda: inner.set_locked_clocks_mhz(min_mhz, max_mhz))

    def reset_locked_clocks(self) -> None:
        self._writer.submit(self.index, self.inner.reset_locked_clocks)


class BackgroundGpuBackend(GpuBackend):
    """Wraps a backend so that its GPUs' clock writes run on one worker thread."""

    def __init__(self, inner: GpuBackend) -> None:
        self.inner = inner
        self.writer = ClockWriter()
        self._gpus: list[Gpu] = [BackgroundGpu(g, self.writer) for g in inner.gpus()]

    def gpus(self) -> list[Gpu]:
        return self._gpus

    def close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.inner.close()

    def __getattr__(self, name: str) -> Any:  # optional extras (fast paths) of the inner backend
        return getattr(self.inner, name)
