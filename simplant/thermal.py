"""Per-server zonal rack model (paper eqs. 1-3), quasi-steady zone air, exact slow states.

N servers along the rack, server 0 nearest the RCU. Each server i has a cold zone (inlet), a
server mass whose temperature is its exhaust temperature, and a hot zone (outlet). The flow
network (docs/plant.md) is mass-consistent per zone:

* supply b_i*Phi_RCU into cold zone i, b_i ~ exp(-decay*i), sum b_i = 1;
* server fan flow s_i from cold zone i through the server into hot zone i;
* recirculation r_i = recirculation_frac*s_i from hot zone i back to cold zone i;
* leakage Phi_L = Phi_RCU + sum r - sum s between the aisles: cold->hot bypass (distributed
  like the supply) when positive, hot->cold back-flow (distributed like the server flows) when
  the RCU supplies less air than the servers draw;
* RCU return: Phi_RCU/N drawn from every hot zone, so the mixed return temperature is exactly the
  paper's mean of the hot zones and Q_load = rho*c_p*Phi_RCU*(theta_ret - theta_RCU) is the heat
  the air carries out;
* net aisle through-flows (the paper's Phi^OC, Phi^OH) from the per-zone balance, upwinded, plus
  a mass-neutral mixing exchange between neighbouring zones.

Signed flows are split into their two directions with a softplus of width
``flow_smoothing_m3s`` (forward - backward = net exactly), so the model is smooth in Phi_RCU.

The zone air (residence 0.1-1 s) is solved as a quasi-steady linear balance each step; the
operator depends only on (Phi_RCU, server_on) and is cached. Server and GPU states advance with
an exact exponential update holding the step's cold zone and power constant, which is
unconditionally stable and has exactly the steady state of :meth:`ZonalRack.steady_state`.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg.lapack import dgesv as _dgesv

from simplant.cooling_power import cooling_power_w
from simplant.gpu_thermal import gpu_target_c
from simplant.params import PlantParams

_CACHE_SIZE = 256


@dataclass(slots=True)
class RackState:
    """Slow thermal state: server (exhaust) temperatures (N,) and GPU temperatures (N, G), deg C."""

    server_c: np.ndarray
    gpu_c: np.ndarray

    def copy(self) -> RackState:
        return RackState(self.server_c.copy(), self.gpu_c.copy())


@dataclass(frozen=True, slots=True)
class Zones:
    """Zone air temperatures (deg C): cold, hot and exhaust per server (N,), mixed return."""

    cold_c: np.ndarray
    hot_c: np.ndarray
    exhaust_c: np.ndarray
    return_c: float


@dataclass(frozen=True, slots=True)
class Flows:
    """Every air flow of the network (m^3/s); see docs/plant.md for the per-zone balance."""

    supply_m3s: np.ndarray  # RCU -> cold_i
    server_m3s: np.ndarray  # cold_i -> server_i -> hot_i
    recirculation_m3s: np.ndarray  # hot_i -> cold_i
    bypass_m3s: np.ndarray  # cold_i -> hot_i (leakage, mostly when Phi_L > 0)
    backflow_m3s: np.ndarray  # hot_i -> cold_i (leakage, mostly when Phi_L < 0); difference = Phi_L
    return_m3s: np.ndarray  # hot_i -> RCU
    cold_through_m3s: np.ndarray  # (N-1,) cold_i -> cold_{i+1}, signed (negative: towards RCU)
    hot_through_m3s: np.ndarray  # (N-1,) hot_i -> hot_{i+1}, signed
    cold_mixing_m3s: float  # each way between neighbouring cold zones
    hot_mixing_m3s: float  # each way between neighbouring hot zones
    leakage_m3s: float  # Phi_L = Phi_RCU + sum r - sum s (signed)


@dataclass(frozen=True, slots=True)
class SteadyState:
    """Steady state of the rack at fixed inputs: temperatures (deg C) and powers (W)."""

    cold_c: np.ndarray
    exhaust_c: np.ndarray
    hot_c: np.ndarray
    return_c: float
    gpu_c: np.ndarray
    heat_generated_w: float
    q_load_w: float
    cooling_power_w: float
    fan_power_w: float
    source_power_w: float


@dataclass(frozen=True, slots=True)
class HorizonPrediction:
    """Output of :meth:`ZonalRack.predict_horizon` for B candidates over K held samples."""

    cold_start_c: np.ndarray  # (B, K, N) cold zones right after each input is applied
    return_start_c: np.ndarray  # (B, K)
    cold_end_c: np.ndarray  # (B, K, N) at the end of each sample
    return_end_c: np.ndarray  # (B, K)
    gpu_max_end_c: np.ndarray  # (B, K, N) hottest GPU of each server at the end of each sample
    gpu_end_c: np.ndarray  # (B, N, G) GPUs at the end of the horizon
    steady_cold_c: np.ndarray | None  # (B, N) steady state at the last input
    steady_return_c: np.ndarray | None  # (B,)
    steady_gpu_c: np.ndarray | None  # (B, N, G)
    steady_gpu_max_c: np.ndarray | None = None  # (B, N) hottest GPU of each server, steady


@dataclass(frozen=True, slots=True)
class _MaskTerms:
    """Flow terms that depend only on which servers are on."""

    s: np.ndarray  # server fan flows (m^3/s)
    rec: np.ndarray  # recirculation flows (m^3/s)
    rec_minus_server_m3s: float  # sum r - sum s, so that Phi_L = Phi_RCU + this
    back_share: np.ndarray  # s_i / sum s: where back-flow enters the cold aisle
    conductance_w_k: np.ndarray  # rho*c_p*s_i (W/K)
    exits_m3s: np.ndarray  # (2N,) flow leaving each zone out of the zone network (to servers)
    rhs_template: np.ndarray  # (2N, N+1) right-hand side with the server-exhaust columns set
    # The balance matrix is linear in f = (1, Phi_RCU, softplus(Phi_L), softplus(through-flows)),
    # the through-flows are linear in f[:3]: a (column-major, flat) = lin_a @ f, t = lin_t @ f[:3].
    lin_a: np.ndarray  # (4N^2, 3 + 2(N-1))
    lin_t: np.ndarray  # (2(N-1), 3) cold then hot net through-flows


@dataclass(frozen=True, slots=True)
class _Operator:
    """Zone temperatures = k_supply*theta_RCU + k_server @ theta_server (cold rows, then hot)."""

    k_supply: np.ndarray  # (2N,)
    k_server: np.ndarray  # (2N, N)
    k_cold_supply: np.ndarray  # (N,) cold rows of k_supply
    k_cold_server: np.ndarray  # (N, N) cold rows of k_server
    k_cr_supply: np.ndarray  # (N+1,) cold rows, then the return (mean of the hot rows)
    k_cr_server: np.ndarray  # (N+1, N) the same for k_server
    conductance_w_k: np.ndarray  # (N,) rho*c_p*s_i
    _steady_inv: list[np.ndarray]  # lazily [(I - k_cold_server)^-1] for steady states

    @property
    def steady_inv(self) -> np.ndarray:
        """(I - k_cold_server)^-1: maps the steady right-hand side to server temperatures."""
        if not self._steady_inv:
            n = self.k_cold_server.shape[0]
            eye = np.eye(n)
            _, _, inv, info = _dgesv(eye - self.k_cold_server, eye)
            if info != 0:  # pragma: no cover - a server always exchanges heat with its zone
                raise RuntimeError(f"steady state is singular (info {info})")
            self._steady_inv.append(inv)
        return self._steady_inv[0]


@dataclass(frozen=True, slots=True)
class _StepTerms:
    """Coefficients of one exact exponential step for a (server_on, dt) pair."""

    a_s: np.ndarray  # (N,) exp(-dt*G/C) of the servers
    w_s: np.ndarray  # (N,) 1 - a_s
    w_s_psum: np.ndarray  # (N,) (1 - a_s)*on/G, multiplies the sum of GPU powers
    w_s_base: np.ndarray  # (N,) (1 - a_s)*(base or standby power)/G
    a_g: float  # exp(-dt/tau) of the GPUs
    w_g: float  # 1 - a_g
    w_g_power: np.ndarray  # (N, 1) (1 - a_g)*R*on
    w_g_offset: np.ndarray  # (N,) (1 - a_g)*offset*on


class ZonalRack:
    """The simulated rack; one instance per plant or per controller model (no shared state)."""

    def __init__(self, params: PlantParams) -> None:
        self.params = params
        r = params.rack
        self.n_servers = r.n_servers
        self.gpus_per_server = r.gpus_per_server
        self._rho_cp = params.air.rho_cp_j_m3k
        w = np.exp(-r.supply_distance_decay * np.arange(r.n_servers, dtype=float))
        self._supply_share = w / w.sum()
        self._all_on = np.ones(r.n_servers, dtype=bool)
        self._ops: OrderedDict[tuple[float, bytes], _Operator] = OrderedDict()
        self._steps: dict[tuple[bytes, float], _StepTerms] = {}
        n = r.n_servers
        idx = np.arange(n)
        self._zeros_n = np.zeros(n)
        self._smooth_m3s = r.flow_smoothing_m3s
        # Directed edges between zones (cold i = i, hot i = n + i): cold forward, cold backward,
        # hot forward, hot backward, hot->cold (recirculation + back-flow), cold->hot (bypass).
        ef = np.concatenate((idx[:-1], idx[1:], n + idx[:-1], n + idx[1:], n + idx, idx))
        et = np.concatenate((idx[1:], idx[:-1], n + idx[1:], n + idx[:-1], idx, n + idx))
        self._edge_from = ef
        self._edge_flat = et + ef * (2 * n)  # Fortran-order flat index of (row to, col from)
        self._diag_flat = np.arange(2 * n) * (2 * n + 1)
        self._hot_ind = np.concatenate((np.zeros(n), np.ones(n)))
        self._masks: dict[bytes, _MaskTerms] = {}

    # ------------------------------------------------------------------ flows and operator
    def _server_on(self, server_on: ArrayLike | None) -> np.ndarray:
        if server_on is None:
            return self._all_on
        on = np.asarray(server_on, dtype=bool)
        if on.shape != (self.n_servers,):
            raise ValueError(f"server_on must have shape ({self.n_servers},), got {on.shape}")
        return on

    def server_flows_m3s(self, server_on: ArrayLike | None = None) -> np.ndarray:
        """Server fan flow per server (m^3/s): full when on, the standby fraction when off."""
        r = self.params.rack
        on = self._server_on(server_on)
        return np.where(on, r.server_fan_flow_m3s, r.server_fan_flow_m3s * r.standby_fan_flow_frac)

    def _mask_terms(self, on: np.ndarray) -> _MaskTerms:
        key = on.tobytes()
        m = self._masks.get(key)
        if m is None:
            r = self.params.rack
            s = self.server_flows_m3s(on)
            rec = r.recirculation_frac * s
            n = self.n_servers
            rhs = np.zeros((2 * n, n + 1), order="F")
            rhs[n + np.arange(n), 1 + np.arange(n)] = s
            back_share = s / s.sum()
            c0 = float(rec.sum() - s.sum())
            exits = np.concatenate((s, np.zeros(n)))
            lin_a, lin_t = self._linear_maps(s, rec, c0, back_share, exits)
            m = _MaskTerms(
                s=s,
                rec=rec,
                rec_minus_server_m3s=c0,
                back_share=back_share,
                conductance_w_k=self._rho_cp * s,
                exits_m3s=exits,
                rhs_template=rhs,
                lin_a=lin_a,
                lin_t=lin_t,
            )
            if len(self._masks) > _CACHE_SIZE:
                self._masks.clear()
            self._masks[key] = m
        return m

    def _flow_arrays(self, phi: float, m: _MaskTerms) -> tuple:
        n = self.n_servers
        share = self._supply_share
        b = share * phi
        leak = phi + m.rec_minus_server_m3s
        w = self._smooth_m3s
        if w > 0.0:  # softplus split: bypass - back-flow = leak exactly, smooth in leak
            pos = max(leak, 0.0) + w * math.log1p(math.exp(-abs(leak) / w))
            bypass = share * pos
            back = m.back_share * (pos - leak)
        elif leak >= 0.0:
            bypass = share * leak
            back = self._zeros_n
        else:
            bypass = self._zeros_n
            back = m.back_share * -leak
        ret = phi / n
        cold_net = b + m.rec + back - m.s - bypass
        hot_net = m.s + bypass - m.rec - back - ret
        return b, bypass, back, ret, np.cumsum(cold_net)[:-1], np.cumsum(hot_net)[:-1], leak

    def _pos(self, t: np.ndarray) -> np.ndarray:
        """Forward part of a signed flow: max(t, 0), or its softplus (fwd - bwd = t exactly)."""
        w = self._smooth_m3s
        if w > 0.0:
            return w * np.logaddexp(0.0, t / w)
        return np.maximum(t, 0.0)

    def flows(self, airflow_m3s: float, server_on: ArrayLike | None = None) -> Flows:
        """The mass-consistent flow network at RCU airflow ``airflow_m3s``."""
        if not airflow_m3s > 0.0:
            raise ValueError(f"airflow_m3s must be > 0, got {airflow_m3s}")
        r = self.params.rack
        n = self.n_servers
        phi = float(airflow_m3s)
        m = self._mask_terms(self._server_on(server_on))
        b, bypass, back, ret, tc, th, leak = self._flow_arrays(phi, m)
        return Flows(
            supply_m3s=b,
            server_m3s=m.s.copy(),
            recirculation_m3s=m.rec.copy(),
            bypass_m3s=np.array(bypass),
            backflow_m3s=np.array(back),
            return_m3s=np.full(n, ret),
            cold_through_m3s=tc,
            hot_through_m3s=th,
            cold_mixing_m3s=r.cold_coupling_frac * phi / n,
            hot_mixing_m3s=r.hot_coupling_frac * phi / n,
            leakage_m3s=leak,
        )

    def _linear_maps(
        self, s: np.ndarray, rec: np.ndarray, c0: float, bs: np.ndarray, exits: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The flow network of :meth:`flows` as linear maps of f (see ``_MaskTerms``).

        With P = softplus(Phi_L), Phi_L = Phi_RCU + c0: supply b = share*Phi_RCU, bypass
        share*P, back-flow bs*(P - Phi_L), return Phi_RCU/N; the net aisle flows are their
        cumulative per-zone balances; each edge flow is a feature (the upwinded through-flows)
        or linear in (1, Phi_RCU, P); row z of the balance is outflow(z)*theta_z - inflows.
        """
        n = self.n_servers
        r = self.params.rack
        share = self._supply_share
        one = np.ones(n)
        cold = np.stack((rec - s - bs * c0, share - bs, bs - share), axis=1)  # (N, 3)
        hot = np.stack((s - rec + bs * c0, bs - one / n, share - bs), axis=1)
        tc, th = np.cumsum(cold, axis=0)[:-1], np.cumsum(hot, axis=0)[:-1]
        f_n = 3 + 2 * (n - 1)
        j = np.arange(n - 1)
        q = np.zeros((4 * (n - 1) + 2 * n, f_n))  # edge flows, in the order of _edge_from
        q[j, 3 + j] = 1.0  # cold forward: softplus(tc) + mixing
        q[j, 1] += r.cold_coupling_frac / n
        q[n - 1 + j] = q[j] - np.pad(tc, ((0, 0), (0, f_n - 3)))  # cold backward = fwd - tc
        h0 = 2 * (n - 1)
        q[h0 + j, 3 + n - 1 + j] = 1.0  # hot forward
        q[h0 + j, 1] += r.hot_coupling_frac / n
        q[h0 + n - 1 + j] = q[h0 + j] - np.pad(th, ((0, 0), (0, f_n - 3)))
        i = np.arange(n)
        e0 = 4 * (n - 1)
        q[e0 + i, 0] = rec - bs * c0  # hot -> cold: recirculation + back-flow
        q[e0 + i, 1] = -bs
        q[e0 + i, 2] = bs
        q[e0 + n + i, 2] = share  # cold -> hot: bypass
        lin_a = np.zeros((4 * n * n, f_n))
        lin_a[self._edge_flat] -= q
        np.add.at(lin_a, self._diag_flat[self._edge_from], q)
        lin_a[self._diag_flat, 0] += exits
        lin_a[self._diag_flat, 1] += self._hot_ind / n
        return lin_a, np.concatenate((tc, th))

    def _build_operator(self, airflow_m3s: float, on: np.ndarray) -> _Operator:
        phi = float(airflow_m3s)
        if not phi > 0.0:
            raise ValueError(f"airflow_m3s must be > 0, got {airflow_m3s}")
        m = self._mask_terms(on)
        n = self.n_servers
        leak = phi + m.rec_minus_server_m3s
        w = self._smooth_m3s
        if w > 0.0:  # softplus split: bypass - back-flow = leak exactly, smooth in leak
            pos = max(leak, 0.0) + w * math.log1p(math.exp(-abs(leak) / w))
        else:
            pos = max(leak, 0.0)
        f3 = np.array((1.0, phi, pos))
        f = np.concatenate((f3, self._pos(m.lin_t @ f3)))
        a = (m.lin_a @ f).reshape((2 * n, 2 * n), order="F")
        rhs = m.rhs_template.copy(order="F")
        rhs[:n, 0] = self._supply_share * phi
        _, _, k, info = _dgesv(a, rhs, overwrite_a=True, overwrite_b=True)
        if info != 0:  # pragma: no cover - the matrix is a nonsingular M-matrix by construction
            raise RuntimeError(f"zone balance is singular at airflow {phi} m^3/s (info {info})")
        k_cr = np.concatenate((k[:n], k[n:].sum(axis=0, keepdims=True) / n))
        return _Operator(
            k_supply=k[:, 0],
            k_server=k[:, 1:],
            k_cold_supply=k[:n, 0],
            k_cold_server=k[:n, 1:],
            k_cr_supply=k_cr[:, 0],
            k_cr_server=k_cr[:, 1:],
            conductance_w_k=m.conductance_w_k,
            _steady_inv=[],
        )

    def _operator(
        self, airflow_m3s: float, on: np.ndarray, on_key: bytes | None = None
    ) -> _Operator:
        key = (float(airflow_m3s), on.tobytes() if on_key is None else on_key)
        op = self._ops.get(key)
        if op is None:
            op = self._build_operator(airflow_m3s, on)
            self._ops[key] = op
            if len(self._ops) > _CACHE_SIZE:
                self._ops.popitem(last=False)
        return op

    def _step_terms(self, op: _Operator, on: np.ndarray, key: bytes, dt_s: float) -> _StepTerms:
        """Per (server_on, dt) coefficients of the exact exponential update (cached)."""
        t = self._steps.get((key, dt_s))
        if t is None:
            if len(self._steps) > _CACHE_SIZE:
                self._steps.clear()
            r, g = self.params.rack, self.params.gpu_thermal
            a_s = np.exp(-dt_s * op.conductance_w_k / r.server_heat_capacity_j_k)
            w_s = 1.0 - a_s
            on_f = on.astype(float)
            base_w = np.where(on, r.server_base_power_w, r.server_standby_power_w)
            a_g = math.exp(-dt_s / g.tau_s)
            t = _StepTerms(
                a_s=a_s,
                w_s=w_s,
                w_s_psum=w_s * on_f / op.conductance_w_k,
                w_s_base=w_s * base_w / op.conductance_w_k,
                a_g=a_g,
                w_g=1.0 - a_g,
                w_g_power=((1.0 - a_g) * g.resistance_k_per_w * on_f)[:, None],
                w_g_offset=(1.0 - a_g) * g.offset_k * on_f,
            )
            self._steps[(key, dt_s)] = t
        return t

    def _server_power_w(self, gpu_power_w: np.ndarray, on: np.ndarray) -> np.ndarray:
        r = self.params.rack
        return np.where(
            on, gpu_power_w.sum(axis=1) + r.server_base_power_w, r.server_standby_power_w
        )

    def _gpu_power(self, gpu_power_w: ArrayLike) -> np.ndarray:
        p = np.asarray(gpu_power_w, dtype=float)
        shape = (self.n_servers, self.gpus_per_server)
        if p.shape != shape:
            if p.ndim != 0:
                raise ValueError(f"gpu_power_w must be a scalar or shape {shape}, got {p.shape}")
            p = np.full(shape, float(p))
        return p

    # ------------------------------------------------------------------ public API
    def initial_state(self) -> RackState:
        t = self.params.initial_temp_c
        return RackState(
            server_c=np.full(self.n_servers, t),
            gpu_c=np.full((self.n_servers, self.gpus_per_server), t),
        )

    def zones(
        self,
        state: RackState,
        supply_c: float,
        airflow_m3s: float,
        server_on: ArrayLike | None = None,
    ) -> Zones:
        """Quasi-steady zone air temperatures for the current server temperatures."""
        on = self._server_on(server_on)
        op = self._operator(airflow_m3s, on)
        z = op.k_supply * supply_c + op.k_server @ state.server_c
        n = self.n_servers
        return Zones(z[:n], z[n:], state.server_c.copy(), float(z[n:].sum()) / n)

    def step(
        self,
        state: RackState,
        supply_c: float,
        airflow_m3s: float,
        gpu_power_w: ArrayLike,
        server_on: ArrayLike | None,
        dt_s: float,
    ) -> RackState:
        """Advance the slow states by ``dt_s`` seconds; inputs held constant over the step.

        The cold zones come from the quasi-steady balance at the start of the step; server and
        GPU temperatures then move exactly along their first-order responses toward the
        resulting targets. A powered-off server dissipates ``server_standby_power_w`` and its
        GPUs nothing, whatever ``gpu_power_w`` says.
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        on = self._server_on(server_on)
        p = self._gpu_power(gpu_power_w)
        key = on.tobytes()
        op = self._operator(airflow_m3s, on, key)
        t = self._step_terms(op, on, key, dt_s)
        cold = op.k_cold_supply * supply_c + op.k_cold_server @ state.server_c
        # theta' = a*theta + (1 - a)*target, target = cold + P/G (server), cold + R*P + c (GPU).
        server_c = t.a_s * state.server_c + t.w_s * cold + t.w_s_psum * p.sum(axis=1) + t.w_s_base
        gpu_c = t.a_g * state.gpu_c + t.w_g_power * p + (t.w_g * cold + t.w_g_offset)[:, None]
        return RackState(server_c, gpu_c)

    def predict_sample(
        self,
        state: RackState,
        supply_c: float,
        airflow_m3s: float,
        gpu_power_w: ArrayLike,
        server_on: ArrayLike | None,
        dt_s: float,
    ) -> tuple[RackState, np.ndarray, float, np.ndarray, float]:
        """One held-input sample for predictors: ``(new_state, cold_start_c, return_start_c,
        cold_end_c, return_end_c)``; the same as ``zones`` + ``step`` + ``zones`` with one
        operator lookup (the MPC's inner loop)."""
        on = self._server_on(server_on)
        op = self._operator(airflow_m3s, on)
        n = self.n_servers
        z0 = op.k_supply * supply_c + op.k_server @ state.server_c
        new = self.step(state, supply_c, airflow_m3s, gpu_power_w, on, dt_s)
        z1 = op.k_supply * supply_c + op.k_server @ new.server_c
        return new, z0[:n], float(z0[n:].sum()) / n, z1[:n], float(z1[n:].sum()) / n

    def predict_horizon(
        self,
        state: RackState,
        supply_c: np.ndarray,
        airflow_m3s: np.ndarray,
        gpu_power_w: np.ndarray,
        server_on: ArrayLike | None,
        dt_s: float,
        steady: bool = True,
        gpu_offset_c: np.ndarray | None = None,
    ) -> HorizonPrediction:
        """B candidate input sequences from one state, vectorised (the MPC's inner loop).

        ``supply_c``, ``airflow_m3s``: (B, K) inputs, each held for ``dt_s``; ``gpu_power_w``:
        (K, N, G). Identical to K times ``zones`` + ``step`` + ``zones`` per candidate, plus
        (``steady``) the steady state at each candidate's last input and last power.
        ``gpu_offset_c`` (N, G) is added to every GPU's steady target (a model-error estimate).
        ``server_on``: (N,) for the whole horizon, or (K, N) per sample.
        """
        k_n = np.shape(supply_c)[1]
        pred = self.horizon_predictor(
            state, gpu_power_w, server_on, k_n, dt_s, steady=steady, gpu_offset_c=gpu_offset_c
        )
        return pred.predict(supply_c, airflow_m3s)

    def horizon_predictor(
        self,
        state: RackState,
        gpu_power_w: np.ndarray,
        server_on: ArrayLike | None,
        k_n: int,
        dt_s: float,
        steady: bool = True,
        gpu_offset_c: np.ndarray | None = None,
    ) -> HorizonPredictor:
        """:meth:`predict_horizon` with everything but the inputs fixed: for many calls from one
        state (the MPC's solver iterations); arguments as there, ``k_n`` samples."""
        return HorizonPredictor(
            self, state, gpu_power_w, server_on, k_n, dt_s, steady, gpu_offset_c
        )

    def _horizon_masks(self, server_on: ArrayLike | None, k_n: int) -> list[np.ndarray]:
        if server_on is not None and np.ndim(server_on) == 2:
            rows = np.asarray(server_on, dtype=bool)
            if rows.shape[0] != k_n:
                raise ValueError(f"server_on has {rows.shape[0]} rows for a {k_n}-sample horizon")
            return [self._server_on(r) for r in rows]
        return [self._server_on(server_on)] * k_n

    def steady_temps(
        self,
        supply_c: float,
        airflow_m3s: float,
        gpu_power_w: ArrayLike,
        server_on: ArrayLike | None = None,
    ) -> tuple[np.ndarray, float, np.ndarray]:
        """Steady ``(cold_c (N,), return_c, gpu_c (N, G))`` without the power bookkeeping."""
        on = self._server_on(server_on)
        p = self._gpu_power(gpu_power_w)
        op = self._operator(airflow_m3s, on)
        n = self.n_servers
        q_srv = self._server_power_w(p, on)
        server_c = op.steady_inv @ (op.k_cold_supply * supply_c + q_srv / op.conductance_w_k)
        z = op.k_supply * supply_c + op.k_server @ server_c
        cold = z[:n]
        return cold, float(z[n:].sum()) / n, gpu_target_c(cold, p, on, self.params.gpu_thermal)

    def steady_state(
        self,
        supply_c: float,
        airflow_m3s: float,
        gpu_power_w: ArrayLike,
        server_on: ArrayLike | None = None,
    ) -> SteadyState:
        """Exact steady state at constant inputs (gpu_power_w scalar or (N, G), W)."""
        on = self._server_on(server_on)
        p = self._gpu_power(gpu_power_w)
        op = self._operator(airflow_m3s, on)
        n = self.n_servers
        q_srv = self._server_power_w(p, on)
        # theta_s = k_c,sup*theta_RCU + K_c,s @ theta_s + P/G  ->  (I - K_c,s) theta_s = ...
        lhs = np.eye(n) - op.k_cold_server
        server_c = np.linalg.solve(lhs, op.k_cold_supply * supply_c + q_srv / op.conductance_w_k)
        z = op.k_supply * supply_c + op.k_server @ server_c
        cold, hot = z[:n], z[n:]
        ret = float(hot.mean())
        q_load = self._rho_cp * airflow_m3s * (ret - supply_c)
        total, source, fan = cooling_power_w(
            q_load, supply_c, airflow_m3s, self.params.cooling_power
        )
        return SteadyState(
            cold_c=cold,
            exhaust_c=server_c,
            hot_c=hot,
            return_c=ret,
            gpu_c=gpu_target_c(cold, p, on, self.params.gpu_thermal),
            heat_generated_w=float(q_srv.sum()),
            q_load_w=float(q_load),
            cooling_power_w=float(total),
            fan_power_w=float(fan),
            source_power_w=float(source),
        )

    def q_load_w(self, zones: Zones, supply_c: float, airflow_m3s: float) -> float:
        """Heat the RCU removes (W): rho*c_p*Phi_RCU*(theta_ret - theta_RCU)."""
        return self._rho_cp * airflow_m3s * (zones.return_c - supply_c)


class HorizonPredictor:
    """:meth:`ZonalRack.predict_horizon` from one state, power forecast and mask sequence.

    Everything that does not depend on the candidate inputs (step coefficients, power terms,
    the steady GPU rise) is computed once here; :meth:`predict` does the per-candidate work.
    The GPUs of server i follow theta_g' = a*theta_g + (1 - a)*(cold_i + R*P_g + c): the part
    driven by each GPU's own power and start (``_d``) is the same for every candidate, the
    part driven by the cold zone is the same for every GPU of a server, so the hottest GPU of
    a server is max_g(d_g) + e_i without looping over GPUs per candidate.
    """

    __slots__ = (
        "_d_end",
        "_d_max",
        "_d_mean_minus_max",
        "_e_off",
        "_keys",
        "_masks",
        "_n",
        "_rack",
        "_s_const",
        "_ss_gpu_rise",
        "_ss_gpu_rise_max",
        "_ss_gpu_rise_mean",
        "_ss_q",
        "_steps",
        "_xs0",
        "k_n",
        "steady",
    )

    def __init__(
        self,
        rack: ZonalRack,
        state: RackState,
        gpu_power_w: np.ndarray,
        server_on: ArrayLike | None,
        k_n: int,
        dt_s: float,
        steady: bool,
        gpu_offset_c: np.ndarray | None,
    ) -> None:
        self._rack = rack
        self._n = rack.n_servers
        self.k_n = k_n
        self.steady = steady
        power = np.asarray(gpu_power_w, dtype=float)
        self._masks = rack._horizon_masks(server_on, k_n)
        self._keys = [on.tobytes() for on in self._masks]
        self._steps = []
        self._s_const = []
        self._e_off = []
        self._d_max = []
        self._d_mean_minus_max = []  # per server: mean GPU - hottest GPU (K)
        d = np.array(state.gpu_c, dtype=float)
        for k in range(k_n):
            on, key = self._masks[k], self._keys[k]
            t = rack._step_terms(rack._mask_terms(on), on, key, dt_s)
            p = power[k]
            self._steps.append(t)
            # theta' = a*theta + (1 - a)*target, target = cold + P/G (server), cold + R*P + c (GPU)
            self._s_const.append(t.w_s_psum * p.sum(axis=1) + t.w_s_base)
            d = t.a_g * d + t.w_g_power * p
            if gpu_offset_c is not None:
                d = d + t.w_g * gpu_offset_c
            self._d_max.append(d.max(axis=1))
            self._d_mean_minus_max.append(d.mean(axis=1) - self._d_max[-1])
            self._e_off.append(t.w_g_offset)
        self._d_end = d
        self._xs0 = np.array(state.server_c, dtype=float)
        self._ss_q = self._ss_gpu_rise = self._ss_gpu_rise_max = self._ss_gpu_rise_mean = None
        if steady:
            p = power[-1]
            on = self._masks[-1]
            m = rack._mask_terms(on)
            self._ss_q = rack._server_power_w(p, on) / m.conductance_w_k
            g = rack.params.gpu_thermal
            rise = np.where(on[:, None], g.resistance_k_per_w * p + g.offset_k, 0.0)
            if gpu_offset_c is not None:
                rise = rise + gpu_offset_c
            self._ss_gpu_rise = rise
            self._ss_gpu_rise_max = rise.max(axis=1)
            self._ss_gpu_rise_mean = rise.mean(axis=1)

    def _run(self, supply_c: np.ndarray, airflow_m3s: np.ndarray) -> tuple:
        """The recurrence over the samples: per sample (B, N+1) zones (cold, then return) at
        its start and end and (B, N) hottest GPUs; the final GPU rise and steady zones."""
        sup = np.asarray(supply_c, dtype=float)
        air = np.asarray(airflow_m3s, dtype=float)
        k_n = sup.shape[1]
        if k_n != self.k_n:
            raise ValueError(f"predictor built for {self.k_n} samples, got {k_n}")
        n = self._n
        ops_of = self._rack._operator
        z_start, z_end, g_max = [], [], []
        xs = self._xs0
        e = None  # (B, N) GPU temperatures above self._d, driven by the cold zones
        ops: list[_Operator] = []
        ks = km = None
        shared = True
        for k, col in enumerate(air.T.tolist()):
            on, key = self._masks[k], self._keys[k]
            ops = [ops_of(a, on, key) for a in col]
            shared = all(op is ops[0] for op in ops)
            if shared:
                ks, km = ops[0].k_cr_supply, ops[0].k_cr_server.T  # (N+1,), (N, N+1)
            else:
                ks = np.stack([op.k_cr_supply for op in ops])  # (B, N+1)
                km = np.stack([op.k_cr_server for op in ops])  # (B, N+1, N)
            t = self._steps[k]
            s_k = sup[:, k, None]
            z0 = s_k * ks + (xs @ km if shared else (km @ xs[..., None])[..., 0])
            c0 = z0[:, :n]
            xs = t.a_s * xs + t.w_s * c0 + self._s_const[k]
            g = t.w_g * c0 + self._e_off[k]
            e = g if e is None else t.a_g * e + g
            z1 = s_k * ks + (xs @ km if shared else (km @ xs[..., None])[..., 0])
            z_start.append(z0)
            z_end.append(z1)
            g_max.append(e + self._d_max[k])
        z_ss = None
        if self.steady:
            s_last = sup[:, -1, None]
            if shared:
                rhs = s_last * ops[0].k_cold_supply + self._ss_q
                srv = rhs @ ops[0].steady_inv.T
                z_ss = s_last * ks + srv @ km
            else:
                inv = np.stack([op.steady_inv for op in ops])
                rhs = s_last * ks[:, :n] + self._ss_q
                srv = (inv @ rhs[:, :, None])[:, :, 0]
                z_ss = s_last * ks + (km @ srv[:, :, None])[:, :, 0]
        return z_start, z_end, g_max, e, z_ss

    def constrained_c(
        self,
        supply_c: np.ndarray,
        airflow_m3s: np.ndarray,
        gpu_on: list[np.ndarray | None],
        ss_gpu_on: np.ndarray | None,
        gpu_mean: bool = False,
    ) -> np.ndarray:
        """The temperatures an MPC constrains, (B, m) deg C, in this order: cold zones at the
        start of each sample (K*N), at the end (K*N), the return at the start (K) and at the end
        (K), the hottest GPU of the servers ``gpu_on[k]`` (indices; None: all) per sample, then
        with ``steady`` the steady cold zones (N), return (1) and hottest GPUs of ``ss_gpu_on``;
        with ``gpu_mean`` last the mean GPU temperature of those servers at the end of each
        sample (K) and, with ``steady``, at the steady state (1)."""
        z_start, z_end, g_max, _, z_ss = self._run(supply_c, airflow_m3s)
        n = self._n
        parts = [z[:, :n] for z in z_start] + [z[:, :n] for z in z_end]
        parts += [z[:, n:] for z in z_start] + [z[:, n:] for z in z_end]
        parts += [g if sel is None else g[:, sel] for g, sel in zip(g_max, gpu_on, strict=True)]
        if z_ss is not None:
            ss_gpu = z_ss[:, :n] + self._ss_gpu_rise_max
            parts += [z_ss, ss_gpu if ss_gpu_on is None else ss_gpu[:, ss_gpu_on]]
        if gpu_mean:  # mean over GPUs of a server = its hottest + (mean - hottest) of its d part
            for g, dm, sel in zip(g_max, self._d_mean_minus_max, gpu_on, strict=True):
                m = g + dm
                parts.append((m if sel is None else m[:, sel]).mean(axis=1, keepdims=True))
            if z_ss is not None:
                m = z_ss[:, :n] + self._ss_gpu_rise_mean
                sel = ss_gpu_on
                parts.append((m if sel is None else m[:, sel]).mean(axis=1, keepdims=True))
        return np.concatenate(parts, axis=1)

    def predict(self, supply_c: np.ndarray, airflow_m3s: np.ndarray) -> HorizonPrediction:
        """Predictions for (B, K) held inputs ``supply_c`` (deg C), ``airflow_m3s``."""
        z_start, z_end, g_max, e, z_ss = self._run(supply_c, airflow_m3s)
        n = self._n
        zs, ze = np.stack(z_start, axis=1), np.stack(z_end, axis=1)  # (B, K, N+1)
        ss_cold = ss_ret = ss_gpu = ss_gpu_max = None
        if z_ss is not None:
            ss_cold, ss_ret = z_ss[:, :n], z_ss[:, n]
            ss_gpu = ss_cold[:, :, None] + self._ss_gpu_rise
            ss_gpu_max = ss_cold + self._ss_gpu_rise_max
        return HorizonPrediction(
            cold_start_c=zs[:, :, :n],
            return_start_c=zs[:, :, n],
            cold_end_c=ze[:, :, :n],
            return_end_c=ze[:, :, n],
            gpu_max_end_c=np.stack(g_max, axis=1),
            gpu_end_c=self._d_end + e[:, :, None],
            steady_cold_c=ss_cold,
            steady_return_c=ss_ret,
            steady_gpu_c=ss_gpu,
            steady_gpu_max_c=ss_gpu_max,
        )
