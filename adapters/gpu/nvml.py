"""The real GPU adapter: NVIDIA GPUs through NVML (``pynvml`` from the ``nvidia-ml-py`` package).

Every NVML call goes through :func:`_nvml`, which maps ``pynvml.NVMLError`` onto the typed errors
of :mod:`adapters.gpu.base` with a message saying what to do. Clocks are whole MHz, power W,
energy J, temperature °C. Setters skip calls that would change nothing: the adapter remembers
what it last applied (the locked-clock range is not readable through NVML, so the first reset
after start-up is always sent).

Clock control uses ``nvmlDeviceSetGpuLockedClocks`` (Volta and newer, root); application-clock
calls are deprecated since CUDA 13 and not used. Legal clocks come from
``nvmlDeviceGetSupportedMemoryClocks`` then ``nvmlDeviceGetSupportedGraphicsClocks`` at the
highest memory clock (the one inference runs at). Even locked clocks drop under power or thermal
limits: :meth:`NvmlGpu.read` reports it as ``throttled`` from the clock-event reasons.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import pynvml

from adapters.gpu.base import (
    Gpu,
    GpuBackend,
    GpuError,
    GpuInitError,
    GpuInvalidArgumentError,
    GpuLostError,
    GpuNotSupportedError,
    GpuPermissionError,
    GpuReading,
)

T = TypeVar("T")

# Clock-event reasons that mean "running below the requested clock" (not idle / app setting).
_SLOWDOWN_REASONS: dict[str, int] = {
    "sw_power_cap": 0x04,
    "hw_slowdown": 0x08,
    "sw_thermal_slowdown": 0x20,
    "hw_thermal_slowdown": 0x40,
    "hw_power_brake_slowdown": 0x80,
}
_OTHER_REASONS: dict[str, int] = {
    "gpu_idle": 0x01,
    "applications_clocks_setting": 0x02,
    "sync_boost": 0x10,
    "display_clock_setting": 0x100,
}
THROTTLE_MASK = sum(_SLOWDOWN_REASONS.values())

_UNKNOWN = object()  # locked-clock state not known yet (NVML cannot read it back)


def _nvml(gpu_index: int | None, what: str, fn: Callable[..., T], *args: Any) -> T:
    """Call ``fn(*args)`` and map NVML errors to typed adapter errors."""
    try:
        return fn(*args)
    except pynvml.NVMLError as e:
        raise map_nvml_error(e, gpu_index, what) from e


def map_nvml_error(e: pynvml.NVMLError, gpu_index: int | None, what: str) -> GpuError:
    """The typed adapter error for an NVML error, with a message that says what to do."""
    code = getattr(e, "value", None)
    where = "NVML" if gpu_index is None else f"GPU {gpu_index}"
    if code == pynvml.NVML_ERROR_NO_PERMISSION:
        return GpuPermissionError(
            f"{where}: {what} needs root (NVML_ERROR_NO_PERMISSION): run coolserve as root and "
            "enable persistence mode (`sudo nvidia-smi -pm 1`) so locked clocks survive"
        )
    clocks = "clock" in what
    if code == pynvml.NVML_ERROR_NOT_SUPPORTED:
        hint = "; locked graphics clocks need a Volta or newer GPU" if clocks else ""
        return GpuNotSupportedError(
            f"{where}: {what} is not supported by this device (NVML_ERROR_NOT_SUPPORTED){hint}"
        )
    if code == pynvml.NVML_ERROR_INVALID_ARGUMENT:
        hint = (
            "see `nvidia-smi -q -d SUPPORTED_CLOCKS` for legal values"
            if clocks
            else "see `nvidia-smi -q -d POWER` for the allowed power limits"
            if "power" in what
            else "check the value"
        )
        return GpuInvalidArgumentError(
            f"{where}: {what} rejected its arguments (NVML_ERROR_INVALID_ARGUMENT); {hint}"
        )
    if code == pynvml.NVML_ERROR_NOT_FOUND:
        return GpuInvalidArgumentError(
            f"{where}: {what}: not found (NVML_ERROR_NOT_FOUND); for clock tables, "
            "gpu.memory_clock_mhz must be one of `nvidia-smi -q -d SUPPORTED_CLOCKS`"
        )
    if code == pynvml.NVML_ERROR_GPU_IS_LOST:
        return GpuLostError(
            f"{where}: the GPU fell off the bus during {what} (NVML_ERROR_GPU_IS_LOST); check "
            "`dmesg` for Xid errors, the node needs a GPU reset or reboot"
        )
    if code in (
        pynvml.NVML_ERROR_UNINITIALIZED,
        pynvml.NVML_ERROR_DRIVER_NOT_LOADED,
        pynvml.NVML_ERROR_LIBRARY_NOT_FOUND,
        pynvml.NVML_ERROR_LIB_RM_VERSION_MISMATCH,
    ):
        return GpuInitError(
            f"{where}: {what} failed: {e}; is the NVIDIA driver loaded (`nvidia-smi` must work)?"
        )
    return GpuError(f"{where}: {what} failed: {e} (NVML error {code})")


class NvmlGpu(Gpu):
    """One NVIDIA GPU behind an NVML handle."""

    def __init__(self, index: int, handle: Any, memory_clock_mhz: int | None = None) -> None:
        self.index = int(index)
        self._handle = handle
        self._memory_clock_mhz = memory_clock_mhz  # None: the highest supported
        self._graphics_by_mem: dict[int, tuple[int, ...]] = {}
        self._locked: object = _UNKNOWN  # (min, max), None (reset) or _UNKNOWN
        self._power_limit_w: float | None = None

    def _call(self, what: str, fn: Callable[..., T], *args: Any) -> T:
        return _nvml(self.index, what, fn, self._handle, *args)

    def name(self) -> str:
        n = self._call("reading the device name", pynvml.nvmlDeviceGetName)
        return n.decode() if isinstance(n, bytes) else str(n)

    # --- clocks ----------------------------------------------------------------------------

    def supported_memory_clocks_mhz(self) -> tuple[int, ...]:
        """Legal memory clocks, descending."""
        mem = self._call("listing memory clocks", pynvml.nvmlDeviceGetSupportedMemoryClocks)
        return tuple(sorted({int(m) for m in mem}, reverse=True))

    def supported_graphics_clocks_mhz(self, memory_clock_mhz: int | None = None) -> tuple[int, ...]:
        """Legal graphics clocks at ``memory_clock_mhz`` (default: the configured memory clock,
        else the highest), descending."""
        if memory_clock_mhz is None:
            memory_clock_mhz = self._memory_clock_mhz
        if memory_clock_mhz is None:
            mems = self.supported_memory_clocks_mhz()
            if not mems:
                raise GpuNotSupportedError(f"GPU {self.index}: NVML lists no memory clocks")
            memory_clock_mhz = mems[0]
        mem = int(memory_clock_mhz)
        if mem not in self._graphics_by_mem and self._memory_clock_mhz == mem:
            mems = self.supported_memory_clocks_mhz()
            if mem not in mems:  # checked once: NVML only says "Not Found"
                raise GpuInvalidArgumentError(
                    f"GPU {self.index}: gpu.memory_clock_mhz {mem} is not a memory clock of this "
                    f"device; supported: {', '.join(map(str, mems))} MHz"
                )
        if mem not in self._graphics_by_mem:
            gfx = self._call(
                f"listing graphics clocks at memory {mem} MHz",
                pynvml.nvmlDeviceGetSupportedGraphicsClocks,
                mem,
            )
            self._graphics_by_mem[mem] = tuple(sorted({int(g) for g in gfx}, reverse=True))
        return self._graphics_by_mem[mem]

    def default_clock_mhz(self) -> int:
        return int(
            self._call(
                "reading the default application clock",
                pynvml.nvmlDeviceGetDefaultApplicationsClock,
                pynvml.NVML_CLOCK_GRAPHICS,
            )
        )

    def max_clock_mhz(self) -> int:
        return int(
            self._call(
                "reading the maximum graphics clock",
                pynvml.nvmlDeviceGetMaxClockInfo,
                pynvml.NVML_CLOCK_GRAPHICS,
            )
        )

    @property
    def locked_clocks_mhz(self) -> tuple[int, int] | None:
        """What this adapter last applied: (min, max), None after a reset.

        ``LookupError`` before the first write (NVML cannot read the locked range back).
        """
        if self._locked is _UNKNOWN:
            raise LookupError(f"GPU {self.index}: locked-clock state not known before a write")
        return self._locked  # type: ignore[return-value]

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        lo, hi = int(min_mhz), int(max_mhz)
        if lo <= 0 or lo > hi:
            raise GpuInvalidArgumentError(
                f"GPU {self.index}: locked clock range must satisfy 0 < min <= max; got "
                f"[{lo}, {hi}] MHz"
            )
        if self._locked == (lo, hi):
            return
        self._call(
            f"locking graphics clocks to [{lo}, {hi}] MHz",
            pynvml.nvmlDeviceSetGpuLockedClocks,
            lo,
            hi,
        )
        self._locked = (lo, hi)

    def reset_locked_clocks(self) -> None:
        if self._locked is None:
            return
        self._call("resetting locked clocks", pynvml.nvmlDeviceResetGpuLockedClocks)
        self._locked = None

    # --- power limit -----------------------------------------------------------------------

    def power_limit_w(self) -> float:
        mw = self._call("reading the power limit", pynvml.nvmlDeviceGetPowerManagementLimit)
        self._power_limit_w = mw / 1000.0
        return self._power_limit_w

    def power_limit_range_w(self) -> tuple[float, float]:
        lo, hi = self._call(
            "reading the power limit range", pynvml.nvmlDeviceGetPowerManagementLimitConstraints
        )
        return lo / 1000.0, hi / 1000.0

    def set_power_limit_w(self, limit_w: float) -> None:
        mw = round(float(limit_w) * 1000.0)
        if self._power_limit_w is not None and round(self._power_limit_w * 1000.0) == mw:
            return
        self._call(
            f"setting the power limit to {mw / 1000.0:.1f} W",
            pynvml.nvmlDeviceSetPowerManagementLimit,
            mw,
        )
        self._power_limit_w = mw / 1000.0

    # --- telemetry -------------------------------------------------------------------------

    def clock_event_reasons(self) -> int:
        """Bitmask of why the clock is below its maximum (NVML clock-event / throttle reasons)."""
        try:
            return int(pynvml.nvmlDeviceGetCurrentClocksEventReasons(self._handle))
        except pynvml.NVMLError as e:
            code = getattr(e, "value", None)
            if code == pynvml.NVML_ERROR_FUNCTION_NOT_FOUND:  # driver older than the events API
                return int(
                    self._call(
                        "reading clock throttle reasons",
                        pynvml.nvmlDeviceGetCurrentClocksThrottleReasons,
                    )
                )
            if code == pynvml.NVML_ERROR_NOT_SUPPORTED:
                return 0
            raise map_nvml_error(e, self.index, "reading clock-event reasons") from e

    @staticmethod
    def reason_names(mask: int) -> tuple[str, ...]:
        """Names of the set bits of a clock-event mask."""
        both = {**_SLOWDOWN_REASONS, **_OTHER_REASONS}
        return tuple(n for n, bit in both.items() if mask & bit)

    def read(self) -> GpuReading:
        power_mw = self._call("reading power", pynvml.nvmlDeviceGetPowerUsage)
        temp = self._call(
            "reading temperature", pynvml.nvmlDeviceGetTemperature, pynvml.NVML_TEMPERATURE_GPU
        )
        clock = self._call(
            "reading the graphics clock", pynvml.nvmlDeviceGetClockInfo, pynvml.NVML_CLOCK_GRAPHICS
        )
        util = self._call("reading utilisation", pynvml.nvmlDeviceGetUtilizationRates)
        try:
            energy_j = pynvml.nvmlDeviceGetTotalEnergyConsumption(self._handle) / 1000.0
        except pynvml.NVMLError as e:
            if getattr(e, "value", None) != pynvml.NVML_ERROR_NOT_SUPPORTED:
                raise map_nvml_error(e, self.index, "reading the energy counter") from e
            energy_j = math.nan  # pre-Volta: no counter (no energy series is exported for it)
        reasons = self.clock_event_reasons()
        return GpuReading(
            index=self.index,
            power_w=power_mw / 1000.0,
            temperature_c=float(temp),
            graphics_clock_mhz=int(clock),
            utilization_frac=float(util.gpu) / 100.0,
            energy_j=float(energy_j),
            throttled=bool(reasons & THROTTLE_MASK),
        )


class NvmlGpuBackend(GpuBackend):
    """All (or the selected) NVIDIA GPUs of the node. Close it (or use ``with``) to shut NVML."""

    def __init__(
        self, device_indices: Sequence[int] | None = None, memory_clock_mhz: int | None = None
    ) -> None:
        try:
            pynvml.nvmlInit()
        except pynvml.NVMLError as e:
            raise GpuInitError(
                f"NVML could not start: {e}. Is the NVIDIA driver installed and loaded "
                "(`nvidia-smi` must work)? Use gpu.adapter: sim to run without GPUs."
            ) from e
        self._open = True
        try:
            count = int(_nvml(None, "counting GPUs", pynvml.nvmlDeviceGetCount))
            if count == 0:
                raise GpuInitError("NVML started but this node has no NVIDIA GPUs")
            indices = list(range(count)) if device_indices is None else list(device_indices)
            bad = [i for i in indices if not 0 <= int(i) < count]
            if bad:
                raise GpuInitError(
                    f"gpu.device_indices {bad} not present: this node has {count} GPUs "
                    f"(indices 0-{count - 1})"
                )
            if len(set(indices)) != len(indices):
                raise GpuInitError(f"gpu.device_indices has duplicates: {indices}")
            self._gpus = [
                NvmlGpu(
                    int(i),
                    _nvml(int(i), "opening the device", pynvml.nvmlDeviceGetHandleByIndex, int(i)),
                    memory_clock_mhz,
                )
                for i in indices
            ]
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_config(cls, cfg: Any) -> NvmlGpuBackend:
        """From a ``GpuAdapterConfig`` (``device_indices``, ``memory_clock_mhz``)."""
        return cls(cfg.device_indices, getattr(cfg, "memory_clock_mhz", None))

    def gpus(self) -> list[Gpu]:
        return list(self._gpus)

    def close(self) -> None:
        if self._open:
            self._open = False
            _nvml(None, "shutting NVML down", pynvml.nvmlShutdown)

    def __enter__(self) -> NvmlGpuBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
