"""The coolserve daemon: the four layers on their timescales, against three adapters.

* sizing every ``sizing.period_s`` (30 min): servers to keep on, hence the GPU budget
  (``sizing_layer.py``);
* TP window every ``tp.window_s`` (5 min): pool mix (MILP), placement plan (``tp_layer.py``),
  executed on idle GPUs (``switch_layer.py``);
* cooling every ``mpc.sample_s`` (60 s) / ``pid.sample_s`` (30 s): RCU setpoints
  (``cooling_layer.py``), written and acknowledged through ``cooling_writes.py``;
* per job (:class:`daemon.core.job_path.JobPath`): pool and clock;
* telemetry every ``telemetry_s``: GPU temperatures for the DVFS thermal bound, safety checks
  and safe mode (``safety_layer.py``), the queue guard and boost (``queue_layer.py``).

It only sees adapters through their interfaces and time through :class:`daemon.core.clock.Clock`,
so the dry run is this same object on simulated adapters and a virtual-time loop. Every layer
decision (sizing, TP window, switch, lanes, cooling, queue guard and boost, serving faults,
safety, overrides) goes to the decision log; the per-job clock decisions, one or more per
request, do not (a clock write the GPU refuses does): they show as the pools' clocks in
``/status`` and the metrics. On any exit, clocks and cooling go back to safe defaults.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adapters.cooling.base import CoolingUnit, CoolingUnitError
from adapters.gpu.base import GpuBackend, GpuError
from adapters.serving.base import PoolSpec, ServingBackend
from daemon.config import CoolserveConfig
from daemon.controllers.clock_map import build_clock_map, snap_down_mhz
from daemon.controllers.clock_precedence import job_clock_mhz
from daemon.controllers.planning_demand import observed_rate_span_s, planning_demand_tokens
from daemon.controllers.queue_boost import (
    BoostState,
    CompletionRate,
    QueueBoostParams,
)
from daemon.controllers.queue_guard import GuardState
from daemon.controllers.scale_in import ScaleInStabiliser
from daemon.core.clock import Clock
from daemon.core.cooling_writes import CoolingWrites
from daemon.core.decision_log import Decision, DecisionLog
from daemon.core.demand import DemandHistory
from daemon.core.dvfs_runtime import DvfsRuntime
from daemon.core.job_path import JobPath, PoolEntry
from daemon.core.policy import Policy, with_static_mix
from daemon.core.power_ahead import power_ahead_w
from daemon.core.switch_layer import PoolSwitcher
from daemon.profile import Profile

log = logging.getLogger("coolserve.daemon")
_MIN_RATE_SPAN_S = 10.0  # shortest span the observed demand rate is averaged over (s)

ForecastFn = Callable[[float, float], tuple[float, str]]
"""(now_s, horizon_s) -> (forecast total tokens over the horizon, source name)."""


@dataclass
class Adapters:
    gpu: GpuBackend
    cooling: CoolingUnit
    serving: ServingBackend


@dataclass
class Overrides:
    """Operator overrides from the REST API; thermal limits still outrank them."""

    supply_c: float | None = None
    airflow_m3s: float | None = None
    clock_mhz: int | None = None
    servers: int | None = None


@dataclass
class DaemonStatus:
    started: bool = False
    active_servers: int = 0
    pools: list[dict[str, Any]] = field(default_factory=list)
    supply_c: float | None = None
    airflow_m3s: float | None = None
    forecast_source: str = "none"
    safe_mode: bool = False
    switching: bool = False
    loop_failures: dict[str, int] = field(default_factory=dict)  # layer loop -> failures
    # Why the last setpoint write to the cooling unit failed; None once a write succeeds.
    cooling_unit_error: str | None = None


class Daemon:
    def __init__(
        self,
        cfg: CoolserveConfig,
        policy: Policy,
        adapters: Adapters,
        profile: Profile,
        forecast: ForecastFn,
        decisions: DecisionLog,
        clock: Clock | None = None,
        telemetry_s: float = 5.0,
        server_wake_s: float = 30.0,
        history: DemandHistory | None = None,
    ) -> None:
        self.cfg = cfg
        # a static-TP policy's per-server mix for this rack (ConfigError when none fits)
        self.policy = with_static_mix(
            policy, cfg.tp.modes, profile.tps, cfg.plant.rack.gpus_per_server
        )
        self.a = adapters
        self.profile = profile
        self.forecast = forecast
        self.decisions = decisions
        self.clock = clock or Clock()
        self.telemetry_s = telemetry_s
        self.server_wake_s = server_wake_s
        self.overrides = Overrides()
        self.status = DaemonStatus()
        self.cooling_writes = CoolingWrites(self)  # setpoints written and what the unit took
        self.history = history
        self._recent: deque[tuple[float, float]] = deque()
        self._observed_from_s: float | None = None  # first observed arrival or finish
        self._window_pending = False  # a TP re-plan was asked for while a switch ran
        self._guard = GuardState()
        self.pressure_boost_frac = cfg.sizing.queue_guard_boost_frac
        self.tp_scale_in = ScaleInStabiliser(cfg.tp.scale_in_stabilization_s)
        self.sizing_scale_in = ScaleInStabiliser(cfg.sizing.scale_in_stabilization_s)
        r = cfg.plant.rack
        self.n_servers = r.n_servers
        self.gpus_per_server = r.gpus_per_server
        self._gpus = adapters.gpu.gpus()
        supported = self._gpus[0].supported_graphics_clocks_mhz()
        self.default_clock_mhz = self._gpus[0].default_clock_mhz()
        self.clock_map = build_clock_map(profile.clocks_mhz, supported)
        self._supported_asc = sorted(supported)
        self._log_clock_map()
        self.min_clock_mhz = min(supported)
        idle = self.min_clock_mhz if cfg.dvfs.idle_clock == "min" else self.default_clock_mhz
        self.idle_clock_mhz = idle
        fixed = policy.fixed_clock_mhz or self.default_clock_mhz
        self.fixed_clock_mhz = self.snap(fixed)
        self.dvfs = DvfsRuntime(
            profile,
            self.clock_map,
            cfg.limits.gpu_max_c,
            cfg.dvfs.solver,
            max_slowdown_frac=cfg.dvfs.max_slowdown_frac,
        )
        self.jobs = JobPath(
            decide_clock=self._decide_clock,
            set_pool_clock=self._set_pool_clock,
            min_hold_s=cfg.dvfs.min_hold_s,
            hysteresis_mhz=cfg.dvfs.hysteresis_mhz,
            idle_clock_mhz=(
                self.fixed_clock_mhz if policy.dvfs == "fixed" else self.clock_map.applied_mhz[0]
            ),
        )
        self._boost = BoostState()
        self._completion = CompletionRate()
        self._boost_params: QueueBoostParams | None = None
        if cfg.dvfs.queue_boost and policy.dvfs == "per_job":
            d = cfg.dvfs
            wait = d.boost_trigger == "expected_wait"
            self._boost_params = QueueBoostParams(
                up_waiting_per_pool=d.boost_up_wait_s if wait else d.boost_up_waiting_per_pool,
                down_waiting_per_pool=(
                    d.boost_down_wait_s if wait else d.boost_down_waiting_per_pool
                ),
                hold_s=d.boost_hold_s,
                max_mhz=d.boost_max_mhz if d.boost_max_mhz is not None else self.fixed_clock_mhz,
            )
        lanes = cfg.lanes
        if policy.prompt_lanes and lanes.enabled:
            self.jobs.lane_threshold_tokens = lanes.prompt_threshold_tokens
            self.jobs.lane_long_share = lanes.initial_long_share
            self.jobs.lane_tau_s = lanes.share_tau_s
            self.jobs.lane_gen_token_weight = lanes.gen_token_weight
            self.jobs.lane_overflow_ratio = lanes.overflow_ratio
        if policy.job_priority:
            self.jobs.priority_mode = cfg.priority.mode
            self.jobs.priority_aging_per_s = cfg.priority.aging_per_s
        # profiled pool capacity at the clock each TP degree will run at (tokens/s)
        self.capacity_tokens_per_s: dict[int, float] = {}
        for tp in profile.tps:
            clk = (
                self.fixed_clock_mhz
                if policy.dvfs == "fixed"
                else (self.dvfs.planning_clock_mhz(tp))
            )
            self.capacity_tokens_per_s[tp] = profile.pool(
                tp
            ).capacity_tokens_per_s * self.dvfs.capacity_ratio(tp, clk)
        self.active_servers: list[bool] = [True] * self.n_servers
        self._switch_lock = asyncio.Lock()
        self._tasks: list[asyncio.Task] = []
        self._safe_until_s = -math.inf
        self._cooling_ctl: Any = None
        self._cooling_last_s: float | None = None  # time of the last cooling decision
        self._last_tp: dict[int, int] = {}
        self._rack_changed = asyncio.Event()
        self.switcher = PoolSwitcher(self)  # switch plans, pool health -> dispatch

    # --- demand the front end reports -------------------------------------------------------
    def observe_arrivals(self, t_s: float, context_tokens: float) -> None:
        """Context tokens of jobs that arrived (known at once), for the demand guard."""
        if self._observed_from_s is None:
            self._observed_from_s = t_s
        self._recent.append((t_s, context_tokens))

    def observe_finished(self, t_s: float, context_tokens: float, generated_tokens: float) -> None:
        """A finished job's (or a batch's) tokens, for the forecaster and the demand guard."""
        if self._observed_from_s is None:
            self._observed_from_s = t_s
        self._recent.append((t_s, generated_tokens))
        if self.history is not None:
            self.history.observe(t_s, context_tokens, generated_tokens)

    def demand_tokens(self, now_s: float, horizon_s: float, forecast_tokens: float) -> float:
        """Demand a layer plans for: the forecast, never below the observed recent rate, raised
        while the queue guard is active."""
        span = observed_rate_span_s(
            self.cfg.tp.window_s, now_s, self._observed_from_s, _MIN_RATE_SPAN_S
        )
        return planning_demand_tokens(
            forecast_tokens,
            self.recent_tokens(now_s, span),
            span,
            horizon_s,
            self.pressure_boost_frac if self._guard.boosted(now_s) else 0.0,
        )

    def recent_tokens(self, now_s: float, span_s: float) -> float:
        """Tokens of jobs finished in the last ``span_s`` seconds."""
        q = self._recent
        while q and q[0][0] < now_s - 3 * span_s:
            q.popleft()
        return float(sum(tok for t, tok in q if t >= now_s - span_s))

    # --- decisions that need the profile ---------------------------------------------------
    def _decide_clock(self, tp: int, job_class, temp_offset_k: float) -> int:
        override = self.overrides.clock_mhz
        return job_clock_mhz(
            safe_mode=self.safe_mode_holds(),
            lowest_mhz=self.clock_map.applied_mhz[0],
            override_mhz=None if override is None else self.snap(override),
            fixed_mhz=self.fixed_clock_mhz if self.policy.dvfs == "fixed" else None,
            dvfs_mhz=lambda: self.dvfs.clock_for(tp, job_class, temp_offset_k),
        )

    def snap(self, clock_mhz: float) -> int:
        """A requested clock -> the highest supported clock not above it."""
        return snap_down_mhz(clock_mhz, self._supported_asc)

    def _set_pool_clock(self, pool: PoolEntry, clock_mhz: int) -> None:
        for g in pool.gpu_indices:
            try:
                self._gpus[g].set_locked_clocks_mhz(clock_mhz, clock_mhz)
            except GpuError as e:
                self._record(
                    "dvfs",
                    {"pool": pool.pool_id},
                    {"clock_mhz": clock_mhz},
                    feasible=False,
                    reason=f"GPU {g}: {e}",
                )

    def _log_clock_map(self) -> None:
        self._record(
            "clock_map",
            {"requested_mhz": list(self.clock_map.requested_mhz)},
            {"applied_mhz": list(self.clock_map.applied_mhz)},
            reason="; ".join(self.clock_map.describe()),
        )

    def _record(
        self,
        layer: str,
        inputs: dict,
        output: dict,
        *,
        solve_ms: float | None = None,
        feasible: bool = True,
        reason: str = "",
    ) -> None:
        now = self.clock.now_s() if self._has_loop() else 0.0
        self.decisions.record(
            Decision(
                t_s=now,
                layer=layer,
                inputs=inputs,
                output=output,
                solve_ms=solve_ms,
                feasible=feasible,
                reason=reason,
                wall_time=self.clock.wall_time() if self._has_loop() else time.time(),
            )
        )

    @staticmethod
    def _has_loop() -> bool:
        try:
            asyncio.get_running_loop()
            return True
        except RuntimeError:
            return False

    # --- lifecycle -----------------------------------------------------------------------
    async def start(self) -> None:
        """Bring up the initial pools and cooling, then start the layer loops."""
        from daemon.core.cooling_layer import make_cooling_controller

        self._cooling_ctl = make_cooling_controller(self.cfg, self.policy)
        self.cooling_writes.listen()
        self._apply_cooling(*self._cooling_ctl.initial_setpoint(), reason="start-up")
        if self.policy.sizing == "static" and self.policy.static_servers is not None:
            n = self.policy.static_servers
        elif self.policy.sizing == "forecast":
            n = self._size(initial=True)
        else:
            n = self.n_servers
        self._set_active_servers(n, initial=True)
        await self._window(initial=True)
        self.status.started = True
        loops = {"cooling": self._cooling_loop, "telemetry": self._telemetry_loop}
        if self.a.cooling.heartbeat_period_s is not None:  # the unit's watchdog, kept fed
            loops["cooling_heartbeat"] = self.cooling_writes.heartbeat_loop
        if self.policy.sizing == "forecast":
            loops["sizing"] = self._sizing_loop
        if self.policy.tp == "milp":
            loops["tp_window"] = self._window_loop
        self._tasks = [
            asyncio.create_task(self._supervised(name, fn), name=name) for name, fn in loops.items()
        ]

    async def _supervised(self, name: str, loop: Callable[[], Awaitable[None]]) -> None:
        """Run a layer loop; if it fails (a bug, an unexpected adapter error), go to safe mode
        (safe cooling setpoints, lowest clocks), log it and restart the loop after a backoff
        (1, 2, 4 … 60 s of the daemon's clock)."""
        failures = 0
        while True:
            try:
                await loop()
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:
                failures += 1
                backoff_s = min(60.0, 2.0 ** (failures - 1))
                log.exception("%s loop failed (%d); restarting in %g s", name, failures, backoff_s)
                self.status.loop_failures[name] = failures
                self._record(
                    "safety",
                    {"loop": name, "failures": failures},
                    {"safe_mode": True, "restart_in_s": backoff_s},
                    feasible=False,
                    reason=f"{name} loop failed: {type(e).__name__}: {e}",
                )
                try:
                    self._enter_safe_mode(self.clock.now_s(), f"{name} loop failed")
                except Exception:  # the fault may be in safe mode's own path: restore all
                    log.exception("safe mode failed; resetting clocks and cooling")
                    self.fail_safe(f"{name} loop failed; safe mode failed")
                await self.clock.sleep(backoff_s)

    async def stop(self) -> None:
        """Stop the loops and put clocks and cooling back to safe defaults."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        self._tasks = []
        self.fail_safe("daemon stopped")

    def fail_safe(self, reason: str) -> None:
        """Reset every GPU clock and drive cooling to its safe setpoint; never raises."""
        errors: list[str] = []
        for g in self._gpus:
            try:
                g.reset_locked_clocks()
            except Exception as e:  # keep restoring the others
                errors.append(f"GPU {g.index}: {e}")
        try:
            self.a.cooling.write_setpoints(
                self.cfg.limits.supply_min_c, self.cfg.limits.airflow_max_m3s
            )
        except Exception as e:
            errors.append(f"cooling unit: {e}")
        self._record(
            "safety",
            {"reason": reason},
            {"restored": True, "errors": errors},
            feasible=not errors,
            reason=reason,
        )

    # --- sizing (30 min) -------------------------------------------------------------------
    def _size(self, initial: bool = False) -> int:
        from daemon.core.sizing_layer import decide_servers

        return decide_servers(self, initial)

    def _set_active_servers(self, n: int, initial: bool = False) -> None:
        """Keep the n servers nearest the RCU on (they get the coldest air)."""
        target = [i < n for i in range(self.n_servers)]
        waking = [i for i, on in enumerate(target) if on and not self.active_servers[i]]
        ctl = self._cooling_ctl
        if waking and not initial and getattr(ctl, "plans_for_servers", False) and self._has_loop():
            # Thermal limits first: a woken server changes the rack's air flows at once, so
            # the cooling unit gets setpoints planned for the new set of servers before it.
            wake_mask = np.array(self.active_servers, dtype=bool)
            wake_mask[waking] = True
            self._decide_cooling(server_on=wake_mask, why="before waking servers")
        for i in waking:
            self._server_standby(i, False)
        self.active_servers = [a or t for a, t in zip(self.active_servers, target, strict=True)]
        self._target_servers = target
        if initial:
            for i, on in enumerate(target):
                if not on:
                    self._server_standby(i, True)
            self.active_servers = target
        self.status.active_servers = sum(self.active_servers)

    def _server_standby(self, server: int, standby: bool) -> None:
        fn = getattr(self.a.gpu, "set_server_standby", None)
        if fn is not None:
            fn(server, standby)
        self._rack_changed.set()  # the cooling layer re-decides at once
        if standby:
            for g in range(server * self.gpus_per_server, (server + 1) * self.gpus_per_server):
                with contextlib.suppress(GpuError):
                    self._gpus[g].set_locked_clocks_mhz(self.min_clock_mhz, self.min_clock_mhz)

    async def _sizing_loop(self) -> None:
        period = self.cfg.sizing.period_s
        while True:
            await self.clock.sleep_until((math.floor(self.clock.now_s() / period) + 1) * period)
            await self._resize()

    async def _resize(self) -> None:
        """One sizing decision, the servers set, then the TP window for them."""
        n = self._size()
        grow = n > sum(self.active_servers)
        self._set_active_servers(n)
        if grow:
            await self.clock.sleep(self.server_wake_s)
        await self._window()

    def resize_now(self) -> bool:
        """Re-size at once (an operator changed the servers override), not at the next
        sizing period; False when the policy does not size by forecast."""
        if self.policy.sizing != "forecast" or not self.status.started:
            return False
        self._spawn("sizing", self._resize)
        return True

    # --- TP window (5 min) -----------------------------------------------------------------
    async def _window_loop(self) -> None:
        period = self.cfg.tp.window_s
        while True:
            await self.clock.sleep_until((math.floor(self.clock.now_s() / period) + 1) * period)
            await self._window()

    async def _window(self, initial: bool = False) -> None:
        from daemon.core.tp_layer import decide_window

        if self._switch_lock.locked():
            # a re-plan asked for during a switch (sizing's, the guard's) is not lost: it runs
            # once the switch is done, with the target servers of then
            self._window_pending = True
            self._record(
                "tp_window", {}, {}, reason="deferred: a switch is running; re-plans when it ends"
            )
            return
        async with self._switch_lock:
            self._window_pending = False
            now = self.clock.now_s()
            servers = [i for i in range(self.n_servers) if self._target_servers[i]]
            current = [
                PoolSpec(p.pool_id, p.tp, p.gpu_indices, p.gpu_indices[0] // self.gpus_per_server)
                for p in self.jobs.pools.values()
                if not p.draining
            ]
            t0 = time.perf_counter()
            plan, info = decide_window(self, now, servers, current, initial)
            self._record(
                "tp_window",
                info["inputs"],
                info["output"],
                solve_ms=(time.perf_counter() - t0) * 1e3,
                feasible=info.get("feasible", True),
                reason=info.get("reason", ""),
            )
            if plan is not None:
                self.status.switching = True
                try:
                    await self._execute(plan, initial)
                finally:
                    self.status.switching = False
            # servers that lost all pools go to standby
            for i in range(self.n_servers):
                if (
                    self.active_servers[i]
                    and not self._target_servers[i]
                    and not any(
                        p.gpu_indices[0] // self.gpus_per_server == i
                        for p in self.jobs.pools.values()
                    )
                ):
                    self._server_standby(i, True)
                    self.active_servers[i] = False
            self._update_lanes(self.clock.now_s())
            self.status.active_servers = sum(self.active_servers)
            self.status.pools = [
                {
                    "pool_id": p.pool_id,
                    "tp": p.tp,
                    "gpus": list(p.gpu_indices),
                    "clock_mhz": p.clock_mhz,
                    "in_flight": p.in_flight,
                }
                for p in self.jobs.pools.values()
            ]
        if self._window_pending:  # asked for while this switch ran: plan again now
            await self._window()

    def _update_lanes(self, now_s: float) -> None:
        """Re-split the pools into prompt lanes from the measured work shares (per window)."""
        jp = self.jobs
        if jp.lane_threshold_tokens is None:
            return
        share = jp.measured_long_share()
        split = jp.set_lane_share(jp.lane_long_share if share is None else share)
        self._record(
            "lanes",
            {"measured_long_share": share, "threshold_tokens": jp.lane_threshold_tokens},
            {
                "long_pools": list(split.long_pools) if split else [],
                "short_pools": list(split.short_pools) if split else [],
                "long_capacity_share": split.long_capacity_share if split else None,
            },
            reason="" if split else jp.one_lane_reason(),
        )

    async def _execute(self, plan, initial: bool) -> None:
        """Run a switch plan (:class:`daemon.core.switch_layer.PoolSwitcher`)."""
        await self.switcher.execute(plan)

    # --- cooling (30 s) --------------------------------------------------------------------
    def _apply_cooling(self, supply_c: float, airflow_m3s: float, reason: str) -> bool:
        """Write the setpoints (:meth:`daemon.core.cooling_writes.CoolingWrites.apply`)."""
        return self.cooling_writes.apply(supply_c, airflow_m3s, reason)

    def _cooling_write_result(self, setpoints: tuple[float, float] | None, error: str | None):
        self.cooling_writes.result(setpoints, error)

    async def _cooling_loop(self) -> None:
        period = self._cooling_ctl.sample_s
        self._cooling_last_s = self.clock.now_s()
        while True:
            waiter = asyncio.ensure_future(self._rack_changed.wait())
            try:  # the sample period, or earlier when the rack changed
                await asyncio.wait({waiter}, timeout=period)
            finally:
                waiter.cancel()
            self._rack_changed.clear()
            self._decide_cooling()

    def _decide_cooling(self, server_on: np.ndarray | None = None, why: str | None = None) -> None:
        """One cooling decision now, for the servers on; with ``server_on`` (servers about to
        wake) an extra one, planned for those, that leaves the regular decisions' timing and
        the controller's estimates alone."""
        ctl = self._cooling_ctl
        now = self.clock.now_s()
        last = self._cooling_last_s if self._cooling_last_s is not None else now
        elapsed = max(now - last, 1e-3)
        if server_on is None:
            self._cooling_last_s = now
        t0 = time.perf_counter()
        try:
            obs = self._observe(plan_server_on=server_on)
            d = ctl.decide(obs, elapsed)
        except (CoolingUnitError, GpuError) as e:
            self._record("cooling", {}, {}, feasible=False, reason=f"telemetry failed: {e}")
            self._apply_cooling(
                self.cfg.limits.supply_min_c,
                self.cfg.limits.airflow_max_m3s,
                "telemetry failed",
            )
            return
        ms = (time.perf_counter() - t0) * 1e3
        reason = d.reason if why is None else f"{why}: {d.reason}"
        if not self._apply_cooling(d.supply_c, d.airflow_m3s, reason):
            return  # logged, with this decision's reason, as a refused write
        out: dict[str, Any] = {
            "supply_c": self.cooling_writes.supply_c,
            "airflow_m3s": self.cooling_writes.airflow_m3s,
            "controller": ctl.name,
        }
        written_over = self.cooling_writes.why_not_proposed(d.supply_c, d.airflow_m3s)
        if written_over:  # the controller's own proposal, and what outranked it
            out["proposed"] = {"supply_c": d.supply_c, "airflow_m3s": d.airflow_m3s}
            reason = f"{reason}; written instead: {written_over}"
        self._record(
            "cooling",
            {"return_c": round(obs.return_c, 3), "max_gpu_c": round(float(obs.gpu_c.max()), 3)},
            out,
            solve_ms=ms,
            feasible=d.feasible,
            reason=reason,
        )

    def _observe(self, plan_server_on: np.ndarray | None = None):
        from daemon.core.cooling_layer import Observation

        temps_fn = getattr(self.a.gpu, "temperatures_c", None)
        powers_fn = getattr(self.a.gpu, "powers_w", None)
        if temps_fn is not None and powers_fn is not None:  # fast path (simulated rack)
            gpu_c = np.asarray(temps_fn(), dtype=float)
            power = np.asarray(powers_fn(), dtype=float)
        else:
            readings = [g.read() for g in self._gpus]
            gpu_c = np.array([r.temperature_c for r in readings])
            power = np.array([r.power_w for r in readings])
        reading = self.a.cooling.read()
        n, g = self.n_servers, self.gpus_per_server
        pools = self.jobs.pools.values()
        ahead = power_ahead_w(
            power.reshape(n, g),
            [p.gpu_indices for p in pools if not p.ready and not p.draining],
            [p.gpu_indices for p in pools if p.ready and not p.draining],
        )
        return Observation(
            return_c=reading.return_c,
            supply_c=reading.supply_c,
            airflow_m3s=reading.airflow_m3s,
            gpu_c=gpu_c.reshape(n, g),
            gpu_power_w=power.reshape(n, g),
            server_on=np.array(self.active_servers, dtype=bool),
            plan_server_on=plan_server_on,
            gpu_power_ahead_w=ahead,
        )

    # --- telemetry and safety --------------------------------------------------------------
    async def _telemetry_loop(self) -> None:
        from daemon.core.safety_layer import telemetry_tick

        while True:
            await self.clock.sleep(self.telemetry_s)
            await telemetry_tick(self, self.clock.now_s())

    async def _pool_waiting(self) -> tuple[float, int]:
        from daemon.core.queue_layer import pool_waiting

        return await pool_waiting(self)

    def _queue_boost(self, now: float, waiting: float, n_pools: int) -> None:
        from daemon.core.queue_layer import apply_queue_boost

        apply_queue_boost(self, now, waiting, n_pools)

    async def _queue_guard(self, now: float) -> None:
        from daemon.core.queue_layer import run_queue_guard

        await run_queue_guard(self, now)

    def _spawn(self, name: str, fn: Callable[[], Awaitable[None]]) -> None:
        """A one-off supervised task (a re-plan), kept until it is done so stop() can cancel it."""
        self._tasks = [t for t in self._tasks if not t.done()]
        self._tasks.append(asyncio.create_task(self._supervised(name, fn), name=name))

    async def _wake_then_window(self) -> None:
        await self.clock.sleep(self.server_wake_s)
        await self._window()

    def safe_mode_holds(self) -> bool:
        """True while safe mode is on and its hold time has not run out. Every decision and
        view asks this, not the flag, which is cleared (and logged) at the next telemetry tick."""
        if not self.status.safe_mode:
            return False
        try:
            return self.clock.now_s() < self._safe_until_s
        except RuntimeError:  # no running loop: trust the flag
            return True

    def _enter_safe_mode(self, now: float, reason: str) -> None:
        from daemon.core.safety_layer import enter_safe_mode

        enter_safe_mode(self, now, reason)
