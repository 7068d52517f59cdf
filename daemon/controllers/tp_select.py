"""Window-level TP selection (paper eq. 8): how many pools of each TP degree to run next window.

Every window (5 min) :func:`decide_tp_window` chooses integers Y_m (pools of TP degree m) that

    minimize   sum_m (P_m - k * m * p_idle + o) Y_m      (power of the active cluster, W)
    subject to sum_m (1 - h) C_m Y_m >= L                 (coverage with utilisation headroom h)
               sum_m u_max,m C_m Y_m >= L                 (thermal: GPUs stay <= theta_max)
               sum_m m Y_m <= G_max                       (GPU budget from sizing)
               sum_m Y_m >= min_pools                     (somewhere to send requests)

with P_m the busy power of one TP_m pool, C_m its capacity in tokens per window, p_idle the power of
a GPU that is on but in no pool (k = 1 when ``count_idle_gpus``), o the host-side overhead of one
pool's server process (``pool_overhead_w``), L the forecast tokens of the
window and u_max,m the thermal utilisation limit from :mod:`daemon.controllers.tp_thermal`. The
derivation and the solver choice are in ``docs/tp-and-sizing.md``. Then :func:`should_switch` weighs
the switch's saving over the window against the restart cost of the pools it must start.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

import pulp
from pulp.apis.coin_api import pulp_cbc_path as _BUNDLED_CBC

from daemon.config import TpConfig
from daemon.profile import Profile

SolverName = Literal["cbc", "highs", "auto"]
# Measured in docs/tp-and-sizing.md: HiGHS in-process with one thread (~1 ms per solve) beats
# CBC, whose process spawn costs 4-15 ms per solve on this 3-variable MILP.
AUTO_SOLVER: Literal["cbc", "highs"] = "highs"
# Smallest per-pool objective term: between equal-power mixes, fewer pools (processes) win (W).
_POOL_TIE_BREAK_W = 1e-3
# Coverage is met to within half a token: far above solver tolerances, far below any demand.
_TOKEN_TOL = 0.5


@dataclass(frozen=True, slots=True)
class ModeProfile:
    """What the window MILP knows about one pool of TP degree ``tp`` (all ``tp`` GPUs together)."""

    tp: int
    capacity_tokens_per_s: float  # profiled throughput of the pool at its reference clock
    busy_power_w: float  # whole pool, serving at capacity
    idle_power_w: float  # whole pool, started but serving nothing
    u_max: float = 1.0  # thermal limit on the pool's utilisation (tp_thermal), in [0, 1]

    def __post_init__(self) -> None:
        if self.tp < 1:
            raise ValueError(f"TP degree must be >= 1, got {self.tp}")
        if not self.capacity_tokens_per_s > 0:
            raise ValueError(
                f"TP{self.tp}: capacity_tokens_per_s must be > 0, got {self.capacity_tokens_per_s}"
            )
        if not (self.busy_power_w >= 0 and self.idle_power_w >= 0):
            raise ValueError(f"TP{self.tp}: pool powers must be >= 0")
        if not 0.0 <= self.u_max <= 1.0:
            raise ValueError(f"TP{self.tp}: u_max must be in [0, 1], got {self.u_max}")


@dataclass(frozen=True, slots=True)
class TpDecision:
    """Pool counts for the window. ``power_w`` includes idle GPUs when the objective counts them."""

    counts: dict[int, int]
    power_w: float  # GPU power of the active cluster with this mix (W)
    capacity_tokens: float  # profiled capacity of the mix over the window (tokens)
    feasible: bool
    reason: str
    solver: str
    gpus_used: int = 0
    # Tokens the mix may serve within the headroom and the thermal limits (min of both sums).
    usable_tokens: float = 0.0
    solved: bool = True  # False: no solver answered; counts are meaningless


@dataclass(frozen=True, slots=True)
class MixEval:
    """How a given mix fares against a window's demand, budget and thermal limits."""

    counts: dict[int, int]
    power_w: float
    capacity_tokens: float
    headroom_tokens: float  # sum (1 - h) C_m Y_m
    thermal_tokens: float  # sum u_max,m C_m Y_m
    gpus_used: int
    covers: bool
    thermal_ok: bool
    within_budget: bool

    @property
    def usable_tokens(self) -> float:
        return min(self.headroom_tokens, self.thermal_tokens)


@dataclass(frozen=True, slots=True)
class TpWindowDecision:
    """What the daemon applies this window: ``counts`` (target or unchanged) and why."""

    counts: dict[int, int]
    switch: bool
    reason: str
    target: TpDecision
    saving_j: float = 0.0  # expected energy saved over the window by switching (J)
    cost_j: float = 0.0  # energy of the pools started by the switch while they load (J)
    current: MixEval | None = field(default=None)


def modes_from_profile(
    profile: Profile, u_max: Mapping[int, float] | None = None, tps: Sequence[int] | None = None
) -> list[ModeProfile]:
    """The MILP's per-mode inputs from a profile's pools (``Profile.pool(tp)``), ascending TP."""
    out = []
    for tp in sorted(profile.tps if tps is None else tps):
        pool = profile.pool(tp)
        out.append(
            ModeProfile(
                tp=int(tp),
                capacity_tokens_per_s=pool.capacity_tokens_per_s,
                busy_power_w=pool.busy_power_w,
                idle_power_w=pool.idle_power_w,
                u_max=1.0 if u_max is None else float(u_max[tp]),
            )
        )
    return out


def resolve_solver(name: SolverName) -> Literal["cbc", "highs"]:
    """The concrete solver for a config value; ``auto`` is the measured-faster one if available."""
    if name == "auto":
        if AUTO_SOLVER == "highs" and not pulp.HiGHS().available():
            return "cbc"
        return AUTO_SOLVER
    if name == "highs" and not pulp.HiGHS().available():
        raise ValueError("tp.solver is 'highs' but highspy is not installed; use 'cbc' or 'auto'")
    return name


def _pulp_solvers(name: Literal["cbc", "highs"]) -> list[pulp.LpSolver]:
    """Solvers to try in order; later ones only if an earlier one errors (not if infeasible)."""
    cbc = pulp.COIN_CMD(path=_BUNDLED_CBC, msg=False, gapRel=0.0)  # the binary bundled with PuLP
    if name == "cbc":
        return [cbc]
    # Presolve, primal heuristics and feasibility jump cost 5-12 ms per solve and buy nothing on a
    # 3-variable MILP; so does HiGHS's thread pool on a loaded host. One thread, plain B&B: ~1 ms.
    # HiGHS fixes its thread count for the whole process at its first solve; see _solve for what
    # happens when another component started it with more threads.
    opts = dict(
        msg=False,
        gapRel=0.0,
        presolve="off",
        mip_heuristic_effort=0.0,
        mip_heuristic_run_feasibility_jump=False,
    )
    return [pulp.HiGHS(threads=1, **opts), pulp.HiGHS(**opts), cbc]


def _mode_map(modes: Sequence[ModeProfile]) -> dict[int, ModeProfile]:
    out: dict[int, ModeProfile] = {}
    for p in modes:
        if p.tp in out:
            raise ValueError(f"TP{p.tp} listed twice in the mode profiles")
        out[p.tp] = p
    if not out:
        raise ValueError("no TP modes given")
    return out


def _need_tokens(forecast_tokens: float) -> float:
    if not math.isfinite(forecast_tokens):
        return math.inf
    return max(0.0, forecast_tokens - _TOKEN_TOL)


def _pool_cost_w(p: ModeProfile, idle_gpu_power_w: float, count_idle_gpus: bool) -> float:
    return p.busy_power_w - (p.tp * idle_gpu_power_w if count_idle_gpus else 0.0)


def evaluate_mix(
    counts: Mapping[int, int],
    modes: Sequence[ModeProfile],
    forecast_tokens: float,
    gpu_budget: int,
    window_s: float,
    headroom_frac: float,
    idle_gpu_power_w: float = 0.0,
    count_idle_gpus: bool = True,
) -> MixEval:
    """Power, capacities and constraint status of ``counts`` for one window (pure)."""
    pm = _mode_map(modes)
    unknown = sorted(set(counts) - set(pm))
    if unknown:
        raise ValueError(f"mix uses TP degrees {unknown} that have no profile")
    cnt = {m: int(counts.get(m, 0)) for m in sorted(pm)}
    gpus = sum(m * y for m, y in cnt.items())
    cap = sum(pm[m].capacity_tokens_per_s * window_s * y for m, y in cnt.items())
    head = (1.0 - headroom_frac) * cap
    therm = sum(pm[m].u_max * pm[m].capacity_tokens_per_s * window_s * y for m, y in cnt.items())
    power = sum(pm[m].busy_power_w * y for m, y in cnt.items())
    if count_idle_gpus:
        power += idle_gpu_power_w * max(0, gpu_budget - gpus)
    need = _need_tokens(forecast_tokens)
    return MixEval(
        counts=cnt,
        power_w=power,
        capacity_tokens=cap,
        headroom_tokens=head,
        thermal_tokens=therm,
        gpus_used=gpus,
        covers=head >= need,
        thermal_ok=therm >= need,
        within_budget=gpus <= gpu_budget,
    )


_ANSWERED = ("Optimal", "Infeasible", "Unbounded")


def _reset_highs_scheduler() -> bool:
    try:
        import highspy

        highspy.Highs.resetGlobalScheduler(True)
    except Exception:  # an older highspy without it: fall through to the next solver
        return False
    return True


class _SolverError(RuntimeError):
    """No solver returned a usable status (not even 'infeasible')."""


def _solve(
    prob: pulp.LpProblem,
    y: dict[int, pulp.LpVariable],
    solver: Literal["cbc", "highs"],
    used: list[str],
) -> dict[int, int] | None:
    """Optimal counts, or None if the problem is infeasible; _SolverError if every solver errs."""
    statuses = []
    for i, s in enumerate(_pulp_solvers(solver)):
        status = pulp.LpStatus[prob.solve(s)]
        if i == 0 and solver == "highs" and status not in _ANSWERED and _reset_highs_scheduler():
            # Another component (e.g. a DVFS MILP with default options) started HiGHS's global
            # scheduler with several threads, so threads=1 errors. Restart the scheduler (safe:
            # controllers solve on one thread, none is running now) and retry; later default
            # solves elsewhere then run on the 1-thread pool, so this happens once per process.
            status = pulp.LpStatus[prob.solve(s)]
        statuses.append(f"{s.name}: {status}")
        if status in _ANSWERED:
            used.append("cbc" if isinstance(s, pulp.COIN_CMD) else "highs")
        if status == "Optimal":
            out: dict[int, int] = {}
            for m, v in y.items():
                val = v.value()
                out[m] = 0 if val is None else round(val)
            return out
        if status in ("Infeasible", "Unbounded"):
            return None
    raise _SolverError("; ".join(statuses))


def _select_tp(
    forecast_tokens: float,
    modes: Sequence[ModeProfile],
    gpu_budget: int,
    window_s: float = 300.0,
    headroom_frac: float = 0.15,
    idle_gpu_power_w: float = 0.0,
    count_idle_gpus: bool = True,
    min_pools: int = 1,
    solver: SolverName = "auto",
    pool_overhead_w: float = 1.0,
) -> TpDecision:
    pm = _mode_map(modes)
    if gpu_budget < 0:
        raise ValueError(f"gpu_budget must be >= 0, got {gpu_budget}")
    if not 0.0 <= headroom_frac < 1.0:
        raise ValueError(f"headroom_frac must be in [0, 1), got {headroom_frac}")
    name = resolve_solver(solver)
    used: list[str] = []  # solver that answered each solve (a HiGHS error falls back to CBC)
    tps = sorted(pm)
    cap = {m: pm[m].capacity_tokens_per_s * window_s for m in tps}
    cost = {m: _pool_cost_w(pm[m], idle_gpu_power_w, count_idle_gpus) for m in tps}
    pools_min = min_pools if gpu_budget >= min_pools * min(tps) else 0
    per_pool_w = max(pool_overhead_w, _POOL_TIE_BREAK_W)

    def decision(counts: dict[int, int], feasible: bool, reason: str) -> TpDecision:
        ev = evaluate_mix(
            counts,
            modes,
            forecast_tokens,
            gpu_budget,
            window_s,
            headroom_frac,
            idle_gpu_power_w,
            count_idle_gpus,
        )
        return TpDecision(
            counts=ev.counts,
            power_w=ev.power_w,
            capacity_tokens=ev.capacity_tokens,
            feasible=feasible,
            reason=reason,
            solver=used[-1] if used else name,
            gpus_used=ev.gpus_used,
            usable_tokens=ev.usable_tokens,
        )

    def variables(prob: pulp.LpProblem) -> dict[int, pulp.LpVariable]:
        y = {m: prob.add_variable(f"y_tp{m}", 0, gpu_budget // m, cat="Integer") for m in tps}
        prob += pulp.lpSum(m * y[m] for m in tps) <= gpu_budget, "gpu_budget"
        if pools_min:
            prob += pulp.lpSum(y.values()) >= pools_min, "min_pools"
        return y

    demand_ok = math.isfinite(forecast_tokens) and forecast_tokens >= 0.0
    # LP-relaxation bound: no mix within the budget serves more than G_max times the best usable
    # tokens per GPU of any mode; above it the coverage MILP is infeasible and is not solved.
    per_gpu = max(min(1.0 - headroom_frac, pm[m].u_max) * cap[m] / m for m in tps)
    if demand_ok and _need_tokens(forecast_tokens) <= gpu_budget * per_gpu * (1.0 + 1e-9):
        need = _need_tokens(forecast_tokens)
        prob = pulp.LpProblem("tp_window", pulp.LpMinimize)
        y = variables(prob)
        prob += pulp.lpSum((cost[m] + per_pool_w) * y[m] for m in tps)
        prob += pulp.lpSum((1.0 - headroom_frac) * cap[m] * y[m] for m in tps) >= need, "coverage"
        prob += pulp.lpSum(pm[m].u_max * cap[m] * y[m] for m in tps) >= need, "thermal"
        sol = _solve(prob, y, name, used)
        if sol is not None:
            mix = {m: n for m, n in sol.items() if n}
            return decision(sol, True, f"min-power mix {mix or 'no pools'} covers the forecast")

    # Infeasible (or no usable forecast): the mix with the most thermally safe capacity.
    prob = pulp.LpProblem("tp_max_capacity", pulp.LpMaximize)
    y = variables(prob)
    eff = {m: pm[m].u_max * cap[m] for m in tps}
    prob += pulp.lpSum(eff[m] * y[m] for m in tps)
    best = _solve(prob, y, name, used)
    if best is None:
        counts = dict.fromkeys(tps, 0)
        return decision(counts, False, f"no mix fits the GPU budget of {gpu_budget}")
    # Second stage: the cheapest mix among those with that capacity.
    best_cap = sum(eff[m] * best[m] for m in tps)
    prob2 = pulp.LpProblem("tp_max_capacity_min_power", pulp.LpMinimize)
    y2 = variables(prob2)
    prob2 += pulp.lpSum((cost[m] + per_pool_w) * y2[m] for m in tps)
    prob2 += pulp.lpSum(eff[m] * y2[m] for m in tps) >= best_cap - _TOKEN_TOL, "capacity"
    counts = _solve(prob2, y2, name, used) or best
    if not demand_ok:
        why = f"forecast {forecast_tokens!r} is not a finite token count >= 0"
    else:
        ev = decision(counts, False, "").usable_tokens
        thermal_cap = sum(eff[m] * counts[m] for m in tps)
        head_cap = sum((1.0 - headroom_frac) * cap[m] * counts[m] for m in tps)
        limit = "thermal limit" if thermal_cap < head_cap else f"{headroom_frac:.0%} headroom"
        why = (
            f"forecast {forecast_tokens:.0f} tokens exceeds the {ev:.0f} tokens the budget of "
            f"{gpu_budget} GPUs can serve within the {limit}"
        )
    return decision(counts, False, f"{why}; running the max-capacity mix")


def select_tp(
    forecast_tokens: float,
    modes: Sequence[ModeProfile],
    gpu_budget: int,
    window_s: float = 300.0,
    headroom_frac: float = 0.15,
    idle_gpu_power_w: float = 0.0,
    count_idle_gpus: bool = True,
    min_pools: int = 1,
    solver: SolverName = "auto",
    pool_overhead_w: float = 1.0,
) -> TpDecision:
    """Solve eq. 8 for one window. Never raises on infeasible demand: returns the max-capacity mix.

    ``forecast_tokens``: L_w, tokens expected in the window. ``gpu_budget``: G_max (GPUs of the
    active servers). Capacities are ``capacity_tokens_per_s * window_s``. ``pool_overhead_w``:
    host-side power of one pool's server process, added per pool to the objective only (not to
    ``power_w``); it also breaks near-ties toward fewer pools. If no solver answers,
    the decision has ``solved=False`` and no pools; :func:`decide_tp_window` then keeps the
    current mix.
    """
    try:
        return _select_tp(
            forecast_tokens,
            modes,
            gpu_budget,
            window_s,
            headroom_frac,
            idle_gpu_power_w,
            count_idle_gpus,
            min_pools,
            solver,
            pool_overhead_w,
        )
    except _SolverError as e:
        tps = sorted(_mode_map(modes))
        return TpDecision(
            counts=dict.fromkeys(tps, 0),
            power_w=0.0,
            capacity_tokens=0.0,
            feasible=False,
            reason=f"solver error ({e})",
            solver=resolve_solver(solver),
            solved=False,
        )


def should_switch(
    current_counts: Mapping[int, int],
    target: TpDecision,
    window_s: float,
    reconfig_cost_s: float,
    modes: Sequence[ModeProfile],
    forecast_tokens: float,
    gpu_budget: int,
    headroom_frac: float = 0.15,
    idle_gpu_power_w: float = 0.0,
    count_idle_gpus: bool = True,
    reconfig_power: Literal["busy", "idle"] = "busy",
) -> tuple[bool, str]:
    """Whether to move from ``current_counts`` to ``target`` this window, and why.

    A switch needed for the GPU budget, thermal safety or coverage is always taken (when the
    target serves more than the current mix). Otherwise it is taken only if its saving over the
    window, (P_current - P_target) * (window_s - reconfig_cost_s), exceeds its cost: each pool it
    must start draws power for ``reconfig_cost_s`` without serving (old pools serve until drained).
    A switch that only stops pools saves from the start of the window and costs nothing.
    """
    switch, reason, *_ = _switch_rule(
        current_counts,
        target,
        window_s,
        reconfig_cost_s,
        modes,
        forecast_tokens,
        gpu_budget,
        headroom_frac,
        idle_gpu_power_w,
        count_idle_gpus,
        reconfig_power,
    )
    return switch, reason


def _switch_rule(
    current_counts: Mapping[int, int],
    target: TpDecision,
    window_s: float,
    reconfig_cost_s: float,
    modes: Sequence[ModeProfile],
    forecast_tokens: float,
    gpu_budget: int,
    headroom_frac: float,
    idle_gpu_power_w: float,
    count_idle_gpus: bool,
    reconfig_power: Literal["busy", "idle"],
) -> tuple[bool, str, float, float, MixEval]:
    pm = _mode_map(modes)
    foreign = sorted(m for m, n in current_counts.items() if n and m not in pm)
    cur = evaluate_mix(
        {m: n for m, n in current_counts.items() if m in pm},
        modes,
        forecast_tokens,
        gpu_budget,
        window_s,
        headroom_frac,
        idle_gpu_power_w,
        count_idle_gpus,
    )
    cost_w = 0.0
    starts = 0
    for m, n in target.counts.items():
        new = max(0, n - cur.counts.get(m, 0))
        if new:
            starts += new
            p = pm[m].busy_power_w if reconfig_power == "busy" else pm[m].idle_power_w
            cost_w += new * (p - (m * idle_gpu_power_w if count_idle_gpus else 0.0))
    cost_j = max(0.0, cost_w) * reconfig_cost_s
    # With new pools the old ones serve until those are up; a pure scale-in saves at once.
    saving_s = max(0.0, window_s - reconfig_cost_s) if starts else window_s
    saving_j = (cur.power_w - target.power_w) * saving_s

    def out(switch: bool, reason: str) -> tuple[bool, str, float, float, MixEval]:
        return switch, reason, saving_j, cost_j, cur

    if not target.solved:
        return out(False, f"keeping the current mix: {target.reason}")
    if foreign:
        return out(True, f"the current mix runs TP degrees {foreign} that are not in tp.modes")
    if cur.counts == target.counts:
        return out(False, "already running the target mix")
    better = target.usable_tokens > cur.usable_tokens
    if not cur.within_budget:
        return out(True, f"budget: the current mix uses {cur.gpus_used} GPUs > budget {gpu_budget}")
    thermal_short = not cur.thermal_ok and cur.thermal_tokens < cur.headroom_tokens
    if thermal_short and better:
        return out(True, "thermal: the current mix cannot serve the forecast within the GPU limit")
    if not (cur.covers and cur.thermal_ok) and better:
        return out(True, "coverage: the current mix cannot serve the forecast within the headroom")
    kj = f"saving {saving_j / 1e3:.1f} kJ over the window"
    if saving_j > cost_j:
        return out(True, f"{kj} > restart cost {cost_j / 1e3:.1f} kJ")
    return out(False, f"{kj} <= restart cost {cost_j / 1e3:.1f} kJ; keeping the current mix")


def decide_tp_window(
    forecast_tokens: float,
    modes: Sequence[ModeProfile],
    gpu_budget: int,
    current_counts: Mapping[int, int],
    window_s: float = 300.0,
    headroom_frac: float = 0.15,
    reconfig_cost_s: float = 60.0,
    idle_gpu_power_w: float = 0.0,
    count_idle_gpus: bool = True,
    min_pools: int = 1,
    reconfig_power: Literal["busy", "idle"] = "busy",
    solver: SolverName = "auto",
    pool_overhead_w: float = 1.0,
) -> TpWindowDecision:
    """The daemon's entry point every window: solve eq. 8, then apply the reconfiguration rule."""
    target = select_tp(
        forecast_tokens,
        modes,
        gpu_budget,
        window_s=window_s,
        headroom_frac=headroom_frac,
        idle_gpu_power_w=idle_gpu_power_w,
        count_idle_gpus=count_idle_gpus,
        min_pools=min_pools,
        solver=solver,
        pool_overhead_w=pool_overhead_w,
    )
    switch, reason, saving_j, cost_j, cur = _switch_rule(
        current_counts,
        target,
        window_s,
        reconfig_cost_s,
        modes,
        forecast_tokens,
        gpu_budget,
        headroom_frac,
        idle_gpu_power_w,
        count_idle_gpus,
        reconfig_power,
    )
    return TpWindowDecision(
        counts=dict(target.counts) if switch else dict(cur.counts),
        switch=switch,
        reason=reason,
        target=target,
        saving_j=saving_j,
        cost_j=cost_j,
        current=cur,
    )


def decide_tp_window_from_config(
    forecast_tokens: float,
    modes: Sequence[ModeProfile],
    gpu_budget: int,
    current_counts: Mapping[int, int],
    tp: TpConfig,
    idle_gpu_power_w: float,
) -> TpWindowDecision:
    """:func:`decide_tp_window` with every knob taken from the ``tp`` config section."""
    return decide_tp_window(
        forecast_tokens,
        modes,
        gpu_budget,
        current_counts,
        window_s=tp.window_s,
        headroom_frac=tp.capacity_headroom_frac,
        reconfig_cost_s=tp.reconfig_cost_s,
        idle_gpu_power_w=idle_gpu_power_w,
        count_idle_gpus=tp.count_idle_gpus,
        min_pools=tp.min_pools,
        reconfig_power=tp.reconfig_power,
        solver=tp.solver,
        pool_overhead_w=tp.pool_overhead_w,
    )
