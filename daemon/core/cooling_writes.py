"""The cooling setpoints as written to the unit, and what the unit made of them.

:class:`CoolingWrites` applies the precedence rules (safe mode > operator overrides > the
controller, clipped to the limits: :func:`daemon.controllers.cooling_precedence.setpoint_to_write`),
writes the result with a heartbeat, and keeps ``status.supply_c`` / ``airflow_m3s`` at what the
unit last *accepted* and ``status.cooling_unit_error`` at why it did not. A unit that writes in
the call raises its own failure; one that writes on its own thread (real units,
``adapters/cooling/background.py``) reports each write's own result through
``set_write_listener``, handed to the event loop. A refused write is a ``cooling`` decision naming
the setpoints refused, once per decision (the unit's retries of it are not logged again). Units
with a supervisor watchdog (``heartbeat_period_s``) are also heartbeaten every that many seconds.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import TYPE_CHECKING, Any

from adapters.cooling.base import CoolingUnitError
from daemon.controllers.cooling_precedence import setpoint_to_write

if TYPE_CHECKING:
    from daemon.core.service import Daemon

log = logging.getLogger("coolserve.daemon")

Setpoints = tuple[float, float]  # (supply °C, airflow m³/s)


class CoolingWrites:
    """The daemon's writes to its cooling unit (one per daemon)."""

    def __init__(self, d: Daemon) -> None:
        self.d = d
        lim = d.cfg.limits
        self.supply_c, self.airflow_m3s = lim.supply_min_c, lim.airflow_max_m3s  # last written
        self.acks_later = False  # the unit reports its writes later (set by listen())
        self._failed_last: tuple[Any, str] | None = None  # the last refusal logged

    def listen(self) -> None:
        """Have a unit that writes on its own thread report each write's result here, on the
        running loop (so a refused write is logged against the setpoints refused)."""
        loop = asyncio.get_running_loop()

        def listener(setpoints: Setpoints | None, error: str | None) -> None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: close() reports
                loop.call_soon_threadsafe(self.result, setpoints, error)

        self.acks_later = self.d.a.cooling.set_write_listener(listener)

    def apply(self, supply_c: float, airflow_m3s: float, reason: str) -> bool:
        """Write the setpoints after the precedence rules; False (logged) when the unit
        refused them or could not be reached in the call."""
        d = self.d
        supply_c, airflow_m3s = setpoint_to_write(
            supply_c,
            airflow_m3s,
            d.cfg.limits,
            safe_mode=d.safe_mode_holds(),
            override_supply_c=d.overrides.supply_c,
            override_airflow_m3s=d.overrides.airflow_m3s,
        )
        self.supply_c, self.airflow_m3s = supply_c, airflow_m3s
        try:
            d.a.cooling.write_setpoints(supply_c, airflow_m3s)
            d.a.cooling.heartbeat()
        except CoolingUnitError as e:
            self.failed((supply_c, airflow_m3s), str(e), reason)
            return False
        if self.acks_later:  # the unit reports when it has written them
            self._failed_last = None  # a refusal of these is this decision's: logged
        else:  # written in the call
            self.ok((supply_c, airflow_m3s))
        return True

    def result(self, setpoints: Setpoints | None, error: str | None) -> None:
        """A write's result as the unit reports it (``setpoints`` None: a heartbeat alone)."""
        if error is None:
            self.ok(setpoints)
        else:
            self.failed(setpoints, error, None)

    def ok(self, setpoints: Setpoints | None) -> None:
        """The unit accepted ``setpoints`` (None: a heartbeat alone, which leaves a refusal of
        setpoints standing: those are still being retried)."""
        failed = self._failed_last
        if setpoints is None and failed is not None and failed[0] is not None:
            return
        self._failed_last = None
        st = self.d.status
        if st.cooling_unit_error is not None:
            log.warning("cooling unit answers again")
            st.cooling_unit_error = None
        if setpoints is not None:
            st.supply_c, st.airflow_m3s = setpoints

    def failed(self, setpoints: Setpoints | None, error: str, reason: str | None) -> None:
        """The unit did not take ``setpoints``: warn once per outage, log the refusal (once per
        setpoints and error unless ``reason`` says a new decision made the write)."""
        st = self.d.status
        if st.cooling_unit_error is None:
            log.warning(
                "cooling unit: %s; its last setpoints stay in force (a unit with a BMS "
                "timeout returns to local control after it); retrying",
                error,
            )
        st.cooling_unit_error = error
        if (setpoints, error) == self._failed_last and reason is None:
            return
        self._failed_last = (setpoints, error)
        out = {} if setpoints is None else {"supply_c": setpoints[0], "airflow_m3s": setpoints[1]}
        why = f"cooling unit: {error}" + (f" (decided: {reason})" if reason else "")
        self.d._record("cooling", {}, out, feasible=False, reason=why)

    def why_not_proposed(self, supply_c: float, airflow_m3s: float) -> str:
        """Why the setpoints written differ from the controller's (empty when they do not)."""
        if abs(self.supply_c - supply_c) < 1e-9 and abs(self.airflow_m3s - airflow_m3s) < 1e-9:
            return ""
        d = self.d
        if d.safe_mode_holds():
            return "safe mode (coldest supply, most airflow)"
        ov = d.overrides
        causes = [
            f"operator override {name}"
            for name, v, proposed, written in (
                ("supply_c", ov.supply_c, supply_c, self.supply_c),
                ("airflow_m3s", ov.airflow_m3s, airflow_m3s, self.airflow_m3s),
            )
            if v is not None and abs(written - proposed) >= 1e-9
        ]
        return ", ".join(causes) or "clipped to the limits"

    async def heartbeat_loop(self) -> None:
        """Heartbeat the unit every ``heartbeat_period_s`` (``cooling_unit.heartbeat_s``)
        between cooling decisions, so its BMS timeout never hands it back to local control
        while the daemon runs; a failure is reported as a failed write."""
        d = self.d
        period = d.a.cooling.heartbeat_period_s
        assert period is not None
        while True:
            await d.clock.sleep(period)
            try:
                d.a.cooling.heartbeat()
            except CoolingUnitError as e:
                self.failed(None, str(e), None)
