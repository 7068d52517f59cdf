"""The serving interface: TP pools of model servers (vLLM processes or simulated).

The daemon decides *what* pools exist (a switch plan); the backend executes it. Each pool is
an OpenAI-compatible HTTP server reachable at ``base_url``.
"""

from __future__ import annotations

import abc
import enum
from collections.abc import Callable
from dataclasses import dataclass, field


class PoolState(enum.Enum):
    STARTING = "starting"
    READY = "ready"
    DRAINING = "draining"
    STOPPED = "stopped"
    FAILED = "failed"


@dataclass(frozen=True, slots=True)
class PoolSpec:
    pool_id: str
    tp: int
    gpu_indices: tuple[int, ...]
    server: int = 0


@dataclass(slots=True)
class PoolStats:
    """Scraped from a pool's ``/metrics`` (vLLM names in comments)."""

    running: float = 0.0  # vllm:num_requests_running
    waiting: float = 0.0  # vllm:num_requests_waiting
    kv_cache_usage_frac: float = 0.0  # vllm:kv_cache_usage_perc
    prompt_tokens_total: float = 0.0  # vllm:prompt_tokens_total
    generation_tokens_total: float = 0.0  # vllm:generation_tokens_total


@dataclass(slots=True)
class PoolStatus:
    spec: PoolSpec
    state: PoolState
    base_url: str
    in_flight: int = 0
    restarts: int = 0
    stats: PoolStats = field(default_factory=PoolStats)
    last_error: str | None = None
    gave_up: bool = False  # FAILED for good: the backend restarts it no more


class ServingError(Exception):
    """Base class of serving adapter errors."""


class ServingBackend(abc.ABC):
    @abc.abstractmethod
    async def start_pool(self, spec: PoolSpec) -> PoolStatus:
        """Launch the pool's server; returns at once in state STARTING."""

    @abc.abstractmethod
    async def wait_ready(self, pool_id: str, timeout_s: float) -> PoolStatus:
        """Wait until the pool answers its health check; raises ServingError on timeout/crash."""

    @abc.abstractmethod
    async def drain_and_stop(self, pool_id: str, timeout_s: float) -> None:
        """Stop routing to the pool, wait for its in-flight requests, then stop it."""

    @abc.abstractmethod
    def pools(self) -> list[PoolStatus]: ...

    @abc.abstractmethod
    async def scrape(self, pool_id: str) -> PoolStats: ...

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop every pool (drain first where possible)."""

    def add_state_listener(self, listener: Callable[[PoolStatus], None]) -> bool:
        """Call ``listener`` (on the backend's event loop) at every pool state change: a crash
        (FAILED), a restart (STARTING), healthy again (READY). False when this backend reports
        none (its pools only change when the caller starts or stops them)."""
        listeners = getattr(self, "listeners", None)
        if not isinstance(listeners, list):
            return False
        listeners.append(listener)
        return True
