"""The MPC's fast paths: HorizonPredictor against step-by-step simulation, and decisions under
the configurations the default tests do not exercise (no terminal constraint, other horizons,
no move penalty, servers off, GPU bias)."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.config import LimitsConfig, MpcConfig
from daemon.controllers.mpc import CoolingMpc
from simplant.params import PlantParams
from simplant.thermal import ZonalRack

N, G = 10, 8


def _state(rack: ZonalRack, rng: np.random.Generator):
    s = rack.initial_state()
    s.server_c[:] = rng.uniform(25.0, 38.0, N)
    s.gpu_c[:] = rng.uniform(30.0, 60.0, (N, G))
    return s


@pytest.mark.parametrize("k_n", [1, 2, 4])
def test_predictor_matches_step_and_zones_shared_and_stacked(k_n: int) -> None:
    rng = np.random.default_rng(k_n)
    rack = ZonalRack(PlantParams())
    state = _state(rack, rng)
    masks = rng.random((k_n, N)) < 0.8
    masks[:, 0] = True
    power = rng.uniform(40.0, 260.0, (k_n, N, G))
    offset = rng.uniform(-1.0, 1.0, (N, G))
    pred = rack.horizon_predictor(state, power, masks, k_n, 30.0, gpu_offset_c=offset)
    sup = rng.uniform(18.0, 27.0, (3, k_n))
    air = rng.uniform(0.9, 3.0, (3, k_n))
    same = np.repeat(air[:1], 3, axis=0)  # every candidate at one airflow: the shared path
    for airflow in (air, same):
        h = pred.predict(sup, airflow)
        for b in range(3):
            x = state
            ref = ZonalRack(PlantParams())  # fresh caches: independent of the predictor's
            for k in range(k_n):
                z0 = ref.zones(x, sup[b, k], airflow[b, k], masks[k])
                x = ref.step(x, sup[b, k], airflow[b, k], power[k], masks[k], 30.0)
                # the step's GPU targets include the offset (as the MPC's bias correction)
                w = 1.0 - np.exp(-30.0 / ref.params.gpu_thermal.tau_s)
                x.gpu_c = x.gpu_c + w * offset
                z1 = ref.zones(x, sup[b, k], airflow[b, k], masks[k])
                np.testing.assert_allclose(h.cold_start_c[b, k], z0.cold_c, rtol=1e-10)
                np.testing.assert_allclose(h.cold_end_c[b, k], z1.cold_c, rtol=1e-10)
                assert h.return_start_c[b, k] == pytest.approx(z0.return_c, rel=1e-10)
                assert h.return_end_c[b, k] == pytest.approx(z1.return_c, rel=1e-10)
                np.testing.assert_allclose(h.gpu_max_end_c[b, k], x.gpu_c.max(axis=1), rtol=1e-10)
            np.testing.assert_allclose(h.gpu_end_c[b], x.gpu_c, rtol=1e-10)
            ss = ref.steady_state(sup[b, -1], airflow[b, -1], power[-1], masks[-1])
            np.testing.assert_allclose(h.steady_cold_c[b], ss.cold_c, rtol=1e-10)
            np.testing.assert_allclose(h.steady_gpu_c[b], ss.gpu_c + offset, rtol=1e-10)
            np.testing.assert_allclose(
                h.steady_gpu_max_c[b], (ss.gpu_c + offset).max(axis=1), rtol=1e-10
            )
    with pytest.raises(ValueError, match="samples"):
        pred.predict(sup[:, :1].repeat(k_n + 1, axis=1), air[:, :1].repeat(k_n + 1, axis=1))


def test_operator_build_matches_the_flow_network() -> None:
    """The linear-map build equals the balance assembled edge by edge from ``flows``."""
    rack = ZonalRack(PlantParams())
    rng = np.random.default_rng(5)
    for _ in range(20):
        on = rng.random(N) < 0.7
        on[3] = True
        phi = float(rng.uniform(0.2, 4.5))
        f = rack.flows(phi, on)
        n = N
        a = np.zeros((2 * n, 2 * n))
        src = np.zeros((2 * n, n + 1))

        def edge(frm: int, to: int, q: float, a: np.ndarray = a) -> None:
            a[frm, frm] += q
            a[to, frm] -= q

        # through-flows as upwinded forward/backward parts plus mixing (as the model does)
        pos = rack._pos
        for i in range(n - 1):
            cf = float(pos(np.array([f.cold_through_m3s[i]]))[0]) + f.cold_mixing_m3s
            hf = float(pos(np.array([f.hot_through_m3s[i]]))[0]) + f.hot_mixing_m3s
            edge(i, i + 1, cf)
            edge(i + 1, i, cf - f.cold_through_m3s[i])
            edge(n + i, n + i + 1, hf)
            edge(n + i + 1, n + i, hf - f.hot_through_m3s[i])
        for i in range(n):
            edge(n + i, i, f.recirculation_m3s[i] + f.backflow_m3s[i])
            edge(i, n + i, f.bypass_m3s[i])
            a[i, i] += f.server_m3s[i]  # cold zone -> server
            a[n + i, n + i] += f.return_m3s[i]  # hot zone -> RCU
            src[i, 0] = f.supply_m3s[i]
            src[n + i, 1 + i] = f.server_m3s[i]
        k = np.linalg.solve(a, src)
        op = rack._build_operator(phi, on)
        np.testing.assert_allclose(op.k_supply, k[:, 0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(op.k_server, k[:, 1:], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(op.k_cr_server[-1], k[n:, 1:].mean(axis=0), atol=1e-12)


@pytest.mark.parametrize(
    "cfg",
    [
        {"terminal_steady_state": False},
        {"horizon_steps": 1},
        {"horizon_steps": 3},
        {"move_penalty_kw": 0.0},
    ],
)
def test_decisions_under_other_configurations(cfg: dict) -> None:
    rng = np.random.default_rng(1)
    plant = ZonalRack(PlantParams())
    mpc = CoolingMpc(ZonalRack(PlantParams()), LimitsConfig(), MpcConfig(**cfg))
    ss = plant.steady_state(22.0, 2.0, 150.0)
    state = plant.initial_state()
    state.server_c[:] = ss.exhaust_c
    state.gpu_c[:] = ss.gpu_c
    on = np.ones(N, dtype=bool)
    on[7:] = False
    u = (22.0, 2.0)
    for step in range(6):
        p = rng.uniform(80.0, 200.0, (N, G))
        state = plant.step(state, *u, p, on, 30.0)
        seen = state.copy()
        seen.gpu_c = seen.gpu_c + 0.8  # a sensor offset the bias estimate must pick up
        d = mpc.decide(seen, p, on, u, elapsed_s=30.0 if step else None, applied_power_w=p)
        assert d.feasible, d.reason
        assert abs(d.supply_c - u[0]) <= mpc.cfg.supply_slew_c_per_step + 1e-6
        assert np.isfinite(d.predicted_cooling_power_w)
        assert d.predicted_gpu_max_c <= LimitsConfig().gpu_max_c
        assert len(d.plan) == mpc.cfg.horizon_steps
        u = (d.supply_c, d.airflow_m3s)
    assert np.any(mpc.gpu_bias_c != 0.0)


def test_constrained_layout_matches_predict() -> None:
    rng = np.random.default_rng(9)
    rack = ZonalRack(PlantParams())
    state = _state(rack, rng)
    masks = np.ones((2, N), dtype=bool)
    masks[1, 4:6] = False
    power = rng.uniform(40.0, 260.0, (2, N, G))
    pred = rack.horizon_predictor(state, power, masks, 2, 30.0)
    sup, air = rng.uniform(18.0, 27.0, (4, 2)), rng.uniform(0.9, 3.0, (4, 2))
    gpu_on = [None, np.flatnonzero(masks[1])]
    flat = pred.constrained_c(sup, air, gpu_on, np.flatnonzero(masks[1]))
    h = pred.predict(sup, air)
    ref = np.concatenate(
        [
            h.cold_start_c.reshape(4, -1),
            h.cold_end_c.reshape(4, -1),
            h.return_start_c,
            h.return_end_c,
            h.gpu_max_end_c.reshape(4, -1)[:, np.flatnonzero(masks.ravel())],
            h.steady_cold_c,
            h.steady_return_c[:, None],
            h.steady_gpu_c.max(axis=2)[:, masks[1]],
        ],
        axis=1,
    )
    np.testing.assert_allclose(flat, ref, rtol=1e-12)


def test_mean_gpu_rows_match_step_by_step_simulation() -> None:
    rng = np.random.default_rng(11)
    rack = ZonalRack(PlantParams())
    state = _state(rack, rng)
    masks = np.ones((2, N), dtype=bool)
    masks[0, 7:] = False
    masks[1, 3:6] = False
    power = rng.uniform(40.0, 260.0, (2, N, G))
    offset = rng.uniform(-1.0, 1.0, (N, G))
    pred = rack.horizon_predictor(state, power, masks, 2, 30.0, gpu_offset_c=offset)
    sup, air = rng.uniform(18.0, 27.0, (3, 2)), rng.uniform(0.9, 3.0, (3, 2))
    gpu_on = [np.flatnonzero(m) for m in masks]
    plain = pred.constrained_c(sup, air, gpu_on, gpu_on[-1])
    flat = pred.constrained_c(sup, air, gpu_on, gpu_on[-1], gpu_mean=True)
    np.testing.assert_array_equal(flat[:, : plain.shape[1]], plain)  # appended, nothing moved
    means = flat[:, plain.shape[1] :]
    assert means.shape == (3, 3)
    w = 1.0 - np.exp(-30.0 / rack.params.gpu_thermal.tau_s)
    for b in range(3):
        x, ref = state, ZonalRack(PlantParams())
        for k in range(2):
            x = ref.step(x, sup[b, k], air[b, k], power[k], masks[k], 30.0)
            x.gpu_c = x.gpu_c + w * offset
            assert means[b, k] == pytest.approx(x.gpu_c[masks[k]].mean(), rel=1e-10)
        ss = ref.steady_state(sup[b, -1], air[b, -1], power[-1], masks[-1])
        assert means[b, 2] == pytest.approx((ss.gpu_c + offset)[masks[-1]].mean(), rel=1e-10)


def test_mean_gpu_target_holds_the_mean_not_every_gpu() -> None:
    """Half the servers hot: a hottest-GPU target cools for them, a mean target does not."""
    plant = ZonalRack(PlantParams())
    power = np.full((N, G), 80.0)
    power[:5] = 125.0
    lim, cfg, target = LimitsConfig(), MpcConfig(), 44.0
    hottest = CoolingMpc(
        ZonalRack(PlantParams()), lim.model_copy(update={"gpu_max_c": target}), cfg
    )
    mean = CoolingMpc(ZonalRack(PlantParams()), lim, cfg, gpu_mean_max_c=target)
    steady = {}
    for name, mpc in (("hottest", hottest), ("mean", mean)):
        u = (22.0, 2.0)
        for _ in range(12):  # the plant settled at each applied setpoint
            ss = plant.steady_state(*u, power)
            state = plant.initial_state()
            state.server_c[:] = ss.exhaust_c
            state.gpu_c[:] = ss.gpu_c
            d = mpc.decide(state, power, None, u)
            assert d.feasible, d.reason
            u = (d.supply_c, d.airflow_m3s)
        steady[name] = (plant.steady_state(*u, power), d)
    ss_h, d_h = steady["hottest"]
    ss_m, d_m = steady["mean"]
    level = target - cfg.temp_margin_c
    assert ss_h.gpu_c.max() <= level + 0.05
    assert ss_m.gpu_c.mean() <= level + 0.05
    assert ss_m.gpu_c.max() > level + 1.0  # the hot half runs above the level
    assert ss_m.gpu_c.max() <= lim.gpu_max_c - cfg.temp_margin_c
    assert d_m.predicted_cooling_power_w < d_h.predicted_cooling_power_w
    assert "mean GPU" in d_m.reason


def test_mean_gpu_target_with_every_server_off() -> None:
    rack = ZonalRack(PlantParams())
    mpc = CoolingMpc(ZonalRack(PlantParams()), LimitsConfig(), MpcConfig(), gpu_mean_max_c=40.0)
    off = np.zeros(N, dtype=bool)
    d = mpc.decide(rack.initial_state(), 0.0, off, (24.0, 1.5))
    assert d.feasible and np.isfinite(d.supply_c), d.reason


def test_decide_without_commit_has_no_side_effects() -> None:
    rng = np.random.default_rng(5)
    plant = ZonalRack(PlantParams())
    mpc = CoolingMpc(ZonalRack(PlantParams()), LimitsConfig(), MpcConfig())
    state = _state(plant, rng)
    p = rng.uniform(80.0, 160.0, (N, G))
    u = (22.0, 2.0)
    d0 = mpc.decide(state, p, None, u)
    state = plant.step(state, d0.supply_c, d0.airflow_m3s, p, None, 60.0)
    d1 = mpc.decide(state, p, None, (d0.supply_c, d0.airflow_m3s), elapsed_s=60.0)
    before = (mpc.gpu_bias_c.copy(), mpc._last_obs, mpc._last_plan_z.copy())
    on = np.ones(N, dtype=bool)
    on[9] = False
    extra = mpc.decide(state, p, on, (d1.supply_c, d1.airflow_m3s), elapsed_s=1e-3, commit=False)
    assert extra.feasible
    np.testing.assert_array_equal(mpc.gpu_bias_c, before[0])
    assert mpc._last_obs is before[1]
    np.testing.assert_array_equal(mpc._last_plan_z, before[2])
