"""Operator overrides: validation against ``cfg.limits`` (and the GPUs' clock table) and apply.

Ranges: ``supply_c`` in [limits.supply_min_c, limits.supply_max_c] °C, ``airflow_m3s`` in
[limits.airflow_min_m3s, limits.airflow_max_m3s] m³/s, ``clock_mhz`` in [lowest, highest]
supported graphics clock (snapped down to a supported clock), ``servers`` in [1,
plant.rack.n_servers]. Thermal limits still outrank every override: while safe mode holds
(a GPU above ``limits.gpu_hard_max_c``) the daemon writes the safe cooling setpoint whatever the
override says, and every setpoint is clipped to the limits again when it is written.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

from pydantic import BaseModel, ConfigDict

from daemon.core.decision_log import Decision

if TYPE_CHECKING:
    from daemon.core.service import Daemon

FIELDS = ("supply_c", "airflow_m3s", "clock_mhz", "servers")

_COOLING_EFFECT = "next cooling decision (every mpc.sample_s / pid.sample_s); ignored in safe mode"
EFFECT = {
    "supply_c": _COOLING_EFFECT,
    "airflow_m3s": _COOLING_EFFECT,
    "clock_mhz": "jobs admitted from now on (snapped down to a supported clock)",
    "servers": "at once (a sizing decision, then the TP window), only when the policy sizes "
    "by forecast",
}


class OverridesBody(BaseModel):
    """PUT /overrides body: fields given are set (``null`` clears one); others stay. Strict
    types: ``true`` or ``"20"`` is a wrong type, not 1 or 20."""

    model_config = ConfigDict(extra="forbid", strict=True)

    supply_c: float | None = None
    airflow_m3s: float | None = None
    clock_mhz: int | None = None
    servers: int | None = None


@dataclass(frozen=True, slots=True)
class OverrideError:
    field: str
    value: Any
    min: float
    max: float
    unit: str
    source: str
    msg: str

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True, slots=True)
class Range:
    lo: float
    hi: float
    unit: str
    source: str


def override_ranges(daemon: Daemon) -> dict[str, Range]:
    lim = daemon.cfg.limits
    clocks = daemon.a.gpu.gpus()[0].supported_graphics_clocks_mhz()
    return {
        "supply_c": Range(lim.supply_min_c, lim.supply_max_c, "C", "limits.supply_min_c/max_c"),
        "airflow_m3s": Range(
            lim.airflow_min_m3s, lim.airflow_max_m3s, "m3/s", "limits.airflow_min_m3s/max_m3s"
        ),
        "clock_mhz": Range(
            float(min(clocks)), float(max(clocks)), "MHz", "supported graphics clocks of GPU 0"
        ),
        "servers": Range(1, daemon.cfg.plant.rack.n_servers, "servers", "plant.rack.n_servers"),
    }


def validate_overrides(daemon: Daemon, values: dict[str, Any]) -> list[OverrideError]:
    """One error per field outside its range (``None`` values clear and are always valid)."""
    ranges = override_ranges(daemon)
    errors: list[OverrideError] = []
    for name, value in values.items():
        if value is None:
            continue
        r = ranges[name]
        try:
            v = float(value)
        except OverflowError:  # an integer beyond any float: out of range all the same
            v = math.inf
        if not math.isfinite(v) or not r.lo <= v <= r.hi:
            shown = value if math.isfinite(v) or not isinstance(value, int) else "(too large)"
            errors.append(
                OverrideError(
                    name,
                    shown,
                    r.lo,
                    r.hi,
                    r.unit,
                    r.source,
                    f"{name} = {shown} is outside [{r.lo:g}, {r.hi:g}] {r.unit} ({r.source})",
                )
            )
    return errors


def apply_overrides(daemon: Daemon, values: dict[str, Any], reason: str) -> None:
    """Set the given fields on ``daemon.overrides`` and log an ``override`` decision."""
    before = current(daemon)
    for name, value in values.items():
        setattr(daemon.overrides, name, value)
    after = current(daemon)
    if after["servers"] != before["servers"]:
        daemon.resize_now()  # the operator expects the rack to follow now, not in 30 min
    clock = daemon.clock
    try:
        now, wall = clock.now_s(), clock.wall_time()
    except RuntimeError:  # no running loop (never in the API, kept for direct callers)
        now, wall = 0.0, None
    daemon.decisions.record(
        Decision(
            t_s=now,
            layer="override",
            inputs={"before": before, "request": values},
            output=after,
            reason=reason,
            wall_time=wall,
        )
    )


def current(daemon: Daemon) -> dict[str, Any]:
    return {name: getattr(daemon.overrides, name) for name in FIELDS}


def describe(daemon: Daemon) -> dict[str, Any]:
    """GET /overrides: the values, what each takes effect on, the allowed ranges."""
    ov = current(daemon)
    ranges = override_ranges(daemon)
    out: dict[str, Any] = {
        "overrides": ov,
        "ranges": {
            n: {"min": r.lo, "max": r.hi, "unit": r.unit, "source": r.source}
            for n, r in ranges.items()
        },
        "effect": EFFECT,
        "safe_mode": daemon.safe_mode_holds(),
        "notes": [],
    }
    if ov["clock_mhz"] is not None:
        out["applied_clock_mhz"] = daemon.snap(ov["clock_mhz"])
    if ov["servers"] is not None and daemon.policy.sizing != "forecast":
        out["notes"].append(
            f"servers override has no effect: policy {daemon.policy.name!r} sizing is "
            f"{daemon.policy.sizing!r}"
        )
    if daemon.safe_mode_holds() and (ov["supply_c"] is not None or ov["airflow_m3s"] is not None):
        out["notes"].append("safe mode: cooling overrides are ignored until it clears")
    return out
