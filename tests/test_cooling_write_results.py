"""A cooling unit that writes on its own thread reports each write's own result to the daemon:
/status shows what the unit last accepted, a refused write is logged against the setpoints it
refused (not against the next write), and a refused fail-safe write at stop is reported."""

from __future__ import annotations

import time

from fastapi.testclient import TestClient

from adapters.cooling.background import BackgroundCoolingUnit
from adapters.cooling.base import CoolingReading, CoolingUnit, CoolingUnitRejected
from daemon.api import create_api
from daemon.compose import compose
from daemon.config import config_from_mapping
from tests.runtimes import dry_runtime


class Refusing(CoolingUnit):
    """The simulated unit, refusing every write while ``refuse`` is set."""

    def __init__(self, inner: CoolingUnit) -> None:
        self.inner, self.refuse = inner, True

    def read(self) -> CoolingReading:
        return self.inner.read()

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        if self.refuse:
            raise CoolingUnitRejected(f"airflow {airflow_m3s:g} m3/s is above 100 % fan")
        self.inner.write_setpoints(supply_c, airflow_m3s)

    def heartbeat(self) -> None:
        self.inner.heartbeat()

    def close(self) -> None:
        self.inner.close()


def _until(cond, timeout_s: float = 10.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "condition not reached"
        time.sleep(0.02)


def test_status_and_log_follow_each_writes_own_result_and_stop_reports_the_last():
    cfg = config_from_mapping({"plant": {"rack": {"n_servers": 2}}})
    comp = compose(cfg, dry_run=True)
    unit = Refusing(comp.adapters.cooling)
    comp.adapters.cooling = BackgroundCoolingUnit(unit, poll_s=0.5)
    rt = dry_runtime(comp, "baseline", stepper_dt_s=0.05)  # fixed setpoints: only we write others
    with TestClient(create_api(rt)) as c:
        d = rt.daemon
        # the start-up setpoint (baseline: 18 C, the PID's fixed 2.5 m3/s) is refused
        _until(lambda: d.status.cooling_unit_error is not None)
        s = c.get("/status").json()
        assert "above 100 % fan" in s["cooling_unit_error"]
        assert s["setpoints"] == {"supply_c": None, "airflow_m3s": None}  # none accepted yet
        refused = [x for x in d.decisions.tail("cooling") if not x.feasible]
        assert refused and refused[0].output == {"supply_c": 18.0, "airflow_m3s": 2.5}
        assert refused[0].reason.startswith("cooling unit: airflow 2.5 m3/s")
        # each new decision's refusal is logged once; the unit's retries of it are not
        n0 = len([x for x in d.decisions.tail("cooling") if not x.feasible])
        for _ in range(2):
            d._decide_cooling()
            time.sleep(1.2)  # two retries at poll_s 0.5
        assert len([x for x in d.decisions.tail("cooling") if not x.feasible]) == n0 + 2
        # a heartbeat that goes through leaves the refusal of the setpoints standing
        d._cooling_write_result(None, None)
        assert d.status.cooling_unit_error is not None
        unit.refuse = False
        d._apply_cooling(22.0, 2.0, "test")  # accepted: status says so once the unit has it
        _until(lambda: d.status.cooling_unit_error is None)
        s = c.get("/status").json()
        assert s["setpoints"] == {"supply_c": 22.0, "airflow_m3s": 2.0}
        assert "coolserve_cooling_unit_write_failing 0.0" in c.get("/metrics").text
        bad = [x for x in d.decisions.tail("cooling") if not x.feasible]
        assert all(x.output.get("airflow_m3s") != 2.0 for x in bad)  # never blamed on 2.0
        unit.refuse = True
    # at stop the fail-safe setpoint (most airflow, 3 m3/s) is refused: reported, not "done"
    assert any("(18 C / 3 m3/s) failed" in e for e in rt.stop_summary["errors"])


class Watchdogged(Refusing):
    """A unit with a supervisor watchdog: it needs a heartbeat every 0.05 s."""

    heartbeat_period_s = 0.05

    def __init__(self, inner: CoolingUnit) -> None:
        super().__init__(inner)
        self.refuse = False
        self.beats = 0

    def heartbeat(self) -> None:
        self.beats += 1
        self.inner.heartbeat()


def test_a_unit_with_a_watchdog_is_heartbeaten_between_cooling_decisions():
    """cooling_unit.heartbeat_s was documented as the heartbeat period but the daemon only
    heartbeat at each cooling decision (every 60 s)."""
    cfg = config_from_mapping({"plant": {"rack": {"n_servers": 2}}})
    comp = compose(cfg, dry_run=True)
    unit = Watchdogged(comp.adapters.cooling)
    comp.adapters.cooling = unit
    rt = dry_runtime(comp, "baseline", stepper_dt_s=0.05)
    with TestClient(create_api(rt)):
        n0 = unit.beats
        time.sleep(0.6)
        assert unit.beats - n0 >= 5  # about 12 in 0.6 s; no cooling decision in between
