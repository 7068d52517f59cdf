"""NVML adapter and control session, with ``pynvml`` patched (autospec) — no GPU needed."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import ExitStack
from types import SimpleNamespace
from typing import Any
from unittest import mock

import pynvml
import pytest

from adapters.gpu.base import (
    Gpu,
    GpuError,
    GpuInitError,
    GpuInvalidArgumentError,
    GpuLostError,
    GpuNotSupportedError,
    GpuPermissionError,
    GpuReading,
)
from adapters.gpu.nvml import THROTTLE_MASK, NvmlGpu, NvmlGpuBackend
from adapters.gpu.session import GpuControlSession, GpuRestoreError

V100_MEM = [877]
V100_GFX = [1530 - round(7.5 * k) for k in range(0, 187)]

_PATCHED = [
    "nvmlInit",
    "nvmlShutdown",
    "nvmlDeviceGetCount",
    "nvmlDeviceGetHandleByIndex",
    "nvmlDeviceGetName",
    "nvmlDeviceGetSupportedMemoryClocks",
    "nvmlDeviceGetSupportedGraphicsClocks",
    "nvmlDeviceGetDefaultApplicationsClock",
    "nvmlDeviceGetMaxClockInfo",
    "nvmlDeviceSetGpuLockedClocks",
    "nvmlDeviceResetGpuLockedClocks",
    "nvmlDeviceGetPowerManagementLimit",
    "nvmlDeviceGetPowerManagementLimitConstraints",
    "nvmlDeviceSetPowerManagementLimit",
    "nvmlDeviceGetPowerUsage",
    "nvmlDeviceGetTemperature",
    "nvmlDeviceGetClockInfo",
    "nvmlDeviceGetUtilizationRates",
    "nvmlDeviceGetTotalEnergyConsumption",
    "nvmlDeviceGetCurrentClocksEventReasons",
    "nvmlDeviceGetCurrentClocksThrottleReasons",
]


def err(code: int) -> pynvml.NVMLError:
    return pynvml.NVMLError(code)


@pytest.fixture
def nv() -> Iterator[SimpleNamespace]:
    with ExitStack() as stack:
        m = {n: stack.enter_context(mock.patch(f"pynvml.{n}", autospec=True)) for n in _PATCHED}
        m["nvmlDeviceGetCount"].return_value = 4
        m["nvmlDeviceGetHandleByIndex"].side_effect = lambda i: f"h{i}"
        m["nvmlDeviceGetName"].return_value = "Tesla V100-SXM2-16GB"
        m["nvmlDeviceGetSupportedMemoryClocks"].return_value = V100_MEM
        m["nvmlDeviceGetSupportedGraphicsClocks"].return_value = list(reversed(V100_GFX))
        m["nvmlDeviceGetDefaultApplicationsClock"].return_value = 1312
        m["nvmlDeviceGetMaxClockInfo"].return_value = 1530
        m["nvmlDeviceGetPowerManagementLimit"].return_value = 300_000
        m["nvmlDeviceGetPowerManagementLimitConstraints"].return_value = [150_000, 300_000]
        m["nvmlDeviceGetPowerUsage"].return_value = 123_456
        m["nvmlDeviceGetTemperature"].return_value = 47
        m["nvmlDeviceGetClockInfo"].return_value = 1312
        m["nvmlDeviceGetUtilizationRates"].return_value = SimpleNamespace(gpu=83, memory=40)
        m["nvmlDeviceGetTotalEnergyConsumption"].return_value = 5_000_500
        m["nvmlDeviceGetCurrentClocksEventReasons"].return_value = 0
        yield SimpleNamespace(**m)


def test_backend_opens_selected_devices_and_shuts_down_once(nv: Any) -> None:
    with NvmlGpuBackend(device_indices=[1, 3]) as b:
        gpus = b.gpus()
        assert [g.index for g in gpus] == [1, 3]
        assert isinstance(gpus[0], NvmlGpu) and gpus[0].name() == "Tesla V100-SXM2-16GB"
    nv.nvmlDeviceGetHandleByIndex.assert_has_calls([mock.call(1), mock.call(3)])
    b.close()
    nv.nvmlShutdown.assert_called_once_with()
    assert len(NvmlGpuBackend().gpus()) == 4


def test_backend_from_config_uses_memory_clock(nv: Any) -> None:
    from daemon.config import GpuAdapterConfig

    nv.nvmlDeviceGetSupportedMemoryClocks.return_value = [810, 877]
    cfg = GpuAdapterConfig(adapter="nvml", device_indices=(2,), memory_clock_mhz=810)
    (g,) = NvmlGpuBackend.from_config(cfg).gpus()
    assert g.index == 2 and g.supported_graphics_clocks_mhz()[0] == 1530
    nv.nvmlDeviceGetSupportedGraphicsClocks.assert_called_once_with("h2", 810)


def test_backend_init_failures_are_typed(nv: Any) -> None:
    nv.nvmlInit.side_effect = err(pynvml.NVML_ERROR_DRIVER_NOT_LOADED)
    with pytest.raises(GpuInitError, match="nvidia-smi"):
        NvmlGpuBackend()
    nv.nvmlInit.side_effect = None
    with pytest.raises(GpuInitError, match=r"\[7\] not present: this node has 4 GPUs"):
        NvmlGpuBackend(device_indices=[0, 7])
    nv.nvmlShutdown.assert_called_once_with()  # a failed start still shuts NVML down
    nv.nvmlDeviceGetCount.return_value = 0
    with pytest.raises(GpuInitError, match="no NVIDIA GPUs"):
        NvmlGpuBackend()


def test_supported_clocks_use_highest_memory_clock_and_are_cached(nv: Any) -> None:
    nv.nvmlDeviceGetSupportedMemoryClocks.return_value = [810, 877]
    g = NvmlGpu(0, "h0")
    clocks = g.supported_graphics_clocks_mhz()
    assert clocks[0] == 1530 and clocks[-1] == 135 and len(clocks) == 187
    assert list(clocks) == sorted(clocks, reverse=True)
    nv.nvmlDeviceGetSupportedGraphicsClocks.assert_called_once_with("h0", 877)
    assert g.supported_graphics_clocks_mhz() is clocks
    assert nv.nvmlDeviceGetSupportedGraphicsClocks.call_count == 1
    assert g.supported_graphics_clocks_mhz(810) == clocks
    nv.nvmlDeviceGetSupportedGraphicsClocks.assert_called_with("h0", 810)
    assert g.default_clock_mhz() == 1312 and g.max_clock_mhz() == 1530
    nv.nvmlDeviceGetDefaultApplicationsClock.assert_called_once_with(
        "h0", pynvml.NVML_CLOCK_GRAPHICS
    )


def test_setters_skip_no_op_calls(nv: Any) -> None:
    g = NvmlGpu(2, "h2")
    with pytest.raises(LookupError):
        _ = g.locked_clocks_mhz
    g.set_locked_clocks_mhz(1200, 1200)
    g.set_locked_clocks_mhz(1200, 1200)
    assert nv.nvmlDeviceSetGpuLockedClocks.call_count == 1
    g.set_locked_clocks_mhz(997, 997)
    nv.nvmlDeviceSetGpuLockedClocks.assert_called_with("h2", 997, 997)
    assert nv.nvmlDeviceSetGpuLockedClocks.call_count == 2 and g.locked_clocks_mhz == (997, 997)
    g.reset_locked_clocks()
    g.reset_locked_clocks()
    nv.nvmlDeviceResetGpuLockedClocks.assert_called_once_with("h2")
    assert g.locked_clocks_mhz is None
    # The first reset after start-up is always sent (the state is unknown).
    NvmlGpu(3, "h3").reset_locked_clocks()
    nv.nvmlDeviceResetGpuLockedClocks.assert_called_with("h3")
    assert g.power_limit_w() == 300.0
    g.set_power_limit_w(300.0)
    nv.nvmlDeviceSetPowerManagementLimit.assert_not_called()
    g.set_power_limit_w(250.0)
    g.set_power_limit_w(250.0)
    nv.nvmlDeviceSetPowerManagementLimit.assert_called_once_with("h2", 250_000)
    assert g.power_limit_range_w() == (150.0, 300.0)


def test_bad_lock_range_is_rejected_before_nvml(nv: Any) -> None:
    with pytest.raises(GpuInvalidArgumentError, match="min <= max"):
        NvmlGpu(0, "h0").set_locked_clocks_mhz(1500, 1000)
    nv.nvmlDeviceSetGpuLockedClocks.assert_not_called()


def test_permission_error_tells_user_what_to_do(nv: Any) -> None:
    nv.nvmlDeviceSetGpuLockedClocks.side_effect = err(pynvml.NVML_ERROR_NO_PERMISSION)
    g = NvmlGpu(0, "h0")
    with pytest.raises(GpuPermissionError) as ei:
        g.set_locked_clocks_mhz(1200, 1200)
    msg = str(ei.value)
    assert "root" in msg and "persistence mode" in msg and "nvidia-smi -pm 1" in msg
    assert "GPU 0" in msg and isinstance(ei.value.__cause__, pynvml.NVMLError)
    nv.nvmlDeviceSetGpuLockedClocks.side_effect = None
    g.set_locked_clocks_mhz(1200, 1200)  # the failed write did not count as applied
    assert nv.nvmlDeviceSetGpuLockedClocks.call_count == 2


@pytest.mark.parametrize(
    ("code", "exc", "text"),
    [
        (pynvml.NVML_ERROR_NOT_SUPPORTED, GpuNotSupportedError, "not supported"),
        (pynvml.NVML_ERROR_INVALID_ARGUMENT, GpuInvalidArgumentError, "SUPPORTED_CLOCKS"),
        (pynvml.NVML_ERROR_GPU_IS_LOST, GpuLostError, "fell off the bus"),
        (pynvml.NVML_ERROR_UNINITIALIZED, GpuInitError, "driver"),
        (pynvml.NVML_ERROR_UNKNOWN, GpuError, "failed"),
    ],
)
def test_nvml_errors_map_to_typed_exceptions(nv: Any, code: int, exc: type, text: str) -> None:
    nv.nvmlDeviceSetGpuLockedClocks.side_effect = err(code)
    with pytest.raises(exc, match=text):
        NvmlGpu(1, "h1").set_locked_clocks_mhz(1000, 1000)
    nv.nvmlDeviceGetPowerUsage.side_effect = err(code)
    with pytest.raises(exc):
        NvmlGpu(1, "h1").read()


def test_read_converts_units_and_reports_throttling(nv: Any) -> None:
    g = NvmlGpu(0, "h0")
    r = g.read()
    assert r == GpuReading(
        index=0,
        power_w=123.456,
        temperature_c=47.0,
        graphics_clock_mhz=1312,
        utilization_frac=0.83,
        energy_j=5000.5,
        throttled=False,
    )
    nv.nvmlDeviceGetTemperature.assert_called_once_with("h0", pynvml.NVML_TEMPERATURE_GPU)
    nv.nvmlDeviceGetCurrentClocksEventReasons.return_value = pynvml.nvmlClocksEventReasonGpuIdle
    assert not g.read().throttled  # idle is not a slowdown
    nv.nvmlDeviceGetCurrentClocksEventReasons.return_value = (
        pynvml.nvmlClocksEventReasonSwThermalSlowdown | pynvml.nvmlClocksEventReasonGpuIdle
    )
    assert g.read().throttled
    assert NvmlGpu.reason_names(g.clock_event_reasons()) == ("sw_thermal_slowdown", "gpu_idle")
    assert THROTTLE_MASK & pynvml.nvmlClocksEventReasonSwPowerCap
    assert THROTTLE_MASK & pynvml.nvmlClocksEventReasonHwPowerBrakeSlowdown
    assert not THROTTLE_MASK & pynvml.nvmlClocksEventReasonApplicationsClocksSetting


def test_read_falls_back_on_old_drivers(nv: Any) -> None:
    nv.nvmlDeviceGetCurrentClocksEventReasons.side_effect = err(
        pynvml.NVML_ERROR_FUNCTION_NOT_FOUND
    )
    nv.nvmlDeviceGetCurrentClocksThrottleReasons.return_value = (
        pynvml.nvmlClocksThrottleReasonHwSlowdown
    )
    nv.nvmlDeviceGetTotalEnergyConsumption.side_effect = err(pynvml.NVML_ERROR_NOT_SUPPORTED)
    r = NvmlGpu(0, "h0").read()
    assert r.throttled and math.isnan(r.energy_j)
    nv.nvmlDeviceGetCurrentClocksThrottleReasons.assert_called_once_with("h0")


# --- control session ----------------------------------------------------------------------


def test_session_restores_every_control_even_if_one_fails(nv: Any) -> None:
    def reset(handle: str) -> None:
        if handle == "h1":
            raise err(pynvml.NVML_ERROR_GPU_IS_LOST)

    nv.nvmlDeviceResetGpuLockedClocks.side_effect = reset
    gpus = [NvmlGpu(i, f"h{i}") for i in range(3)]
    s = GpuControlSession(gpus)
    for i in range(3):
        s.set_locked_clocks_mhz(i, 1200, 1200)
    s.set_power_limit_w(0, 200.0)
    s.set_power_limit_w(0, 180.0)  # saved once, before the first write
    assert s.saved[(0, "power_limit")] == 300.0
    assert nv.nvmlDeviceGetPowerManagementLimit.call_count == 1
    failures = s.close()
    assert [(f.gpu_index, f.control) for f in failures] == [(1, "locked_clocks")]
    assert isinstance(failures[0].error, GpuLostError)
    assert [c.args[0] for c in nv.nvmlDeviceResetGpuLockedClocks.call_args_list] == [
        "h2",
        "h1",
        "h0",
    ]
    nv.nvmlDeviceSetPowerManagementLimit.assert_called_with("h0", 300_000)
    assert s.close() == () and s.closed
    with pytest.raises(GpuError, match="closed"):
        s.set_locked_clocks_mhz(0, 1000, 1000)


def test_session_context_manager_restores_on_exception(nv: Any) -> None:
    gpus = [NvmlGpu(i, f"h{i}") for i in range(2)]
    with pytest.raises(RuntimeError, match="boom"), GpuControlSession(gpus) as s:
        s.set_locked_clocks_mhz(0, 997, 997)
        s.set_locked_clocks_mhz(1, 1530, 1530)
        raise RuntimeError("boom")
    assert nv.nvmlDeviceResetGpuLockedClocks.call_count == 2


def test_session_reports_all_failures_at_exit(nv: Any) -> None:
    nv.nvmlDeviceResetGpuLockedClocks.side_effect = err(pynvml.NVML_ERROR_NO_PERMISSION)
    gpus = [NvmlGpu(i, f"h{i}") for i in range(2)]
    with pytest.raises(GpuRestoreError) as ei, GpuControlSession(gpus) as s:
        s.set_locked_clocks_mhz(0, 997, 997)
        s.set_locked_clocks_mhz(1, 997, 997)
    assert {f.gpu_index for f in ei.value.failures} == {0, 1}
    assert "nvidia-smi -rgc" in str(ei.value)
    # With an exception in flight, the original propagates and carries the failures as a note.
    with pytest.raises(KeyError) as ki, GpuControlSession([NvmlGpu(0, "h0")]) as s:
        s.set_locked_clocks_mhz(0, 997, 997)
        raise KeyError("x")
    assert any("could not restore 1 GPU control" in n for n in ki.value.__notes__)


def test_rejected_first_write_needs_no_restore(nv: Any) -> None:
    nv.nvmlDeviceSetGpuLockedClocks.side_effect = err(pynvml.NVML_ERROR_NO_PERMISSION)
    s = GpuControlSession([NvmlGpu(0, "h0")])
    with pytest.raises(GpuPermissionError):
        s.set_locked_clocks_mhz(0, 1200, 1200)
    assert s.saved == {} and s.close() == ()
    nv.nvmlDeviceResetGpuLockedClocks.assert_not_called()


class _PlainGpu(Gpu):
    """A minimal adapter (no power limit, no lock bookkeeping)."""

    def __init__(self, index: int) -> None:
        self.index = index
        self.calls: list[tuple] = []

    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        return (1530, 135)

    def default_clock_mhz(self) -> int:
        return 1312

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        self.calls.append(("lock", min_mhz, max_mhz))

    def reset_locked_clocks(self) -> None:
        self.calls.append(("reset",))

    def read(self) -> GpuReading:
        raise NotImplementedError


def test_session_with_any_adapter() -> None:
    g = _PlainGpu(5)
    with GpuControlSession([g]) as s:
        s.set_locked_clocks_mhz(5, 1000, 1000)
        with pytest.raises(GpuNotSupportedError):
            s.set_power_limit_w(5, 200.0)
        with pytest.raises(KeyError, match="not in this session"):
            s.set_locked_clocks_mhz(6, 1000, 1000)
    assert g.calls == [("lock", 1000, 1000), ("reset",)]
    with pytest.raises(ValueError, match="twice"):
        GpuControlSession([g, g])


def test_session_restores_a_lock_the_adapter_knew(nv: Any) -> None:
    g = NvmlGpu(0, "h0")
    g.set_locked_clocks_mhz(1312, 1312)  # applied before the session (known state)
    with GpuControlSession([g]) as s:
        s.set_locked_clocks_mhz(0, 997, 997)
    nv.nvmlDeviceSetGpuLockedClocks.assert_called_with("h0", 1312, 1312)
    nv.nvmlDeviceResetGpuLockedClocks.assert_not_called()


def test_a_memory_clock_the_device_lacks_is_named_with_the_supported_ones(nv: Any) -> None:
    """NVML only says Not Found (error 6) for gpu.memory_clock_mhz 876 on a V100 (877)."""
    g = NvmlGpu(0, "h0", memory_clock_mhz=876)
    with pytest.raises(GpuInvalidArgumentError, match=r"memory_clock_mhz 876 .* supported: 877"):
        g.supported_graphics_clocks_mhz()
    nv.nvmlDeviceGetSupportedGraphicsClocks.assert_not_called()


def test_error_hints_fit_the_operation(nv: Any) -> None:
    nv.nvmlDeviceSetPowerManagementLimit.side_effect = err(pynvml.NVML_ERROR_INVALID_ARGUMENT)
    with pytest.raises(GpuInvalidArgumentError, match="POWER") as e:
        NvmlGpu(1, "h1").set_power_limit_w(100.0)
    assert "SUPPORTED_CLOCKS" not in str(e.value)
    nv.nvmlDeviceGetTotalEnergyConsumption.side_effect = err(pynvml.NVML_ERROR_GPU_IS_LOST)
    nv.nvmlDeviceGetPowerUsage.side_effect = err(pynvml.NVML_ERROR_NOT_SUPPORTED)
    with pytest.raises(GpuNotSupportedError) as e:
        NvmlGpu(1, "h1").read()
    assert "Volta" not in str(e.value)  # a power reading, not locked clocks
