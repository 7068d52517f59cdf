"""Simulated GPUs backed by :class:`simplant.world.SimWorld` (a V100-SXM2-like clock table)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from adapters.gpu.base import Gpu, GpuBackend, GpuInvalidArgumentError, GpuReading
from daemon.controllers.clock_map import V100_SXM2_DEFAULT_APP_MHZ as V100_DEFAULT_MHZ
from daemon.controllers.clock_map import v100_sxm2_clocks_mhz

if TYPE_CHECKING:
    from simplant.world import SimWorld


def v100_graphics_clocks_mhz() -> tuple[int, ...]:
    """V100-SXM2 graphics clocks, highest first (as NVML lists them)."""
    return tuple(sorted(v100_sxm2_clocks_mhz(), reverse=True))


class SimGpu(Gpu):
    def __init__(self, world: SimWorld, index: int, clocks: tuple[int, ...], default_mhz: int):
        self.index = index
        self._world = world
        self._clocks = clocks
        self._clock_set = frozenset(clocks)
        self._default = default_mhz
        self._locked: tuple[int, int] | None = None
        self.set_calls = 0

    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        return self._clocks

    def default_clock_mhz(self) -> int:
        return self._default

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        if (min_mhz, max_mhz) == self._locked:
            return
        if min_mhz > max_mhz or max_mhz not in self._clock_set:
            raise GpuInvalidArgumentError(
                f"GPU {self.index}: locked clocks {min_mhz}-{max_mhz} MHz not supported"
            )
        self._locked = (min_mhz, max_mhz)
        self.set_calls += 1
        self._world.set_gpu_clock(self.index, max_mhz)

    def reset_locked_clocks(self) -> None:
        self._locked = None
        self._world.set_gpu_clock(self.index, self._default)

    def read(self) -> GpuReading:
        w = self._world
        return GpuReading(
            index=self.index,
            power_w=float(w.gpu_power_w[self.index]),
            temperature_c=float(w.gpu_temps_c()[self.index]),
            graphics_clock_mhz=int(w.gpu_clock_mhz[self.index]),
            utilization_frac=float(w.gpu_util[self.index]),  # what its power is modelled on
            energy_j=float(w.gpu_energy_j[self.index]),
            throttled=False,
        )


class SimGpuBackend(GpuBackend):
    """All GPUs of the simulated rack; also puts whole servers into standby."""

    def __init__(self, world: SimWorld, default_mhz: int = V100_DEFAULT_MHZ):
        clocks = v100_graphics_clocks_mhz()
        n = world.n_servers * world.gpus_per_server
        self._world = world
        self._gpus: list[Gpu] = [SimGpu(world, i, clocks, default_mhz) for i in range(n)]

    def gpus(self) -> list[Gpu]:
        return self._gpus

    def set_server_standby(self, server: int, standby: bool) -> None:
        self._world.set_server_on(server, not standby)

    def temperatures_c(self):
        """All GPU temperatures at once (fast path for the simulated rack)."""
        return self._world.gpu_temps_c()

    def powers_w(self):
        """All GPU powers at once (fast path for the simulated rack)."""
        return self._world.gpu_power_w

    def close(self) -> None:
        pass
