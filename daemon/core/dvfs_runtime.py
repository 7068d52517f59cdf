"""DVFS on the request path: profile rows on the device's clocks, decisions cached.

A decision depends only on (TP degree, job class, thermal offset), so it is cached with the
offset rounded to ``offset_step_k``; the cache is what makes per-job DVFS cost a dict lookup.
"""

from __future__ import annotations

import numpy as np

from daemon.controllers.clock_map import ClockMap
from daemon.controllers.dvfs import DvfsTable, decide_clock_milp, temperature_offset_c
from daemon.job_classes import CLASSES, JobClass
from daemon.profile import Profile


class DvfsRuntime:
    def __init__(
        self,
        profile: Profile,
        clock_map: ClockMap,
        temp_max_c: float,
        solver: str = "enumerate",
        offset_step_k: float = 0.5,
        max_slowdown_frac: float | None = None,
    ) -> None:
        self.profile = profile
        self.clock_map = clock_map
        self.temp_max_c = temp_max_c
        self.solver = solver
        self.offset_step_k = offset_step_k
        self.tables: dict[tuple[int, JobClass], DvfsTable] = {}
        for tp in profile.tps:
            for c in CLASSES:
                t = profile.dvfs_table(tp, c)
                self.tables[(tp, c)] = clock_map.dvfs_table(t.latency_s, t.power_w, t.temp_c)
        # eq. 10's bound: the profile's SLO bound, tightened to a slowdown tolerance over the
        # class's fastest profiled latency (on TP-independent terms: the fastest over all TPs)
        self.bounds = dict(profile.latency_bound_s)
        self.tp_bounds: dict[tuple[int, JobClass], float] = {}
        for (tp, c), t in self.tables.items():
            b = self.bounds[c]
            if max_slowdown_frac is not None:
                b = min(b, (1.0 + max_slowdown_frac) * min(t.latency_s))
            self.tp_bounds[(tp, c)] = b
        self._cache: dict[tuple[int, JobClass, int], int] = {}
        self._ref_temp_c: dict[tuple[int, float], float] = {}  # (tp, clock) -> profile temp
        self.decisions = 0
        self.infeasible = 0

    def clock_for(self, tp: int, job_class: JobClass, temp_offset_k: float) -> int:
        """The clock (MHz, a supported one) a job of this class needs on a TP-``tp`` pool."""
        q = round(temp_offset_k / self.offset_step_k)
        key = (tp, job_class, q)
        c = self._cache.get(key)
        if c is not None:
            return c
        table = self.tables[(tp, job_class)]
        off = q * self.offset_step_k
        bound = self.tp_bounds[(tp, job_class)]
        if self.solver == "milp":
            d = decide_clock_milp(
                table.clocks_mhz,
                table.latency_s,
                table.power_w,
                table.temp_c,
                latency_max_s=bound,
                temp_max_c=self.temp_max_c,
                temp_offset_c=off,
            )
        else:
            d = table.decide(bound, self.temp_max_c, off)
        self.decisions += 1
        if not d.feasible:
            self.infeasible += 1
        self._cache[key] = d.clock_mhz
        return d.clock_mhz

    def planning_clock_mhz(self, tp: int) -> int:
        """The clock a TP-``tp`` pool runs at when it serves every class (the max they need)."""
        return max(self.clock_for(tp, c, 0.0) for c in CLASSES)

    def capacity_ratio(self, tp: int, clock_mhz: float) -> float:
        """Throughput at ``clock_mhz`` relative to the profile's pool reference clock.

        Estimated from the profile's own rows: service time of the slowest class (L) at the
        reference clock over that at ``clock_mhz`` (linear interpolation between rows).
        """
        t = self.tables[(tp, JobClass.L)]
        ref = self.profile.pool(tp).reference_clock_mhz
        lat_ref = float(np.interp(ref, t.clocks_mhz, t.latency_s))
        lat_f = float(np.interp(clock_mhz, t.clocks_mhz, t.latency_s))
        return min(1.0, lat_ref / lat_f) if clock_mhz < ref else lat_ref / lat_f

    def temp_offset_k(self, tp: int, clock_mhz: float, measured_max_c: float) -> float:
        """Measured pool temperature minus the profile's (class M rows) at the current clock."""
        key = (tp, float(clock_mhz))
        ref = self._ref_temp_c.get(key)
        if ref is None:  # the profile's temperature at this clock, interpolated once
            t = self.tables[(tp, JobClass.M)]
            ref = self._ref_temp_c[key] = -temperature_offset_c(
                0.0, t.clocks_mhz, t.temp_c, clock_mhz
            )
        return float(measured_max_c) - ref
