"""The cooling-unit interface: RCU supply-air setpoint and airflow, with a heartbeat.

Implementations: ``adapters.cooling.modbus`` (real protocol) and ``adapters.cooling.sim``.
Loss of the unit is a fault (:class:`CoolingUnitUnreachable`), never silent success.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass


class CoolingUnitError(Exception):
    """Base class of cooling-unit adapter errors."""


class CoolingUnitUnreachable(CoolingUnitError):
    """The unit did not answer (network, timeout, protocol error)."""


class CoolingUnitRejected(CoolingUnitError):
    """The unit refused a write (out of range, read-only register)."""


@dataclass(frozen=True, slots=True)
class CoolingReading:
    supply_c: float
    return_c: float
    airflow_m3s: float
    supply_setpoint_c: float
    airflow_setpoint_m3s: float
    power_w: float | None = None


WriteListener = Callable[[tuple[float, float] | None, str | None], None]
"""``(setpoints attempted or None for a heartbeat alone, error or None)`` after each write."""


class CoolingUnit(abc.ABC):
    # Seconds between heartbeats the unit's supervisor watchdog needs (the daemon then calls
    # heartbeat() that often, besides each write); None: no watchdog (the simulated unit).
    heartbeat_period_s: float | None = None

    @abc.abstractmethod
    def read(self) -> CoolingReading: ...

    def probe(self) -> None:
        """Prove at start-up that the unit answers everything the daemon will use, without
        writing (default: one reading)."""
        self.read()

    def set_write_listener(self, listener: WriteListener) -> bool:
        """Ask to be told each write's own result as it completes. Units that write later
        (on a worker thread) call ``listener`` from that thread and return True; their
        ``write_setpoints`` / ``heartbeat`` then only queue and never raise an earlier write's
        failure. The default (a unit that writes in the call, raising its own failure) keeps
        no listener and returns False."""
        return False

    @abc.abstractmethod
    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        """Write both setpoints; skips the write when unchanged (the heartbeat still runs)."""

    @abc.abstractmethod
    def heartbeat(self) -> None:
        """Refresh the supervisor watchdog (BMS timeout) so the unit keeps our setpoints."""

    @abc.abstractmethod
    def close(self) -> None: ...
