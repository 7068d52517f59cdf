"""The sizing layer as the daemon runs it (every ``sizing.period_s``, 30 min): servers to keep on.

Demand is the forecast over the next period, never less than what the last period actually
served (:meth:`Daemon.demand_tokens`), held up for ``sizing.scale_in_stabilization_s`` by the
scale-in stabiliser; the pure decision is :func:`daemon.controllers.sizing.size_cluster` against
the TP8 pool capacity (or, where ``tp.modes`` or the server's GPU count rule TP8 out, the largest
whole-server mix of the allowed, profiled TP degrees). No forecast yet means every server on; an
operator override wins within the rack (also before a forecast exists), and a change of it
re-sizes at once (``Daemon.resize_now``).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING

from daemon.controllers.sizing import server_capacity_tokens_per_s, size_cluster

if TYPE_CHECKING:
    from daemon.config import CoolserveConfig
    from daemon.core.service import Daemon
    from daemon.profile import Profile


def server_capacity_tokens(d: Daemon, period_s: float) -> float:
    """Tokens one server serves in ``period_s`` (s): its TP8 pools, else its best whole-server
    mix of the allowed degrees (:func:`server_capacity_tokens_per_s`)."""
    return rack_server_capacity_tokens_per_s(d.cfg, d.profile) * period_s


def rack_server_capacity_tokens_per_s(cfg: CoolserveConfig, profile: Profile) -> float:
    """Tokens/s one server of ``cfg``'s rack serves at ``profile``'s pool capacities, for the
    degrees ``cfg.tp.modes`` allows (also the synthetic day's scale, daemon/sim/compare.py)."""
    caps = {m: profile.pool(m).capacity_tokens_per_s for m in profile.tps}
    return server_capacity_tokens_per_s(caps, cfg.tp.modes, cfg.plant.rack.gpus_per_server)


def _override(d: Daemon) -> int | None:
    """The operator's servers override, within the rack; None when unset."""
    o = d.overrides.servers
    return None if o is None else max(1, min(d.n_servers, o))


def hold_servers(d: Daemon, now_s: float, n: int) -> None:
    """Remember ``n`` servers as a demand the scale-in stabilisation holds (the demand that
    sizes exactly ``n`` at ``sizing.headroom_frac``): a size set outside the periodic decision
    (the queue guard's escalation) is not undone by the next one within the period."""
    c = server_capacity_tokens(d, d.cfg.sizing.period_s)
    d.sizing_scale_in.plan(now_s, n * c / (1.0 + d.cfg.sizing.headroom_frac))


def decide_servers(d: Daemon, initial: bool = False) -> int:
    """The number of servers to keep on for the next sizing period (a ``sizing`` decision)."""
    now = d.clock.now_s() if d._has_loop() else 0.0
    period = d.cfg.sizing.period_s
    t0 = time.perf_counter()
    tokens, source = d.forecast(now, period)
    d.status.forecast_source = source
    if not math.isfinite(tokens):
        n, why = d.n_servers, "no forecast yet: all servers on"
        if (o := _override(d)) is not None:  # the operator's number is no guess: it wins
            n, why = o, f"no forecast yet; operator override: {o} servers"
        # remembered as the capacity of those servers: the first forecasts scale in only after
        # sizing.scale_in_stabilization_s, as after any higher demand
        d.sizing_scale_in.plan(now, tokens, unknown_tokens=n * server_capacity_tokens(d, period))
        d._record(
            "sizing",
            {"forecast_tokens": None, "source": source},
            {"n_servers": n, "gpu_budget": n * d.gpus_per_server},
            reason=why,
        )
        return n
    c8 = server_capacity_tokens(d, period)
    own = d.demand_tokens(now, period, tokens)
    planned, held = d.sizing_scale_in.plan(now, own)
    s = d.cfg.sizing
    dec = size_cluster(
        forecast_tokens_30min=planned,
        c8_tokens_per_30min=c8,
        n_available=d.n_servers,
        headroom_frac=s.headroom_frac,
        min_servers=max(1, s.min_servers),
        gpus_per_server=d.gpus_per_server,
        current_servers=sum(d.active_servers) if not initial else None,
        hysteresis_frac=s.scale_down_hysteresis_frac,
    )
    n, reason = dec.n_servers, dec.reason + held
    if (o := _override(d)) is not None:
        n, reason = o, f"operator override: {o} servers (sizing alone: {dec.n_servers}; {reason})"
    d._record(
        "sizing",
        {
            "forecast_tokens": tokens,
            "source": source,
            "c8_tokens": c8,
            "own_tokens": own,
            "planned_tokens": planned,
        },
        {"n_servers": n, "gpu_budget": n * d.gpus_per_server},
        solve_ms=(time.perf_counter() - t0) * 1e3,
        reason=reason,
    )
    return n
