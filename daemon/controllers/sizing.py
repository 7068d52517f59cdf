"""Cluster sizing (paper Sec. IV-A, every 30 min): how many servers to keep on.

N = ceil((1 + headroom) * L_30 / C_8^(30)), with C_8^(30) the profiled token capacity of one TP8
server over the period, bounded to [min_servers, n_available]. The GPU budget of the window
layer is N * gpus_per_server. Scale-down hysteresis: with a current server count, a server is
dropped only if the forecast would still fit the smaller cluster with ``hysteresis_frac`` to
spare, so a forecast hovering at a boundary does not flap servers on and off every period.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from daemon.config import ConfigError, SizingConfig

# Forecasts within this relative distance above a multiple of C_8 do not round up a server.
_CEIL_TOL_FRAC = 1e-9


@dataclass(frozen=True, slots=True)
class SizingDecision:
    n_servers: int
    gpu_budget: int  # n_servers * gpus_per_server: G_max of the window MILP
    reason: str
    servers_needed: float = 0.0  # (1 + headroom) * L_30 / C_8^(30), before rounding and bounds
    feasible: bool = True  # False when the servers available cannot cover the forecast


def c8_tokens_per_period(tp8_capacity_tokens_per_s: float, period_s: float = 1800.0) -> float:
    """C_8^(30): tokens one TP8 server processes over a sizing period at its profiled capacity."""
    return tp8_capacity_tokens_per_s * period_s


def server_degrees(
    modes: Sequence[int], profiled: Iterable[int], gpus_per_server: int
) -> list[int]:
    """The TP degrees a whole server can run: allowed by ``tp.modes``, in the profile, dividing
    ``gpus_per_server``. A ConfigError naming ``tp.modes`` when there is none."""
    have = set(profiled)
    fit = [m for m in modes if m in have and m > 0 and gpus_per_server % m == 0]
    if not fit:
        has = ", ".join(map(str, sorted(have)))
        raise ConfigError(
            f"tp.modes {list(modes)}: no TP degree the profile has ({has}) divides "
            f"plant.rack.gpus_per_server ({gpus_per_server})"
        )
    return fit


def server_capacity_tokens_per_s(
    capacity_by_tp: Mapping[int, float], modes: Sequence[int], gpus_per_server: int
) -> float:
    """Tokens/s one server serves at the profiled pool capacities (``capacity_by_tp``: TP
    degree -> tokens/s): its TP8 pools when ``tp.modes`` allows TP8 and it divides the server,
    else the best whole-server mix of one allowed, profiled degree dividing the server.

    16,241 tokens/s on the default rack (one TP8 pool per 8-GPU server); 8,105.9 on a 4-GPU
    server (one TP4 pool; TP8 does not fit it). A ConfigError naming ``tp.modes`` when no
    degree qualifies.
    """
    fit = server_degrees(modes, capacity_by_tp, gpus_per_server)
    if 8 in fit:
        return capacity_by_tp[8] * (gpus_per_server // 8)
    return max(capacity_by_tp[m] * (gpus_per_server // m) for m in fit)


def _ceil(x: float) -> int:
    return math.ceil(x * (1.0 - _CEIL_TOL_FRAC))


def size_cluster(
    forecast_tokens_30min: float,
    c8_tokens_per_30min: float,
    n_available: int,
    headroom_frac: float = 0.15,
    min_servers: int = 1,
    gpus_per_server: int = 8,
    current_servers: int | None = None,
    hysteresis_frac: float = 0.0,
) -> SizingDecision:
    """Servers to run next period. Never raises on a bad forecast (sizes to all available)."""
    if not c8_tokens_per_30min > 0:
        raise ValueError(f"c8_tokens_per_30min must be > 0, got {c8_tokens_per_30min}")
    if n_available < 0 or min_servers < 0 or gpus_per_server < 1:
        raise ValueError("n_available and min_servers must be >= 0, gpus_per_server >= 1")
    if headroom_frac < 0 or hysteresis_frac < 0:
        raise ValueError("headroom_frac and hysteresis_frac must be >= 0")
    floor_n = min(min_servers, n_available)

    def decision(n: int, reason: str, needed: float, feasible: bool = True) -> SizingDecision:
        return SizingDecision(n, n * gpus_per_server, reason, needed, feasible)

    if not (math.isfinite(forecast_tokens_30min) and forecast_tokens_30min >= 0):
        return decision(
            n_available,
            f"forecast {forecast_tokens_30min!r} is not a finite token count >= 0; "
            f"sizing to all {n_available} available servers",
            math.nan,
            feasible=False,
        )
    needed = (1.0 + headroom_frac) * forecast_tokens_30min / c8_tokens_per_30min
    n = _ceil(needed)
    if n > n_available:
        return decision(
            n_available,
            f"forecast needs {n} servers ({needed:.2f} with {headroom_frac:.0%} headroom), "
            f"only {n_available} available",
            needed,
            feasible=False,
        )
    why = f"{needed:.2f} servers needed with {headroom_frac:.0%} headroom -> {n}"
    if current_servers is not None and n < current_servers and hysteresis_frac > 0:
        n_hyst = min(current_servers, n_available, _ceil(needed * (1.0 + hysteresis_frac)))
        if n_hyst > n:
            why += f"; hysteresis {hysteresis_frac:.0%} keeps {n_hyst} (now {current_servers})"
            n = n_hyst
    if n < floor_n:
        why += f"; raised to min_servers {floor_n}"
        n = floor_n
    return decision(n, why, needed)


def size_cluster_from_config(
    forecast_tokens_30min: float,
    tp8_capacity_tokens_per_s: float,
    n_available: int,
    gpus_per_server: int,
    sizing: SizingConfig,
    current_servers: int | None = None,
) -> SizingDecision:
    """:func:`size_cluster` with C_8 from the TP8 pool profile and knobs from the config."""
    return size_cluster(
        forecast_tokens_30min,
        c8_tokens_per_period(tp8_capacity_tokens_per_s, sizing.period_s),
        n_available,
        headroom_frac=sizing.headroom_frac,
        min_servers=sizing.min_servers,
        gpus_per_server=gpus_per_server,
        current_servers=current_servers,
        hysteresis_frac=sizing.scale_down_hysteresis_frac,
    )
