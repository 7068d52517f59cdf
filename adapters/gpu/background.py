"""GPU clock writes and telemetry reads on their own threads, off the daemon's event loop.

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
* ``read()`` (with ``read_poll_s`` > 0) returns the latest reading of that GPU, which a
  :class:`ReadingPoller` thread takes every ``read_poll_s``: one node read is six NVML calls
  per GPU, about 50 on an 8-GPU node, and the telemetry tick, each cooling decision and each
  Prometheus scrape read every GPU. The poller's last failure for a GPU is raised, typed, by
  ``read()``; a reading older than ``read_stale_s`` (a hung driver call) raises
  :class:`GpuError`, which the daemon treats as failed telemetry (safe mode). With
  ``read_poll_s`` 0 reads go straight to the device, as do the clock tables and the
  backend's fast paths;
* ``settle()`` applies every queued write and takes a fresh round of readings (the stop
  summary reads the clocks after the fail-safe resets);
* ``close()`` stops the poller, lets the writer apply what is queued (the fail-safe clocks
  written at stop included), stops it, then closes the inner backend, which restores the
  controls it saved.

Start-up checks (the permission probe) run on the unwrapped backend, so a GPU that refuses
writes still fails at start with its own message.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from adapters.gpu.base import Gpu, GpuBackend, GpuError, GpuReading, WrappedGpu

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
        """Apply what is queued, then stop the worker. Raises :class:`GpuError` naming every
        write that was never applied (queued past ``timeout_s``) or failed unreported (the
        fail-safe resets at stop among them)."""
        drained = self.drain(timeout_s)
        with self._cond:
            self._stop = True
            self._cond.notify_all()
            errors = dict(self._errors)
            self._errors.clear()
            queued = sorted(self._pending)
        self._thread.join(timeout_s)
        problems = [str(e) for _, e in sorted(errors.items())]  # each names its GPU
        if not drained:
            problems.append(f"writes to GPUs {queued} still queued after {timeout_s:g} s")
        if problems:
            raise GpuError("; ".join(problems))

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


class ReadingPoller:
    """One thread reading every GPU each ``poll_s``; :meth:`latest` hands out the newest.

    The first round runs in the constructor (the caller's thread), so a reading exists from the
    start. ``clock`` (monotonic seconds) is injectable for tests.
    """

    def __init__(
        self,
        gpus: Sequence[Gpu],
        poll_s: float,
        stale_s: float,
        clock: Callable[[], float] = time.monotonic,
        name: str = "coolserve-gpu-reads",
    ) -> None:
        if poll_s <= 0 or stale_s <= poll_s:
            raise ValueError(f"need 0 < poll_s < stale_s, got {poll_s} and {stale_s}")
        self._gpus = list(gpus)
        self.poll_s, self.stale_s = poll_s, stale_s
        self._clock = clock
        self._lock = threading.Lock()
        # gpu index -> (time of the last successful read, reading), and its last failure
        self._latest: dict[int, tuple[float, GpuReading]] = {}
        self._failed: dict[int, GpuError] = {}
        self._round = threading.Lock()  # one round at a time: a later round never loses
        self._stop = threading.Event()
        self.poll_once()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def poll_once(self, timeout_s: float = -1) -> bool:
        """Read every GPU once; a failure is kept for that GPU until its next good read.
        Rounds never overlap: with ``timeout_s`` >= 0, False when the round in progress (a
        hung driver call) did not end within it, and nothing was read."""
        if not self._round.acquire(timeout=timeout_s):
            return False
        try:
            self._read_all()
        finally:
            self._round.release()
        return True

    def _read_all(self) -> None:
        for g in self._gpus:
            try:
                r = g.read()
            except GpuError as e:
                err: GpuError | None = e
            except Exception as e:  # keep it typed for the daemon
                err = GpuError(f"GPU {g.index}: reading failed: {e}")
            else:
                err = None
            with self._lock:
                if err is None:
                    self._latest[g.index] = (self._clock(), r)
                    self._failed.pop(g.index, None)
                else:
                    self._failed[g.index] = err
            if err is not None:
                log.debug("GPU %d: reading failed: %s", g.index, err)

    def latest(self, index: int) -> GpuReading:
        """The newest reading of GPU ``index``; raises its last read failure, or
        :class:`GpuError` when the newest reading is older than ``stale_s``."""
        with self._lock:
            err = self._failed.get(index)
            got = self._latest.get(index)
        if err is not None:  # a new exception each time (re-raising one grows its traceback)
            raise type(err)(*err.args)
        if got is None:
            raise GpuError(f"GPU {index}: no reading yet")
        age_s = self._clock() - got[0]
        if age_s > self.stale_s:
            raise GpuError(
                f"GPU {index}: newest reading is {age_s:.1f} s old (gpu.read_stale_s "
                f"{self.stale_s:g} s): the driver is not answering"
            )
        return got[1]

    def close(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while not self._stop.wait(self.poll_s):
            self.poll_once()


class BackgroundGpu(WrappedGpu):
    """A GPU whose clock writes go to a :class:`ClockWriter` (if given) and whose readings come
    from a :class:`ReadingPoller` (if given); everything else passes through."""

    def __init__(
        self, inner: Gpu, writer: ClockWriter | None, poller: ReadingPoller | None = None
    ) -> None:
        super().__init__(inner)
        self._writer = writer
        self._poller = poller

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        inner = self.inner
        if self._writer is None:
            inner.set_locked_clocks_mhz(min_mhz, max_mhz)
            return
        self._writer.submit(self.index, lambda: inner.set_locked_clocks_mhz(min_mhz, max_mhz))

    def reset_locked_clocks(self) -> None:
        if self._writer is None:
            self.inner.reset_locked_clocks()
            return
        self._writer.submit(self.index, self.inner.reset_locked_clocks)

    def read(self) -> GpuReading:
        if self._poller is None:
            return self.inner.read()
        return self._poller.latest(self.index)


class BackgroundGpuBackend(GpuBackend):
    """Wraps a backend so that its GPUs' clock writes run on one worker thread
    (``writes``) and their readings are polled by another (``read_poll_s`` > 0)."""

    def __init__(
        self,
        inner: GpuBackend,
        writes: bool = True,
        read_poll_s: float = 0.0,
        read_stale_s: float = 10.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.inner = inner
        self.writer = ClockWriter() if writes else None
        gpus = inner.gpus()
        try:
            self.poller = (
                ReadingPoller(gpus, read_poll_s, read_stale_s, clock) if read_poll_s > 0 else None
            )
        except BaseException:
            if self.writer is not None:
                self.writer.close()
            raise
        self._gpus: list[Gpu] = [BackgroundGpu(g, self.writer, self.poller) for g in gpus]

    def gpus(self) -> list[Gpu]:
        return self._gpus

    def settle(self, timeout_s: float = 10.0) -> bool:
        """Apply every queued write, then take a fresh round of readings (so a read after
        this shows the writes); False when the writes or the round did not finish within
        ``timeout_s`` each."""
        done = self.writer.drain(timeout_s) if self.writer is not None else True
        if self.poller is not None:
            done = self.poller.poll_once(timeout_s) and done
        return done

    def close(self) -> None:
        """Stop the poller, apply the queued writes, close the inner backend (which restores
        what it saved); every step runs, and every failure is raised (one error naming all)."""
        errors: list[Exception] = []
        for step in (
            self.poller.close if self.poller is not None else None,
            self.writer.close if self.writer is not None else None,
            self.inner.close,
        ):
            if step is None:
                continue
            try:
                step()
            except Exception as e:  # keep closing: the restore must run
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        if errors:
            raise GpuError("; ".join(str(e) for e in errors))

    def __getattr__(self, name: str) -> Any:  # optional extras (fast paths) of the inner backend
        return getattr(self.inner, name)
