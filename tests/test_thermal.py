"""The zonal rack: flow/energy consistency, monotonicity, gradient, stepping, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.cli import main
from simplant.params import PlantParams, RackGeometry
from simplant.thermal import ZonalRack

RACK = ZonalRack(PlantParams())
N, G = RACK.n_servers, RACK.gpus_per_server


def _all_temps(ss) -> np.ndarray:
    return np.concatenate([ss.cold_c, ss.exhaust_c, ss.hot_c, ss.gpu_c.ravel(), [ss.return_c]])


# ----------------------------------------------------------------------------- flows
@pytest.mark.parametrize("airflow", [0.9, 1.5, 1.89, 2.0, 3.0])
@pytest.mark.parametrize("k_on", [10, 6, 1])
def test_flow_network_is_mass_consistent_per_zone(airflow: float, k_on: int) -> None:
    on = np.arange(N) < k_on
    f = RACK.flows(airflow, on)
    tc = np.concatenate([[0.0], f.cold_through_m3s, [0.0]])
    th = np.concatenate([[0.0], f.hot_through_m3s, [0.0]])
    cold_in = f.supply_m3s + f.recirculation_m3s + f.backflow_m3s + tc[:-1]
    cold_out = f.server_m3s + f.bypass_m3s + tc[1:]
    np.testing.assert_allclose(cold_in, cold_out, atol=1e-12)
    hot_in = f.server_m3s + f.bypass_m3s + th[:-1]
    hot_out = f.return_m3s + f.recirculation_m3s + f.backflow_m3s + th[1:]
    np.testing.assert_allclose(hot_in, hot_out, atol=1e-12)
    assert f.supply_m3s.sum() == pytest.approx(airflow)
    assert f.return_m3s.sum() == pytest.approx(airflow)
    # Phi_L = Phi_RCU + Phi_rec - sum Phi_s (plant-and-hardware.md), split by sign.
    leak = airflow + f.recirculation_m3s.sum() - f.server_m3s.sum()
    assert f.leakage_m3s == pytest.approx(leak)
    assert f.bypass_m3s.sum() - f.backflow_m3s.sum() == pytest.approx(leak)
    assert min(f.bypass_m3s.min(), f.backflow_m3s.min()) >= 0.0


# ----------------------------------------------------------------------------- energy
@pytest.mark.parametrize("supply", [18.0, 22.0, 27.0])
@pytest.mark.parametrize("airflow", [0.9, 2.0, 3.0])
@pytest.mark.parametrize("k_on", [10, 3, 0])
def test_steady_state_heat_generated_equals_heat_removed(
    supply: float, airflow: float, k_on: int
) -> None:
    rng = np.random.default_rng(int(supply * 10 + airflow * 100 + k_on))
    p = rng.uniform(20.0, 300.0, (N, G))
    on = np.arange(N) < k_on
    ss = RACK.steady_state(supply, airflow, p, on)
    rack = RACK.params.rack
    expected = np.where(on, p.sum(axis=1) + rack.server_base_power_w, rack.server_standby_power_w)
    assert ss.heat_generated_w == pytest.approx(expected.sum())
    assert abs(ss.q_load_w - ss.heat_generated_w) <= 0.005 * ss.heat_generated_w


def test_defaults_match_the_self_consistent_rack_of_the_brief() -> None:
    lo, hi = RACK.steady_state(22.0, 2.0, 70.0), RACK.steady_state(22.0, 2.0, 220.0)
    for ss in (lo, hi):
        assert 22.0 < ss.cold_c.mean() < 22.45
    assert lo.return_c == pytest.approx(26.5, abs=0.1)
    assert hi.return_c == pytest.approx(31.5, abs=0.1)
    assert lo.gpu_c.mean() == pytest.approx(40.5, abs=0.3)
    assert hi.gpu_c.mean() == pytest.approx(54.0, abs=0.5)
    assert lo.cooling_power_w == pytest.approx(3500.0, rel=0.03)
    assert hi.cooling_power_w == pytest.approx(6700.0, rel=0.03)
    assert lo.fan_power_w == pytest.approx(88.9 * 8.0)


def test_powered_off_servers_draw_standby_and_cool_down() -> None:
    on = np.arange(N) < 5
    ss = RACK.steady_state(22.0, 2.0, 220.0, on)
    rack = RACK.params.rack
    assert ss.heat_generated_w == pytest.approx(
        5 * (8 * 220 + 500) + 5 * rack.server_standby_power_w
    )
    # An off server's GPUs dissipate nothing and sit at their cold-zone temperature.
    np.testing.assert_allclose(ss.gpu_c[~on], np.repeat(ss.cold_c[~on, None], G, axis=1))
    flows = RACK.flows(2.0, on)
    np.testing.assert_allclose(
        flows.server_m3s[~on], rack.server_fan_flow_m3s * rack.standby_fan_flow_frac
    )


# ----------------------------------------------------------------------------- shape
@pytest.mark.parametrize("power", [70.0, 220.0])
@pytest.mark.parametrize("airflow", [1.2, 2.0, 3.0])
def test_far_servers_are_warmer_than_near_ones(power: float, airflow: float) -> None:
    ss = RACK.steady_state(22.0, airflow, power)
    for arr in (ss.cold_c, ss.hot_c, ss.exhaust_c, ss.gpu_c.max(axis=1)):
        assert np.all(np.diff(arr) > 0.0)
    assert ss.cold_c[-1] - ss.cold_c[0] > 0.1


def test_starved_rack_recirculates_hot_air() -> None:
    ok = RACK.steady_state(22.0, 2.0, 220.0)
    starved = RACK.steady_state(22.0, 0.9, 220.0)
    assert RACK.flows(0.9).backflow_m3s.sum() > 0.5
    assert starved.cold_c.max() > ok.cold_c.max() + 5.0


@settings(max_examples=40, deadline=None)
@given(
    power=st.floats(20.0, 300.0),
    supply=st.floats(18.0, 26.0),
    airflow=st.floats(0.9, 2.9),
    d_supply=st.floats(0.05, 1.0),
    d_airflow=st.floats(0.01, 0.5),
    mask_bits=st.integers(1, 2**N - 1),
    seed=st.integers(0, 2**16),
)
def test_more_airflow_or_colder_supply_never_warms_anything(
    power, supply, airflow, d_supply, d_airflow, mask_bits, seed
) -> None:
    rng = np.random.default_rng(seed)
    p = power * rng.uniform(0.3, 1.0, (N, G))
    on = np.array([(mask_bits >> i) & 1 == 1 for i in range(N)])
    base = _all_temps(RACK.steady_state(supply, airflow, p, on))
    colder = _all_temps(RACK.steady_state(supply - d_supply, airflow, p, on))
    more_air = _all_temps(RACK.steady_state(supply, min(airflow + d_airflow, 3.0), p, on))
    assert np.all(colder <= base + 1e-9)
    assert np.all(more_air <= base + 1e-9)


def test_monotonic_on_a_grid() -> None:
    p = np.linspace(60.0, 280.0, N * G).reshape(N, G)
    for on in (np.ones(N, bool), np.arange(N) % 3 != 0):
        for supply in np.linspace(18.0, 27.0, 5):
            prev = None
            for airflow in np.linspace(0.9, 3.0, 15):
                t = _all_temps(RACK.steady_state(supply, airflow, p, on))
                if prev is not None:
                    assert np.all(t <= prev + 1e-9)
                prev = t


# ----------------------------------------------------------------------------- stepping
@pytest.mark.parametrize(
    ("dt", "t_end", "off"),
    [(0.1, 2400.0, None), (1.0, 15000.0, 3), (10.0, 15000.0, 3), (60.0, 15000.0, 3)],
)
def test_step_converges_to_steady_state_for_any_dt(dt: float, t_end: float, off) -> None:
    """Off servers have a long time constant (standby fan flow), hence the longer run."""
    rng = np.random.default_rng(1)
    p = rng.uniform(50.0, 250.0, (N, G))
    on = np.arange(N) != (N if off is None else off)
    state = RACK.initial_state()
    for _ in range(round(t_end / dt)):
        state = RACK.step(state, 21.0, 1.7, p, on, dt)
    ss = RACK.steady_state(21.0, 1.7, p, on)
    np.testing.assert_allclose(state.server_c, ss.exhaust_c, atol=1e-4)
    np.testing.assert_allclose(state.gpu_c, ss.gpu_c, atol=1e-4)
    z = RACK.zones(state, 21.0, 1.7, on)
    np.testing.assert_allclose(z.cold_c, ss.cold_c, atol=1e-4)
    assert z.return_c == pytest.approx(ss.return_c, abs=1e-4)


@pytest.mark.parametrize("dt", [0.1, 1.0, 30.0, 60.0])
def test_step_is_stable_and_monotone_without_overshoot(dt: float) -> None:
    """A heat-up from cold never overshoots the steady state (no oscillation at large dt)."""
    state = RACK.initial_state()
    ss = RACK.steady_state(22.0, 2.0, 220.0)
    prev = state.gpu_c.copy()
    for _ in range(round(1200.0 / dt)):
        state = RACK.step(state, 22.0, 2.0, 220.0, None, dt)
        assert np.all(state.gpu_c >= prev - 1e-12)
        assert np.all(state.gpu_c <= ss.gpu_c + 1e-9)
        assert np.all(state.server_c <= ss.exhaust_c + 1e-9)
        prev = state.gpu_c


def test_step_matches_fine_reference_at_coarse_dt() -> None:
    """The coarse exact-exponential step stays close to a fine-step trajectory."""
    p_hi = np.full((N, G), 220.0)
    fine, coarse = RACK.initial_state(), RACK.initial_state()
    for _ in range(300 * 10):
        fine = RACK.step(fine, 22.0, 2.0, p_hi, None, 0.1)
    for _ in range(10):
        coarse = RACK.step(coarse, 22.0, 2.0, p_hi, None, 30.0)
    assert np.abs(fine.gpu_c - coarse.gpu_c).max() < 0.5
    assert np.abs(fine.server_c - coarse.server_c).max() < 0.5


def test_gpu_time_constant() -> None:
    """One tau after a power step the GPU covers 1 - 1/e of the way (cold zone fixed)."""
    p = PlantParams(rack=RackGeometry(recirculation_frac=0.0, flow_smoothing_m3s=0.0))
    rack = ZonalRack(p)
    lo, hi = rack.steady_state(22.0, 2.0, 70.0), rack.steady_state(22.0, 2.0, 220.0)
    state = rack.initial_state()
    state.server_c[:] = lo.exhaust_c
    state.gpu_c[:] = lo.gpu_c
    for _ in range(60):
        state = rack.step(state, 22.0, 2.0, 220.0, None, 1.0)
    frac = (state.gpu_c - lo.gpu_c) / (hi.gpu_c - lo.gpu_c)
    np.testing.assert_allclose(frac, 1.0 - np.exp(-1.0), atol=1e-9)


def test_bad_inputs_raise_clear_errors() -> None:
    state = RACK.initial_state()
    with pytest.raises(ValueError, match="dt_s"):
        RACK.step(state, 22.0, 2.0, 100.0, None, 0.0)
    with pytest.raises(ValueError, match="gpu_power_w"):
        RACK.step(state, 22.0, 2.0, np.zeros((N, G + 1)), None, 1.0)
    with pytest.raises(ValueError, match="server_on"):
        RACK.step(state, 22.0, 2.0, 100.0, np.ones(N + 1, bool), 1.0)
    with pytest.raises(ValueError, match="airflow"):
        RACK.steady_state(22.0, 0.0, 100.0)


def test_single_server_rack() -> None:
    rack = ZonalRack(PlantParams(rack=RackGeometry(n_servers=1)))
    ss = rack.steady_state(22.0, 0.3, 200.0)
    assert ss.q_load_w == pytest.approx(ss.heat_generated_w, rel=1e-9)


# ----------------------------------------------------------------------------- CLI
def test_cli_plant_steady_json(capsys) -> None:
    rc = main(
        [
            "plant",
            "steady",
            "--supply-c",
            "22",
            "--airflow-m3s",
            "2.0",
            "--gpu-power-w",
            "220",
            "--servers-on",
            "7",
            "--json",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(out["servers"]) == N
    assert {"cold_c", "exhaust_c", "hot_c"} <= set(out["servers"][0])
    for key in (
        "return_c",
        "gpu_temp_c",
        "gpu_temp_max_c",
        "heat_generated_w",
        "q_load_w",
        "cooling_power_w",
        "fan_power_w",
    ):
        assert isinstance(out[key], float)
    assert out["heat_generated_w"] == pytest.approx(7 * 2260 + 3 * 30)
    assert sum(s["on"] for s in out["servers"]) == 7


def test_cli_rejects_inputs_outside_limits(capsys) -> None:
    rc = main(
        ["plant", "steady", "--supply-c", "12", "--airflow-m3s", "2.0", "--gpu-power-w", "220"]
    )
    assert rc == 2
    assert "--supply-c" in capsys.readouterr().err
    rc = main(
        ["plant", "steady", "--supply-c", "22", "--airflow-m3s", "0.03", "--gpu-power-w", "220"]
    )
    assert rc == 2
    assert "airflow" in capsys.readouterr().err


def test_cli_respects_config_file(tmp_path, capsys) -> None:
    cfg = tmp_path / "c.yaml"
    cfg.write_text("plant:\n  rack:\n    n_servers: 4\n")
    rc = main(
        [
            "--config",
            str(cfg),
            "plant",
            "steady",
            "--supply-c",
            "22",
            "--airflow-m3s",
            "1.0",
            "--gpu-power-w",
            "100",
            "--json",
        ]
    )
    assert rc == 0
    assert len(json.loads(capsys.readouterr().out)["servers"]) == 4


def test_cli_table(capsys) -> None:
    assert (
        main(["plant", "steady", "--supply-c", "22", "--airflow-m3s", "2", "--gpu-power-w", "70"])
        == 0
    )
    out = capsys.readouterr().out
    assert "return air" in out and "cooling power" in out


def test_predictor_fast_paths_match_step_and_zones() -> None:
    rng = np.random.default_rng(3)
    on = np.arange(N) % 4 != 1
    state = RACK.initial_state()
    state.server_c[:] = rng.uniform(25.0, 35.0, N)
    state.gpu_c[:] = rng.uniform(30.0, 60.0, (N, G))
    power = rng.uniform(50.0, 250.0, (3, N, G))
    sup, air = rng.uniform(18.0, 27.0, (4, 3)), rng.uniform(0.9, 3.0, (4, 3))
    offset = rng.uniform(-1.0, 1.0, (N, G))
    h = RACK.predict_horizon(state, sup, air, power, on, 30.0, gpu_offset_c=offset)
    shifted = ZonalRack(PlantParams())
    for b in range(4):
        x = state
        for k in range(3):
            z0 = RACK.zones(x, sup[b, k], air[b, k], on)
            new, c0, r0, c1, r1 = RACK.predict_sample(x, sup[b, k], air[b, k], power[k], on, 30.0)
            x = RACK.step(x, sup[b, k], air[b, k], power[k], on, 30.0)
            z1 = RACK.zones(x, sup[b, k], air[b, k], on)
            np.testing.assert_allclose(new.gpu_c, x.gpu_c)
            np.testing.assert_allclose([c0, c1], [z0.cold_c, z1.cold_c])
            assert (r0, r1) == pytest.approx((z0.return_c, z1.return_c))
            np.testing.assert_allclose(h.cold_start_c[b, k], z0.cold_c)
            np.testing.assert_allclose(h.cold_end_c[b, k], z1.cold_c)
            assert h.return_start_c[b, k] == pytest.approx(z0.return_c)
            assert h.return_end_c[b, k] == pytest.approx(z1.return_c)
        ss = shifted.steady_state(sup[b, -1], air[b, -1], power[-1], on)
        cold, ret, gpu = RACK.steady_temps(sup[b, -1], air[b, -1], power[-1], on)
        assert ret == pytest.approx(ss.return_c)
        np.testing.assert_allclose(cold, ss.cold_c)
        np.testing.assert_allclose(gpu, ss.gpu_c)
        np.testing.assert_allclose(h.steady_cold_c[b], ss.cold_c)
        assert h.steady_return_c[b] == pytest.approx(ss.return_c)
        np.testing.assert_allclose(h.steady_gpu_c[b], ss.gpu_c + offset)
    # The offset enters every GPU target: after k samples it has moved the GPUs by
    # offset * (1 - a^k) relative to the prediction without it.
    h0 = RACK.predict_horizon(state, sup, air, power, on, 30.0)
    a = np.exp(-30.0 / RACK.params.gpu_thermal.tau_s)
    np.testing.assert_allclose(
        h.gpu_end_c - h0.gpu_end_c, np.broadcast_to(offset * (1 - a**3), h.gpu_end_c.shape)
    )


@pytest.mark.parametrize(("dt", "tol"), [(1.0, 1e-4), (30.0, 2e-3)])
def test_energy_is_conserved_through_transients(dt: float, tol: float) -> None:
    """Heat generated = heat the RCU removed + heat stored in the server masses."""
    c = RACK.params.rack.server_heat_capacity_j_k
    state = RACK.initial_state()
    start = state.server_c.copy()
    gen_j = removed_j = 0.0
    q_prev = RACK.q_load_w(RACK.zones(state, 22.0, 2.0), 22.0, 2.0)
    for k in range(round(1200.0 / dt)):
        power = 220.0 if k * dt < 600.0 else 70.0
        state = RACK.step(state, 22.0, 2.0, power, None, dt)
        q = RACK.q_load_w(RACK.zones(state, 22.0, 2.0), 22.0, 2.0)
        gen_j += N * (G * power + RACK.params.rack.server_base_power_w) * dt
        removed_j += 0.5 * (q_prev + q) * dt
        q_prev = q
    stored_j = c * float((state.server_c - start).sum())
    assert abs(gen_j - removed_j - stored_j) <= tol * gen_j


def test_predict_horizon_with_a_mask_per_sample() -> None:
    masks = np.ones((2, N), dtype=bool)
    masks[1, 6:] = False
    state = RACK.initial_state()
    sup, air = np.array([[22.0, 23.0]]), np.array([[2.0, 1.5]])
    h = RACK.predict_horizon(state, sup, air, np.full((2, N, G), 150.0), masks, 30.0)
    x = RACK.step(state, 22.0, 2.0, 150.0, masks[0], 30.0)
    x = RACK.step(x, 23.0, 1.5, 150.0, masks[1], 30.0)
    np.testing.assert_allclose(h.gpu_end_c[0], x.gpu_c)
    np.testing.assert_allclose(h.cold_end_c[0, 1], RACK.zones(x, 23.0, 1.5, masks[1]).cold_c)
    ss = RACK.steady_state(23.0, 1.5, 150.0, masks[1])
    np.testing.assert_allclose(h.steady_gpu_c[0], ss.gpu_c)
