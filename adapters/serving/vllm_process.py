"""Pools of real vLLM OpenAI servers, one process per pool, supervised.

Each pool runs ``launch_command`` (default ``python -m vllm.entrypoints.openai.api_server``; a
bare ``python`` first is the daemon's own interpreter, so a service started without the venv on
its PATH finds the vLLM installed beside coolserve; a venv's python, ``vllm serve`` or a
container command work the same) with, unless ``append_standard_args`` is off, ``--model M
--served-model-name N --host H --port P --tensor-parallel-size TP`` (and ``--scheduling-policy
priority`` when the daemon's job priority is on and the command names no policy) and then
``extra_args``. Arguments and env values may use the
placeholders ``{pool_id} {tp} {gpus} {port} {host} {model} {served_model_name}`` (for container
commands). The process gets ``CUDA_VISIBLE_DEVICES`` = its GPU group as device indices
(``device_ids``: the daemon's GPU positions mapped to NVML indices, so a ``gpu.device_indices``
subset runs vLLM on the GPUs whose clocks the daemon sets) with ``CUDA_DEVICE_ORDER=PCI_BUS_ID``
(NVML's order; CUDA's default is fastest first), its own session (so the whole process tree is
signalled), and its output appended to ``log_dir/<pool_id>.log``.

Supervision: ``/health`` is polled until 200 (READY); while READY it is polled every
``health_interval_s``, and ``health_failures`` misses in a row count as a crash. A crashed
process (or one not ready within ``health_timeout_s``) has its process group killed and is
restarted after an exponential backoff (``restart_backoff_s`` doubling up to
``restart_backoff_max_s``), at most ``max_restarts`` times; then the pool stays FAILED (its
status says ``gave_up``).
``on_state`` is called on every state change (the pool manager uses it to steer dispatch).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp

from adapters.serving.base import (
    PoolSpec,
    PoolState,
    PoolStats,
    PoolStatus,
    ServingBackend,
    ServingError,
)
from adapters.serving.metrics_scrape import scrape_pool

StateListener = Callable[[PoolStatus], None]


@dataclass(slots=True)
class _Pool:
    spec: PoolSpec
    port: int
    slot: int
    status: PoolStatus
    log_path: Path
    proc: asyncio.subprocess.Process | None = None
    supervisor: asyncio.Task | None = None
    stopping: bool = False
    ready: asyncio.Event = field(default_factory=asyncio.Event)
    changed: asyncio.Event = field(default_factory=asyncio.Event)
    launches: int = 0


def _tail(path: Path, n_bytes: int = 1500) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - n_bytes))
            return f.read().decode("utf-8", "replace").strip()
    except OSError:
        return ""


class VllmProcessBackend(ServingBackend):
    """:class:`ServingBackend` running one vLLM OpenAI server process per pool."""

    def __init__(
        self,
        *,
        model: str,
        served_model_name: str,
        launch_command: Sequence[str] = ("python", "-m", "vllm.entrypoints.openai.api_server"),
        extra_args: Sequence[str] = (),
        env: Mapping[str, str] | None = None,
        env_by_tp: Mapping[int, Mapping[str, str]] | None = None,
        host: str = "127.0.0.1",
        base_port: int = 8100,
        log_dir: str | os.PathLike[str] = "runs/vllm-logs",
        append_standard_args: bool = True,
        scheduling_policy: str | None = None,
        health_timeout_s: float = 300.0,
        health_interval_s: float = 2.0,
        health_failures: int = 3,
        restart_backoff_s: float = 2.0,
        restart_backoff_max_s: float = 60.0,
        max_restarts: int = 5,
        stop_timeout_s: float = 30.0,
        on_state: StateListener | None = None,
        device_ids: Sequence[int] | None = None,
    ) -> None:
        if not launch_command:
            raise ServingError("serving.launch_command is empty")
        # A pool's GPUs are positions in the daemon's GPU list; ``device_ids[pos]`` is that
        # GPU's device index (NVML's, i.e. PCI order) for CUDA_VISIBLE_DEVICES and {gpus}.
        # None: position = device index (every GPU of the host).
        self.device_ids = None if device_ids is None else tuple(int(i) for i in device_ids)
        self.model = model
        self.served_model_name = served_model_name
        cmd = tuple(launch_command)
        if cmd[0] == "python":  # the daemon's interpreter, not whatever PATH finds (or none)
            cmd = (sys.executable, *cmd[1:])
        self.launch_command = cmd
        self.extra_args = tuple(extra_args)
        self.env = dict(env or {})
        self.env_by_tp = {int(k): dict(v) for k, v in (env_by_tp or {}).items()}
        self.host = host
        self.base_port = base_port
        self.log_dir = Path(log_dir)
        self.append_standard_args = append_standard_args
        self.scheduling_policy = scheduling_policy
        self.health_timeout_s = health_timeout_s
        self.health_interval_s = health_interval_s
        self.health_failures = health_failures
        self.restart_backoff_s = restart_backoff_s
        self.restart_backoff_max_s = restart_backoff_max_s
        self.max_restarts = max_restarts
        self.stop_timeout_s = stop_timeout_s
        self.listeners: list[StateListener] = [on_state] if on_state else []
        self._pools: dict[str, _Pool] = {}
        self._session: aiohttp.ClientSession | None = None

    @classmethod
    def from_config(cls, cfg: Any, **kw: Any) -> VllmProcessBackend:
        """From a ``ServingConfig`` (fields missing from older configs take the defaults)."""
        names = (
            "model", "served_model_name", "launch_command", "extra_args", "env", "env_by_tp",
            "host", "base_port", "log_dir", "append_standard_args", "health_timeout_s",
            "health_interval_s", "restart_backoff_s", "restart_backoff_max_s", "max_restarts",
            "stop_timeout_s",
        )  # fmt: skip
        for n in names:
            if hasattr(cfg, n):
                kw.setdefault(n, getattr(cfg, n))
        return cls(**kw)

    # --- helpers ---
    def _http(self) -> aiohttp.ClientSession:
        if self._session is None or self._session.closed:
            self._session = aiohttp.ClientSession(timeout=aiohttp.ClientTimeout(total=5.0))
        return self._session

    def _set_state(self, p: _Pool, state: PoolState, error: str | None = None) -> None:
        p.status.state = state
        if error is not None:
            p.status.last_error = error
        p.changed.set()
        if state is PoolState.READY:
            p.ready.set()
        else:
            p.ready.clear()
        for cb in list(self.listeners):
            try:
                cb(p.status)
            except Exception:  # a listener must not kill the supervisor
                import logging

                logging.getLogger("coolserve.serving").exception("pool state listener failed")

    def _subst(self, p: _Pool) -> dict[str, str]:
        return {
            "pool_id": p.spec.pool_id,
            "tp": str(p.spec.tp),
            "gpus": ",".join(str(i) for i in self.devices_of(p.spec)),
            "port": str(p.port),
            "host": self.host,
            "model": self.model,
            "served_model_name": self.served_model_name,
        }

    def devices_of(self, spec: PoolSpec) -> list[int]:
        """The device indices of a pool's GPUs (its positions mapped through ``device_ids``)."""
        if self.device_ids is None:
            return list(spec.gpu_indices)
        try:
            return [self.device_ids[g] for g in spec.gpu_indices]
        except IndexError:
            raise ServingError(
                f"pool {spec.pool_id}: GPUs {list(spec.gpu_indices)} beyond the "
                f"{len(self.device_ids)} GPUs the daemon controls"
            ) from None

    def command_for(self, p: _Pool) -> list[str]:
        sub = self._subst(p)
        try:
            cmd = [a.format(**sub) for a in self.launch_command]
            if self.append_standard_args:
                cmd += [
                    "--model", self.model,
                    "--served-model-name", self.served_model_name,
                    "--host", self.host,
                    "--port", str(p.port),
                    "--tensor-parallel-size", str(p.spec.tp),
                ]  # fmt: skip
            cmd += [a.format(**sub) for a in self.extra_args]
            policy = self.scheduling_policy
            if (
                self.append_standard_args  # a custom wrapper gets only what it is given
                and policy not in (None, "fcfs")  # vLLM's default
                and not any(
                    a == "--scheduling-policy" or a.startswith("--scheduling-policy=") for a in cmd
                )
            ):
                cmd += ["--scheduling-policy", policy]
        except (KeyError, IndexError, ValueError) as e:
            raise ServingError(f"bad placeholder in serving.launch_command/extra_args: {e}") from e
        return cmd

    def env_for(self, p: _Pool) -> dict[str, str]:
        sub = self._subst(p)
        env = dict(os.environ)
        if p.spec.gpu_indices:
            # CUDA numbers GPUs fastest first unless told PCI order, which NVML uses
            env["CUDA_DEVICE_ORDER"] = "PCI_BUS_ID"
            env["CUDA_VISIBLE_DEVICES"] = sub["gpus"]
        for k, v in {**self.env, **self.env_by_tp.get(p.spec.tp, {})}.items():
            env[k] = str(v).format(**sub)
        return env

    # --- ServingBackend ---
    async def start_pool(self, spec: PoolSpec) -> PoolStatus:
        if spec.pool_id in self._pools:
            raise ServingError(f"pool {spec.pool_id!r} already exists")
        used = {p.slot for p in self._pools.values()}
        slot = next(i for i in range(len(used) + 1) if i not in used)
        port = self.base_port + slot
        self.log_dir.mkdir(parents=True, exist_ok=True)
        status = PoolStatus(spec, PoolState.STARTING, f"http://{self.host}:{port}")
        p = _Pool(spec, port, slot, status, self.log_dir / f"{spec.pool_id}.log")
        self.command_for(p)  # validate placeholders before anything starts
        self._pools[spec.pool_id] = p
        p.supervisor = asyncio.create_task(self._supervise(p), name=f"vllm-{spec.pool_id}")
        return status

    async def _launch(self, p: _Pool) -> None:
        p.launches += 1
        cmd = self.command_for(p)
        with open(p.log_path, "ab") as log:
            stamp = time.strftime("%Y-%m-%dT%H:%M:%S")
            log.write(f"\n=== coolserve launch {p.launches} at {stamp}: {' '.join(cmd)}\n".encode())
            log.flush()
            try:
                p.proc = await asyncio.create_subprocess_exec(
                    *cmd,
                    stdin=asyncio.subprocess.DEVNULL,
                    stdout=log,
                    stderr=asyncio.subprocess.STDOUT,
                    env=self.env_for(p),
                    start_new_session=True,
                )
            except OSError as e:
                p.proc = None
                raise ServingError(f"cannot launch {cmd[0]!r}: {e.strerror}") from None

    async def _healthy(self, p: _Pool) -> bool:
        try:
            async with self._http().get(p.status.base_url + "/health") as r:
                return r.status == 200
        except (aiohttp.ClientError, TimeoutError, OSError):
            return False

    async def _until_ready(self, p: _Pool) -> bool:
        """Poll /health; False when the process exits or the health timeout passes."""
        t_end = time.monotonic() + self.health_timeout_s
        while time.monotonic() < t_end:
            if p.proc is None or p.proc.returncode is not None:
                return False
            if await self._healthy(p):
                return True
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(p.proc.wait()), 0.5)
        p.status.last_error = f"not healthy within {self.health_timeout_s} s"
        return False

    async def _monitor(self, p: _Pool) -> None:
        """Return when the READY process exits or fails its health check repeatedly."""
        misses = 0
        assert p.proc is not None
        while p.proc.returncode is None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(asyncio.shield(p.proc.wait()), self.health_interval_s)
            if p.proc.returncode is not None or p.stopping:
                return
            misses = 0 if await self._healthy(p) else misses + 1
            if misses >= self.health_failures:
                p.status.last_error = f"{misses} health checks failed in a row"
                return

    async def _kill_group(self, p: _Pool, sig: int = signal.SIGKILL) -> None:
        proc = p.proc
        if proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        if proc.returncode is None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(proc.wait(), self.stop_timeout_s)
        if proc.returncode is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            await proc.wait()
        # the session may hold children that outlived the leader (e.g. an engine core)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)

    async def _supervise(self, p: _Pool) -> None:
        delay = self.restart_backoff_s
        while not p.stopping:
            try:
                await self._launch(p)
            except ServingError as e:
                p.status.gave_up = True
                self._set_state(p, PoolState.FAILED, str(e))
                return
            if p.status.state is not PoolState.STARTING:
                self._set_state(p, PoolState.STARTING)
            if await self._until_ready(p):
                if p.stopping:
                    break
                self._set_state(p, PoolState.READY)
                delay = self.restart_backoff_s
                await self._monitor(p)
            if p.stopping:
                break
            rc = p.proc.returncode if p.proc else None
            await self._kill_group(p)
            why = p.status.last_error if rc is None else f"exited with status {rc}"
            tail = _tail(p.log_path)
            # listeners learn with the FAILED report whether another restart follows
            p.status.gave_up = p.status.restarts >= self.max_restarts
            self._set_state(p, PoolState.FAILED, f"{why}; log {p.log_path}:\n{tail[-800:]}")
            if p.status.gave_up:
                return
            p.status.restarts += 1
            await asyncio.sleep(delay)
            delay = min(delay * 2.0, self.restart_backoff_max_s)
            if not p.stopping:
                self._set_state(p, PoolState.STARTING)

    async def wait_ready(self, pool_id: str, timeout_s: float) -> PoolStatus:
        p = self._get(pool_id)
        t_end = time.monotonic() + timeout_s
        while p.status.state is not PoolState.READY:
            if p.status.state is PoolState.FAILED and (
                p.status.restarts >= self.max_restarts
                or p.supervisor is None
                or p.supervisor.done()
            ):
                raise ServingError(f"pool {pool_id} failed: {p.status.last_error}")
            if p.status.state is PoolState.FAILED:
                raise ServingError(f"pool {pool_id} crashed while starting: {p.status.last_error}")
            left = t_end - time.monotonic()
            if left <= 0:
                raise ServingError(f"pool {pool_id} not ready within {timeout_s} s")
            p.changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(p.changed.wait(), left)
        return p.status

    async def drain_and_stop(self, pool_id: str, timeout_s: float) -> None:
        """Wait until the server reports no running or waiting request (or timeout), then stop."""
        p = self._get(pool_id)
        if p.status.state is PoolState.READY:
            self._set_state(p, PoolState.DRAINING)
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                try:
                    st = await self.scrape(pool_id)
                except ServingError:
                    # /metrics did not answer (the server may be dead, or only slow): stop once
                    # the requests the proxy still has in flight on it have ended
                    if p.status.in_flight <= 0:
                        break
                else:
                    if st.running + st.waiting <= 0 and p.status.in_flight <= 0:
                        break
                await asyncio.sleep(0.25)
        await self._stop(p)

    async def _stop(self, p: _Pool) -> None:
        p.stopping = True
        await self._kill_group(p, signal.SIGTERM)
        if p.supervisor is not None and not p.supervisor.done():
            p.supervisor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await p.supervisor
        self._set_state(p, PoolState.STOPPED)
        self._pools.pop(p.spec.pool_id, None)

    def pools(self) -> list[PoolStatus]:
        return [p.status for p in self._pools.values()]

    def pid_of(self, pool_id: str) -> int | None:
        """The server process id (tests kill it to check the restart)."""
        proc = self._get(pool_id).proc
        return proc.pid if proc is not None and proc.returncode is None else None

    def log_path(self, pool_id: str) -> Path:
        return self._get(pool_id).log_path

    async def scrape(self, pool_id: str) -> PoolStats:
        p = self._get(pool_id)
        stats = await scrape_pool(self._http(), p.status.base_url)
        p.status.stats = stats
        return stats

    async def close(self) -> None:
        await asyncio.gather(
            *(self.drain_and_stop(pid, 5.0) for pid in list(self._pools)), return_exceptions=True
        )
        if self._session is not None:
            await self._session.close()
            self._session = None

    def _get(self, pool_id: str) -> _Pool:
        try:
            return self._pools[pool_id]
        except KeyError:
            raise ServingError(f"unknown pool {pool_id!r}") from None
