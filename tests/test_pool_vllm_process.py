"""VllmProcessBackend supervision, driven by a stand-in server (``coolserve sim-pool``)."""

from __future__ import annotations

import asyncio
import os
import signal
import sys

import aiohttp
import pytest

from adapters.serving.base import PoolSpec, PoolState, ServingError
from adapters.serving.pool_manager import PoolManager
from adapters.serving.vllm_process import VllmProcessBackend, _Pool
from daemon.proxy import DispatchRouter
from tests.ports import free_base_port

SIM = (sys.executable, "-m", "daemon", "sim-pool", "--host", "{host}", "--port", "{port}")
SIM_ARGS = ("--timing", "fixed", "--token-ms", "0", "--model", "{served_model_name}")


def backend(tmp_path, command=SIM, **kw) -> VllmProcessBackend:
    args = dict(
        model="m",
        served_model_name="tiny",
        launch_command=command,
        extra_args=SIM_ARGS if command is SIM else (),
        append_standard_args=False,
        base_port=free_base_port(),
        log_dir=tmp_path / "logs",
        health_timeout_s=30.0,
        health_interval_s=0.2,
        restart_backoff_s=0.05,
        max_restarts=2,
        stop_timeout_s=5.0,
    )
    args.update(kw)
    return VllmProcessBackend(**args)


def test_command_env_and_placeholders(tmp_path):
    be = VllmProcessBackend(
        model="/models/llama",
        served_model_name="llama",
        launch_command=("docker", "run", "--gpus", "device={gpus}", "-p", "{port}:{port}", "img"),
        extra_args=("--seed", "0"),
        env={"A": "1"},
        env_by_tp={2: {"VLLM_CPU_OMP_THREADS_BIND": "0|1", "POOL": "{pool_id}"}},
        base_port=9000,
        log_dir=tmp_path,
    )
    p = _Pool(PoolSpec("p1", 2, (4, 5)), 9003, 3, None, tmp_path / "p1.log")  # type: ignore[arg-type]
    cmd = be.command_for(p)
    assert cmd[:7] == ["docker", "run", "--gpus", "device=4,5", "-p", "9003:9003", "img"]
    assert cmd[7:] == [
        "--model", "/models/llama", "--served-model-name", "llama", "--host", "127.0.0.1",
        "--port", "9003", "--tensor-parallel-size", "2", "--seed", "0",
    ]  # fmt: skip
    env = be.env_for(p)
    assert env["CUDA_VISIBLE_DEVICES"] == "4,5" and env["A"] == "1"
    assert env["VLLM_CPU_OMP_THREADS_BIND"] == "0|1" and env["POOL"] == "p1"
    bad = VllmProcessBackend(
        model="m", served_model_name="n", launch_command=("x", "{nope}"), log_dir=tmp_path
    )
    with pytest.raises(ServingError, match="placeholder"):
        bad.command_for(p)


def test_a_device_subset_runs_vllm_on_the_gpus_the_daemon_clocks(tmp_path):
    """gpu.device_indices [4, 5, 6, 7]: the daemon's GPU positions 0-3 are devices 4-7, and a
    pool on positions (0, 1) must get CUDA devices 4,5 (it got 0,1: vLLM on idle GPUs while
    DVFS set the clocks of others)."""
    be = VllmProcessBackend(
        model="m",
        served_model_name="n",
        launch_command=("serve", "--gpus", "{gpus}"),
        append_standard_args=False,
        log_dir=tmp_path,
        device_ids=(4, 5, 6, 7),
    )
    p = _Pool(PoolSpec("p", 2, (0, 1)), 9000, 0, None, tmp_path / "p.log")  # type: ignore[arg-type]
    env = be.env_for(p)
    assert env["CUDA_VISIBLE_DEVICES"] == "4,5" and env["CUDA_DEVICE_ORDER"] == "PCI_BUS_ID"
    assert be.command_for(p) == ["serve", "--gpus", "4,5"]
    beyond = _Pool(PoolSpec("q", 2, (4, 5)), 9001, 1, None, tmp_path / "q.log")  # type: ignore[arg-type]
    with pytest.raises(ServingError, match=r"GPUs \[4, 5\] beyond the 4 GPUs"):
        be.env_for(beyond)


async def test_start_serve_kill_restart_and_stop(tmp_path):
    be = backend(tmp_path)
    states: list[tuple[str, str]] = []
    be.listeners.append(lambda st: states.append((st.spec.pool_id, st.state.value)))
    await be.start_pool(PoolSpec("a", 1, (0,)))
    st = await be.wait_ready("a", 30)
    assert st.state is PoolState.READY
    async with aiohttp.ClientSession() as s:
        body = {"model": "tiny", "prompt": "x", "max_tokens": 3}
        async with s.post(st.base_url + "/v1/completions", json=body) as r:
            assert r.status == 200
    stats = await be.scrape("a")
    assert stats.generation_tokens_total == 3
    pid = be.pid_of("a")
    os.kill(pid, signal.SIGKILL)
    for _ in range(300):
        await asyncio.sleep(0.1)
        if st.state is PoolState.READY and st.restarts == 1:
            break
    assert st.state is PoolState.READY and st.restarts == 1
    assert be.pid_of("a") not in (None, pid)
    assert "exited with status -9" in (st.last_error or "")
    log = be.log_path("a").read_text()
    assert "launch 1" in log and "launch 2" in log
    await be.drain_and_stop("a", 5)
    assert be.pools() == []
    assert states[:2] == [("a", "ready"), ("a", "failed")]
    assert states[-2:] == [("a", "draining"), ("a", "stopped")]
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    await be.close()


async def test_crash_loop_gives_up_after_max_restarts(tmp_path):
    cmd = (sys.executable, "-c", "print('boom'); raise SystemExit(3)")
    be = backend(tmp_path, cmd, max_restarts=2)
    failed_reports: list[tuple[int, bool]] = []  # (restarts, gave_up) at each FAILED report
    be.add_state_listener(
        lambda s: (
            failed_reports.append((s.restarts, s.gave_up)) if s.state is PoolState.FAILED else None
        )
    )
    await be.start_pool(PoolSpec("a", 1, (0,)))
    with pytest.raises(ServingError, match="exited with status 3"):
        await be.wait_ready("a", 10)
    st = be.pools()[0]
    for _ in range(100):
        if st.restarts == 2 and st.state is PoolState.FAILED:
            break
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.3)
    assert st.state is PoolState.FAILED and st.restarts == 2  # bounded
    assert failed_reports == [(0, False), (1, False), (2, True)]  # only the last one is final
    assert "boom" in (st.last_error or "")
    await be.close()


async def test_health_timeout_and_bad_executable(tmp_path):
    be = backend(
        tmp_path, (sys.executable, "-c", "import time; time.sleep(60)"), health_timeout_s=0.5
    )
    await be.start_pool(PoolSpec("a", 1, ()))
    with pytest.raises(ServingError, match="not healthy within"):
        await be.wait_ready("a", 10)
    await be.close()
    be2 = backend(tmp_path, ("/nonexistent/python",))
    await be2.start_pool(PoolSpec("b", 1, ()))
    with pytest.raises(ServingError, match="cannot launch"):
        await be2.wait_ready("b", 5)
    await be2.close()


async def test_pool_manager_follows_a_restart(tmp_path):
    be = backend(tmp_path)
    router = DispatchRouter()
    mgr = PoolManager(be, router, health_timeout_s=30, drain_timeout_s=5)
    await mgr.start_pools([PoolSpec("a", 1, (0,)), PoolSpec("b", 1, (1,))])
    assert sorted(router.accepting()) == ["a", "b"]
    os.kill(be.pid_of("a"), signal.SIGKILL)
    for _ in range(100):
        await asyncio.sleep(0.05)
        if router.accepting() == ["b"]:
            break
    assert router.accepting() == ["b"]
    for _ in range(300):
        await asyncio.sleep(0.1)
        if sorted(router.accepting()) == ["a", "b"]:
            break
    assert sorted(router.accepting()) == ["a", "b"]
    await mgr.close()
    assert be.pools() == [] and router.routes() == []


async def test_a_drain_whose_metrics_fail_still_waits_for_requests_in_flight(tmp_path):
    be = backend(tmp_path)
    await be.start_pool(PoolSpec("a", 1, (0,)))
    st = await be.wait_ready("a", 30)
    st.in_flight = 1  # the proxy has a request on it

    async def unreachable(pool_id: str):
        raise ServingError("/metrics timed out")

    be.scrape = unreachable  # type: ignore[method-assign]
    drain = asyncio.create_task(be.drain_and_stop("a", 30))
    await asyncio.sleep(1.0)
    assert not drain.done() and st.state is PoolState.DRAINING  # not stopped under a request
    st.in_flight = 0  # the request ended
    await asyncio.wait_for(drain, 5)
    assert be.pools() == []
    await be.close()
