"""P_GPU(f, U): vectorized model, and the least-squares fit to the paper's Tables I and II."""

from __future__ import annotations

import numpy as np
import pytest

from simplant.gpu_power import FitSettings, fit_gpu_power, gpu_power_w
from simplant.paper_tables import TABLE_I, TABLE_II
from simplant.params import GpuPowerParams

# The errors docs/gpu-and-serving-model.md reports (rounded up).
TABLE_II_RMSE_W = 27.0
TABLE_II_MAX_ABS_W = 49.0
TABLE_I_MAX_ABS_W = 2.5


@pytest.fixture(scope="module")
def fit():
    return fit_gpu_power()


def test_defaults_are_the_fit(fit):
    fitted, _ = fit
    d = GpuPowerParams()
    assert fitted.a3_w_per_mhz == pytest.approx(d.a3_w_per_mhz, rel=1e-3)
    assert fitted.a1_w == pytest.approx(d.a1_w, rel=1e-3)
    assert fitted.a0_w == pytest.approx(d.a0_w, abs=0.05)
    assert fitted.a2_w_per_mhz == pytest.approx(d.a2_w_per_mhz, abs=1e-4)


def test_fit_reproduces_table_ii_within_stated_error(fit):
    _, rep = fit
    assert len([r for r in rep.rows if r.table == "II"]) == 15
    assert rep.rmse_w("II") <= TABLE_II_RMSE_W
    assert rep.max_abs_err_w("II") <= TABLE_II_MAX_ABS_W
    # Rows at 1600/1800 MHz are fitted at the V100's 1530 MHz ceiling.
    assert max(r.clock_mhz for r in rep.rows) == 1530.0


def test_fit_reproduces_table_i_within_stated_error(fit):
    _, rep = fit
    rows = [r for r in rep.rows if r.table == "I"]
    assert len(rows) == 15
    assert rep.max_abs_err_w("I") <= TABLE_I_MAX_ABS_W
    # Table I is per pool: ~73 W per GPU.
    np.testing.assert_allclose([r.measured_w for r in rows[:3]], [72.5, 74.75, 74.75])
    for u in rep.table_i_utilization.values():
        assert 0.0 < u < 1.0


def test_fitted_model_is_monotone_where_the_table_is_not(fit):
    p, rep = fit
    f = np.linspace(1000, 1530, 50)
    assert np.all(np.diff(gpu_power_w(f, 1.0, p)) > 0)
    assert np.all(np.diff(gpu_power_w(1200.0, np.linspace(0, 1, 20), p)) > 0)
    # Table II's 935-token column drops from 1600 to 1800 MHz; the fit cannot, and reports it.
    j = TABLE_II.total_tokens.index(935)
    assert TABLE_II.gpu_power_w[4, j] < TABLE_II.gpu_power_w[3, j]
    r1800 = next(r for r in rep.rows if r.label == "935 tokens @1800")
    assert r1800.residual_w > 30.0


def test_vectorized_and_clamped():
    p = GpuPowerParams()
    f = np.array([[1000.0, 1530.0], [1200.0, 1400.0]])
    u = np.array([[0.0, 1.0], [0.5, 0.25]])
    out = gpu_power_w(f, u, p)
    assert out.shape == (2, 2)
    raw = p.a3_w_per_mhz * f * u + p.a2_w_per_mhz * f + p.a1_w * u + p.a0_w
    np.testing.assert_allclose(out, np.clip(raw, p.min_power_w, p.max_power_w))
    assert gpu_power_w(1530.0, 5.0, p) == gpu_power_w(1530.0, 1.0, p)  # U clipped to [0, 1]
    hot = p.model_copy(update={"max_power_w": 150.0})
    assert float(gpu_power_w(1530.0, 1.0, hot)) == 150.0
    assert float(gpu_power_w(1530.0, 1.0, p, clamp=False)) == pytest.approx(
        p.a3_w_per_mhz * 1530 + p.a2_w_per_mhz * 1530 + p.a1_w + p.a0_w
    )


def test_fit_settings_matter():
    # Without the 1530 MHz ceiling the fit is worse (the table's 1600/1800 rows are ~flat).
    _, capped = fit_gpu_power()
    _, uncapped = fit_gpu_power(settings=FitSettings(hw_max_clock_mhz=5000.0))
    assert capped.rmse_w("II") < uncapped.rmse_w("II")
    p, _ = fit_gpu_power(settings=FitSettings(idle_power_w=30.0))
    assert float(gpu_power_w(1000.0, 0.0, p, clamp=False)) == pytest.approx(30.0, abs=0.5)


def test_table_i_power_is_per_pool():
    ratio = TABLE_I.pool_power_w[:, 2] / TABLE_I.pool_power_w[:, 0]
    assert np.all((ratio > 3.9) & (ratio < 4.2))
