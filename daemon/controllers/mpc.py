"""Cooling MPC (paper eq. 9): choose (theta_RCU, Phi_RCU) over a short horizon with SLSQP.

Decision variables: u_k = (supply_c, airflow_m3s), k = 0..Np-1, each held for ``sample_s``.
Objective: sum over the horizon of the cooling power (source Q_load/COP + fan), trapezoid over
each sample, plus a tiny move penalty. Constraints: actuator bounds, slew limits between samples
(and from the applied setpoint), cold zones <= cold_max, return <= return_max at the start and
end of each sample, every GPU <= gpu_max at the end of each sample, and optionally the same
limits on the steady state at the last input (terminal constraint). All temperature limits are
backed off by ``temp_margin_c``.

The prediction model is the MPC's own :class:`ZonalRack` (quasi-steady zones, exact exponential
servers/GPUs), so a mismatched model can be tested. Measured zone temperatures, when given, shift
the predicted cold and return temperatures by the current model error (offset-free correction).

On infeasibility or solver failure the decision is the safe setpoint (coldest supply, most
airflow, regardless of slew limits) with ``feasible=False`` and the reason. No clocks here: the
caller measures solve time; the decision reports SLSQP's iteration count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from daemon.config import LimitsConfig, MpcConfig
from simplant.cooling_power import fan_power_w
from simplant.thermal import HorizonPredictor, RackState, ZonalRack, Zones

_FEAS_TOL_C = 1e-3


@dataclass(frozen=True, slots=True)
class MpcDecision:
    supply_c: float
    airflow_m3s: float
    feasible: bool
    reason: str
    predicted_cooling_power_w: float  # mean over the horizon
    predicted_cold_max_c: float
    predicted_return_max_c: float
    predicted_gpu_max_c: float
    iterations: int
    plan: tuple[tuple[float, float], ...]  # (supply_c, airflow_m3s) per horizon step
    safe_mode: bool


class _Prediction:
    """One candidate's prediction: objective, constraint slack, and (on demand) the maxima."""

    __slots__ = ("_ctx", "_temps", "_u_last", "cooling_w", "objective_kw", "slack")

    def __init__(
        self,
        objective_kw: float,
        cooling_w: np.ndarray,
        slack: np.ndarray,
        temps: np.ndarray,
        u_last: tuple[float, float],
        ctx: _Context,
    ) -> None:
        self.objective_kw = objective_kw
        self.cooling_w = cooling_w  # (Np,) mean cooling power per sample (W)
        self.slack = slack  # constraint values, >= 0 when feasible (K)
        self._temps = temps  # the constrained temperatures, bias-corrected (deg C)
        self._u_last = u_last
        self._ctx = ctx

    def _max(self, seg: slice, empty: float) -> float:
        v = self._temps[seg]
        return float(v.max()) if v.size else empty

    @property
    def cold_max_c(self) -> float:
        return self._max(self._ctx.seg_cold, -np.inf)

    @property
    def return_max_c(self) -> float:
        return self._max(self._ctx.seg_return, -np.inf)

    @property
    def gpu_max_c(self) -> float:
        return self._max(self._ctx.seg_gpu, -np.inf)

    @property
    def gpu_mean_c(self) -> float:
        """The warmest predicted mean GPU temperature (NaN without a mean constraint)."""
        seg = self._ctx.seg_gpu_mean
        return self._max(seg, np.nan) if seg is not None else np.nan

    @property
    def terminal(self) -> tuple[float, ...]:
        """(supply, airflow, GPU max, cold max, return) at the steady state; () without it."""
        c = self._ctx
        if c.seg_ss_cold is None:
            return ()
        return (
            *self._u_last,
            self._max(c.seg_ss_gpu, np.nan),
            self._max(c.seg_ss_cold, np.nan),
            float(self._temps[c.seg_ss_return][0]),
        )


@dataclass(frozen=True, slots=True)
class _Context:
    """Per decision: the horizon predictor from the current state, and the constraint layout.

    The constrained temperatures of a candidate form one vector (cold zones at the start, then
    at the end of each sample; return at the start and end; the GPUs of powered-on servers;
    then the steady cold zones, return and GPUs); slack = limit - temperature.
    """

    predictor: HorizonPredictor
    gpu_on: list[np.ndarray | None]  # powered-on servers per sample (None: all)
    ss_gpu_on: np.ndarray | None  # powered-on servers at the last sample (steady GPUs)
    bias: np.ndarray  # added to the model's temperatures (measured - modelled), K
    limit: np.ndarray  # per temperature, deg C (margins applied)
    seg_cold: slice
    seg_return: slice
    seg_return_start: slice
    seg_return_end: slice
    seg_gpu: slice
    seg_ss_cold: slice | None
    seg_ss_return: slice | None
    seg_ss_gpu: slice | None
    gpu_mean: bool = False  # the mean-GPU rows (per sample, then steady) come last
    seg_gpu_mean: slice | None = None


class CoolingMpc:
    """Economic MPC of the RCU; keeps its last plan for the warm start (``reset`` clears it).

    ``gpu_mean_max_c``: also keep the mean GPU temperature of the powered-on servers at or below
    this (deg C, less the margin) at the end of each sample and at the steady state.
    """

    def __init__(
        self,
        model: ZonalRack,
        limits: LimitsConfig,
        cfg: MpcConfig,
        gpu_mean_max_c: float | None = None,
    ) -> None:
        self.model = model
        self.gpu_mean_max_c = gpu_mean_max_c
        self.limits = limits
        self.cfg = cfg
        self._lo = np.array([limits.supply_min_c, limits.airflow_min_m3s])
        self._span = np.array(
            [
                limits.supply_max_c - limits.supply_min_c,
                limits.airflow_max_m3s - limits.airflow_min_m3s,
            ]
        )
        self._span[self._span <= 0.0] = 1.0  # a fixed actuator: z is irrelevant there
        self._slew_z = (
            np.array([cfg.supply_slew_c_per_step, cfg.airflow_slew_m3s_per_step]) / self._span
        )
        self._gpu_decay = float(np.exp(-cfg.sample_s / model.params.gpu_thermal.tau_s))
        self._last_plan_z: np.ndarray | None = None
        self.gpu_bias_c = np.zeros((model.n_servers, model.gpus_per_server))
        self._last_obs: tuple[RackState, np.ndarray, np.ndarray] | None = None
        np_ = cfg.horizon_steps
        self._z_safe = np.tile([0.0, 1.0], np_)
        self._slew_rows: dict[tuple[int, bool], tuple[np.ndarray, np.ndarray]] = {}
        # COP over the supply range (a quadratic: its ends and its vertex); inputs are clipped
        # to the limits, so a positive minimum here makes the per-candidate check unnecessary.
        cp = model.params.cooling_power
        s_lo, s_hi = limits.supply_min_c, limits.supply_max_c
        s_chk = [s_lo, s_hi]
        if cp.cop_a2 != 0.0 and s_lo < -cp.cop_a1 / (2 * cp.cop_a2) < s_hi:
            s_chk.append(-cp.cop_a1 / (2 * cp.cop_a2))
        self._cop_positive = all((cp.cop_a2 * x + cp.cop_a1) * x + cp.cop_a0 > 0 for x in s_chk)

    def reset(self) -> None:
        """Forget the previous plan and the GPU bias estimate (next decision starts cold)."""
        self._last_plan_z = None
        self.gpu_bias_c = np.zeros_like(self.gpu_bias_c)
        self._last_obs = None

    def _update_gpu_bias(
        self,
        state: RackState,
        previous_u: tuple[float, float],
        elapsed_s: float,
        applied_power_w: np.ndarray | None,
    ) -> None:
        """Offset-free correction: the one-sample GPU prediction error, scaled to a steady bias.

        A constant error b in the GPU target shows up after dt as (1 - e^(-dt/tau)) * b.
        """
        if self._last_obs is None or not elapsed_s > 0.0 or self.cfg.gpu_bias_gain <= 0.0:
            return
        last_state, last_power, last_on = self._last_obs
        power = last_power if applied_power_w is None else applied_power_w
        m = self.model
        pred = m.step(last_state, previous_u[0], previous_u[1], power, last_on, elapsed_s).gpu_c
        w = 1.0 - float(np.exp(-elapsed_s / m.params.gpu_thermal.tau_s))
        pred = pred + w * self.gpu_bias_c
        err = np.where(last_on[:, None], state.gpu_c - pred, 0.0)
        lim = self.cfg.gpu_bias_max_c
        self.gpu_bias_c = np.clip(self.gpu_bias_c + self.cfg.gpu_bias_gain * err / w, -lim, lim)

    # ------------------------------------------------------------------ helpers
    def _u(self, z: np.ndarray) -> np.ndarray:
        return self._lo + z.reshape(-1, 2) * self._span

    def _forecast(self, gpu_power_forecast_w: ArrayLike) -> np.ndarray:
        n, g, np_ = self.model.n_servers, self.model.gpus_per_server, self.cfg.horizon_steps
        p = np.asarray(gpu_power_forecast_w, dtype=float)
        if p.ndim == 0 or p.shape == (n, g):
            return np.broadcast_to(p, (np_, n, g))
        if p.ndim == 3 and p.shape[1:] == (n, g) and p.shape[0] >= 1:
            if p.shape[0] >= np_:
                return p[:np_]
            return np.concatenate([p, np.repeat(p[-1:], np_ - p.shape[0], axis=0)])
        raise ValueError(
            f"gpu_power_forecast_w must be scalar, ({n},{g}) or (Np,{n},{g}); got {p.shape}"
        )

    def _masks(self, server_on: ArrayLike | None) -> np.ndarray:
        """server_on as (Np, N): None (all on), (N,) held, or (K, N) per sample (extended)."""
        n, np_ = self.model.n_servers, self.cfg.horizon_steps
        if server_on is None:
            return np.ones((np_, n), dtype=bool)
        on = np.asarray(server_on, dtype=bool)
        if on.shape == (n,):
            return np.broadcast_to(on, (np_, n))
        if on.ndim == 2 and on.shape[1] == n and on.shape[0] >= 1:
            if on.shape[0] >= np_:
                return on[:np_]
            return np.concatenate([on, np.repeat(on[-1:], np_ - on.shape[0], axis=0)])
        raise ValueError(f"server_on must have shape ({n},) or (Np, {n}); got {on.shape}")

    def _context(
        self,
        state: RackState,
        power: np.ndarray,
        on: np.ndarray,
        bias_cold: np.ndarray,
        bias_ret: float,
        bias_gpu: np.ndarray,
    ) -> _Context:
        """Everything of one decision that does not depend on the candidate inputs."""
        cfg, lim = self.cfg, self.limits
        margin = cfg.temp_margin_c
        np_, n = on.shape
        pred = self.model.horizon_predictor(
            state,
            power,
            on,
            np_,
            cfg.sample_s,
            steady=cfg.terminal_steady_state,
            gpu_offset_c=bias_gpu if np.any(bias_gpu) else None,
        )
        gpu_cols = np.flatnonzero(on.ravel())
        cold, ret, gpu = lim.cold_max_c - margin, lim.return_max_c - margin, lim.gpu_max_c - margin
        sizes = [2 * np_ * n, np_, np_, gpu_cols.size]
        limits = [cold, ret, ret, gpu]
        biases = [np.tile(bias_cold, 2 * np_), np.full(2 * np_, bias_ret), np.zeros(gpu_cols.size)]
        ss_cols = None
        if cfg.terminal_steady_state:
            ss_cols = np.flatnonzero(on[-1])
            sizes += [n, 1, ss_cols.size]
            limits += [cold, ret, gpu]
            biases += [bias_cold, np.array([bias_ret]), np.zeros(ss_cols.size)]
        # the mean needs a powered-on server at every sample (none on: nothing to bound)
        gpu_mean = self.gpu_mean_max_c is not None and bool(on.any(axis=1).all())
        if gpu_mean:
            k_mean = np_ + (1 if cfg.terminal_steady_state else 0)
            sizes.append(k_mean)
            limits.append(float(self.gpu_mean_max_c) - margin)
            biases.append(np.zeros(k_mean))
        ends = np.cumsum(sizes).tolist()
        seg = [slice(e - z, e) for z, e in zip(sizes, ends, strict=True)]
        steady = cfg.terminal_steady_state
        return _Context(
            predictor=pred,
            gpu_on=[None if row.all() else np.flatnonzero(row) for row in on],
            ss_gpu_on=None if on[-1].all() else np.flatnonzero(on[-1]),
            bias=np.concatenate(biases).astype(float),
            limit=np.repeat(limits, sizes).astype(float),
            seg_cold=seg[0],
            seg_return=slice(seg[1].start, seg[2].stop),
            seg_return_start=seg[1],
            seg_return_end=seg[2],
            seg_gpu=seg[3],
            seg_ss_cold=seg[4] if steady else None,
            seg_ss_return=seg[5] if steady else None,
            seg_ss_gpu=seg[6] if steady else None,
            gpu_mean=gpu_mean,
            seg_gpu_mean=seg[-1] if gpu_mean else None,
        )

    def _predict_batch(
        self, zb: np.ndarray, ctx: _Context
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Objective (B,) kW, slack (B, m) K (>= 0 feasible), cooling (B, Np) W, the constrained
        temperatures (B, m) deg C and the inputs (B, Np, 2) for B normalised inputs in [0, 1]."""
        m = self.model
        cp = m.params.cooling_power
        b_n = zb.shape[0]
        u = self._lo + zb.reshape(b_n, -1, 2) * self._span  # (B, Np, 2)
        sup, air = u[:, :, 0], u[:, :, 1]
        temps = (
            ctx.predictor.constrained_c(sup, air, ctx.gpu_on, ctx.ss_gpu_on, ctx.gpu_mean)
            + ctx.bias
        )
        r0, r1 = temps[:, ctx.seg_return_start], temps[:, ctx.seg_return_end]
        # Trapezoid of the cooling power over each sample (source + fan), paper eqs. 5-8.
        cop = (cp.cop_a2 * sup + cp.cop_a1) * sup + cp.cop_a0
        if not self._cop_positive and np.any(cop <= 0.0):
            raise ValueError("COP <= 0 inside the supply limits; check plant.cooling_power.cop_*")
        rho_cp = m.params.air.rho_cp_j_m3k
        q = 0.5 * (np.maximum(r0 - sup, 0.0) + np.maximum(r1 - sup, 0.0)) * rho_cp * air
        cooling = q / cop + np.asarray(fan_power_w(air, cp))
        objective = cooling.sum(axis=1) / 1000.0
        return objective, ctx.limit - temps, cooling, temps, u

    def _predict(self, z: np.ndarray, ctx: _Context) -> _Prediction:
        obj, slack, cooling, temps, u = self._predict_batch(z[None, :], ctx)
        u_last = (float(u[0, -1, 0]), float(u[0, -1, 1]))
        return _Prediction(float(obj[0]), cooling[0], slack[0], temps[0], u_last, ctx)

    def _move_matrix(self, np_: int, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Moves between consecutive inputs (and from ``z_prev``) as ``d @ z - d0``."""
        nz = 2 * np_
        eye = np.eye(nz)
        d = eye[2:] - eye[:-2]
        d0 = np.zeros(nz - 2)
        if z_prev is not None:
            d = np.vstack([eye[:2], d])
            d0 = np.concatenate([np.asarray(z_prev, dtype=float), d0])
        return d, d0

    def _slew_matrix(self, np_: int, z_prev: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Linear slew constraints  b + A z >= 0  in normalised units."""
        key = (np_, z_prev is None)
        cached = self._slew_rows.get(key)
        if cached is None:
            rows, slew = [], []
            nz = 2 * np_
            for k in range(np_):
                for j in range(2):
                    if k == 0 and z_prev is None:
                        continue
                    d = np.zeros(nz)
                    d[2 * k + j] = 1.0
                    if k > 0:
                        d[2 * (k - 1) + j] = -1.0
                    # slew - (d.z + off) >= 0  and  slew + (d.z + off) >= 0
                    rows += [-d, d]
                    slew.append(self._slew_z[j])
            a_rows = np.array(rows) if rows else np.zeros((0, nz))
            cached = self._slew_rows[key] = (a_rows, np.array(slew, dtype=float))
        a_rows, slew = cached
        off = np.zeros(slew.size)
        if z_prev is not None:
            off[:2] = -np.asarray(z_prev, dtype=float)  # the first move starts at z_prev
        return a_rows, np.stack((slew - off, slew + off), axis=1).ravel()

    def _safe(self, reason: str, pred: _Prediction | None, iterations: int) -> MpcDecision:
        lim = self.limits
        np_ = self.cfg.horizon_steps
        self._last_plan_z = None
        nan = float("nan")
        return MpcDecision(
            supply_c=lim.supply_min_c,
            airflow_m3s=lim.airflow_max_m3s,
            feasible=False,
            reason=reason,
            predicted_cooling_power_w=float(pred.cooling_w.mean()) if pred else nan,
            predicted_cold_max_c=pred.cold_max_c if pred else nan,
            predicted_return_max_c=pred.return_max_c if pred else nan,
            predicted_gpu_max_c=pred.gpu_max_c if pred else nan,
            iterations=iterations,
            plan=tuple((lim.supply_min_c, lim.airflow_max_m3s) for _ in range(np_)),
            safe_mode=True,
        )

    # ------------------------------------------------------------------ decision
    def decide(
        self,
        state: RackState,
        gpu_power_forecast_w: ArrayLike,
        server_on: ArrayLike | None = None,
        previous_u: tuple[float, float] | None = None,
        measured: Zones | None = None,
        elapsed_s: float | None = None,
        applied_power_w: ArrayLike | None = None,
        measured_return_c: float | None = None,
        commit: bool = True,
    ) -> MpcDecision:
        """Setpoints for the next sample.

        ``commit=False`` plans without side effects: the GPU bias estimate, the remembered
        observation (for the next bias update) and the warm-start plan stay as they were, so an
        extra decision between two regular ones (e.g. before servers wake) leaves those intact.

        ``state``: measured/estimated server and GPU temperatures; ``gpu_power_forecast_w``:
        predicted GPU powers, scalar, (N, G) held over the horizon, or (Np, N, G);
        ``server_on``: (N,) bool held over the horizon, or (Np, N) per sample;
        ``previous_u``: the applied (supply_c, airflow_m3s), the
        origin of the slew limits; ``measured``: measured zone temperatures at ``previous_u``,
        used to correct the model's cold/return bias (``measured_return_c`` alone: the return
        bias only, when the cold zones are not measured); ``elapsed_s``: time since the previous
        decision, with ``applied_power_w`` (N, G) the mean GPU power over it (default: the
        previous forecast's first step): updates the GPU bias estimate (offset-free MPC).
        """
        args = (state, gpu_power_forecast_w, server_on, previous_u, measured)
        if commit:
            return self._decide(*args, elapsed_s, applied_power_w, measured_return_c)
        saved = (self._last_plan_z, self._last_obs, self.gpu_bias_c.copy())
        try:
            return self._decide(*args, None, applied_power_w, measured_return_c)
        finally:
            self._last_plan_z, self._last_obs, self.gpu_bias_c = saved

    def _decide(
        self,
        state: RackState,
        gpu_power_forecast_w: ArrayLike,
        server_on: ArrayLike | None,
        previous_u: tuple[float, float] | None,
        measured: Zones | None,
        elapsed_s: float | None,
        applied_power_w: ArrayLike | None,
        measured_return_c: float | None,
    ) -> MpcDecision:
        cfg, m = self.cfg, self.model
        np_ = cfg.horizon_steps
        power = self._forecast(gpu_power_forecast_w)
        on_h = self._masks(server_on)  # (Np, N)
        on = on_h[0]
        bias_cold = np.zeros(m.n_servers)
        bias_ret = 0.0
        z_prev = None
        if previous_u is not None:
            z_prev = (np.asarray(previous_u, dtype=float) - self._lo) / self._span
            if measured is not None or measured_return_c is not None:
                zm = m.zones(state, previous_u[0], previous_u[1], on)
                if measured is not None:
                    bias_cold = np.asarray(measured.cold_c, dtype=float) - zm.cold_c
                    bias_ret = float(measured.return_c) - zm.return_c
                else:
                    bias_ret = float(measured_return_c) - zm.return_c
            if elapsed_s is not None:
                ap = None if applied_power_w is None else self._forecast(applied_power_w)[0]
                self._update_gpu_bias(state, previous_u, elapsed_s, ap)
        self._last_obs = (state.copy(), power[0].copy(), on.copy())
        args = (self._context(state, power, on_h, bias_cold, bias_ret, self.gpu_bias_c),)

        # 1. Is the problem feasible at all? Maximum cooling is the most feasible input.
        safe_pred = self._predict(self._z_safe, *args)
        if safe_pred.slack.min() < -_FEAS_TOL_C:
            worst = self._describe_violation(safe_pred)
            return self._safe(f"infeasible even at maximum cooling: {worst}", safe_pred, 0)

        # 2. Warm start: the previous plan shifted by one sample, else hold the applied input.
        if self._last_plan_z is not None and self._last_plan_z.size == 2 * np_:
            z0 = np.concatenate([self._last_plan_z[2:], self._last_plan_z[-2:]])
        elif z_prev is not None:
            z0 = np.tile(np.clip(z_prev, 0.0, 1.0), np_)
        else:
            z0 = self._z_safe.copy()
        z0 = self._project_slew(z0, z_prev)

        a_slew, b_slew = self._slew_matrix(np_, z_prev)
        d_mv, d0_mv = self._move_matrix(np_, z_prev)  # moves = d_mv @ z - d0_mv
        w_mv = cfg.move_penalty_kw
        cache: dict[bytes, _Prediction] = {}  # by the clipped input
        last: dict[str, object] = {}

        best: dict[str, object] = {}

        def clip01(z: np.ndarray) -> np.ndarray:
            return np.minimum(np.maximum(z, 0.0), 1.0)

        def evaluate(z: np.ndarray) -> _Prediction:
            key = z.tobytes()
            if last.get("key") == key:
                return last["pred"]  # type: ignore[return-value]
            zc = clip01(z)
            ckey = zc.tobytes()
            pred = cache.get(ckey)
            if pred is None:
                pred = self._predict(zc, *args)
                cache[ckey] = pred
                # Remember the best verified-feasible point the solver has visited.
                if pred.slack.min() >= -_FEAS_TOL_C and (
                    a_slew.shape[0] == 0 or float((b_slew + a_slew @ zc).min()) >= -1e-9
                ):
                    mv = d_mv @ zc - d0_mv
                    f = pred.objective_kw + w_mv * float(mv @ mv)
                    if f < best.get("f", np.inf):  # type: ignore[operator]
                        best["f"], best["z"] = f, zc
            last["key"], last["pred"] = key, pred
            return pred

        def objective(z: np.ndarray) -> float:
            mv = d_mv @ z - d0_mv
            return evaluate(z).objective_kw + w_mv * float(mv @ mv)

        jcache: dict[str, object] = {}

        def jacobians(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            key = z.tobytes()
            if jcache.get("key") != key:
                base = evaluate(z)
                steps = np.where(z + cfg.fd_step <= 1.0, cfg.fd_step, -cfg.fd_step)
                zb = clip01(z[None, :] + np.diag(steps))
                obj_b, slack_b, _, _, _ = self._predict_batch(zb, *args)
                jf = (obj_b - base.objective_kw) / steps
                jg = ((slack_b - base.slack[None, :]) / steps[:, None]).T
                if w_mv > 0.0:
                    jf = jf + (2.0 * w_mv) * (d_mv.T @ (d_mv @ z - d0_mv))
                jcache["key"] = key
                jcache["val"] = (jf, jg)
            return jcache["val"]  # type: ignore[return-value]

        constraints = [
            {
                "type": "ineq",
                "fun": lambda z: evaluate(z).slack,
                "jac": lambda z: jacobians(z)[1],
            }
        ]
        if a_slew.shape[0]:
            constraints.append(
                {"type": "ineq", "fun": lambda z: b_slew + a_slew @ z, "jac": lambda z: a_slew}
            )
        # 3. SLSQP from the warm start; if it ends without a verified-feasible point, once more
        # from the strongest cooling the slew limits allow.
        starts = [z0]
        z_cool = self._project_slew(self._z_safe, z_prev)
        if not bool(np.all(np.abs(z_cool - z0) <= 1e-8 + 1e-5 * np.abs(z0))):  # np.allclose
            starts.append(z_cool)
        iterations = 0
        for attempt, start in enumerate(starts):
            try:
                res = minimize(
                    objective,
                    start,
                    jac=lambda z: jacobians(z)[0],
                    method="SLSQP",
                    bounds=[(0.0, 1.0)] * (2 * np_),
                    constraints=constraints,
                    options={"maxiter": cfg.max_iterations, "ftol": cfg.tolerance_kw},
                )
            except (ValueError, np.linalg.LinAlgError, FloatingPointError) as e:
                return self._safe(f"solver error: {e}", safe_pred, iterations)
            iterations += int(res.nit)
            z = clip01(res.x)
            pred = cache.get(z.tobytes()) or self._predict(z, *args)
            slew_ok = a_slew.shape[0] == 0 or float((b_slew + a_slew @ z).min()) >= -1e-6
            if res.success and pred.slack.min() >= -_FEAS_TOL_C and slew_ok:
                reason = "optimal" if attempt == 0 else "optimal (second start)"
                break
            if "z" in best:
                # Not converged, but the solver visited points meeting every predicted
                # constraint; the best of them is as safe as the safe setpoint and cheaper.
                z = best["z"]  # type: ignore[assignment]
                pred = cache.get(z.tobytes()) or self._predict(z, *args)
                reason = f"solver stopped ({res.message}); best feasible point visited"
                break
        else:
            why = "slew limits" if not slew_ok else self._describe_violation(pred)
            return self._safe(
                f"solver failed ({res.message}; {why}); no feasible point found",
                safe_pred,
                iterations,
            )
        self._last_plan_z = z
        u = self._u(z)
        binding = self._binding(pred)
        if binding:
            reason += f"; binding: {binding}"
        return MpcDecision(
            supply_c=float(u[0, 0]),
            airflow_m3s=float(u[0, 1]),
            feasible=True,
            reason=reason,
            predicted_cooling_power_w=float(pred.cooling_w.mean()),
            predicted_cold_max_c=pred.cold_max_c,
            predicted_return_max_c=pred.return_max_c,
            predicted_gpu_max_c=pred.gpu_max_c,
            iterations=iterations,
            plan=tuple((float(a), float(b)) for a, b in u),
            safe_mode=False,
        )

    def _project_slew(self, z: np.ndarray, z_prev: np.ndarray | None) -> np.ndarray:
        zz = np.minimum(np.maximum(z.reshape(-1, 2), 0.0), 1.0)  # a copy: z is not modified
        ref = z_prev
        for k in range(zz.shape[0]):
            if ref is not None:
                zz[k] = np.minimum(np.maximum(zz[k], ref - self._slew_z), ref + self._slew_z)
            ref = zz[k]
        return np.minimum(np.maximum(zz.ravel(), 0.0), 1.0)

    def _describe_violation(self, pred: _Prediction) -> str:
        lim, margin = self.limits, self.cfg.temp_margin_c
        parts = []
        if pred.gpu_max_c > lim.gpu_max_c - margin + _FEAS_TOL_C:
            parts.append(f"GPU {pred.gpu_max_c:.2f} C > {lim.gpu_max_c - margin:.2f} C")
        if pred.cold_max_c > lim.cold_max_c - margin + _FEAS_TOL_C:
            parts.append(f"cold zone {pred.cold_max_c:.2f} C > {lim.cold_max_c - margin:.2f} C")
        if pred.return_max_c > lim.return_max_c - margin + _FEAS_TOL_C:
            parts.append(f"return {pred.return_max_c:.2f} C > {lim.return_max_c - margin:.2f} C")
        if self.gpu_mean_max_c is not None:
            mean_lim = self.gpu_mean_max_c - margin
            if pred.gpu_mean_c > mean_lim + _FEAS_TOL_C:
                parts.append(f"mean GPU {pred.gpu_mean_c:.2f} C > {mean_lim:.2f} C")
        if not parts and pred.terminal:
            sup, air, g, c, r = pred.terminal
            parts.append(
                f"steady state at ({sup:.2f} C, {air:.2f} m3/s) over a limit: GPU {g:.2f} C, "
                f"cold {c:.2f} C, return {r:.2f} C"
            )
        if not parts:
            parts.append("a temperature constraint is violated")
        return ", ".join(parts)

    def _binding(self, pred: _Prediction) -> str:
        lim, margin = self.limits, self.cfg.temp_margin_c
        parts = []
        if pred.gpu_max_c > lim.gpu_max_c - margin - 0.05:
            parts.append("GPU")
        if pred.cold_max_c > lim.cold_max_c - margin - 0.05:
            parts.append("cold zone")
        if pred.return_max_c > lim.return_max_c - margin - 0.05:
            parts.append("return")
        if (
            self.gpu_mean_max_c is not None
            and pred.gpu_mean_c > self.gpu_mean_max_c - margin - 0.05
        ):
            parts.append("mean GPU")
        return ", ".join(parts)
