"""An LSTM whose input step (10 min) is finer than its forecast step (30 min).

Targets sum the input steps of one forecast step, the model file keeps the input step, the
evaluation feeds the model its own resolution on the same test targets as the baselines, and
the runtime Forecaster keeps fine history for it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from daemon.config import ForecasterConfig
from daemon.forecast.evaluate import (
    chronological_split,
    evaluate,
    input_train_end,
    lstm_predictions,
)
from daemon.forecast.forecaster import Forecaster
from daemon.forecast.lstm import LstmHyper, TrainConfig, _targets, level_logs, train_lstm
from daemon.forecast.model_file import ModelFileError, load_model, save_model
from daemon.forecast.series import TokenSeries, aggregate


def fine_series(n: int = 450, gap_at: tuple[int, ...] = ()) -> TokenSeries:
    rng = np.random.default_rng(3)
    t = np.arange(n)
    v = 1e5 * (1.5 + np.sin(2 * np.pi * t / 144)) * np.exp(0.1 * rng.standard_normal(n))
    gap = np.zeros(n, dtype=bool)
    gap[list(gap_at)] = True
    return TokenSeries(0.0, 600.0, np.where(gap, 0.0, v), 0.1 * v, gap, "synthetic-10min")


def hyper(lookback: int = 12) -> LstmHyper:
    return LstmHyper(step_s=1800.0, input_step_s=600.0, lookback_steps=lookback, hidden=8)


def tiny_fine_model(s: TokenSeries, train_end: int):
    return train_lstm(s, hyper(), TrainConfig(epochs=3, patience=3, seeds=(0,)), train_end)


def test_hyper_validates_the_input_step() -> None:
    assert hyper().sub_steps == 3 and hyper().in_step_s == 600.0
    assert LstmHyper().sub_steps == 1 and LstmHyper().in_step_s == 1800.0
    with pytest.raises(ValueError, match="must divide"):
        LstmHyper(step_s=1800.0, input_step_s=700.0)
    with pytest.raises(ValueError, match="time-of-day"):
        LstmHyper(
            step_s=1800.0,
            input_step_s=600.0,
            features=("log_ctx", "log_gen", "tod_sin", "tod_cos"),
        )
    with pytest.raises(ValueError, match="must divide"):
        ForecasterConfig(step_s=1800.0, input_step_s=700.0)


def test_targets_sum_the_input_steps_and_skip_gaps() -> None:
    s = fine_series(30, gap_at=(10,))
    logs = level_logs(s)
    y, m = _targets(hyper(), logs, s.gap, np.array([3, 9, 27, 28]), np.zeros((4, 2)))
    expect = np.log1p(s.context_tokens[3:6].sum())
    assert m[:, 0].tolist() == [True, False, True, False]  # 9: step 10 is a gap; 28: past end
    assert y[0, 0, 0] == pytest.approx(expect)


def test_training_uses_every_input_step_and_validates_on_aligned_origins() -> None:
    s = fine_series()
    m = tiny_fine_model(s, train_end=360)
    # origins 1 .. 357 whose 3-step target ends before the validation tail (~15 %)
    n_val = round(359 * 0.15)
    assert m.info["train_origins"] == len(range(1, 360 - n_val - 3 + 1))
    assert m.info["val_origins"] == len([o for o in range(360 - n_val, 358) if o % 3 == 0])


def test_round_trip_keeps_the_input_step_and_refuses_a_mismatch(tmp_path: Path) -> None:
    s = fine_series()
    m = tiny_fine_model(s, train_end=360)
    path = save_model(tmp_path / "fine", m)
    loaded, meta = load_model(path, step_s=1800.0, input_step_s=600.0)
    assert meta["input_step_s"] == 600.0 and loaded.hyper.sub_steps == 3
    origins = np.arange(360, 447, 3)
    a = m.predict_totals(level_logs(s), s.gap, s.t0_s, origins)
    b = loaded.predict_totals(level_logs(s), s.gap, s.t0_s, origins)
    np.testing.assert_allclose(a, b, rtol=1e-6)
    with pytest.raises(ModelFileError, match="input_step_s is 600 in the model, 1800"):
        load_model(path, step_s=1800.0, input_step_s=1800.0)


def test_evaluation_scores_the_same_targets_as_the_baselines() -> None:
    s10 = fine_series()
    s30 = aggregate(s10, 1800.0)
    split = chronological_split(len(s30))
    end = input_train_end(s30, split, s10)
    assert end == 3 * split.train_end
    m = tiny_fine_model(s10, end)
    out = evaluate(s30, m, split, s10)
    assert set(out) >= {"lstm", "persistence", "ridge"} and out["n_test_scored"] == 30
    assert np.isfinite(out["lstm"]["mape_pct"])
    with pytest.raises(ValueError, match="600 s input series"):
        lstm_predictions(m, s30, split.test, None)
    # the forecast of step t uses input steps < 3t only: changing later data changes nothing
    t = split.test[:5]
    p = lstm_predictions(m, s30, t, s10)
    later = TokenSeries(0.0, 600.0, s10.context_tokens.copy(), s10.generated_tokens, s10.gap)
    later.context_tokens[3 * t[-1] :] *= 5.0
    assert lstm_predictions(m, s30, t, later) == pytest.approx(p)


def test_runtime_forecaster_keeps_fine_history_for_the_model(tmp_path: Path) -> None:
    s = fine_series()
    m = tiny_fine_model(s, train_end=360)
    path = save_model(tmp_path / "fine", m)
    cfg = ForecasterConfig(model_path=str(path), use_default_substep_model=False)
    fc = Forecaster.from_config(cfg, strict=True)
    for i in range(11):  # 11 input steps: below the 4 x 3 needed
        fc.observe(i * 600.0, s.context_tokens[i], s.generated_tokens[i], 600.0)
    f = fc.forecast_tokens(1800.0)
    assert f.source != "lstm" and "needs 12 complete 600 s input steps" in f.reason
    for i in range(11, 120):
        fc.observe(i * 600.0, s.context_tokens[i], s.generated_tokens[i], 600.0)
    now = 120 * 600.0
    f = fc.forecast_tokens(1800.0, now)
    assert f.source == "lstm" and "600 s input steps of history" in f.reason
    # the same window through the offline path gives the same forecast
    offline = m.predict_totals(level_logs(s), s.gap, s.t0_s, [120])[0]
    assert f.total_tokens == pytest.approx(offline, rel=1e-5)
    two = fc.forecast_tokens(3600.0, now)
    assert two.source == "lstm" and two.total_tokens > f.total_tokens
