"""Cluster sizing N = ceil(L_30 / C_8^(30)) with headroom, bounds and scale-down hysteresis."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from daemon.config import SizingConfig
from daemon.controllers.sizing import c8_tokens_per_period, size_cluster, size_cluster_from_config

C8 = c8_tokens_per_period(6000.0, 1800.0)  # 10.8M tokens per 30 min for one TP8 server


@given(frac=st.floats(0.0, 9.99), n_avail=st.integers(10, 64))
def test_matches_the_paper_formula_without_headroom(frac, n_avail):
    forecast = frac * C8
    d = size_cluster(forecast, C8, n_avail, headroom_frac=0.0, min_servers=0)
    assert d.n_servers == math.ceil(forecast / C8 * (1 - 1e-9))
    assert d.gpu_budget == 8 * d.n_servers and d.feasible


def test_headroom_and_exact_multiples():
    assert size_cluster(3 * C8, C8, 10, headroom_frac=0.0).n_servers == 3
    assert size_cluster(3 * C8 + 1, C8, 10, headroom_frac=0.0).n_servers == 4
    # 2.5 C8 with 15% headroom needs 2.875 servers -> 3; with 25% 3.125 -> 4.
    assert size_cluster(2.5 * C8, C8, 10, headroom_frac=0.15).n_servers == 3
    d = size_cluster(2.5 * C8, C8, 10, headroom_frac=0.25)
    assert d.n_servers == 4 and d.servers_needed == pytest.approx(3.125)


def test_bounded_by_available_and_min_servers():
    d = size_cluster(20 * C8, C8, 10)
    assert d.n_servers == 10 and d.gpu_budget == 80
    assert not d.feasible and "only 10 available" in d.reason
    d = size_cluster(0.0, C8, 10, min_servers=2)
    assert d.n_servers == 2 and "min_servers" in d.reason
    assert size_cluster(0.0, C8, 10, min_servers=0).n_servers == 0
    assert size_cluster(0.0, C8, 1, min_servers=3).n_servers == 1


def test_scale_down_hysteresis():
    # 2.98 servers needed: without hysteresis 3, with 5% hysteresis a 4-server cluster stays.
    forecast = 2.98 * C8
    assert size_cluster(forecast, C8, 10, headroom_frac=0.0, current_servers=4).n_servers == 3
    d = size_cluster(forecast, C8, 10, 0.0, current_servers=4, hysteresis_frac=0.05)
    assert d.n_servers == 4 and "hysteresis" in d.reason
    # Well below the boundary: drops anyway (2.5 * 1.05 = 2.625 -> 3).
    d = size_cluster(2.5 * C8, C8, 10, 0.0, current_servers=4, hysteresis_frac=0.05)
    assert d.n_servers == 3
    # Never holds more than are running now, and scale-up ignores it.
    d = size_cluster(2.98 * C8, C8, 10, 0.0, current_servers=3, hysteresis_frac=0.5)
    assert d.n_servers == 3
    assert (
        size_cluster(5.5 * C8, C8, 10, 0.0, current_servers=3, hysteresis_frac=0.5).n_servers == 6
    )


@pytest.mark.parametrize("bad", [math.nan, math.inf, -5.0])
def test_unusable_forecast_sizes_to_everything(bad):
    d = size_cluster(bad, C8, 7)
    assert d.n_servers == 7 and not d.feasible and "not a finite" in d.reason


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="c8"):
        size_cluster(1.0, 0.0, 4)
    with pytest.raises(ValueError):
        size_cluster(1.0, C8, -1)


def test_from_config_uses_the_period_and_knobs():
    cfg = SizingConfig(headroom_frac=0.15)  # the knob this case was computed with
    d = size_cluster_from_config(2.5 * C8, 6000.0, 10, 8, cfg)
    assert d.n_servers == 3 and d.gpu_budget == 24
    fast = SizingConfig(period_s=900.0, headroom_frac=0.0)
    # Half the period halves C8: 2.5 C8(30 min) tokens need 5 servers.
    assert size_cluster_from_config(2.5 * C8, 6000.0, 10, 8, fast).n_servers == 5
