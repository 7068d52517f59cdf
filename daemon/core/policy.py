"""Which layers run, and how: the policies the daemon (and the dry run) can operate under.

A policy only switches layers between their optimizing form and a fixed form; the control code is
the same daemon either way. See docs/evaluation.md for what each named policy does.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Literal

from daemon.config import ConfigError
from daemon.controllers.sizing import server_degrees

SizingMode = Literal["forecast", "all", "static"]
TpMode = Literal["milp", "static"]
DvfsMode = Literal["per_job", "fixed"]
CoolingMode = Literal["mpc", "pid", "static"]


@dataclass(frozen=True)
class Policy:
    name: str
    sizing: SizingMode = "forecast"
    tp: TpMode = "milp"
    dvfs: DvfsMode = "per_job"
    cooling: CoolingMode = "mpc"
    # static forms
    static_servers: int | None = None  # sizing == "static": servers kept on
    # tp == "static": pools per server; None = the whole server at the largest TP degree the
    # config allows (:func:`whole_server_mix`), {8: 1} on the default 8-GPU rack
    static_pools_per_server: dict[int, int] | None = None
    static_counts: dict[int, int] | None = None  # whole-rack pool counts (overrides per-server)
    fixed_clock_mhz: int | None = None  # dvfs == "fixed": None = device default clock
    static_supply_c: float | None = None  # cooling == "static"
    static_airflow_m3s: float | None = None
    # oracle: true future load for sizing/TP and the true job class for DVFS
    oracle: bool = False
    # prompt lanes (long and short prompts on separate pools) when config lanes.enabled
    prompt_lanes: bool = False
    # job priority (config priority.mode) sent to vLLM instead of first come, first served
    job_priority: bool = False
    # why a derived policy is weaker than its name says (best-static when nothing fits the limits)
    note: str | None = None

    def with_(self, **kw: object) -> Policy:
        return replace(self, **kw)  # type: ignore[arg-type]


BASELINE = Policy("baseline", sizing="all", tp="static", dvfs="fixed", cooling="pid")
COOLSERVE = Policy("coolserve", prompt_lanes=True, job_priority=True)
DVFS_ONLY = Policy("dvfs-only", sizing="all", tp="static", dvfs="per_job", cooling="pid")
TP_ONLY = Policy("tp-only", sizing="forecast", tp="milp", dvfs="fixed", cooling="pid")
MPC_ONLY = Policy("mpc-only", sizing="all", tp="static", dvfs="fixed", cooling="mpc")
ORACLE = Policy("oracle", oracle=True, prompt_lanes=True, job_priority=True)
# The paper's MPC-vs-PID comparison: the same hierarchy (same workload, IT power profile), PID.
COOLSERVE_PID = Policy("coolserve-pid", cooling="pid", prompt_lanes=True, job_priority=True)

NAMED: dict[str, Policy] = {
    p.name: p for p in (BASELINE, COOLSERVE, DVFS_ONLY, TP_ONLY, MPC_ONLY, ORACLE, COOLSERVE_PID)
}
# best-static is derived offline from the workload's peak (daemon/sim/best_static.py).
ALL_NAMES: tuple[str, ...] = (*NAMED, "best-static")


def whole_server_mix(
    modes: Sequence[int], profiled: Sequence[int], gpus_per_server: int
) -> dict[int, int]:
    """Pools per server of a static TP mix: the whole server (``gpus_per_server`` GPUs) at the
    largest TP degree that ``tp.modes`` allows, the profile has and that divides the server.

    ``{8: 1}`` on the default rack; ``{2: 4}`` with ``tp.modes: [2]``. A :class:`ConfigError`
    naming ``tp.modes`` when no degree qualifies (no static mix could serve anything).
    """
    m = max(server_degrees(modes, profiled, gpus_per_server))
    return {m: gpus_per_server // m}


def with_static_mix(
    policy: Policy, modes: Sequence[int], profiled: Sequence[int], gpus_per_server: int
) -> Policy:
    """``policy`` with its per-server static pool mix resolved for this rack (a static-TP
    policy without one gets :func:`whole_server_mix`); other policies unchanged.

    A given mix must use degrees ``tp.modes`` allows and fit a server, else a ConfigError (it
    would have been filtered to fewer pools, or none, silently).
    """
    if policy.tp != "static":
        return policy
    mix = policy.static_pools_per_server
    if mix is None:
        return policy.with_(
            static_pools_per_server=whole_server_mix(modes, profiled, gpus_per_server)
        )
    bad = [m for m, k in mix.items() if k and m not in modes]
    if bad or sum(m * k for m, k in mix.items()) > gpus_per_server:
        raise ConfigError(
            f"policy {policy.name}: static pool mix {mix} does not fit tp.modes {list(modes)} "
            f"on plant.rack.gpus_per_server {gpus_per_server}"
        )
    return policy


def policy_by_name(name: str) -> Policy:
    try:
        return NAMED[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; choose from {', '.join(ALL_NAMES)}") from None
