"""Which layers run, and how: the policies the daemon (and the dry run) can operate under.

A policy only switches layers between their optimizing form and a fixed form; the control code is
the same daemon either way. See docs/evaluation.md for what each named policy does.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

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
    static_pools_per_server: dict[int, int] = field(default_factory=lambda: {8: 1})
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


def policy_by_name(name: str) -> Policy:
    try:
        return NAMED[name]
    except KeyError:
        raise ValueError(f"unknown policy {name!r}; choose from {', '.join(ALL_NAMES)}") from None
