"""GPU clock writes on a worker thread: the caller never waits for the device, the newest write
per GPU wins, a refused write is raised by the next write to that GPU, close applies the rest.
GPU readings polled on another thread: the caller gets the newest, typed failures, and a stale
reading is a failure."""

from __future__ import annotations

import threading
import time

import pytest

from adapters.gpu.background import BackgroundGpuBackend, ClockWriter, ReadingPoller
from adapters.gpu.base import Gpu, GpuBackend, GpuError, GpuPermissionError, GpuReading


class SlowGpu(Gpu):
    """Each write takes ``write_s``; ``gate`` (if set) holds writes until it opens."""

    def __init__(self, index: int, write_s: float = 0.0, gate: threading.Event | None = None):
        self.index = index
        self.write_s = write_s
        self.gate = gate
        self.writes: list[tuple[int, int] | None] = []
        self.refuse = False

    def supported_graphics_clocks_mhz(self) -> tuple[int, ...]:
        return (1530, 1312, 997)

    def default_clock_mhz(self) -> int:
        return 1312

    def _write(self, value: tuple[int, int] | None) -> None:
        if self.gate is not None:
            self.gate.wait(10)
        time.sleep(self.write_s)
        if self.refuse:
            raise GpuPermissionError(f"GPU {self.index}: no permission to set clocks")
        self.writes.append(value)

    def set_locked_clocks_mhz(self, min_mhz: int, max_mhz: int) -> None:
        self._write((min_mhz, max_mhz))

    def reset_locked_clocks(self) -> None:
        self._write(None)

    def read(self) -> GpuReading:
        return GpuReading(self.index, 100.0, 40.0, 1312, 0.0, 0.0, False)


class ReadGpu(SlowGpu):
    """Records which thread read it; its temperature is the number of reads so far."""

    def __init__(self, index: int) -> None:
        super().__init__(index)
        self.readers: list[int] = []
        self.fail: GpuError | Exception | None = None

    def read(self) -> GpuReading:
        self.readers.append(threading.get_ident())
        if self.fail is not None:
            raise self.fail
        return GpuReading(self.index, 100.0, float(len(self.readers)), 1312, 0.0, 0.0, False)


class Backend(GpuBackend):
    def __init__(self, gpus: list[Gpu]) -> None:
        self._gpus = gpus
        self.closed_after: list[list] = []

    def gpus(self) -> list[Gpu]:
        return self._gpus

    def close(self) -> None:  # records what each GPU had applied when the backend closed
        self.closed_after = [list(g.writes) for g in self._gpus]  # type: ignore[attr-defined]

    def temperatures_c(self) -> list[float]:
        return [40.0] * len(self._gpus)


def test_a_write_returns_before_the_device_has_applied_it() -> None:
    gpus = [SlowGpu(i, write_s=0.2) for i in range(8)]
    be = BackgroundGpuBackend(Backend(gpus))
    t0 = time.perf_counter()
    for g in be.gpus():  # a TP8 pool's clock: eight device calls
        g.set_locked_clocks_mhz(997, 997)
    assert time.perf_counter() - t0 < 0.1  # 1.6 s of device time, not waited for
    assert be.writer.drain(10.0)
    assert all(g.writes == [(997, 997)] for g in gpus)
    assert be.temperatures_c() == [40.0] * 8  # the backend's fast paths pass through
    be.close()


def test_the_newest_write_per_gpu_wins_and_none_is_reordered() -> None:
    gate = threading.Event()
    g0, g1 = SlowGpu(0, gate=gate), SlowGpu(1, gate=gate)
    be = BackgroundGpuBackend(Backend([g0, g1]))
    a, b = be.gpus()
    a.set_locked_clocks_mhz(997, 997)  # the worker takes it and waits at the gate
    time.sleep(0.05)
    a.set_locked_clocks_mhz(1200, 1200)  # pending: replaced by the next one
    b.set_locked_clocks_mhz(1312, 1312)
    a.reset_locked_clocks()
    gate.set()
    assert be.writer.drain(10.0)
    assert g0.writes == [(997, 997), None]  # 1200 never applied, nothing after the reset
    assert g1.writes == [(1312, 1312)]
    be.close()


def test_a_refused_write_is_raised_by_the_next_write_to_that_gpu() -> None:
    g = SlowGpu(3)
    g.refuse = True
    be = BackgroundGpuBackend(Backend([g]))
    (bg,) = be.gpus()
    bg.set_locked_clocks_mhz(997, 997)  # accepted for the worker; the device refuses it
    assert be.writer.drain(10.0)
    g.refuse = False
    with pytest.raises(GpuPermissionError, match="no permission"):
        bg.set_locked_clocks_mhz(1312, 1312)  # still queued and applied
    assert be.writer.drain(10.0) and g.writes == [(1312, 1312)]
    bg.set_locked_clocks_mhz(997, 997)  # the error was reported once
    be.close()


def test_close_applies_every_queued_write_before_the_inner_backend_closes() -> None:
    gpus = [SlowGpu(i, write_s=0.02) for i in range(4)]
    inner = Backend(gpus)
    be = BackgroundGpuBackend(inner)
    for g in be.gpus():
        g.reset_locked_clocks()  # the fail-safe writes at stop
    be.close()
    assert inner.closed_after == [[None]] * 4
    with pytest.raises(Exception, match="closed"):
        be.gpus()[0].set_locked_clocks_mhz(997, 997)


def test_a_write_that_raises_an_untyped_error_comes_back_typed() -> None:
    w = ClockWriter()

    def boom() -> None:
        raise RuntimeError("driver went away")

    w.submit(0, boom)
    assert w.drain(5.0)
    with pytest.raises(GpuError, match="driver went away"):
        w.submit(0, lambda: None)
    w.close()


def test_reads_come_from_the_poller_thread_never_the_callers() -> None:
    gpus = [ReadGpu(i) for i in range(8)]
    be = BackgroundGpuBackend(Backend(gpus), read_poll_s=0.02)
    me = threading.get_ident()
    first = [g.read().temperature_c for g in be.gpus()]  # the constructor's round
    assert first == [1.0] * 8
    time.sleep(0.2)
    later = [g.read().temperature_c for g in be.gpus()]
    assert all(t > 1.0 for t in later)  # newer rounds, taken by the poller
    be.close()
    assert all(set(g.readers[1:]) and me not in g.readers[1:] for g in gpus)
    n = len(gpus[0].readers)
    time.sleep(0.1)
    assert len(gpus[0].readers) == n  # the poller stopped at close


def test_a_failed_poll_is_raised_typed_until_the_next_good_read() -> None:
    g = ReadGpu(4)
    t = [0.0]
    p = ReadingPoller([g], poll_s=1.0, stale_s=5.0, clock=lambda: t[0])
    g.fail = GpuPermissionError("GPU 4: reading power: no permission")
    p.poll_once()
    with pytest.raises(GpuPermissionError, match="no permission"):
        p.latest(4)
    g.fail = RuntimeError("driver went away")  # not the adapter's error: comes back typed
    p.poll_once()
    with pytest.raises(GpuError, match="driver went away"):
        p.latest(4)
    g.fail = None
    p.poll_once()
    assert p.latest(4).temperature_c == 4.0
    p.close()


def test_a_stale_reading_is_failed_telemetry() -> None:
    g = ReadGpu(0)
    t = [100.0]
    p = ReadingPoller([g], poll_s=1.0, stale_s=5.0, clock=lambda: t[0])
    p.close()  # no more rounds: the driver "hangs"
    t[0] = 104.9
    assert p.latest(0).temperature_c == 1.0
    t[0] = 105.1
    with pytest.raises(GpuError, match=r"5\.1 s old .*not answering"):
        p.latest(0)


def test_the_poller_refuses_a_stale_limit_below_its_period() -> None:
    with pytest.raises(ValueError, match="poll_s < stale_s"):
        ReadingPoller([ReadGpu(0)], poll_s=2.0, stale_s=2.0)


def test_config_refuses_a_stale_limit_below_the_poll_period() -> None:
    from daemon.config import ConfigError, config_from_mapping

    with pytest.raises(ConfigError, match="read_stale_s"):
        config_from_mapping({"gpu": {"read_poll_s": 5, "read_stale_s": 5}})
    assert config_from_mapping({"gpu": {"read_poll_s": 0, "read_stale_s": 1}}).gpu.read_poll_s == 0


def test_settle_applies_the_queued_writes_and_refreshes_the_readings() -> None:
    g = ReadGpu(0)
    g.write_s = 0.1
    be = BackgroundGpuBackend(Backend([g]), read_poll_s=30.0, read_stale_s=60.0)
    (bg,) = be.gpus()
    bg.reset_locked_clocks()  # queued on the writer
    assert bg.read().temperature_c == 1.0  # the constructor's round; the next is 30 s away
    assert be.settle(5.0)
    assert g.writes == [None] and bg.read().temperature_c == 2.0
    be.close()


def test_close_raises_when_the_fail_safe_reset_was_refused() -> None:
    g = SlowGpu(2)
    be = BackgroundGpuBackend(Backend([g]))
    g.refuse = True
    be.gpus()[0].reset_locked_clocks()  # the fail-safe write at stop, refused by the device
    with pytest.raises(GpuError, match="^GPU 2: no permission to set clocks$"):
        be.close()


def test_a_stored_failure_is_raised_afresh_each_time() -> None:
    import traceback

    g = ReadGpu(0)
    p = ReadingPoller([g], poll_s=60.0, stale_s=120.0)
    g.fail = GpuPermissionError("GPU 0: reading power: no permission")
    p.poll_once()
    depths = []
    for _ in range(50):
        try:
            p.latest(0)
        except GpuPermissionError as e:
            depths.append(len(traceback.extract_tb(e.__traceback__)))
    assert len(set(depths)) == 1  # re-raising one object grew its traceback by a frame a read
    p.close()


def test_a_round_waits_for_the_one_in_progress_and_gives_up_after_its_timeout() -> None:
    gate = threading.Event()

    class Hanging(ReadGpu):
        def read(self) -> GpuReading:
            if self.readers:  # the first (constructor's) round passes, later ones hang
                gate.wait(10)
            return super().read()

    g = Hanging(0)
    p = ReadingPoller([g], poll_s=0.01, stale_s=60.0)
    time.sleep(0.1)  # the poller's round is now stuck in the driver call
    assert p.poll_once(timeout_s=0.2) is False
    gate.set()
    assert p.poll_once(timeout_s=5.0) is True
    p.close()


def test_close_reports_a_refused_reset_and_a_failed_restore_together() -> None:
    class RestoreFails(Backend):
        def close(self) -> None:
            super().close()
            raise GpuError("could not restore GPU 2 clocks; reset by hand: nvidia-smi -rgc")

    g = SlowGpu(2)
    inner = RestoreFails([g])
    be = BackgroundGpuBackend(inner)
    g.refuse = True
    be.gpus()[0].reset_locked_clocks()
    with pytest.raises(GpuError) as e:
        be.close()
    assert "no permission to set clocks" in str(e.value) and "nvidia-smi -rgc" in str(e.value)
    assert inner.closed_after == [[]]  # the inner backend was closed all the same
