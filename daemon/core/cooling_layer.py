"""The cooling layer as the daemon runs it: MPC, the PID baseline, or fixed setpoints.

Each wraps a pure controller from ``daemon/controllers`` with what the live loop needs: the
first setpoint at start-up, and for the MPC a state estimate. The rack's slow states (server
masses) are not measured, so the MPC keeps its own model instance running as an open-loop
observer on the applied setpoints and measured GPU powers, corrected every sample by the
measured GPU temperatures (see docs/cooling-control.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from daemon.config import CoolserveConfig
from daemon.core.policy import Policy


@dataclass(frozen=True)
class Observation:
    return_c: float
    supply_c: float
    airflow_m3s: float
    gpu_c: np.ndarray  # (N, G)
    gpu_power_w: np.ndarray  # (N, G)
    server_on: np.ndarray  # (N,)
    # The servers the decision plans for, when they differ from those on now (about to wake).
    plan_server_on: np.ndarray | None = None
    # (N, G) GPU power the MPC plans with over its horizon (None: the measured power held):
    # known load ahead, e.g. GPUs of pools still starting (daemon/core/power_ahead.py).
    gpu_power_ahead_w: np.ndarray | None = None

    @property
    def planned_on(self) -> np.ndarray:
        return self.server_on if self.plan_server_on is None else self.plan_server_on

    @property
    def planned_power_w(self) -> np.ndarray:
        return self.gpu_power_w if self.gpu_power_ahead_w is None else self.gpu_power_ahead_w


@dataclass(frozen=True)
class CoolingChoice:
    supply_c: float
    airflow_m3s: float
    feasible: bool
    reason: str


class PidLayer:
    name = "pid"
    plans_for_servers = False  # acts on the return error alone

    def __init__(self, cfg: CoolserveConfig) -> None:
        from daemon.controllers.pid import PidController

        self.cfg = cfg
        self.sample_s = cfg.pid.sample_s
        self.pid = PidController(cfg.pid, cfg.limits)

    def initial_setpoint(self) -> tuple[float, float]:
        return self.cfg.limits.supply_min_c, self.cfg.pid.fixed_airflow_m3s

    def decide(self, obs: Observation, dt_s: float) -> CoolingChoice:
        d = self.pid.update(obs.return_c, dt_s)
        return CoolingChoice(d.supply_c, d.airflow_m3s, True, d.reason)


class MpcLayer:
    name = "mpc"
    plans_for_servers = True  # predicts the zones for a given set of powered-on servers

    def __init__(self, cfg: CoolserveConfig) -> None:
        from daemon.controllers.mpc import CoolingMpc
        from simplant.thermal import ZonalRack

        self.cfg = cfg
        self.sample_s = cfg.mpc.sample_s
        self.model = ZonalRack(cfg.plant)  # the controller's own model instance
        # two levels: prefer the GPU operating target; when that is infeasible (e.g. GPUs at
        # full clock), fall back to the hard limits rather than to the safe setpoint
        self.mpc = CoolingMpc(self.model, cfg.limits, cfg.mpc)
        self.mpc_target = None
        t = cfg.mpc.gpu_target_c
        self.target_of_mean = cfg.mpc.gpu_target_of == "mean"
        if t is not None and self.target_of_mean:
            self.mpc_target = CoolingMpc(self.model, cfg.limits, cfg.mpc, gpu_mean_max_c=t)
        elif t is not None and t < cfg.limits.gpu_max_c:
            lim = cfg.limits.model_copy(update={"gpu_max_c": t})
            self.mpc_target = CoolingMpc(self.model, lim, cfg.mpc)
        self.state = self.model.initial_state()
        self.prev: tuple[float, float] | None = None

    def initial_setpoint(self) -> tuple[float, float]:
        lim = self.cfg.limits
        return lim.supply_min_c, lim.airflow_max_m3s

    def decide(self, obs: Observation, dt_s: float) -> CoolingChoice:
        """Setpoints now. ``dt_s``: time since the last regular decision. With
        ``obs.plan_server_on`` (servers about to wake) the decision is an extra one: it plans
        for those servers and changes no estimate (observer state, GPU bias), so the regular
        decision that follows the wake sees the same history as without it."""
        plan_only = obs.plan_server_on is not None
        st = self.model.step(
            self.state, obs.supply_c, obs.airflow_m3s, obs.gpu_power_w, obs.server_on, dt_s
        )
        st.gpu_c = np.array(obs.gpu_c, dtype=float, copy=True)
        if not plan_only:
            self.state = st
        prev = self.prev or (obs.supply_c, obs.airflow_m3s)
        if plan_only and self._zones_within_limits(st, prev, obs):
            return CoolingChoice(*prev, True, "the setpoints keep the zone limits as they are")
        kw = {
            "elapsed_s": dt_s,
            "applied_power_w": obs.gpu_power_w,
            # the measured return is for the servers on now; planning for servers about to
            # wake, the model's return for them would not be comparable (no bias this once)
            "measured_return_c": None if plan_only else obs.return_c,
            "commit": not plan_only,
        }
        d = None
        if self.mpc_target is not None:
            d = self.mpc_target.decide(st, obs.planned_power_w, obs.planned_on, prev, **kw)
            if not d.feasible or d.safe_mode:
                d = None
                if self._target_attainable(obs):
                    # the target can be met, only not within this horizon's slew limits:
                    # move towards the strongest cooling as fast as the slew limits allow
                    u = self._towards_strongest(prev)
                    self.prev = u
                    why = f"recovering towards the {self._target_name()}"
                    return CoolingChoice(u[0], u[1], True, why)
        if d is None:
            d = self.mpc.decide(st, obs.planned_power_w, obs.planned_on, prev, **kw)
            reason = d.reason
            if self.mpc_target is not None:
                reason = f"GPU target unattainable at this load; {reason}"
        else:
            reason = f"{self._target_name()}; {d.reason}"
        self.prev = (d.supply_c, d.airflow_m3s)
        return CoolingChoice(d.supply_c, d.airflow_m3s, d.feasible, reason)

    def _zones_within_limits(self, st, u: tuple[float, float], obs: Observation) -> bool:
        """Cold zones of the planned servers and the return within their limits (less the
        margin) at setpoints ``u``, by the model at its current state."""
        lim, margin = self.cfg.limits, self.cfg.mpc.temp_margin_c
        on = np.asarray(obs.planned_on, dtype=bool)
        z = self.model.zones(st, u[0], u[1], on)
        cold = float(np.max(np.asarray(z.cold_c)[on])) if on.any() else -np.inf
        return cold <= lim.cold_max_c - margin and float(z.return_c) <= lim.return_max_c - margin

    def _target_name(self) -> str:
        kind = "mean GPU target" if self.target_of_mean else "GPU target"
        return f"{kind} {self.cfg.mpc.gpu_target_c:g} C"

    def _target_attainable(self, obs: Observation) -> bool:
        """Would the strongest cooling keep every GPU (their mean, for a mean target) at the
        target at the current load?"""
        lim, m = self.cfg.limits, self.cfg.mpc
        ss = self.model.steady_state(
            lim.supply_min_c, lim.airflow_max_m3s, obs.planned_power_w, obs.planned_on
        )
        on = np.asarray(obs.planned_on, dtype=bool)
        if not on.any():
            return True
        gpus = np.asarray(ss.gpu_c)[on]
        level = float(gpus.mean()) if self.target_of_mean else float(gpus.max())
        return level <= m.gpu_target_c - m.temp_margin_c

    def _towards_strongest(self, prev: tuple[float, float]) -> tuple[float, float]:
        lim, m = self.cfg.limits, self.cfg.mpc
        supply = max(lim.supply_min_c, prev[0] - m.supply_slew_c_per_step)
        airflow = min(lim.airflow_max_m3s, prev[1] + m.airflow_slew_m3s_per_step)
        return supply, airflow


class StaticLayer:
    name = "static"
    plans_for_servers = False

    def __init__(self, cfg: CoolserveConfig, supply_c: float, airflow_m3s: float) -> None:
        self.sample_s = cfg.mpc.sample_s
        self.u = (supply_c, airflow_m3s)

    def initial_setpoint(self) -> tuple[float, float]:
        return self.u

    def decide(self, obs: Observation, dt_s: float) -> CoolingChoice:
        return CoolingChoice(*self.u, True, "static setpoints")


def make_cooling_controller(cfg: CoolserveConfig, policy: Policy):
    if policy.cooling == "mpc":
        return MpcLayer(cfg)
    if policy.cooling == "pid":
        return PidLayer(cfg)
    lim = cfg.limits
    return StaticLayer(
        cfg,
        lim.supply_min_c if policy.static_supply_c is None else policy.static_supply_c,
        lim.airflow_max_m3s if policy.static_airflow_m3s is None else policy.static_airflow_m3s,
    )
