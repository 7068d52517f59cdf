"""Demand the sizing and TP layers plan for (controllers/planning_demand.py)."""

from __future__ import annotations

import math

import pytest

from daemon.controllers.planning_demand import observed_rate_span_s, planning_demand_tokens


def test_the_forecast_is_planned_for_when_it_is_above_the_observed_rate() -> None:
    # 300 s window: 3e5 tokens observed = 1000 tokens/s; 1800 s horizon -> 1.8e6 observed
    assert planning_demand_tokens(2.0e6, 3.0e5, 300.0, 1800.0) == 2.0e6


def test_never_below_the_observed_rate_over_the_horizon() -> None:
    assert planning_demand_tokens(1.0e6, 3.0e5, 300.0, 1800.0) == pytest.approx(1.8e6)


def test_the_queue_guard_boost_raises_whichever_applies() -> None:
    assert planning_demand_tokens(2.0e6, 3.0e5, 300.0, 1800.0, 0.5) == pytest.approx(3.0e6)
    assert planning_demand_tokens(1.0e6, 3.0e5, 300.0, 1800.0, 0.5) == pytest.approx(2.7e6)


def test_an_unknown_forecast_passes_through_even_with_observed_demand() -> None:
    assert math.isnan(planning_demand_tokens(math.nan, 3.0e5, 300.0, 1800.0, 0.5))


def test_rate_span_is_the_window_once_observed_for_longer() -> None:
    assert observed_rate_span_s(300.0, 1000.0, None, 10.0) == 300.0
    assert observed_rate_span_s(300.0, 1000.0, 100.0, 10.0) == 300.0


def test_rate_span_is_the_time_observed_so_far_at_least_the_minimum() -> None:
    # observed for 60 s: the rate is the tokens of those 60 s / 60 s, not / 300 s (a lull)
    assert observed_rate_span_s(300.0, 160.0, 100.0, 10.0) == 60.0
    assert observed_rate_span_s(300.0, 102.0, 100.0, 10.0) == 10.0
