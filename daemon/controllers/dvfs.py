"""Per-job DVFS (paper eq. 10): the clock of a job from its class's profile rows.

Problem (one job of class c on a pool of TP degree m, rows f of the profile):

    min_x  sum_f P(f) x_f
    s.t.   sum_f x_f = 1,  x_f in {0, 1}
           sum_f lat_c(f) x_f <= lat_max_c
           sum_f (theta(f) + offset) x_f <= theta_max

Ties are broken lexicographically: lowest power, then lowest latency, then lowest clock. Values
are compared on a fixed grid (``POWER_QUANTUM_W``, ``LATENCY_QUANTUM_S``, ``TEMP_QUANTUM_C``)
so that the enumeration and the MILP decide on identical integer data: two values closer than
one quantum are equal for both solvers, and a bound is met when the rounded value does not
exceed the rounded bound.

Two solvers that return the same decision on every table:

* :class:`DvfsRows` / :func:`decide_clock` -- exact enumeration for the request path: rows are
  sorted once by the tie-break key, so a decision is the first row meeting both bounds.
* :func:`decide_clock_milp` -- the paper's binary MILP through PuLP (HiGHS or CBC), solved
  lexicographically: stage 1 is eq. 10; stage 2 keeps the rows at the optimal power and
  minimises latency; stage 3 keeps those at that latency and minimises the clock (later stages
  run only while more than one row is left).

When no row meets both bounds the decision is infeasible and carries the safest row instead: the
lowest latency (the row that best meets the latency bound), then the lowest temperature, then
the lowest clock. Infeasibility is never an exception; malformed tables are (``ValueError``).

``temp_offset_c`` moves every profiled temperature by the same amount so the thermal bound uses
live data: pass the measured GPU temperature minus the profile's temperature at the clock the
GPU runs now (:func:`temperature_offset_c`), or a predicted rise.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from daemon.controllers.clock_map import ClockMap
    from daemon.profile import Profile

# Comparison grid: steps per unit (exact floats) and the step sizes they imply.
_PQ = 1_000.0  # steps per W (1 mW)
_LQ = 100_000.0  # steps per s (10 us)
_TQ = 1_000.0  # steps per °C (0.001 °C)
POWER_QUANTUM_W = 1.0 / _PQ
LATENCY_QUANTUM_S = 1.0 / _LQ
TEMP_QUANTUM_C = 1.0 / _TQ

_FEASIBLE = "lowest power meeting the latency and temperature bounds"

MilpSolver = Literal["auto", "highs", "cbc"]


@dataclass(frozen=True, slots=True)
class DvfsDecision:
    """The clock chosen for one job. ``temp_c`` is the predicted temperature (profile + offset)."""

    clock_mhz: int
    feasible: bool
    reason: str
    power_w: float
    latency_s: float
    temp_c: float


def _q_power(x: float) -> int:
    return round(x * _PQ)


def _q_latency(x: float) -> int:
    return round(x * _LQ)


def _q_temp(x: float) -> int:
    return round(x * _TQ)


_NO_BOUND = 1 << 62


def _q_bound(x: float, scale: float, name: str) -> int:
    """A bound (or offset) on the grid; +-inf is no bound, NaN a ``ValueError``."""
    try:
        return round(x * scale)
    except OverflowError:
        return _NO_BOUND if x > 0 else -_NO_BOUND
    except ValueError:
        raise ValueError(f"DVFS {name} must be a number; got {x!r}") from None


# Row layout (tuple for speed): power_q, latency_q, clock, temp_q, power_w, latency_s, temp_c.
_Row = tuple[int, int, int, int, float, float, float]


class DvfsRows:
    """The profile rows of one (TP degree, job class), prepared for fast decisions.

    ``clocks_mhz``, ``latency_s``, ``power_w`` and ``temp_c`` are aligned arrays (one row per
    clock the device applies; clocks distinct).
    """

    __slots__ = ("_by_key", "_rows", "_safest", "clocks_mhz", "latency_s", "power_w", "temp_c")

    def __init__(
        self,
        clocks_mhz: Sequence[int],
        latency_s: Sequence[float],
        power_w: Sequence[float],
        temp_c: Sequence[float],
    ) -> None:
        n = len(clocks_mhz)
        if n == 0:
            raise ValueError("DVFS table needs at least one clock row")
        if not (len(latency_s) == len(power_w) == len(temp_c) == n):
            raise ValueError(
                f"DVFS table arrays differ in length: clocks {n}, latency {len(latency_s)}, "
                f"power {len(power_w)}, temperature {len(temp_c)}"
            )
        clocks = tuple(int(c) for c in clocks_mhz)
        if len(set(clocks)) != n:
            raise ValueError(f"DVFS table clocks must be distinct; got {clocks}")
        rows: list[_Row] = []
        for c, lat, pw, t in zip(clocks, latency_s, power_w, temp_c, strict=True):
            lat, pw, t = float(lat), float(pw), float(t)
            if c <= 0:
                raise ValueError(f"clock {c} MHz must be positive")
            if not (math.isfinite(lat) and lat >= 0.0):
                raise ValueError(f"latency at {c} MHz must be finite and >= 0; got {lat}")
            if not (math.isfinite(pw) and pw >= 0.0):
                raise ValueError(f"power at {c} MHz must be finite and >= 0; got {pw}")
            if not math.isfinite(t):
                raise ValueError(f"temperature at {c} MHz must be finite; got {t}")
            rows.append((_q_power(pw), _q_latency(lat), c, _q_temp(t), pw, lat, t))
        self.clocks_mhz = clocks
        self.latency_s = tuple(r[5] for r in rows)
        self.power_w = tuple(r[4] for r in rows)
        self.temp_c = tuple(r[6] for r in rows)
        self._rows: tuple[_Row, ...] = tuple(rows)
        # Tie-break order (power, latency, clock): the first feasible row is the optimum.
        self._by_key: tuple[_Row, ...] = tuple(sorted(rows, key=lambda r: (r[0], r[1], r[2])))
        # Safest row (latency, temperature, clock); a common offset does not change it.
        self._safest: _Row = min(rows, key=lambda r: (r[1], r[3], r[2]))

    def __len__(self) -> int:
        return len(self._rows)

    def decide(
        self, latency_max_s: float, temp_max_c: float, temp_offset_c: float = 0.0
    ) -> DvfsDecision:
        """Lowest-power clock meeting ``latency_max_s`` and ``temp_max_c`` (enumeration)."""
        lat_b = _q_bound(latency_max_s, _LQ, "latency bound")
        tmp_b = _q_bound(temp_max_c, _TQ, "temperature bound") - _q_bound(
            temp_offset_c, _TQ, "temperature offset"
        )
        for r in self._by_key:
            if r[1] <= lat_b and r[3] <= tmp_b:
                return DvfsDecision(r[2], True, _FEASIBLE, r[4], r[5], r[6] + temp_offset_c)
        return self._infeasible(lat_b, tmp_b, latency_max_s, temp_max_c, temp_offset_c)

    def _infeasible(
        self,
        lat_b: int,
        tmp_b: int,
        latency_max_s: float,
        temp_max_c: float,
        offset_c: float,
        safe_index: int | None = None,
    ) -> DvfsDecision:
        """The safest row (``safe_index``, else the precomputed one) with the reason."""
        s = self._safest if safe_index is None else self._rows[safe_index]
        lat_ok = [r for r in self._rows if r[1] <= lat_b]
        if not lat_ok:
            reason = (
                f"infeasible: no clock meets latency <= {latency_max_s:.4g} s "
                f"(fastest {s[5]:.4g} s at {s[2]} MHz); running the lowest-latency clock"
            )
        else:
            coolest = min(lat_ok, key=lambda r: (r[3], r[2]))
            reason = (
                f"infeasible: clocks meeting latency <= {latency_max_s:.4g} s exceed "
                f"temperature {temp_max_c:.4g} °C (coolest {coolest[6] + offset_c:.4g} °C at "
                f"{coolest[2]} MHz, offset {offset_c:+.3g} °C); running the lowest-latency clock"
            )
        return DvfsDecision(s[2], False, reason, s[4], s[5], s[6] + offset_c)

    def quantized_rows(self) -> tuple[tuple[int, int, int, int], ...]:
        """(clock_mhz, power_q, latency_q, temp_q) per row, in input order (for the MILP)."""
        return tuple((r[2], r[0], r[1], r[3]) for r in self._rows)

    def row_of(self, clock_mhz: int) -> int:
        """Index of the row with this clock (``ValueError`` if absent)."""
        return self.clocks_mhz.index(int(clock_mhz))


DvfsTable = DvfsRows
"""Alias of :class:`DvfsRows` (not :class:`daemon.profile.DvfsTable`, the file's raw arrays)."""


def decide_clock(
    clocks_mhz: Sequence[int],
    latency_s: Sequence[float],
    power_w: Sequence[float],
    temp_c: Sequence[float],
    *,
    latency_max_s: float,
    temp_max_c: float,
    temp_offset_c: float = 0.0,
) -> DvfsDecision:
    """Enumeration solver on plain arrays (builds a :class:`DvfsRows`; reuse one when hot)."""
    return DvfsRows(clocks_mhz, latency_s, power_w, temp_c).decide(
        latency_max_s, temp_max_c, temp_offset_c
    )


_HIGHS_AVAILABLE: bool | None = None


def _solver(name: MilpSolver) -> Any:
    import pulp

    global _HIGHS_AVAILABLE
    if name in ("auto", "highs"):
        if _HIGHS_AVAILABLE is None:
            try:
                _HIGHS_AVAILABLE = bool(pulp.HiGHS(msg=False).available())
            except Exception:  # highspy missing or broken: fall back to CBC
                _HIGHS_AVAILABLE = False
        if _HIGHS_AVAILABLE:
            return pulp.HiGHS(msg=False, gapRel=0.0, gapAbs=0.0)
        if name == "highs":
            raise RuntimeError("HiGHS solver requested but highspy is not available")
    # The CBC binary bundled with PuLP, through the non-deprecated COIN_CMD interface.
    return pulp.COIN_CMD(path=pulp.PULP_CBC_CMD.pulp_cbc_path, msg=False, gapRel=0.0, gapAbs=0.0)


def _lex_solve(
    rows: Sequence[tuple[int, int, int, int]],
    bounds: Sequence[tuple[int, int]],
    objectives: Sequence[int],
    solver: Any,
) -> int | None:
    """Lexicographic binary MILP over one-hot ``x``: the chosen row, or None if infeasible.

    ``rows`` hold integer columns; ``bounds`` are (column, limit) constraints
    ``sum_f rows[f][column] x_f <= limit``; ``objectives`` are columns minimised in turn, each
    stage keeping only the rows that reach the previous optimum (``x_f`` fixed to 0 elsewhere).
    """
    import pulp

    prob = pulp.LpProblem("dvfs_eq10", pulp.LpMinimize)
    x = [prob.add_variable(f"x_{i}", cat=pulp.LpBinary) for i in range(len(rows))]
    prob += pulp.lpSum(x) == 1, "one_hot"
    for k, (col, limit) in enumerate(bounds):
        row = _bound_row(rows, x, col, limit)
        if row is not None:
            prob += row <= 0, f"b{k}"
    chosen: int | None = None
    for col in objectives:
        if any(r[col] for r in rows):
            prob.setObjective(pulp.lpSum(r[col] * xi for r, xi in zip(rows, x, strict=True)))
        else:  # all-zero objective: use sum(x) == 1, constant on the feasible set (PuLP would
            prob.setObjective(pulp.lpSum(x))  # otherwise write a dummy column CBC rejects)
        status = pulp.LpStatus[prob.solve(solver)]
        if status == "Infeasible" and chosen is None:
            return None
        if status != "Optimal":
            raise RuntimeError(f"DVFS MILP: solver {solver.name} returned status {status!r}")
        values = [xi.value() or 0.0 for xi in x]
        chosen = max(range(len(rows)), key=lambda i: values[i])
        # Next stage: only rows that reach this optimum (x_f = 0 elsewhere; exact for one-hot).
        optimum = rows[chosen][col]
        for r, xi in zip(rows, x, strict=True):
            if r[col] > optimum:
                xi.upBound = 0
        if sum(1 for xi in x if xi.upBound != 0) == 1:
            break  # a single candidate left: later stages cannot change the choice
    assert chosen is not None
    for col, limit in bounds:  # exact check of the solver's answer on the integer data
        if rows[chosen][col] > limit:
            raise RuntimeError(f"DVFS MILP: solver {solver.name} returned a row over a bound")
    return chosen


def _bound_row(rows: Sequence[tuple[int, ...]], x: Sequence[Any], col: int, limit: int) -> Any:
    """``sum_f a_f x_f <= limit`` written as ``sum_f clip(a_f - limit, -1, 1) x_f <= 0``.

    Exact for one-hot ``x`` (the row then reads ``a_chosen <= limit``) and keeps coefficients in
    {-1, 0, 1}, so solver feasibility tolerances (~1e-7 relative) cannot admit a row that misses
    the bound by one quantum. Returns None when no coefficient is positive: the row then holds
    for every one-hot ``x`` (and PuLP cannot write an all-zero row to MPS).
    """
    import pulp

    terms = [(max(-1, min(1, r[col] - limit)), xi) for r, xi in zip(rows, x, strict=True)]
    if not any(a > 0 for a, _ in terms):
        return None
    return pulp.lpSum(a * xi for a, xi in terms if a != 0)


def decide_clock_milp(
    clocks_mhz: Sequence[int],
    latency_s: Sequence[float],
    power_w: Sequence[float],
    temp_c: Sequence[float],
    *,
    latency_max_s: float,
    temp_max_c: float,
    temp_offset_c: float = 0.0,
    solver: MilpSolver = "auto",
) -> DvfsDecision:
    """The paper's binary MILP (eq. 10) through PuLP, with the same tie-break and fallback."""
    table = DvfsRows(clocks_mhz, latency_s, power_w, temp_c)
    rows = table.quantized_rows()  # (clock, power_q, latency_q, temp_q)
    lat_b = _q_bound(latency_max_s, _LQ, "latency bound")
    tmp_b = _q_bound(temp_max_c, _TQ, "temperature bound") - _q_bound(
        temp_offset_c, _TQ, "temperature offset"
    )
    s = _solver(solver)
    idx = _lex_solve(rows, [(2, lat_b), (3, tmp_b)], [1, 2, 0], s)
    if idx is not None:
        return DvfsDecision(
            table.clocks_mhz[idx],
            True,
            _FEASIBLE,
            table.power_w[idx],
            table.latency_s[idx],
            table.temp_c[idx] + temp_offset_c,
        )
    safe = _lex_solve(rows, [], [2, 3, 0], s)  # lowest latency, temperature, clock
    if safe is None:  # an unconstrained one-hot problem is always feasible
        raise RuntimeError("DVFS MILP: solver failed on the unconstrained fallback problem")
    return table._infeasible(lat_b, tmp_b, latency_max_s, temp_max_c, temp_offset_c, safe)


def temperature_offset_c(
    measured_temp_c: float,
    clocks_mhz: Sequence[int],
    temp_c: Sequence[float],
    current_clock_mhz: float,
) -> float:
    """Measured GPU temperature minus the profile's temperature at the current clock (°C).

    The profile temperature is interpolated linearly between rows and held flat outside them.
    """
    if len(clocks_mhz) == 0 or len(clocks_mhz) != len(temp_c):
        raise ValueError("clocks_mhz and temp_c must be non-empty and aligned")
    pts = sorted(zip((float(c) for c in clocks_mhz), (float(t) for t in temp_c), strict=True))
    f = float(current_clock_mhz)
    if f <= pts[0][0]:
        ref = pts[0][1]
    elif f >= pts[-1][0]:
        ref = pts[-1][1]
    else:
        ref = pts[-1][1]
        for (c0, t0), (c1, t1) in itertools.pairwise(pts):
            if c0 <= f <= c1:
                ref = t0 + (t1 - t0) * (f - c0) / (c1 - c0)
                break
    return float(measured_temp_c) - ref


class DvfsPolicy:
    """Every (TP degree, class) table of a profile prepared once, for the request path.

    ``profile`` is a :class:`daemon.profile.Profile`; with ``clock_map`` (built from the
    profile's ``clocks_mhz``) the rows are collapsed onto the clocks the device applies, and
    decisions return applied clocks. Latency bounds default to the profile's class bounds.
    """

    __slots__ = ("_bounds", "_rows", "clock_map", "profile")

    def __init__(self, profile: Profile, clock_map: ClockMap | None = None) -> None:
        self.profile = profile
        self.clock_map = clock_map
        if clock_map is not None and tuple(clock_map.requested_mhz) != tuple(profile.clocks_mhz):
            raise ValueError(
                f"clock map levels {clock_map.requested_mhz} differ from the profile's "
                f"clocks_mhz {profile.clocks_mhz}"
            )
        self._bounds = {int(c): float(v) for c, v in profile.latency_bound_s.items()}
        self._rows: dict[tuple[int, int], DvfsRows] = {}
        for tp, by_cls in profile.dvfs.items():
            for cls, t in by_cls.items():
                lat = [float(v) for v in t.latency_s]
                pw = [float(v) for v in t.power_w]
                temp = [float(v) for v in t.temp_c]
                if clock_map is None:
                    rows = DvfsRows(profile.clocks_mhz, lat, pw, temp)
                else:
                    rows = clock_map.dvfs_rows(lat, pw, temp)
                self._rows[(int(tp), int(cls))] = rows

    def rows(self, tp: int, cls: int) -> DvfsRows:
        try:
            return self._rows[(int(tp), int(cls))]
        except KeyError:
            raise KeyError(
                f"no DVFS rows for TP{tp} class {cls!r}; TP degrees {sorted(self.profile.dvfs)}"
            ) from None

    def latency_bound_s(self, cls: int) -> float:
        return self._bounds[int(cls)]

    def decide(
        self,
        tp: int,
        cls: int,
        temp_max_c: float,
        temp_offset_c: float = 0.0,
        latency_max_s: float | None = None,
    ) -> DvfsDecision:
        """Enumeration decision for one job (``cls`` a :class:`JobClass` or its int code)."""
        bound = self._bounds[int(cls)] if latency_max_s is None else latency_max_s
        return self._rows[(int(tp), int(cls))].decide(bound, temp_max_c, temp_offset_c)

    def decide_milp(
        self,
        tp: int,
        cls: int,
        temp_max_c: float,
        temp_offset_c: float = 0.0,
        latency_max_s: float | None = None,
        solver: MilpSolver = "auto",
    ) -> DvfsDecision:
        """The same decision through the paper's MILP (for checks and the dry-run report)."""
        r = self.rows(tp, cls)
        return decide_clock_milp(
            r.clocks_mhz,
            r.latency_s,
            r.power_w,
            r.temp_c,
            latency_max_s=self._bounds[int(cls)] if latency_max_s is None else latency_max_s,
            temp_max_c=temp_max_c,
            temp_offset_c=temp_offset_c,
            solver=solver,
        )

    def temperature_offset_c(
        self, tp: int, cls: int, measured_temp_c: float, current_clock_mhz: float
    ) -> float:
        """Measured die temperature minus this class's profiled temperature at the clock now."""
        r = self.rows(tp, cls)
        return temperature_offset_c(measured_temp_c, r.clocks_mhz, r.temp_c, current_clock_mhz)


def decide_for_job(
    profile: Profile,
    tp: int,
    cls: int,
    *,
    temp_max_c: float,
    temp_offset_c: float = 0.0,
    latency_max_s: float | None = None,
    clock_map: ClockMap | None = None,
    solver: Literal["enumerate", "milp"] = "enumerate",
) -> DvfsDecision:
    """One job's clock from a profile (convenience; hot paths keep a :class:`DvfsPolicy`)."""
    policy = DvfsPolicy(profile, clock_map)
    if solver == "milp":
        return policy.decide_milp(tp, cls, temp_max_c, temp_offset_c, latency_max_s)
    if solver != "enumerate":
        raise ValueError(f"unknown DVFS solver {solver!r}; expected 'enumerate' or 'milp'")
    return policy.decide(tp, cls, temp_max_c, temp_offset_c, latency_max_s)
