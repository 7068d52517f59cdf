"""The plausibility guard: a model forecast far off the last step is refused (idle resume)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from daemon.config import ForecasterConfig
from daemon.forecast.evaluate import chronological_split, evaluate, unusual_windows
from daemon.forecast.forecaster import DEFAULT_MODEL, Forecaster
from daemon.forecast.plausibility import (
    guard_predictions,
    implausible,
    step_ratio,
    unusual_window,
    window_dip,
)
from daemon.forecast.series import TokenSeries
from tests.test_forecast_model import STEP_S, default_tiny_model, synthetic_series

TEN_MIN_S = 600.0


def test_step_ratio_is_symmetric_and_undefined_without_a_scale() -> None:
    assert step_ratio(300.0, 100.0) == pytest.approx(3.0)
    assert step_ratio(100.0, 300.0) == pytest.approx(3.0)
    assert step_ratio(0.0, 100.0) == math.inf
    assert step_ratio(5.0, 0.0) is None


def test_implausible_only_beyond_the_factor_and_never_when_disabled() -> None:
    assert not implausible(299.0, 100.0, 3.0)
    assert implausible(301.0, 100.0, 3.0)
    assert implausible(33.0, 100.0, 3.0)
    assert not implausible(34.0, 100.0, 3.0)
    assert not implausible(1e9, 100.0, None)
    assert not implausible(1e9, 0.0, 3.0)  # after a zero step there is no scale to judge by


def test_window_dip_and_the_window_check() -> None:
    assert window_dip(np.array([100.0, 100.0, 100.0])) == 1.0
    assert window_dip(np.array([100.0, 100.0, 10.0])) == pytest.approx(10.0)
    assert window_dip(np.array([100.0, 0.0, 100.0])) == math.inf
    assert window_dip(np.array([0.0, 0.0, 5.0])) == 1.0  # mostly idle: no level to dip below
    assert window_dip(np.array([])) == 1.0
    w, no_gap = np.array([100.0, 0.0, 100.0]), np.zeros(3, bool)
    assert unusual_window(w, no_gap, 10.0) == math.inf
    assert unusual_window(w, np.array([False, True, False]), 10.0) is None  # gaps are not read
    assert unusual_window(w, no_gap, None) is None
    assert unusual_window(np.array([100.0, 20.0, 100.0]), no_gap, 10.0) is None


def test_guard_predictions_replaces_by_persistence_and_counts() -> None:
    out, n = guard_predictions(np.array([100.0, 500.0, 5.0]), np.array([90.0, 100.0, 100.0]), 3.0)
    assert out.tolist() == [100.0, 100.0, 100.0] and n == 2
    same, n0 = guard_predictions(np.array([500.0]), np.array([100.0]), None)
    assert same.tolist() == [500.0] and n0 == 0
    refused = np.array([True, False])
    out, n = guard_predictions(np.array([95.0, 99.0]), np.array([100.0, 100.0]), 3.0, refused)
    assert out.tolist() == [100.0, 99.0] and n == 1


def test_eval_scores_refused_windows_as_persistence_and_counts_them() -> None:
    """forecast eval runs the daemon's guard: targets whose window holds an idle run."""
    s = synthetic_series()
    ctx = s.context_tokens.copy()
    ctx[128:132] = 0.0  # two idle hours inside the test tail (steps 120-149)
    idle = TokenSeries(0.0, STEP_S, ctx, 0.1 * ctx, s.gap, "synthetic")
    split = chronological_split(len(idle))
    m = default_tiny_model()
    refused = unusual_windows(m, idle, split.test, None, 10.0)
    lookback = m.hyper.lookback_steps
    expect = [(128 < t <= 131 + lookback) for t in split.test]
    assert refused.tolist() == expect
    on = evaluate(idle, m, split, None, 3.0, 10.0)
    off = evaluate(idle, m, split, None, None, None)
    assert on["lstm_guarded_steps"] >= sum(expect) and off["lstm_guarded_steps"] == 0
    assert on["max_window_dip"] == 10.0 and off["max_step_ratio"] is None
    assert evaluate(s, m, split, None, 3.0, 10.0)["lstm_guarded_steps"] == 0  # ordinary data


def test_config_refuses_a_factor_of_one_or_less() -> None:
    for key in ("max_step_ratio", "max_window_dip"):
        with pytest.raises(ValueError):
            ForecasterConfig(**{key: 1.0})
        assert getattr(ForecasterConfig(**{key: None}), key) is None


def _day_idle_resume(fc: Forecaster, idle_h: float, resume_h: float) -> float:
    """A diurnal day at 10-min steps, ``idle_h`` of zero-token windows, then ``resume_h`` of
    traffic at the day's level; returns the time at the end."""
    t = 0.0
    level = 1e8 * (1.0 + 0.3 * np.sin(2 * np.pi * np.arange(144) / 144))
    for v in level:
        fc.observe(t, 0.8 * v, 0.2 * v, TEN_MIN_S)
        t += TEN_MIN_S
    for _ in range(round(idle_h * 6)):
        fc.observe(t, 0.0, 0.0, TEN_MIN_S)
        t += TEN_MIN_S
    for _ in range(round(resume_h * 6)):
        fc.observe(t, 0.8e8, 0.2e8, TEN_MIN_S)
        t += TEN_MIN_S
    return t


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no shipped default model")
def test_forecast_after_a_long_idle_period_is_not_anchored_to_the_zeros() -> None:
    """Hours of zeros drag the window-mean LSTMs to near 0 after traffic resumes; the window
    check hands the step to persistence (not the ridge fitted on the same history)."""
    step_tokens = 3 * 1e8  # the resumed 30-min demand
    off = ForecasterConfig(max_step_ratio=None, max_window_dip=None)
    unguarded = Forecaster.from_config(off)
    t = _day_idle_resume(unguarded, idle_h=8, resume_h=2)
    f = unguarded.forecast_tokens(1800.0, t)
    assert f.source == "lstm" and f.total_tokens < step_tokens / 3  # what the guard is for

    fc = Forecaster.from_config(ForecasterConfig())
    t = _day_idle_resume(fc, idle_h=8, resume_h=2)
    f = fc.forecast_tokens(1800.0, t)
    assert f.source == "persistence", f.reason
    assert "a step of 0 tokens (forecaster.max_window_dip 10" in f.reason
    assert "ridge skipped" in f.reason
    assert f.total_tokens == pytest.approx(step_tokens)
    # the 5-min horizon: the sub-step model is refused too, the step path answers
    f5 = fc.forecast_tokens(300.0, t)
    assert f5.source == "persistence"
    assert f5.total_tokens == pytest.approx(step_tokens / 6, rel=1e-6)
    assert fc.status(t)["active"] == "persistence"


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no shipped default model")
def test_step_ratio_guard_alone_refuses_the_anchored_forecast() -> None:
    fc = Forecaster.from_config(ForecasterConfig(max_window_dip=None))
    t = _day_idle_resume(fc, idle_h=8, resume_h=2)
    f = fc.forecast_tokens(1800.0, t)
    assert f.source == "persistence" and "forecaster.max_step_ratio" in f.reason


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no shipped default model")
def test_the_lstm_answers_again_once_the_idle_run_leaves_its_window() -> None:
    fc = Forecaster.from_config(ForecasterConfig())
    t = _day_idle_resume(fc, idle_h=2, resume_h=26)  # > the 147 input steps the blend reads
    assert fc.forecast_tokens(1800.0, t).source == "lstm"


@pytest.mark.skipif(not DEFAULT_MODEL.exists(), reason="no shipped default model")
def test_guard_does_not_touch_ordinary_traffic() -> None:
    fc = Forecaster.from_config(ForecasterConfig())
    t = _day_idle_resume(fc, idle_h=0, resume_h=0)
    assert fc.forecast_tokens(1800.0, t).source == "lstm"
    assert fc.forecast_tokens(300.0, t).source == "lstm"
