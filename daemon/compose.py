"""The composition root: the one place that picks concrete adapters, by name, from the config.

``gpu.adapter`` (sim | nvml), ``cooling_unit.adapter`` (sim | modbus) and ``serving.backend``
(sim | vllm) name modules that are imported here only when chosen, so the daemon never imports a
concrete adapter. ``sim`` GPUs and cooling share one :class:`simplant.world.SimWorld` (as in the
dry run, ``daemon/sim/run.py``).

Composition fails fast and leaves nothing half-started: every adapter is probed once (NVML
starts and lists the GPUs, every GPU's locked clocks are reset to the driver default, which also
proves the permission to write them; the cooling unit answers a read), the GPU count must match
``plant.rack``, and on any failure whatever was already opened is closed again before a one-line
:class:`StartupError` is raised.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from adapters.cooling.base import CoolingUnit, CoolingUnitError, CoolingUnitUnreachable
from adapters.gpu.base import Gpu, GpuBackend, GpuError, WrappedGpu
from adapters.serving.base import PoolSpec, ServingBackend, ServingError
from daemon.config import CoolserveConfig
from daemon.core.service import Adapters

if TYPE_CHECKING:
    from adapters.gpu.session import GpuControlSession
    from simplant.world import SimWorld

log = logging.getLogger("coolserve.compose")

# adapter name -> "module:factory"; modules are imported only when named in the config.
GPU_ADAPTERS = {"sim": "adapters.gpu.sim:SimGpuBackend", "nvml": "adapters.gpu.nvml:NvmlGpuBackend"}
COOLING_ADAPTERS = {
    "sim": "adapters.cooling.sim:SimCoolingUnit",
    "modbus": "adapters.cooling.modbus:ModbusCoolingUnit",
}
SERVING_BACKENDS = {
    "sim": "adapters.serving.sim_server:SimServerBackend",  # HTTP sim pools (live)
    "sim-inprocess": "adapters.serving.sim_inprocess:SimServingBackend",  # dry run
    "vllm": "adapters.serving.vllm_process:VllmProcessBackend",
}


class StartupError(Exception):
    """A component could not start; the message is one line naming it and what to do."""

    def __init__(self, component: str, message: str) -> None:
        self.component = component
        super().__init__(f"{component}: {message}")


def _load(spec: str) -> Any:
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name)


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def build_world(cfg: CoolserveConfig) -> SimWorld:
    """The simulated rack, initialised at the safe cooling setpoint (as the dry run does)."""
    from adapters.gpu.sim import V100_DEFAULT_MHZ
    from simplant.world import SimWorld

    lim, r = cfg.limits, cfg.plant.rack
    return SimWorld(
        cfg.plant,
        max_pools=r.n_servers * (r.gpus_per_server // min(cfg.tp.modes)),
        default_clock_mhz=V100_DEFAULT_MHZ,
        initial_supply_c=lim.supply_min_c,
        initial_airflow_m3s=lim.airflow_max_m3s,
        limits_gpu_c=lim.gpu_max_c,
        limits_cold_c=lim.cold_max_c,
        limits_return_c=lim.return_max_c,
    )


# --- GPU writes through the GEOPM-style control session ---------------------------------------
class SessionGpu(WrappedGpu):
    """A GPU whose clock writes go through a :class:`GpuControlSession` (restored on close)."""

    def __init__(self, inner: Gpu, session: GpuControlSession) -> None:
        super().__init__(inner)
        self._session = session

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        self._session.set_locked_clocks_mhz(self.index, min_mhz, max_mhz)

    def reset_locked_clocks(self) -> None:
        self._session.reset_locked_clocks(self.index)


class SessionGpuBackend(GpuBackend):
    """Wraps a backend so that :meth:`close` first restores every control the daemon changed."""

    def __init__(self, inner: GpuBackend) -> None:
        from adapters.gpu.session import GpuControlSession

        self.inner = inner
        self.session = GpuControlSession(inner.gpus())
        self._gpus: list[Gpu] = [SessionGpu(g, self.session) for g in inner.gpus()]

    def gpus(self) -> list[Gpu]:
        return self._gpus

    def close(self) -> None:
        try:
            failures = self.session.close()
            if failures:
                from adapters.gpu.session import GpuRestoreError

                raise GpuRestoreError(failures)
        finally:
            self.inner.close()

    def __getattr__(self, name: str) -> Any:  # optional extras (fast paths) of the inner backend
        return getattr(self.inner, name)


# --- the composition ---------------------------------------------------------------------------
@dataclass
class Composition:
    """The adapters the daemon runs against, and what :meth:`aclose` must put back."""

    cfg: CoolserveConfig
    adapters: Adapters
    names: dict[str, str]
    world: SimWorld | None = None
    closed: bool = False
    close_errors: list[str] = field(default_factory=list)

    async def aclose(self) -> list[str]:
        """Close serving, cooling (restores its saved setpoints) and GPUs (restores controls).

        Every adapter is closed even when one fails; returns the failures (also logged)."""
        if self.closed:
            return self.close_errors
        self.closed = True
        errors: list[str] = []
        try:
            await self.adapters.serving.close()
        except Exception as e:
            errors.append(f"serving backend: {_one_line(e)}")
        for what, fn in (("cooling unit", self.adapters.cooling.close), ("GPUs", self._gpu_close)):
            try:
                fn()
            except Exception as e:
                errors.append(f"{what}: {_one_line(e)}")
        for e in errors:
            log.error("close: %s", e)
        self.close_errors = errors
        return errors

    def _gpu_close(self) -> None:
        self.adapters.gpu.close()


def _gpu_backend(cfg: CoolserveConfig, world: SimWorld | None) -> GpuBackend:
    name = cfg.gpu.adapter
    factory = _load(GPU_ADAPTERS[name])
    if name == "sim":
        from adapters.gpu.sim import V100_DEFAULT_MHZ

        return factory(world, default_mhz=V100_DEFAULT_MHZ)
    try:
        backend = factory.from_config(cfg.gpu)
    except GpuError as e:  # GpuInitError (no driver/devices), GpuPermissionError, ...
        raise StartupError("gpu.adapter nvml", f"{type(e).__name__}: {_one_line(e)}") from e
    return SessionGpuBackend(backend) if cfg.gpu.restore_on_exit else backend


def _check_gpus(cfg: CoolserveConfig, gpu: GpuBackend) -> None:
    r = cfg.plant.rack
    want = r.n_servers * r.gpus_per_server
    try:
        gpus = gpu.gpus()
        have = len(gpus)
        if have and not gpus[0].supported_graphics_clocks_mhz():
            raise StartupError(f"gpu.adapter {cfg.gpu.adapter}", "GPU 0 lists no graphics clocks")
    except GpuError as e:
        raise StartupError(
            f"gpu.adapter {cfg.gpu.adapter}", f"{type(e).__name__}: {_one_line(e)}"
        ) from e
    if have != want:
        raise StartupError(
            f"gpu.adapter {cfg.gpu.adapter}",
            f"{have} GPUs found but plant.rack is {r.n_servers} servers x "
            f"{r.gpus_per_server} GPUs = {want}; set plant.rack (or gpu.device_indices) to match",
        )
    try:  # start from the driver's default clocks; also proves we may write (root for NVML)
        for g in gpus:
            g.reset_locked_clocks()
    except GpuError as e:
        raise StartupError(
            f"gpu.adapter {cfg.gpu.adapter}", f"{type(e).__name__}: {_one_line(e)}"
        ) from e


def _cooling_unit(cfg: CoolserveConfig, world: SimWorld | None) -> CoolingUnit:
    name = cfg.cooling_unit.adapter
    factory = _load(COOLING_ADAPTERS[name])
    lim = cfg.limits
    if name == "sim":
        return factory(
            world, (lim.supply_min_c, lim.supply_max_c), (lim.airflow_min_m3s, lim.airflow_max_m3s)
        )
    unit = factory(cfg.cooling_unit)
    try:
        unit.probe()  # the unit must answer every point it is read and written on, first
    except CoolingUnitUnreachable as e:
        with contextlib.suppress(Exception):
            unit.close()
        raise StartupError(
            "cooling_unit.adapter modbus",
            f"CoolingUnitUnreachable: {_one_line(e)}; check cooling_unit.host/port and that the "
            "unit's Modbus TCP server is enabled",
        ) from e
    except CoolingUnitError as e:
        with contextlib.suppress(Exception):
            unit.close()
        raise StartupError(
            "cooling_unit.adapter modbus", f"{type(e).__name__}: {_one_line(e)}"
        ) from e
    if cfg.cooling_unit.background_io:
        from adapters.cooling.background import BackgroundCoolingUnit

        return BackgroundCoolingUnit(unit, poll_s=cfg.cooling_unit.poll_s)
    return unit


def _sim_gpu_clock(world: SimWorld) -> Callable[[PoolSpec], float]:
    """The clock of a pool's simulated GPUs now (the first of the pool: the daemon locks a
    pool's GPUs together), so HTTP sim pools on simulated GPUs run at what DVFS sets."""
    return lambda spec: float(world.gpu_clock_mhz[spec.gpu_indices[0] if spec.gpu_indices else 0])


def _sim_gpu_busy(world: SimWorld) -> Callable[[PoolSpec, float], None]:
    """HTTP sim pools on simulated GPUs load the simulated rack: their GPUs' power (and so
    temperatures and cooling) follow whether the pool is running a request."""
    return lambda spec, u: world.set_gpu_utilization(spec.gpu_indices, u)


def _serving(
    cfg: CoolserveConfig, world: SimWorld | None, dry_run: bool, gpu: GpuBackend | None = None
) -> ServingBackend:
    name = cfg.serving.backend
    if dry_run:
        if world is None:
            raise StartupError("serving", "the dry run needs the simulated rack")
        return _load(SERVING_BACKENDS["sim-inprocess"])(world, startup_s=0.0)
    factory = _load(SERVING_BACKENDS[name])
    try:
        policy = "fcfs" if cfg.priority.mode == "fcfs" else "priority"
        if name == "sim":
            sim_gpus = world if cfg.gpu.adapter == "sim" else None  # the rack these pools load
            return factory(
                model=cfg.serving.served_model_name,
                scheduling_policy=policy,
                max_num_seqs=cfg.plant.serving.max_num_seqs,  # as vLLM's and the dry run's
                # on real GPUs the pools keep a fixed clock and load nothing
                clock_of=None if sim_gpus is None else _sim_gpu_clock(sim_gpus),
                busy_to=None if sim_gpus is None else _sim_gpu_busy(sim_gpus),
                host=cfg.serving.host,
                # the ports vLLM pools would take when base_port is set, else free ports
                base_port=(
                    cfg.serving.base_port if "base_port" in cfg.serving.model_fields_set else None
                ),
            )
        # coolserve's job priority needs vLLM's priority scheduling (without it vLLM ignores
        # the priority, or refuses it as its API documents); a policy named in extra_args or
        # launch_command is kept
        # real GPUs: a pool's GPU positions are mapped to their NVML indices for vLLM (a
        # gpu.device_indices subset: position 0 may be device 4)
        devices = None if gpu is None or cfg.gpu.adapter == "sim" else [g.index for g in gpu.gpus()]
        return factory.from_config(cfg.serving, scheduling_policy=policy, device_ids=devices)
    except ServingError as e:
        raise StartupError(f"serving.backend {name}", _one_line(e)) from e


def compose(
    cfg: CoolserveConfig,
    *,
    dry_run: bool = False,
    world_factory: Callable[[CoolserveConfig], SimWorld] = build_world,
) -> Composition:
    """Build the adapters the config names; raises :class:`StartupError` with nothing left open.

    ``dry_run``: every adapter simulated on one SimWorld (serving in-process), whatever the
    config's adapter names say.
    """
    if dry_run:
        cfg = cfg.model_copy(
            update={
                "gpu": cfg.gpu.model_copy(update={"adapter": "sim"}),
                "cooling_unit": cfg.cooling_unit.model_copy(update={"adapter": "sim"}),
            }
        )
    names = {
        "gpu": cfg.gpu.adapter,
        "cooling": cfg.cooling_unit.adapter,
        "serving": "sim-inprocess" if dry_run else cfg.serving.backend,
    }
    need_world = dry_run or "sim" in (cfg.gpu.adapter, cfg.cooling_unit.adapter)
    world = world_factory(cfg) if need_world else None
    opened: list[Callable[[], Any]] = []
    try:
        gpu = _gpu_backend(cfg, world)
        opened.append(gpu.close)
        _check_gpus(cfg, gpu)  # synchronous: a GPU that refuses writes fails the start here
        g = cfg.gpu
        if g.adapter != "sim" and (g.background_writes or g.read_poll_s > 0):
            from adapters.gpu.background import BackgroundGpuBackend

            gpu = BackgroundGpuBackend(
                gpu,
                writes=g.background_writes,
                read_poll_s=g.read_poll_s,
                read_stale_s=g.read_stale_s,
            )
            opened[-1] = gpu.close
        cooling = _cooling_unit(cfg, world)
        opened.append(cooling.close)
        serving = _serving(cfg, world, dry_run, gpu)
    except BaseException:
        for close in reversed(opened):
            try:
                close()
            except Exception as e:  # report, keep closing the others
                log.error("closing after a failed start: %s", _one_line(e))
        raise
    return Composition(cfg, Adapters(gpu, cooling, serving), names, world)
