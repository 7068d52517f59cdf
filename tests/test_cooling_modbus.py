"""ModbusCoolingUnit against a real pymodbus TCP server on 127.0.0.1 (random free port)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from pymodbus.client import ModbusTcpClient
from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from adapters.cooling.base import CoolingUnitError, CoolingUnitRejected, CoolingUnitUnreachable
from adapters.cooling.modbus import ModbusCoolingUnit
from daemon.config import CoolingAdapterConfig

N_REGS = 1000
# Protocol addresses of the default (Liebert iCOM) map: register number - 40001.
FAN_ADDR, SUPPLY_ADDR, BMS_ADDR = 18, 19, 447


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeUnit:
    """A pymodbus TCP server in a thread, with write log, rejection and clamping hooks."""

    def __init__(self, initial: dict[int, int]) -> None:
        self.port = _free_port()
        self.writes: list[tuple[int, list[int]]] = []
        self.reject_above: dict[int, int] = {}  # address -> largest accepted raw value
        self.clamp_above: dict[int, int] = {}  # address -> unit silently clamps to this
        self.initial = initial
        self._loop = asyncio.new_event_loop()
        self._server: ModbusTcpServer | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        if not self._ready.wait(10):
            raise RuntimeError("test Modbus server did not start")
        self._wait_listening()

    async def _action(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        current_registers: list[int],
        set_values: list[int] | None,
    ) -> ExcCodes | None:
        if set_values is None:
            return None
        self.writes.append((address, list(set_values)))
        limit = self.reject_above.get(address)
        if limit is not None and set_values[0] > limit:
            return ExcCodes.ILLEGAL_VALUE
        clamp = self.clamp_above.get(address)
        if clamp is not None and set_values[0] > clamp:
            set_values[0] = clamp
        return None

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._serve())

    async def _serve(self) -> None:
        values = [self.initial.get(a, 0) for a in range(N_REGS)]
        device = SimDevice(
            id=1,
            simdata=[SimData(address=0, values=values, datatype=DataType.REGISTERS)],
            action=self._action,
        )
        self._server = ModbusTcpServer(device, address=("127.0.0.1", self.port))
        self._ready.set()
        with contextlib.suppress(asyncio.CancelledError):
            await self._server.serve_forever()

    def _wait_listening(self) -> None:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", self.port)) == 0:
                    return
            time.sleep(0.02)
        raise RuntimeError("test Modbus server is not listening")

    def peek(self, address: int, count: int = 1) -> list[int]:
        c = ModbusTcpClient("127.0.0.1", port=self.port, timeout=2)
        try:
            assert c.connect()
            return list(c.read_holding_registers(address, count=count, device_id=1).registers)
        finally:
            c.close()

    def stop(self) -> None:
        if self._server is not None and self._loop.is_running():
            fut = asyncio.run_coroutine_threadsafe(self._server.shutdown(), self._loop)
            fut.result(10)
        self._thread.join(10)


@pytest.fixture
def unit() -> Iterator[FakeUnit]:
    u = FakeUnit({FAN_ADDR: 80, SUPPLY_ADDR: 24, BMS_ADDR: 15})
    yield u
    u.stop()


def _cfg(port: int, **kw: Any) -> CoolingAdapterConfig:
    base: dict[str, Any] = {
        "adapter": "modbus",
        "host": "127.0.0.1",
        "port": port,
        "timeout_s": 0.5,
        "retries": 0,
    }
    base.update(kw)
    return CoolingAdapterConfig.model_validate(base)


def test_write_read_round_trip_default_map(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port))
    cu.write_setpoints(supply_c=21.6, airflow_m3s=1.5)  # whole deg C, 3.0 m3/s at 100 %
    assert unit.peek(SUPPLY_ADDR) == [22]
    assert unit.peek(FAN_ADDR) == [50]
    r = cu.read()
    assert r.supply_setpoint_c == 22.0
    assert r.airflow_setpoint_m3s == pytest.approx(1.5)
    assert math.isnan(r.supply_c) and r.power_w is None  # measurement points not configured
    cu.close()


def test_scaled_int32_tenths_of_fahrenheit_and_measurements() -> None:
    # Schneider InRow RC Gen2 style: 40008 supply-air setpoint, INT32 tenths of deg F.
    unit = FakeUnit({7: 0, 8: 700, 100: 655, 101: 954, 102: 425, 103: 37})
    try:
        pt = {"data_type": "int32", "scale": 10.0, "unit": "F"}
        cfg = _cfg(
            unit.port,
            supply_setpoint={"register_number": 40008, **pt},
            fan_max_pct={"register_number": 40011, "scale": 10.0, "unit": "%"},
            supply_temp={"register_number": 40101, "scale": 10.0, "unit": "F"},
            return_temp={"register_number": 40102, "scale": 10.0, "unit": "F"},
            fan_speed_pct={"register_number": 40103, "scale": 10.0, "unit": "%"},
            power={"register_number": 40104, "scale": 10.0, "unit": "kW"},
        )
        cu = ModbusCoolingUnit(cfg)
        cu.write_setpoints(supply_c=20.0, airflow_m3s=2.25)
        assert unit.peek(7, 2) == [0, 680]  # 68.0 F, big-endian words
        assert unit.peek(10) == [750]  # 75.0 %
        r = cu.read()
        assert r.supply_setpoint_c == pytest.approx(20.0)
        assert r.airflow_setpoint_m3s == pytest.approx(2.25)
        assert r.supply_c == pytest.approx((65.5 - 32) * 5 / 9)
        assert r.return_c == pytest.approx((95.4 - 32) * 5 / 9)
        assert r.airflow_m3s == pytest.approx(0.425 * 3.0)
        assert r.power_w == pytest.approx(3700.0)
        cu.close()
        assert unit.peek(7, 2) == [0, 700] and unit.peek(10) == [0]  # restored
    finally:
        unit.stop()


def test_unchanged_setpoints_are_not_rewritten(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port, restore_on_close=False))
    cu.write_setpoints(22.0, 1.5)
    n = len(unit.writes)
    assert n == 2 and cu.register_writes == 2
    cu.write_setpoints(22.2, 1.5)  # same register values (whole degrees)
    assert len(unit.writes) == n
    cu.write_setpoints(23.0, 1.5)  # only the supply setpoint changes
    assert unit.writes[n:] == [(SUPPLY_ADDR, [23])]
    cu.close()


def test_setpoint_reverted_by_the_unit_is_written_again(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port, restore_on_close=False))
    cu.write_setpoints(22.0, 1.5)
    other = ModbusTcpClient("127.0.0.1", port=unit.port, timeout=2)
    assert other.connect()
    other.write_register(SUPPLY_ADDR, 24, device_id=1)  # the unit took back control
    other.close()
    cu.write_setpoints(22.0, 1.5)
    assert unit.peek(SUPPLY_ADDR) == [22]
    cu.close()


def test_heartbeat_writes_bms_timeout(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port, bms_timeout_min=3.0, restore_on_close=False))
    cu.heartbeat()
    cu.heartbeat()
    assert [w for w in unit.writes if w[0] == BMS_ADDR] == [(BMS_ADDR, [3])] * 2
    assert unit.peek(BMS_ADDR) == [3]
    cu.close()


def test_heartbeat_can_rewrite_setpoints(unit: FakeUnit) -> None:
    cfg = _cfg(unit.port, heartbeat_rewrites_setpoints=True, restore_on_close=False)
    cu = ModbusCoolingUnit(cfg)
    cu.write_setpoints(22.0, 1.5)
    n = len(unit.writes)
    cu.heartbeat()
    assert sorted(a for a, _ in unit.writes[n:]) == [FAN_ADDR, SUPPLY_ADDR, BMS_ADDR]
    cu.close()


def test_close_restores_original_setpoints(unit: FakeUnit) -> None:
    cfg = _cfg(unit.port, fan_mode={"register_number": 40274, "unit": "%"}, fan_mode_value=1)
    cu = ModbusCoolingUnit(cfg)
    saved = cu.save()
    assert saved["supply_setpoint"] == [24] and saved["fan_max_pct"] == [80]
    cu.write_setpoints(20.0, 3.0)
    cu.heartbeat()
    assert unit.peek(SUPPLY_ADDR) == [20] and unit.peek(273) == [1]
    cu.close()
    assert unit.peek(SUPPLY_ADDR) == [24]
    assert unit.peek(FAN_ADDR) == [80]
    assert unit.peek(BMS_ADDR) == [15]
    assert unit.peek(273) == [0]
    with pytest.raises(CoolingUnitError, match="closed"):
        cu.read()
    cu.close()  # idempotent


def test_restore_tries_every_point_and_collects_errors(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port))
    cu.write_setpoints(20.0, 1.5)
    unit.reject_above[SUPPLY_ADDR] = 22  # the original 24 can no longer be written back
    with pytest.raises(CoolingUnitError, match=r"1 point\(s\): supply_setpoint"):
        cu.close()
    assert unit.peek(FAN_ADDR) == [80]  # the other points were still restored
    assert unit.peek(BMS_ADDR) == [15]


def test_rejected_and_clamped_writes_raise(unit: FakeUnit) -> None:
    cu = ModbusCoolingUnit(_cfg(unit.port, restore_on_close=False))
    unit.reject_above[SUPPLY_ADDR] = 30
    with pytest.raises(CoolingUnitRejected, match="ILLEGAL_VALUE"):
        cu.write_setpoints(31.0, 1.5)
    unit.clamp_above[FAN_ADDR] = 90
    with pytest.raises(CoolingUnitRejected, match="holds"):
        cu.write_setpoints(22.0, 3.0)
    with pytest.raises(CoolingUnitRejected, match="fan"):
        cu.write_setpoints(22.0, 3.5)  # above max airflow: never sent
    with pytest.raises(CoolingUnitRejected, match="not finite"):
        cu.write_setpoints(math.nan, 1.0)
    cu.close()


def test_unreachable_port_fails_fast_with_host_and_port() -> None:
    port = _free_port()  # nothing listens there
    cu = ModbusCoolingUnit(_cfg(port, timeout_s=0.3))
    t0 = time.monotonic()
    with pytest.raises(CoolingUnitUnreachable, match=rf"127\.0\.0\.1:{port}.*connect"):
        cu.write_setpoints(22.0, 1.5)
    assert time.monotonic() - t0 < 5.0
    cu.close()  # nothing was saved, nothing to restore


def test_pymodbus_own_error_lines_are_debug_only(caplog) -> None:
    """One error line for an unreachable unit (ours, raised); pymodbus's appears only at DEBUG.
    (pymodbus says "Repeating...." instead of a repeated line, so DEBUG goes first.)"""
    port = _free_port()
    caplog.set_level(logging.DEBUG)
    cu = ModbusCoolingUnit(_cfg(port, timeout_s=0.3))
    with pytest.raises(CoolingUnitUnreachable):
        cu.read()
    cu.close()
    theirs = [r for r in caplog.records if r.name.startswith("pymodbus")]
    assert any("failed" in r.getMessage() for r in theirs)  # its connection error...
    assert all(r.levelno == logging.DEBUG for r in theirs)  # ...demoted from ERROR
    caplog.clear()
    caplog.set_level(logging.INFO)
    cu = ModbusCoolingUnit(_cfg(_free_port(), timeout_s=0.3))
    with pytest.raises(CoolingUnitUnreachable):
        cu.read()
    cu.close()
    assert not [r for r in caplog.records if r.name.startswith("pymodbus")]


def test_silent_unit_times_out() -> None:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    port = srv.getsockname()[1]
    accepted: list[socket.socket] = []
    t = threading.Thread(target=lambda: accepted.append(srv.accept()[0]), daemon=True)
    t.start()
    try:
        cu = ModbusCoolingUnit(_cfg(port, timeout_s=0.3))
        t0 = time.monotonic()
        with pytest.raises(CoolingUnitUnreachable, match=rf"127\.0\.0\.1:{port}.*read"):
            cu.read()
        assert time.monotonic() - t0 < 5.0
        cu.close()
    finally:
        for s in accepted:
            s.close()
        srv.close()


def test_server_stopping_mid_session_is_a_fault() -> None:
    unit = FakeUnit({FAN_ADDR: 80, SUPPLY_ADDR: 24, BMS_ADDR: 15})
    cu = ModbusCoolingUnit(_cfg(unit.port))
    cu.write_setpoints(22.0, 1.5)
    unit.stop()
    with pytest.raises(CoolingUnitUnreachable, match=str(unit.port)):
        cu.heartbeat()
    with pytest.raises(CoolingUnitUnreachable):
        cu.write_setpoints(23.0, 1.5)
    with pytest.raises(CoolingUnitError, match="restore"):
        cu.close()


def test_partial_point_override_keeps_the_default_register() -> None:
    from daemon.config import load_config

    env = {"COOLSERVE__COOLING_UNIT__SUPPLY_SETPOINT__SCALE": "10"}
    sp = load_config(environ=env).cooling_unit.supply_setpoint
    assert (sp.register_number, sp.scale, sp.unit) == (40020, 10.0, "C")
    with pytest.raises(ValueError, match=r"supply_setpoint\.unit must be one of C, F"):
        CoolingAdapterConfig.model_validate({"supply_setpoint": {"unit": "%"}})
    with pytest.raises(ValueError, match="heartbeat_s must be shorter"):
        CoolingAdapterConfig.model_validate({"heartbeat_s": 600.0, "bms_timeout_min": 5.0})


def test_background_io_over_a_real_modbus_server(unit: FakeUnit) -> None:
    """The composition root's wrapping: writes land on the unit, close restores it."""
    from adapters.cooling.background import BackgroundCoolingUnit
    from daemon.compose import _cooling_unit
    from daemon.config import config_from_mapping

    cfg = config_from_mapping(
        {"cooling_unit": {**_cfg(unit.port).model_dump(mode="json"), "poll_s": 0.1}}
    )
    cu = _cooling_unit(cfg, None)
    assert isinstance(cu, BackgroundCoolingUnit)
    cu.write_setpoints(21.0, 1.5)
    cu.heartbeat()
    deadline = time.monotonic() + 10.0
    while unit.peek(SUPPLY_ADDR) != [21] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert unit.peek(SUPPLY_ADDR) == [21] and unit.peek(FAN_ADDR) == [50]
    while cu.read().supply_setpoint_c != 21.0 and time.monotonic() < deadline:
        time.sleep(0.05)  # the next poll sees the new setpoint
    assert cu.read().supply_setpoint_c == 21.0
    cu.close()
    assert unit.peek(SUPPLY_ADDR) == [24] and unit.peek(FAN_ADDR) == [80]


class NoBmsRegister(FakeUnit):
    """A unit whose map has no BMS-timeout register (ILLEGAL_ADDRESS on it)."""

    async def _action(self, function_code, start_address, address, count, cur, set_values):
        if address == BMS_ADDR:
            return ExcCodes.ILLEGAL_ADDRESS
        return await super()._action(function_code, start_address, address, count, cur, set_values)


def test_a_control_register_the_unit_refuses_fails_the_start_not_every_write() -> None:
    """The start-up probe read only the setpoints and measurements: the daemon started, then
    every write and heartbeat failed on the BMS-timeout register (audit)."""
    from daemon.compose import StartupError, _cooling_unit
    from daemon.config import config_from_mapping

    u = NoBmsRegister({FAN_ADDR: 80, SUPPLY_ADDR: 24})
    try:
        cfg = config_from_mapping(
            {
                "cooling_unit": {
                    "adapter": "modbus",
                    "host": "127.0.0.1",
                    "port": u.port,
                    "timeout_s": 0.5,
                    "retries": 0,
                    "background_io": False,
                }
            }
        )
        with pytest.raises(StartupError, match=r"bms_timeout \(holding register 40448\) refused"):
            _cooling_unit(cfg, None)
        assert u.writes == []  # nothing was written to it
    finally:
        u.stop()
