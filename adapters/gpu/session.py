"""GEOPM-style control session: every GPU control coolserve writes is put back when it ends.

``GpuControlSession(gpus)`` is the only way the daemon writes GPU controls. Before the first write
to a control of a GPU it saves that control's current value; :meth:`GpuControlSession.close`
(also on leaving a ``with`` block, with or without an exception) restores every saved control,
continues when one restore fails, and reports all failures.

Saved values:

* locked clocks: what the adapter reports it last applied (``gpu.locked_clocks_mhz``) when it
  knows; otherwise the driver default, so the restore is ``reset_locked_clocks()`` (NVML cannot
  read a locked range back);
* power limit (adapters with ``power_limit_w`` / ``set_power_limit_w``): the limit read before the
  first write, restored exactly.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

from adapters.gpu.base import Gpu, GpuError, GpuNotSupportedError

log = logging.getLogger(__name__)

LOCKED_CLOCKS = "locked_clocks"
POWER_LIMIT = "power_limit"


@dataclass(frozen=True, slots=True)
class RestoreFailure:
    gpu_index: int
    control: str
    error: BaseException

    def __str__(self) -> str:
        return f"GPU {self.gpu_index} {self.control}: {self.error}"


class GpuRestoreError(GpuError):
    """One or more controls could not be restored; ``failures`` lists each."""

    def __init__(self, failures: Sequence[RestoreFailure]) -> None:
        self.failures = tuple(failures)
        lines = "; ".join(str(f) for f in self.failures)
        super().__init__(
            f"could not restore {len(self.failures)} GPU control(s): {lines}. Reset by hand "
            "with `sudo nvidia-smi -rgc` (clocks) and `sudo nvidia-smi -pl <W>` (power limit)"
        )


class GpuControlSession:
    """Writes GPU controls and restores all of them at the end (context manager or close())."""

    def __init__(self, gpus: Sequence[Gpu]) -> None:
        self._gpus: dict[int, Gpu] = {}
        for g in gpus:
            if g.index in self._gpus:
                raise ValueError(f"GPU {g.index} given twice to the control session")
            self._gpus[g.index] = g
        # (gpu index, control) -> saved value, in the order of first write.
        self._saved: dict[tuple[int, str], Any] = {}
        self._closed = False

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def saved(self) -> dict[tuple[int, str], Any]:
        """Saved original values by (gpu index, control)."""
        return dict(self._saved)

    def gpu(self, index: int) -> Gpu:
        try:
            return self._gpus[index]
        except KeyError:
            raise KeyError(f"GPU {index} is not in this session ({sorted(self._gpus)})") from None

    def set_locked_clocks_mhz(self, index: int, min_mhz: int, max_mhz: int) -> None:
        g = self._writable(index)
        self._write(
            index,
            LOCKED_CLOCKS,
            lambda: _known_locked(g),
            lambda: g.set_locked_clocks_mhz(min_mhz, max_mhz),
        )

    def reset_locked_clocks(self, index: int) -> None:
        g = self._writable(index)
        self._write(index, LOCKED_CLOCKS, lambda: _known_locked(g), g.reset_locked_clocks)

    def set_power_limit_w(self, index: int, limit_w: float) -> None:
        g = self._writable(index)
        getter = getattr(g, "power_limit_w", None)
        setter = getattr(g, "set_power_limit_w", None)
        if getter is None or setter is None:
            raise GpuNotSupportedError(f"GPU {index}: this adapter has no power-limit control")
        self._write(index, POWER_LIMIT, getter, lambda: setter(limit_w))

    def close(self) -> tuple[RestoreFailure, ...]:
        """Restore every saved control (last saved first); returns the failures (idempotent)."""
        if self._closed:
            return ()
        self._closed = True
        failures: list[RestoreFailure] = []
        for (index, control), value in reversed(list(self._saved.items())):
            g = self._gpus[index]
            try:
                if control == LOCKED_CLOCKS:
                    if value is None:
                        g.reset_locked_clocks()
                    else:
                        g.set_locked_clocks_mhz(*value)
                elif control == POWER_LIMIT:
                    g.set_power_limit_w(value)  # type: ignore[attr-defined]
            except Exception as e:  # keep restoring the others
                failures.append(RestoreFailure(index, control, e))
                log.error("restoring GPU %d %s to %r failed: %s", index, control, value, e)
        return tuple(failures)

    def __enter__(self) -> GpuControlSession:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        failures = self.close()
        if not failures:
            return
        err = GpuRestoreError(failures)
        if exc is None:
            raise err
        exc.add_note(str(err))  # keep the original exception; the restore failure rides along

    def _writable(self, index: int) -> Gpu:
        if self._closed:
            raise GpuError("the GPU control session is closed; open a new one to write controls")
        return self.gpu(index)

    def _write(
        self, index: int, control: str, read: Callable[[], Any], write: Callable[[], None]
    ) -> None:
        """Save the control before its first write, then write. A first write that the device
        rejects changed nothing, so its saved value is dropped again (no restore needed)."""
        key = (index, control)
        first = key not in self._saved
        if first:
            self._saved[key] = read()
        try:
            write()
        except Exception:
            if first:
                del self._saved[key]
            raise


def _known_locked(g: Gpu) -> tuple[int, int] | None:
    """The lock the adapter knows it applied, else None (restore = reset to driver default)."""
    try:
        value = getattr(g, "locked_clocks_mhz", None)
    except LookupError:
        return None
    if value is None or callable(value):
        return None
    lo, hi = value
    return int(lo), int(hi)
