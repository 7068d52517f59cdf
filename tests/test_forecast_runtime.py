"""The runtime Forecaster: fallback chain, status, gap handling, sub-step horizons."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from daemon.config import ForecasterConfig
from daemon.forecast.forecaster import DEFAULT_MODEL, Forecaster
from daemon.forecast.model_file import ModelFileError, save_model
from tests.test_forecast_model import STEP_S, default_tiny_model

NO_MODEL = ForecasterConfig(use_default_model=False)


def feed(fc: Forecaster, totals: list[float], step_s: float = STEP_S, t0_s: float = 0.0) -> None:
    for i, v in enumerate(totals):
        fc.observe(t0_s + i * step_s, 0.9 * v, 0.1 * v, duration_s=step_s)


def test_prior_then_persistence_then_ridge_without_a_model() -> None:
    fc = Forecaster.from_config(NO_MODEL)
    f = fc.forecast_tokens(1800.0, now_s=0.0)
    assert f.source == "unknown" and math.isnan(f.total_tokens)  # plan for everything
    assert "no model configured" in fc.status(0.0)["reason"]
    assert "no prior" in fc.status(0.0)["reason"]
    told = Forecaster.from_config(NO_MODEL.model_copy(update={"prior_tokens_per_s": 1000.0}))
    assert told.forecast_tokens(1800.0, now_s=0.0).total_tokens == pytest.approx(1000.0 * 1800)
    feed(fc, [5000.0])
    f = fc.forecast_tokens(1800.0)
    assert f.source == "persistence" and f.total_tokens == pytest.approx(5000.0)
    feed(fc, list(1000.0 + 100.0 * np.arange(20)), t0_s=STEP_S)
    st = fc.status()
    assert st["active"] == "ridge" and "ridge on 21 steps" in st["reason"]
    assert st["model_loaded"] is False
    f = fc.forecast_tokens(1800.0)
    assert 2500 < f.total_tokens < 3500  # continues the ramp (last 2900)


def test_persistence_fallback_configured_and_partial_step() -> None:
    fc = Forecaster(ForecasterConfig(use_default_model=False, fallback="persistence"))
    fc.observe(0.0, 300.0, 0.0, duration_s=300.0)  # 1 token/s over the first 5 minutes
    f = fc.forecast_tokens(300.0)
    assert f.source == "persistence" and f.total_tokens == pytest.approx(300.0)
    feed(fc, [1000.0 * (i + 1) for i in range(30)])
    assert fc.forecast_tokens(1800.0).source == "persistence"


def test_sub_step_horizon_is_the_covered_fraction_of_the_step_forecast() -> None:
    fc = Forecaster.from_config(NO_MODEL)
    feed(fc, [6000.0] * 3)
    assert fc.forecast_tokens(300.0).total_tokens == pytest.approx(1000.0)
    # Mid-step, a horizon crossing the boundary spans two steps.
    assert fc.forecast_tokens(1800.0, now_s=3 * STEP_S + 900).total_tokens == pytest.approx(6000)
    assert fc.forecast_tokens(3 * 1800.0).total_tokens == pytest.approx(18000.0)


def test_gap_steps_are_not_read_as_lulls() -> None:
    fc = Forecaster.from_config(ForecasterConfig(use_default_model=False, fallback="persistence"))
    feed(fc, [4000.0] * 5)
    # Steps 5 and 6 are never observed (an outage), then now_s moves on.
    f = fc.forecast_tokens(1800.0, now_s=7 * STEP_S)
    assert f.total_tokens == pytest.approx(4000.0)
    # A step covered less than half is also a gap.
    fc.observe(7 * STEP_S, 1.0, 0.0, duration_s=60.0)
    assert fc.forecast_tokens(1800.0, now_s=8 * STEP_S).total_tokens == pytest.approx(4000.0)
    assert fc.history_steps(8 * STEP_S) == 5


def _saved(tmp_path: Path) -> Path:
    return save_model(tmp_path / "fc", default_tiny_model())


def test_lstm_is_used_when_model_matches_and_history_suffices(tmp_path: Path) -> None:
    cfg = ForecasterConfig(model_path=str(_saved(tmp_path)), lookback_steps=8)
    fc = Forecaster.from_config(cfg)
    assert fc.model is not None
    feed(fc, [2e6])
    assert fc.forecast_tokens(1800.0).source == "persistence"  # 1 < lstm_min_history_steps
    feed(fc, list(1e6 * (1.5 + np.sin(np.arange(1, 20) / 8))), t0_s=STEP_S)
    f = fc.forecast_tokens(1800.0)
    assert f.source == "lstm" and np.isfinite(f.total_tokens) and f.total_tokens > 0
    assert fc.status()["active"] == "lstm"
    f3 = fc.forecast_tokens(3 * 1800.0)  # multi-step roll-out
    assert f3.source == "lstm" and f3.total_tokens > f.total_tokens


def test_mismatched_or_missing_model_falls_back_and_says_why(tmp_path: Path, caplog) -> None:
    path = _saved(tmp_path)
    with caplog.at_level("WARNING", logger="coolserve.forecast"):
        fc = Forecaster.from_config(ForecasterConfig(model_path=str(path), lookback_steps=48))
    assert fc.model is None
    # the operator is told at start, not only in /status
    assert any("forecast model refused" in r.getMessage() for r in caplog.records)
    st = fc.status(0.0)
    assert st["active"] == "unknown"
    assert (
        "model refused" in st["reason"] and "lookback_steps is 8 in the model, 48" in st["reason"]
    )
    with pytest.raises(ModelFileError):
        Forecaster.from_config(
            ForecasterConfig(model_path=str(path), lookback_steps=48), strict=True
        )
    with pytest.raises(
        ModelFileError, match="input_step_s is 1800 in the model, 600 in forecaster"
    ):
        Forecaster.from_config(
            ForecasterConfig(model_path=str(path), input_step_s=600.0), strict=True
        )
    # unset lookback / input step: the file's own settings are taken
    assert Forecaster.from_config(ForecasterConfig(model_path=str(path)), strict=True).model
    fc = Forecaster.from_config(ForecasterConfig(model_path=str(tmp_path / "nope.json")))
    assert "not found" in fc.model_note
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    assert (
        "not a coolserve forecast model"
        in Forecaster.from_config(ForecasterConfig(model_path=str(bad))).model_note
    )


def test_nan_model_output_falls_back_to_ridge(tmp_path: Path) -> None:
    cfg = ForecasterConfig(model_path=str(_saved(tmp_path)), lookback_steps=8)
    fc = Forecaster.from_config(cfg)
    assert fc.model is not None
    fc.model.ensemble.head_b[:] = float("nan")  # the runtime's numpy model
    feed(fc, list(1000.0 + 50.0 * np.arange(20)))
    f = fc.forecast_tokens(1800.0)
    assert f.source == "ridge" and "lstm output was not finite" in f.reason
    assert np.isfinite(f.total_tokens)


def test_shipped_default_model_loads_with_the_default_config() -> None:
    if not DEFAULT_MODEL.exists():
        pytest.skip("no shipped default model")
    fc = Forecaster.from_config(ForecasterConfig())
    assert fc.model is not None, fc.model_note
    feed(fc, list(3e8 * (1.0 + 0.3 * np.sin(np.arange(30) / 7))))
    f = fc.forecast_tokens(1800.0)
    assert f.source == "lstm" and 1e8 < f.total_tokens < 1e9
    # The shipped 10-min model answers the 5-min horizon.
    assert fc.substep is not None, fc.substep_note
    f5 = fc.forecast_tokens(300.0)
    assert f5.source == "lstm" and f5.reason.startswith("sub-step model")
    assert 1e7 < f5.total_tokens < 2e8


def test_observe_rejects_bad_input() -> None:
    fc = Forecaster.from_config(NO_MODEL)
    with pytest.raises(ValueError):
        fc.observe(0.0, -1.0, 0.0)
    with pytest.raises(ValueError):
        fc.observe(0.0, float("nan"), 0.0)
    with pytest.raises(ValueError):
        fc.forecast_tokens(0.0)


def test_runtime_forecast_equals_the_offline_prediction(tmp_path: Path) -> None:
    from daemon.forecast.lstm import level_logs
    from tests.test_forecast_model import synthetic_series

    s = synthetic_series(gap_at=(100,))
    cfg = ForecasterConfig(model_path=str(_saved(tmp_path)), lookback_steps=8)
    fc = Forecaster.from_config(cfg)
    assert fc.model is not None
    offline = fc.model.predict_totals(level_logs(s), s.gap, s.t0_s, [110, 130])
    for i in range(130):
        if not s.gap[i]:
            fc.observe(i * STEP_S, s.context_tokens[i], s.generated_tokens[i], STEP_S)
        if i + 1 in (110, 130):
            f = fc.forecast_tokens(STEP_S, now_s=(i + 1) * STEP_S)
            assert f.source == "lstm"
            assert f.total_tokens == pytest.approx(offline[0 if i + 1 == 110 else 1], rel=1e-5)


def test_sub_step_forecast_blends_in_the_recent_rate() -> None:
    cfg = ForecasterConfig(use_default_model=False, fallback="persistence")
    fc = Forecaster.from_config(cfg)
    feed(fc, [1800.0] * 4)  # 1 token/s
    fc.observe(4 * STEP_S, 2400.0, 0.0, duration_s=600.0)  # last 10 min at 4 tokens/s
    f = fc.forecast_tokens(300.0)
    w = cfg.substep_recent_weight
    assert f.total_tokens == pytest.approx(300.0 * 4.0**w)
    assert "blended with the last 600 s rate" in f.reason
    # Whole-step horizons are never blended; weight 0 gives the uniform split.
    assert fc.forecast_tokens(1800.0, now_s=5 * STEP_S).total_tokens == pytest.approx(1800.0)
    fc0 = Forecaster(ForecasterConfig(use_default_model=False, substep_recent_weight=0.0))
    feed(fc0, [1800.0] * 4)
    fc0.observe(4 * STEP_S, 2400.0, 0.0, duration_s=600.0)
    assert fc0.forecast_tokens(300.0).total_tokens == pytest.approx(300.0)


def test_sub_step_model_answers_short_horizons(tmp_path: Path) -> None:
    from daemon.forecast.lstm import LstmHyper, TrainConfig, train_lstm
    from daemon.forecast.series import TokenSeries

    n = 150
    v = 1e5 * (1.5 + np.sin(np.arange(n) / 9.0))
    s10 = TokenSeries(0.0, 600.0, v, 0.1 * v, np.zeros(n, dtype=bool), "synthetic-10min")
    hyper = LstmHyper(step_s=600.0, lookback_steps=8, hidden=8)
    m10 = train_lstm(s10, hyper, TrainConfig(epochs=2, patience=2, seeds=(0,)), train_end=120)
    path = save_model(tmp_path / "sub", m10)
    cfg = ForecasterConfig(use_default_model=False, substep_model_path=str(path))
    fc = Forecaster.from_config(cfg)
    assert fc.substep is not None and "600 s step" in fc.status(0.0)["substep_model"]
    for i in range(12):
        fc.observe(i * 600.0, v[i], 0.1 * v[i], 600.0)
    f = fc.forecast_tokens(300.0)
    assert f.source == "lstm" and f.reason.startswith("sub-step model")
    assert fc.forecast_tokens(1800.0).source == "persistence"  # the 30-min chain is unchanged
    # A sub-step model whose step does not divide the main step is refused, with the reason.
    bad = Forecaster.from_config(
        ForecasterConfig(use_default_model=False, step_s=1000.0, substep_model_path=str(path))
    )
    assert bad.substep is None and "must divide" in bad.substep_note


@pytest.mark.parametrize("exc", [FloatingPointError, IndexError, MemoryError])
def test_a_model_that_raises_anything_falls_back_and_says_so(tmp_path: Path, exc) -> None:
    """Only ValueError/RuntimeError were caught: others escaped into the sizing and TP loops."""
    cfg = ForecasterConfig(model_path=str(_saved(tmp_path)), lookback_steps=8)
    fc = Forecaster.from_config(cfg)
    assert fc.model is not None

    def boom(*a, **k):
        raise exc("model blew up")

    fc.model.predict_log_ratio = boom  # type: ignore[method-assign]
    feed(fc, list(1000.0 + 50.0 * np.arange(20)))
    f = fc.forecast_tokens(1800.0)
    assert f.source == "ridge" and f"lstm raised {exc.__name__}: model blew up" in f.reason
    assert np.isfinite(f.total_tokens)


@pytest.mark.parametrize(("field", "value"), [("step_s", None), ("features", None)])
def test_malformed_model_metadata_is_refused_not_a_crash(tmp_path: Path, field, value) -> None:
    path = _saved(tmp_path)
    meta_path = path if path.suffix == ".json" else path.with_suffix(".json")
    meta = json.loads(meta_path.read_text())
    meta[field] = value
    meta_path.write_text(json.dumps(meta))
    fc = Forecaster.from_config(ForecasterConfig(model_path=str(path)))
    assert fc.model is None and "model refused" in fc.status(0.0)["reason"]
    with pytest.raises(ModelFileError):
        Forecaster.from_config(ForecasterConfig(model_path=str(path)), strict=True)
