"""Composition root: adapters picked by name, probed, and nothing left open when one fails."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path
from typing import ClassVar

import pynvml
import pytest

import daemon.compose as compose_mod
from adapters.gpu.background import BackgroundGpuBackend
from adapters.gpu.base import Gpu, GpuBackend, GpuReading
from adapters.gpu.sim import SimGpuBackend
from daemon.cli import main
from daemon.compose import (
    Composition,
    SessionGpuBackend,
    StartupError,
    compose,
)
from daemon.config import config_from_mapping

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"plant": {"rack": {"n_servers": 2}}, "sizing": {"min_servers": 1}}


def _cfg(**sections):
    data = {**SMALL, **sections}
    return config_from_mapping(data)


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens here now: connections are refused at once
    return port


class FakeGpu(Gpu):
    def __init__(self, index: int) -> None:
        self.index = index
        self.locked: tuple[int, int] | None = None
        self.resets = 0

    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        return (1530, 1312, 135)

    def default_clock_mhz(self) -> int:
        return 1312

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        self.locked = (min_mhz, max_mhz)

    def reset_locked_clocks(self) -> None:
        self.locked = None
        self.resets += 1

    def read(self) -> GpuReading:
        return GpuReading(self.index, 100.0, 40.0, 1312, 0.0, 0.0, False)


class FakeNvml(GpuBackend):
    instances: ClassVar[list[FakeNvml]] = []

    def __init__(self, n: int) -> None:
        self._gpus = [FakeGpu(i) for i in range(n)]
        self.closed = False
        FakeNvml.instances.append(self)

    @classmethod
    def from_config(cls, cfg) -> FakeNvml:
        return cls(16)

    def gpus(self) -> list[Gpu]:
        return list(self._gpus)

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def fake_nvml(monkeypatch):
    FakeNvml.instances = []
    real = compose_mod._load

    def load(spec: str):
        return FakeNvml if spec == compose_mod.GPU_ADAPTERS["nvml"] else real(spec)

    monkeypatch.setattr(compose_mod, "_load", load)
    return FakeNvml


def test_sim_composition_shares_one_world():
    comp = compose(_cfg())
    assert comp.names == {"gpu": "sim", "cooling": "sim", "serving": "sim"}
    assert isinstance(comp.adapters.gpu, SimGpuBackend)
    assert len(comp.adapters.gpu.gpus()) == 16
    comp.adapters.cooling.write_setpoints(20.0, 2.0)
    assert comp.world is not None and comp.world.supply_c == 20.0
    comp.adapters.gpu.gpus()[3].set_locked_clocks_mhz(135, 135)
    assert comp.world.gpu_clock_mhz[3] == 135
    assert asyncio.run(comp.aclose()) == []


def test_dry_run_forces_sim_adapters_and_inprocess_serving():
    cfg = _cfg(gpu={"adapter": "nvml"}, cooling_unit={"adapter": "modbus"})
    comp = compose(cfg, dry_run=True)
    assert comp.names == {"gpu": "sim", "cooling": "sim", "serving": "sim-inprocess"}
    assert comp.cfg.gpu.adapter == "sim"
    assert type(comp.adapters.serving).__name__ == "SimServingBackend"
    asyncio.run(comp.aclose())


def test_nvml_without_driver_is_one_line_gpu_init_error(monkeypatch):
    def no_driver():
        raise pynvml.NVMLError(pynvml.NVML_ERROR_LIBRARY_NOT_FOUND)

    monkeypatch.setattr(pynvml, "nvmlInit", no_driver)
    with pytest.raises(StartupError) as e:
        compose(_cfg(gpu={"adapter": "nvml"}))
    msg = str(e.value)
    assert msg.startswith("gpu.adapter nvml: GpuInitError: NVML could not start")
    assert "gpu.adapter: sim" in msg and "\n" not in msg


def test_nvml_gpu_count_must_match_rack(fake_nvml):
    with pytest.raises(StartupError, match=r"16 GPUs found but plant.rack is 1 servers x 8"):
        compose(
            config_from_mapping({"plant": {"rack": {"n_servers": 1}}, "gpu": {"adapter": "nvml"}})
        )
    assert fake_nvml.instances[-1].closed  # opened, then closed again


def test_unreachable_modbus_unit_closes_gpus_first(fake_nvml):
    cfg = _cfg(
        gpu={"adapter": "nvml"},
        cooling_unit={"adapter": "modbus", "port": _closed_port(), "timeout_s": 0.5, "retries": 0},
    )
    with pytest.raises(StartupError) as e:
        compose(cfg)
    msg = str(e.value)
    assert msg.startswith("cooling_unit.adapter modbus: CoolingUnitUnreachable: cooling unit 127.")
    assert "cannot connect" in msg and "\n" not in msg
    backend = fake_nvml.instances[-1]
    assert backend.closed, "the GPU backend opened before the cooling unit must be closed again"
    assert all(g.locked is None for g in backend._gpus)  # nothing locked


def test_nvml_writes_go_through_the_restoring_session(fake_nvml):
    comp = compose(_cfg(gpu={"adapter": "nvml", "background_writes": False, "read_poll_s": 0}))
    gpu = comp.adapters.gpu
    assert isinstance(gpu, SessionGpuBackend)
    gpu.gpus()[5].set_locked_clocks_mhz(1312, 1312)
    inner = fake_nvml.instances[-1]._gpus[5]
    assert inner.locked == (1312, 1312)
    asyncio.run(comp.aclose())
    assert inner.locked is None and inner.resets == 2  # start-up reset, then the restore
    assert fake_nvml.instances[-1].closed


def test_nvml_writes_run_off_the_loop_and_are_applied_and_restored_at_close(fake_nvml):
    comp = compose(_cfg(gpu={"adapter": "nvml"}))  # background_writes: the default
    gpu = comp.adapters.gpu
    assert isinstance(gpu, BackgroundGpuBackend) and isinstance(gpu.inner, SessionGpuBackend)
    inner = fake_nvml.instances[-1]._gpus[5]
    assert inner.resets == 1  # the start-up permission probe ran synchronously, unwrapped
    gpu.gpus()[5].set_locked_clocks_mhz(1312, 1312)
    assert gpu.writer.drain(5.0) and inner.locked == (1312, 1312)
    gpu.gpus()[5].set_locked_clocks_mhz(1530, 1530)  # queued; close applies it, then restores
    assert gpu.poller is not None and gpu.gpus()[5].read().temperature_c == 40.0  # polled
    asyncio.run(comp.aclose())
    assert inner.locked is None and inner.resets == 2
    assert fake_nvml.instances[-1].closed


def test_nvml_reads_alone_can_be_polled_with_writes_in_place(fake_nvml):
    comp = compose(_cfg(gpu={"adapter": "nvml", "background_writes": False, "read_poll_s": 0.5}))
    gpu = comp.adapters.gpu
    assert isinstance(gpu, BackgroundGpuBackend) and gpu.writer is None
    assert gpu.poller is not None and gpu.poller.poll_s == 0.5
    gpu.gpus()[2].set_locked_clocks_mhz(1312, 1312)  # applied at once, on this thread
    assert fake_nvml.instances[-1]._gpus[2].locked == (1312, 1312)
    asyncio.run(comp.aclose())
    assert fake_nvml.instances[-1]._gpus[2].locked is None


def test_restore_on_exit_false_uses_the_bare_backend(fake_nvml):
    cfg = _cfg(
        gpu={
            "adapter": "nvml",
            "restore_on_exit": False,
            "background_writes": False,
            "read_poll_s": 0,
        }
    )
    comp = compose(cfg)
    assert isinstance(comp.adapters.gpu, FakeNvml)
    asyncio.run(comp.aclose())


def test_aclose_closes_every_adapter_even_when_one_fails():
    comp = compose(_cfg())
    calls = []

    def bad_close():
        calls.append("cooling")
        raise RuntimeError("unit went away")

    comp.adapters.cooling.close = bad_close  # type: ignore[method-assign]
    gpu_close = comp.adapters.gpu.close

    def gpu_closed():
        calls.append("gpu")
        gpu_close()

    comp.adapters.gpu.close = gpu_closed  # type: ignore[method-assign]
    errors = asyncio.run(comp.aclose())
    assert calls == ["cooling", "gpu"]
    assert errors == ["cooling unit: unit went away"]
    assert asyncio.run(comp.aclose()) == errors  # idempotent
    assert isinstance(comp, Composition)


# --- the CLI's start-up failures: one line, exit 2, nothing started -------------------------
def test_run_with_invalid_config_exits_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("limits:\n  supply_min_c: 50\n")
    assert main(["--config", str(bad), "run", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "invalid configuration" in err and "limits.supply_min_c" in err


def test_run_without_nvml_exits_2_with_one_line(tmp_path, capsys, monkeypatch):
    def no_driver():
        raise pynvml.NVMLError(pynvml.NVML_ERROR_DRIVER_NOT_LOADED)

    monkeypatch.setattr(pynvml, "nvmlInit", no_driver)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("gpu:\n  adapter: nvml\n")
    assert main(["--config", str(cfg), "run", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("coolserve: error: gpu.adapter nvml: GpuInitError")


def test_run_with_unreachable_cooling_unit_exits_2(tmp_path, capsys):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "plant: {rack: {n_servers: 2}}\n"
        f"cooling_unit: {{adapter: modbus, port: {_closed_port()}, timeout_s: 0.5, retries: 0}}\n"
    )
    assert main(["--config", str(cfg), "run", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(
        "coolserve: error: cooling_unit.adapter modbus: CoolingUnitUnreachable"
    )


def test_run_with_busy_api_port_exits_2(capsys):
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        assert main(["run", "--host", "127.0.0.1", "--port", str(s.getsockname()[1])]) == 2
    finally:
        s.close()
    assert "api: cannot listen on 127.0.0.1" in capsys.readouterr().err


def test_example_deploy_config_is_valid():
    from daemon.config import load_config

    cfg = load_config(ROOT / "deploy" / "coolserve.yaml", environ={})
    assert cfg.gpu.adapter == "nvml" and cfg.cooling_unit.adapter == "modbus"
    assert cfg.serving.backend == "vllm"
    n = cfg.plant.rack.n_servers * cfg.plant.rack.gpus_per_server
    assert n == 8


def test_nvml_without_permission_fails_at_start(fake_nvml, monkeypatch):
    from adapters.gpu.base import GpuPermissionError

    def denied(self):
        raise GpuPermissionError(
            f"GPU {self.index}: resetting locked clocks needs root (NVML_ERROR_NO_PERMISSION)"
        )

    monkeypatch.setattr(FakeGpu, "reset_locked_clocks", denied)
    with pytest.raises(StartupError) as e:
        compose(_cfg(gpu={"adapter": "nvml"}))
    assert str(e.value).startswith(
        "gpu.adapter nvml: GpuPermissionError: GPU 0: resetting locked clocks needs root"
    )
    assert fake_nvml.instances[-1].closed


def test_vllm_pools_get_the_nvml_indices_of_the_daemons_gpus(fake_nvml, monkeypatch, tmp_path):
    """A gpu.device_indices subset: the daemon's GPU positions map to NVML devices 8-23."""

    def shifted(cls, cfg) -> FakeNvml:
        be = cls(16)
        for g in be._gpus:
            g.index += 8
        return be

    monkeypatch.setattr(FakeNvml, "from_config", classmethod(shifted))
    cfg = _cfg(
        gpu={"adapter": "nvml", "background_writes": False, "read_poll_s": 0},
        serving={"backend": "vllm", "log_dir": str(tmp_path)},
    )
    comp = compose(cfg)
    try:
        assert comp.adapters.serving.device_ids == tuple(range(8, 24))
    finally:
        asyncio.run(comp.aclose())
