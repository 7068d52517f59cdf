"""A cooling unit whose blocking I/O runs on its own thread, off the daemon's event loop.

The Modbus adapter blocks for up to ``timeout_s × (retries + 1)`` when the unit does not
answer; the proxy shares the daemon's event loop, so a direct call would stall every client
request for that long. :class:`BackgroundCoolingUnit` wraps any blocking
:class:`~adapters.cooling.base.CoolingUnit`:

* ``read()`` returns the latest reading polled every ``poll_s`` by the worker thread; a failed
  poll, or a reading older than ``stale_s``, raises :class:`CoolingUnitUnreachable` (with the
  unit's own message), so the daemon's fault handling sees the loss as before;
* ``write_setpoints()`` and ``heartbeat()`` hand the request to the worker and return at once;
  the newest setpoints win (older pending ones are dropped, never reordered). Each write's
  own result goes to the listener set by ``set_write_listener`` (the daemon's: it updates the
  status and logs a refused write against the setpoints that were refused); without one, a
  failure of the worker's last write or heartbeat is raised by the next call. Either way a
  failed write is retried, and a lost unit is never a silent success;
* ``close()`` lets the worker finish what is queued (the fail-safe setpoints written at stop
  included), then closes the inner unit, which restores the controls it saved, and raises
  when those last setpoints were not written.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from adapters.cooling.base import (
    CoolingReading,
    CoolingUnit,
    CoolingUnitError,
    CoolingUnitUnreachable,
    WriteListener,
)

log = logging.getLogger(__name__)


class BackgroundCoolingUnit(CoolingUnit):
    """Non-blocking facade over a blocking cooling unit (one worker thread)."""

    def __init__(
        self,
        inner: CoolingUnit,
        poll_s: float = 5.0,
        stale_s: float | None = None,
        close_timeout_s: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if poll_s <= 0:
            raise ValueError("poll_s must be > 0")
        self.inner = inner
        self.poll_s = float(poll_s)
        self.stale_s = 3.0 * self.poll_s if stale_s is None else float(stale_s)
        self.close_timeout_s = close_timeout_s
        self._clock = clock
        self._cv = threading.Condition()
        self._pending: tuple[float, float] | None = None
        self._retry: tuple[float, float] | None = None
        self._beat = False
        self._stop = False
        self._reading: CoolingReading | None = None
        self._read_at: float = -float("inf")
        self._read_error: str | None = None
        self._write_error: str | None = None
        self._failed_job: tuple[float, float] | None = None  # what the failed write carried
        self._listener: WriteListener | None = None
        self._closed = False
        self._poll_once()  # the first reading, synchronously (at start-up, before the loop)
        self._thread = threading.Thread(target=self._run, name="cooling-unit-io", daemon=True)
        self._thread.start()

    # -- worker ------------------------------------------------------------------------------

    def _poll_once(self) -> None:
        try:
            r = self.inner.read()
        except CoolingUnitError as e:
            with self._cv:
                self._read_error = str(e)
            return
        with self._cv:
            self._reading, self._read_at, self._read_error = r, self._clock(), None

    def _run(self) -> None:
        next_poll = self._clock() + self.poll_s
        while True:
            with self._cv:
                while not (self._stop or self._pending or self._beat):
                    wait = next_poll - self._clock()
                    if wait <= 0:
                        break
                    self._cv.wait(wait)
                job, beat, stop = self._pending, self._beat, self._stop
                self._pending, self._beat = None, False
                due = self._clock() >= next_poll
                if job is not None:
                    self._retry = None  # newer setpoints supersede a failed write
                elif self._retry is not None and (due or stop):
                    job, self._retry = self._retry, None
            if job is not None or beat:
                self._write(job, beat)
            if stop:
                return
            if self._clock() >= next_poll:
                self._poll_once()
                next_poll = self._clock() + self.poll_s

    def _write(self, job: tuple[float, float] | None, beat: bool) -> None:
        error: str | None = None
        try:
            if job is not None:
                self.inner.write_setpoints(*job)
            if beat or job is not None:
                self.inner.heartbeat()
        except CoolingUnitError as e:
            error = str(e)
        with self._cv:
            self._write_error = error
            self._failed_job = job if error is not None else None
            if job is not None and error is not None and self._pending is None:
                self._retry = job  # retried at the next poll (or superseded)
            listener = self._listener
        if listener is not None:
            try:
                listener(job, error)
            except Exception:  # the listener's loop may be gone (at stop): keep writing
                log.debug("cooling write listener failed", exc_info=True)

    # -- CoolingUnit ---------------------------------------------------------------------------

    def read(self) -> CoolingReading:
        with self._cv:
            r, at, err = self._reading, self._read_at, self._read_error
        if err is not None:
            raise CoolingUnitUnreachable(err)
        age = self._clock() - at
        if r is None or age > self.stale_s:
            raise CoolingUnitUnreachable(
                f"no reading from the cooling unit for {age:.0f} s (polled every "
                f"{self.poll_s:g} s; the I/O thread is blocked or the unit does not answer)"
            )
        return r

    @property
    def heartbeat_period_s(self) -> float | None:  # type: ignore[override]
        return self.inner.heartbeat_period_s

    def set_write_listener(self, listener: WriteListener) -> bool:
        with self._cv:
            self._listener = listener
        return True

    def _request(self, setpoints: tuple[float, float] | None) -> None:
        """Queue setpoints (newest wins) or a heartbeat; without a listener, raise the last
        write's failure (with one, the listener has been told)."""
        with self._cv:
            if self._closed:
                raise CoolingUnitError("cooling unit is closed")
            if setpoints is None:
                self._beat = True
            else:
                self._pending = setpoints
            err = None if self._listener is not None else self._write_error
            self._cv.notify()
        if err is not None:
            raise CoolingUnitUnreachable(f"last write to the cooling unit failed: {err}")

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        self._request((float(supply_c), float(airflow_m3s)))

    def heartbeat(self) -> None:
        self._request(None)

    def close(self) -> None:
        """Flush queued writes (up to ``close_timeout_s``), then close the inner unit. Raises
        :class:`CoolingUnitError` when the last setpoints (the fail-safe ones at stop) were
        not written, or the flush did not finish, after closing the inner unit all the same."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            self._stop = True
            self._listener = None  # the daemon's loop is stopping; close reports instead
            self._cv.notify()
        self._thread.join(self.close_timeout_s)
        with self._cv:
            flushed = not self._thread.is_alive() and self._pending is None
            err, job = self._write_error, self._failed_job
        problems: list[str] = []
        if not flushed:
            problems.append(
                f"cooling unit writes still queued after {self.close_timeout_s:g} s at close"
            )
        if err is not None:
            what = f"{job[0]:g} C / {job[1]:g} m3/s" if job is not None else "the heartbeat"
            problems.append(f"last write to the cooling unit ({what}) failed: {err}")
        try:
            self.inner.close()  # restores the saved setpoints
        except Exception as e:
            if not problems:
                raise
            problems.append(str(e))  # both reported: the failed write and the failed restore
        if problems:
            raise CoolingUnitUnreachable("; ".join(problems))

    def __getattr__(self, name: str):
        # save()/restore() and other adapter-specific calls go to the inner unit
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
