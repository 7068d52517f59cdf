"""COP, fan power and total cooling power against the figures of plant-and-hardware.md."""

from __future__ import annotations

import numpy as np
import pytest

from simplant.cooling_power import cooling_power_w, cop, fan_power_w
from simplant.params import CoolingPowerParams

P = CoolingPowerParams()
QUAD = CoolingPowerParams(fan_model="quadratic")


@pytest.mark.parametrize(("t", "expected"), [(18.0, 2.68), (22.0, 3.77), (27.0, 5.44)])
def test_cop_matches_moore_et_al(t: float, expected: float) -> None:
    assert cop(t, P) == pytest.approx(expected, abs=0.01)


def test_cop_vectorised_and_increasing() -> None:
    t = np.linspace(18.0, 27.0, 10)
    c = cop(t, P)
    assert c.shape == (10,)
    assert np.all(np.diff(c) > 0)


def test_cubic_fan_power() -> None:
    assert fan_power_w(3.0, P) == pytest.approx(2400.0, rel=0.001)
    assert fan_power_w(2.0, P) == pytest.approx(711.2)
    assert fan_power_w(0.0, P) == 0.0


def test_quadratic_fan_fits_the_cubic_inside_its_range() -> None:
    phi = np.linspace(0.9, 3.0, 50)
    cub, quad = fan_power_w(phi, P), fan_power_w(phi, QUAD)
    assert np.max(np.abs(cub - quad)) < 150.0
    assert fan_power_w(3.0, QUAD) == pytest.approx(543 - 955 * 3 + 520 * 9)
    assert np.all(quad > 0.0)


def test_cooling_power_total_is_source_plus_fan() -> None:
    total, source, fan = cooling_power_w(22600.0, 22.0, 2.0, P)
    assert source == pytest.approx(22600.0 / 3.767, rel=1e-3)
    assert fan == pytest.approx(711.2)
    assert total == pytest.approx(source + fan)
    assert total == pytest.approx(6711.0, abs=2.0)


def test_negative_load_costs_no_source_power() -> None:
    total, source, fan = cooling_power_w(-500.0, 22.0, 1.0, P)
    assert source == 0.0
    assert total == pytest.approx(fan)


def test_cooling_power_vectorised() -> None:
    total, source, fan = cooling_power_w(np.array([1e4, 2e4]), np.array([20.0, 25.0]), 2.0, P)
    assert total.shape == source.shape == fan.shape == (2,)
    np.testing.assert_allclose(total, source + fan)
