"""The GPU interface: a small typed surface with units in every name (Zeus style).

Implementations: ``adapters.gpu.nvml`` (real, through ``pynvml``) and ``adapters.gpu.sim``
(simplant-backed). Errors are mapped to the typed exceptions below; setters skip no-op calls.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass


class GpuError(Exception):
    """Base class of GPU adapter errors."""


class GpuPermissionError(GpuError):
    """The caller may not change this setting (NVML_ERROR_NO_PERMISSION: run as root)."""


class GpuNotSupportedError(GpuError):
    """The device does not support the call (NVML_ERROR_NOT_SUPPORTED)."""


class GpuInvalidArgumentError(GpuError):
    """A value outside what the device accepts (NVML_ERROR_INVALID_ARGUMENT)."""


class GpuLostError(GpuError):
    """The GPU fell off the bus (NVML_ERROR_GPU_IS_LOST)."""


class GpuInitError(GpuError):
    """The backend could not start (no driver, no devices)."""


@dataclass(frozen=True, slots=True)
class GpuReading:
    index: int
    power_w: float
    temperature_c: float
    graphics_clock_mhz: int
    utilization_frac: float
    energy_j: float
    throttled: bool


class Gpu(abc.ABC):
    """One GPU."""

    index: int

    @abc.abstractmethod
    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        """Legal graphics clocks, descending (highest first)."""

    @abc.abstractmethod
    def default_clock_mhz(self) -> int:
        """The device's default application clock."""

    @abc.abstractmethod
    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        """Lock the graphics clock into [min_mhz, max_mhz]; skips the call when unchanged."""

    @abc.abstractmethod
    def reset_locked_clocks(self) -> None:
        """Return the clock to the driver's default behaviour."""

    @abc.abstractmethod
    def read(self) -> GpuReading:
        """Current power, temperature, clock, utilisation and energy counter."""


class WrappedGpu(Gpu):
    """A GPU that passes every call to ``inner``; wrappers override what they change (the
    restoring session's and the background writer's GPUs override the two writes)."""

    def __init__(self, inner: Gpu) -> None:
        self.inner = inner
        self.index = inner.index

    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        return self.inner.supported_graphics_clocks_mhz()

    def default_clock_mhz(self) -> int:
        return self.inner.default_clock_mhz()

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        self.inner.set_locked_clocks_mhz(min_mhz, max_mhz)

    def reset_locked_clocks(self) -> None:
        self.inner.reset_locked_clocks()

    def read(self) -> GpuReading:
        return self.inner.read()


class GpuBackend(abc.ABC):
    """All GPUs of the node."""

    @abc.abstractmethod
    def gpus(self) -> list[Gpu]: ...

    @abc.abstractmethod
    def close(self) -> None:
        """Release the backend (restoring saved controls is the session's job)."""
