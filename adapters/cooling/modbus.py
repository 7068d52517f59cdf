"""A real cooling unit over Modbus TCP (pymodbus 3.16 synchronous client).

The register map comes from :class:`daemon.config.CoolingAdapterConfig` (defaults: Vertiv
Liebert iCOM v4). Rules, each a guard against reporting success that did not happen:

* Every write is read back; a unit that holds another value raises :class:`CoolingUnitRejected`.
* A setpoint write first reads the unit's current value and skips registers that already hold
  the target, so a unit that reverted on its own (BMS timeout) is written again.
* The unit's original value of every control point is saved before the first write
  (GEOPM-style) and restored on :meth:`close`, all points even when one fails; the failures are
  collected into one error.
* No answer, a refused connection or a protocol error raises :class:`CoolingUnitUnreachable`
  naming ``host:port``, the unit id and the request; an exception response of
  ILLEGAL_FUNCTION / ADDRESS / VALUE, or a value that cannot be encoded, raises
  :class:`CoolingUnitRejected`.
* pymodbus's own log records (it logs a refused connection as ERROR) are demoted to DEBUG and
  shown only when debug logging is on: the error coolserve raises names the unit, the register
  and the request, so the operator sees one error line, not two.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any

from pymodbus.client import ModbusTcpClient
from pymodbus.exceptions import ModbusException

from adapters.cooling.base import (
    CoolingReading,
    CoolingUnit,
    CoolingUnitError,
    CoolingUnitRejected,
    CoolingUnitUnreachable,
)
from daemon.config import CoolingAdapterConfig

Point = CoolingAdapterConfig.Point


class _PymodbusAsDebug(logging.Filter):
    """Demotes pymodbus's records to DEBUG; passes them only when the root logs DEBUG."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno > logging.DEBUG:
            record.levelno, record.levelname = logging.DEBUG, "DEBUG"
        return logging.getLogger().isEnabledFor(logging.DEBUG)


_PYMODBUS_LOGGER = "pymodbus.logging"  # the one logger pymodbus 3.x writes to
if not any(isinstance(f, _PymodbusAsDebug) for f in logging.getLogger(_PYMODBUS_LOGGER).filters):
    logging.getLogger(_PYMODBUS_LOGGER).addFilter(_PymodbusAsDebug())

_DTYPE = {
    "int16": ModbusTcpClient.DATATYPE.INT16,
    "uint16": ModbusTcpClient.DATATYPE.UINT16,
    "int32": ModbusTcpClient.DATATYPE.INT32,
    "uint32": ModbusTcpClient.DATATYPE.UINT32,
}
_RANGE = {
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
}
# Exception codes meaning "the unit refused this request" (config or value problem).
_REFUSED_CODES = {1: "ILLEGAL_FUNCTION", 2: "ILLEGAL_ADDRESS", 3: "ILLEGAL_VALUE"}
_OTHER_CODES = {
    4: "DEVICE_FAILURE",
    5: "ACKNOWLEDGE",
    6: "DEVICE_BUSY",
    10: "GATEWAY_PATH",
    11: "GATEWAY_NO_RESPONSE",
}
# The control points saved before the first write and restored on close, in restore order.
_CONTROLS = ("supply_setpoint", "fan_max_pct", "fan_mode", "bms_timeout")


def _to_unit(value: float, unit: str) -> float:
    """From coolserve units (deg C, %, min, W) to the point's unit."""
    if unit == "F":
        return value * 9.0 / 5.0 + 32.0
    if unit == "s":
        return value * 60.0  # bms timeout given in min
    if unit == "kW":
        return value / 1000.0
    return value


def _from_unit(value: float, unit: str) -> float:
    if unit == "F":
        return (value - 32.0) * 5.0 / 9.0
    if unit == "s":
        return value / 60.0
    if unit == "kW":
        return value * 1000.0
    return value


class ModbusCoolingUnit(CoolingUnit):
    """A cooling unit driven over Modbus TCP; see the module docstring for the guarantees.

    ``client``: an already built pymodbus client (tests); by default one is made from ``cfg``.
    Thread-safe: one lock serialises all requests (the heartbeat may run on another thread).
    """

    def __init__(self, cfg: CoolingAdapterConfig, client: ModbusTcpClient | None = None) -> None:
        self.cfg = cfg
        self.heartbeat_period_s = cfg.heartbeat_s  # the BMS-timeout watchdog's feed
        self._where = f"cooling unit {cfg.host}:{cfg.port} (unit id {cfg.unit_id})"
        self._client = client or ModbusTcpClient(
            cfg.host,
            port=cfg.port,
            timeout=cfg.timeout_s,
            retries=cfg.retries,
            reconnect_delay=0,  # reconnects happen on the next call, never in the background
        )
        self._lock = threading.RLock()
        self._saved: dict[str, list[int]] | None = None
        self._fan_mode_set = False
        self._last_setpoints: tuple[float, float] | None = None
        self._closed = False
        #: Register write requests sent to the unit (skipped no-op writes are not counted).
        self.register_writes = 0

    # -- encoding ------------------------------------------------------------------------------

    def _address(self, point: Point) -> int:
        addr = point.register_number - self.cfg.address_offset
        if not 0 <= addr <= 65535:
            raise CoolingUnitRejected(
                f"{self._where}: register {point.register_number} minus address_offset "
                f"{self.cfg.address_offset} is not a Modbus address (0-65535)"
            )
        return addr

    def _count(self, point: Point) -> int:
        return 2 if point.data_type in ("int32", "uint32") else 1

    def encode(self, name: str, point: Point, value: float) -> list[int]:
        """Raw registers for an engineering value already in the point's unit."""
        if not math.isfinite(value):
            raise CoolingUnitRejected(f"{self._where}: {name} value {value!r} is not finite")
        raw = round(value * point.scale)
        lo, hi = _RANGE[point.data_type]
        if not lo <= raw <= hi:
            raise CoolingUnitRejected(
                f"{self._where}: {name} = {value:g} {point.unit} (raw {raw}) does not fit "
                f"{point.data_type}"
            )
        regs = ModbusTcpClient.convert_to_registers(
            int(raw), _DTYPE[point.data_type], word_order=self.cfg.word_order
        )
        return list(regs)

    def decode(self, point: Point, regs: list[int]) -> float:
        raw = ModbusTcpClient.convert_from_registers(
            regs, _DTYPE[point.data_type], word_order=self.cfg.word_order
        )
        return float(raw) / point.scale  # type: ignore[arg-type]

    # -- transport -----------------------------------------------------------------------------

    def _call(self, what: str, fn: Callable[[], Any]) -> Any:
        if self._closed:
            raise CoolingUnitError(f"{self._where}: adapter is closed")
        try:
            if not self._client.connected and not self._client.connect():
                raise CoolingUnitUnreachable(
                    f"{self._where}: cannot connect (timeout {self.cfg.timeout_s:g} s) "
                    f"while trying to {what}"
                )
            rsp = fn()
        except CoolingUnitError:
            raise
        except (ModbusException, OSError) as e:
            self._client.close()
            raise CoolingUnitUnreachable(f"{self._where}: {what} failed: {e}") from None
        if rsp is None:
            raise CoolingUnitUnreachable(f"{self._where}: {what}: no response")
        if rsp.isError():
            code = int(getattr(rsp, "exception_code", 0) or 0)
            if code in _REFUSED_CODES:
                raise CoolingUnitRejected(
                    f"{self._where}: {what} refused by the unit ({_REFUSED_CODES[code]})"
                )
            label = _OTHER_CODES.get(code, f"exception code {code}")
            raise CoolingUnitUnreachable(f"{self._where}: {what} failed: unit answered {label}")
        return rsp

    def read_raw(self, name: str, point: Point) -> list[int]:
        addr, n, dev = self._address(point), self._count(point), self.cfg.unit_id
        what = f"read {name} ({point.table} register {point.register_number})"
        if point.table == "input":
            fn = self._client.read_input_registers
        else:
            fn = self._client.read_holding_registers
        rsp = self._call(what, lambda: fn(addr, count=n, device_id=dev))
        regs = list(rsp.registers)
        if len(regs) != n:
            raise CoolingUnitUnreachable(f"{self._where}: {what}: got {len(regs)} registers")
        return regs

    def write_raw(self, name: str, point: Point, regs: list[int]) -> None:
        """Write registers and read them back; never returns unless the unit holds them."""
        if point.table != "holding":
            raise CoolingUnitRejected(f"{self._where}: {name} is an input register (read-only)")
        addr, dev = self._address(point), self.cfg.unit_id
        what = f"write {name} = {regs} (holding register {point.register_number})"
        if len(regs) == 1:
            self._call(what, lambda: self._client.write_register(addr, regs[0], device_id=dev))
        else:
            self._call(what, lambda: self._client.write_registers(addr, regs, device_id=dev))
        self.register_writes += 1
        back = self.read_raw(name, point)
        if back != regs:
            raise CoolingUnitRejected(
                f"{self._where}: wrote {name} = {regs} but the unit holds {back} "
                f"(out of its range, or locally overridden)"
            )

    # -- save / restore ------------------------------------------------------------------------

    def _controls(self) -> list[tuple[str, Point]]:
        return [(n, p) for n in _CONTROLS if (p := getattr(self.cfg, n)) is not None]

    def probe(self) -> None:
        """A reading, then every control point read once (the ones save() and the writes use:
        a unit that refuses the BMS-timeout register fails the start, not every write later);
        nothing is saved or written."""
        with self._lock:
            self.read()
            for name, point in self._controls():
                self.read_raw(name, point)

    def save(self) -> dict[str, list[int]]:
        """Read and keep the unit's raw value of every control point (only the first call)."""
        with self._lock:
            if self._saved is None:
                self._saved = {n: self.read_raw(n, p) for n, p in self._controls()}
            return dict(self._saved)

    def restore(self) -> None:
        """Write every saved control point back; tries all, then raises one collected error."""
        with self._lock:
            if self._saved is None:
                return
            errors: list[str] = []
            for name, point in self._controls():
                if name not in self._saved:
                    continue
                try:
                    self.write_raw(name, point, self._saved[name])
                except CoolingUnitError as e:
                    errors.append(f"{name}: {e}")
            if errors:
                raise CoolingUnitError(
                    f"{self._where}: restore of original setpoints failed for "
                    f"{len(errors)} point(s): " + "; ".join(errors)
                )
            self._saved = None
            self._fan_mode_set = False

    # -- CoolingUnit ---------------------------------------------------------------------------

    def _read_value(self, name: str) -> float:
        point = getattr(self.cfg, name)
        if point is None:
            return math.nan
        return _from_unit(self.decode(point, self.read_raw(name, point)), point.unit)

    def read(self) -> CoolingReading:
        with self._lock:
            max_m3s = self.cfg.max_airflow_m3s
            power = self._read_value("power")
            return CoolingReading(
                supply_c=self._read_value("supply_temp"),
                return_c=self._read_value("return_temp"),
                airflow_m3s=self._read_value("fan_speed_pct") / 100.0 * max_m3s,
                supply_setpoint_c=self._read_value("supply_setpoint"),
                airflow_setpoint_m3s=self._read_value("fan_max_pct") / 100.0 * max_m3s,
                power_w=None if math.isnan(power) else power,
            )

    def fan_pct(self, airflow_m3s: float) -> float:
        """Fan speed (%) for an airflow; rejects airflow outside [min_fan_pct, 100] %."""
        if not math.isfinite(airflow_m3s):
            raise CoolingUnitRejected(f"{self._where}: airflow {airflow_m3s!r} is not finite")
        pct = 100.0 * airflow_m3s / self.cfg.max_airflow_m3s
        if pct > 100.0 + 1e-9 or pct < self.cfg.min_fan_pct - 1e-9:
            raise CoolingUnitRejected(
                f"{self._where}: airflow {airflow_m3s:g} m3/s is {pct:.1f} % fan; allowed "
                f"{self.cfg.min_fan_pct:g}-100 % (max_airflow_m3s {self.cfg.max_airflow_m3s:g})"
            )
        return pct

    def _setpoint_regs(
        self, supply_c: float, airflow_m3s: float
    ) -> list[tuple[str, Point, list[int]]]:
        """Encoded supply-air and fan setpoints; raises before anything is sent."""
        sp, fan = self.cfg.supply_setpoint, self.cfg.fan_max_pct
        sp_regs = self.encode("supply_setpoint", sp, _to_unit(supply_c, sp.unit))
        fan_regs = self.encode("fan_max_pct", fan, self.fan_pct(airflow_m3s))
        return [("supply_setpoint", sp, sp_regs), ("fan_max_pct", fan, fan_regs)]

    def write_setpoints(self, supply_c: float, airflow_m3s: float) -> None:
        with self._lock:
            targets = self._setpoint_regs(supply_c, airflow_m3s)
            self.save()
            if self.cfg.fan_mode is not None and not self._fan_mode_set:
                mode = self.encode("fan_mode", self.cfg.fan_mode, float(self.cfg.fan_mode_value))
                self.write_raw("fan_mode", self.cfg.fan_mode, mode)
                self._fan_mode_set = True
            for name, point, regs in targets:
                if self.read_raw(name, point) != regs:
                    self.write_raw(name, point, regs)
            self._last_setpoints = (supply_c, airflow_m3s)

    def heartbeat(self) -> None:
        with self._lock:
            point = self.cfg.bms_timeout
            self.save()
            regs = self.encode("bms_timeout", point, _to_unit(self.cfg.bms_timeout_min, point.unit))
            self.write_raw("bms_timeout", point, regs)
            if self.cfg.heartbeat_rewrites_setpoints and self._last_setpoints is not None:
                for name, p, r in self._setpoint_regs(*self._last_setpoints):
                    self.write_raw(name, p, r)

    def close(self) -> None:
        """Restore the saved setpoints (if configured), then close the connection."""
        with self._lock:
            if self._closed:
                return
            try:
                if self.cfg.restore_on_close:
                    self.restore()
            finally:
                self._closed = True
                self._client.close()
