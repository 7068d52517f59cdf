"""The LSTM + ridge AR blend: model file round trip, runtime = offline, evaluation keys."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from daemon.config import ForecasterConfig
from daemon.forecast.baselines import RidgeAR, fit_ridge_select
from daemon.forecast.blend import (
    BLEND_KINDS,
    DEFAULT_RIDGE_WEIGHT,
    FINE_RIDGE_WEIGHT,
    PLAIN_RIDGE_WEIGHT,
    RidgeBlend,
    fit_blend,
)
from daemon.forecast.evaluate import chronological_split, evaluate, lstm_predictions
from daemon.forecast.forecaster import DEFAULT_MODEL, Forecaster
from daemon.forecast.lstm import TrainedLstm
from daemon.forecast.model_file import (
    ModelFileError,
    load_model,
    load_runtime_model,
    model_paths,
    save_model,
)
from tests.test_forecast_model import STEP_S, default_tiny_model, synthetic_series


def _blended(series=None, weight: float = 0.3, kind: str = "plain", train_end: int = 120):
    s = series or synthetic_series()
    m = default_tiny_model()
    b = fit_blend(s.total_tokens, s.gap, s.t_start_s, s.step_s, train_end, weight, kind=kind)
    return TrainedLstm(m.hyper, m.scaler, m.models, dict(m.info), b)


def test_blend_is_the_weighted_geometric_mean() -> None:
    b = _blended().blend
    assert b is not None
    out = b.combine([100.0, 1000.0], [400.0, 1000.0])
    assert out == pytest.approx([100.0**0.7 * 400.0**0.3, 1000.0])
    for w in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError, match="weight"):
            RidgeBlend(w, b.ridge, {})


def test_blend_round_trips_through_the_model_file(tmp_path: Path) -> None:
    s = synthetic_series()
    m = _blended(s)
    out = save_model(tmp_path / "fc", m)
    meta = json.loads(out.read_text())
    assert meta["ridge_blend"]["weight"] == 0.3
    t = np.arange(120, 150)
    want = lstm_predictions(m, s, t, None)
    for loader in (load_model, load_runtime_model):
        m2, _ = loader(out)
        assert m2.blend is not None and m2.blend.ridge.lags == m.blend.ridge.lags
        assert np.allclose(lstm_predictions(m2, s, t, None), want, rtol=1e-6)
        # Without the blend: the LSTM alone, which differs.
        alone = lstm_predictions(m2, s, t, None, blend=False)
        assert not np.allclose(alone, want, rtol=1e-3)


def test_malformed_blend_block_is_refused(tmp_path: Path) -> None:
    out = save_model(tmp_path / "fc", _blended())
    meta = json.loads(out.read_text())
    meta["ridge_blend"]["ridge"]["coef"] = meta["ridge_blend"]["ridge"]["coef"][:-1]
    out.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="ridge_blend"):
        load_runtime_model(out)
    with pytest.raises(ModelFileError, match="ridge_blend"):
        Forecaster.from_config(ForecasterConfig(model_path=str(out)), strict=True)


def test_runtime_forecast_with_blend_equals_the_offline_prediction(tmp_path: Path) -> None:
    s = synthetic_series(gap_at=(100,))
    path = save_model(tmp_path / "fc", _blended(s))
    on = Forecaster.from_config(ForecasterConfig(model_path=str(path), lookback_steps=8))
    off = Forecaster.from_config(
        ForecasterConfig(model_path=str(path), lookback_steps=8, ridge_blend=False)
    )
    assert on.model is not None and on.model.blend is not None
    origins = [110, 130]
    offline = lstm_predictions(on.model, s, origins, None)
    alone = lstm_predictions(on.model, s, origins, None, blend=False)
    for i in range(130):
        if not s.gap[i]:
            for fc in (on, off):
                fc.observe(i * STEP_S, s.context_tokens[i], s.generated_tokens[i], STEP_S)
        if i + 1 in origins:
            j = origins.index(i + 1)
            f = on.forecast_tokens(STEP_S, now_s=(i + 1) * STEP_S)
            assert f.source == "lstm" and "ridge AR (weight 0.3)" in f.reason
            assert f.total_tokens == pytest.approx(offline[j], rel=1e-5)
            g = off.forecast_tokens(STEP_S, now_s=(i + 1) * STEP_S)
            assert g.total_tokens == pytest.approx(alone[j], rel=1e-5)
    assert on.status(130 * STEP_S)["ridge_blend_weight"] == 0.3
    assert off.status(130 * STEP_S)["ridge_blend_weight"] == 0.0
    # Multi-step roll-outs blend step by step and stay finite.
    f3 = on.forecast_tokens(3 * STEP_S, now_s=130 * STEP_S)
    assert f3.source == "lstm" and np.isfinite(f3.total_tokens) and f3.total_tokens > 0


def test_evaluate_reports_the_blend_and_the_lstm_alone() -> None:
    s = synthetic_series()
    split = chronological_split(len(s))
    m = _blended(s)
    m.blend = fit_blend(s.total_tokens, s.gap, s.t_start_s, s.step_s, split.train_end, kind="plain")
    out = evaluate(s, m, split)
    assert {"lstm", "lstm_alone", "ridge", "persistence"} <= set(out)
    assert out["lstm"] != out["lstm_alone"]
    assert out["lstm_ridge_blend_weight"] == PLAIN_RIDGE_WEIGHT
    # The blend's ridge is the evaluation's ridge baseline (same fit on the same range).
    sel = out["ridge_selected"]
    assert (m.blend.ridge.lags, m.blend.ridge.alpha, m.blend.ridge.use_tod) == (
        sel["lags"],
        sel["alpha"],
        sel["use_tod"],
    )
    assert "lstm_alone" not in evaluate(s, default_tiny_model(), split)


def test_cli_default_weight_is_the_library_default() -> None:
    from daemon.commands import forecast

    assert forecast.DEFAULT_RIDGE_WEIGHT == DEFAULT_RIDGE_WEIGHT
    assert forecast.PLAIN_RIDGE_WEIGHT == PLAIN_RIDGE_WEIGHT
    assert forecast.FINE_RIDGE_WEIGHT == FINE_RIDGE_WEIGHT
    assert forecast.BLEND_KINDS == BLEND_KINDS


# --- the seasonal ridge (the default blend) ---------------------------------------------------

LONG = 300  # steps of 30 min: more than the three days the seasonal ridge needs


def test_seasonal_ridge_reads_only_steps_before_the_target() -> None:
    s = synthetic_series(LONG, gap_at=(200, 201))
    r = RidgeAR(4, 0.1, True, season_steps=48).fit(
        s.total_tokens, s.gap, s.t_start_s, STEP_S, np.arange(1, 250)
    )
    assert r.coef.shape == (4 + 2 + 3,) and r.min_history_steps == 49
    t = np.array([260, 275])
    want = r.predict(s.total_tokens, s.gap, s.t_start_s, STEP_S, t)
    later = s.total_tokens.copy()
    later[260:] *= 5.0  # the target step and everything after it
    got = r.predict(later, s.gap, s.t_start_s, STEP_S, t[:1])
    assert got == pytest.approx(want[:1])
    earlier = s.total_tokens.copy()
    earlier[260 - 48] *= 5.0  # a day before the target: a seasonal input
    assert r.predict(earlier, s.gap, s.t_start_s, STEP_S, t[:1])[0] != pytest.approx(want[0])
    with pytest.raises(ValueError, match="season_steps"):
        RidgeAR(4, 0.1, True, season_steps=1)
    # the validation-tail selection can fit a seasonal ridge too
    sel, info = fit_ridge_select(
        s.total_tokens, s.gap, s.t_start_s, STEP_S, np.arange(1, 200), np.arange(200, 250),
        lags_grid=(2, 4), alpha_grid=(1.0,), season_steps=48,
    )  # fmt: skip
    assert sel.season_steps == 48 and info["season_steps"] == 48
    assert sel.coef.shape == (sel.n_features,)


def test_fit_blend_defaults_to_the_seasonal_ridge_and_falls_back_on_short_ranges() -> None:
    s = synthetic_series(LONG)
    b = fit_blend(s.total_tokens, s.gap, s.t_start_s, STEP_S, 250)
    assert b.weight == DEFAULT_RIDGE_WEIGHT and b.info["kind"] == "seasonal"
    assert b.ridge.season_steps == 48 and b.info["season_steps"] == 48
    short = fit_blend(s.total_tokens, s.gap, s.t_start_s, STEP_S, 120)  # < 3 days
    assert short.info["kind"] == "plain" and short.ridge.season_steps == 0
    assert short.weight == PLAIN_RIDGE_WEIGHT
    with pytest.raises(ValueError, match="kind"):
        fit_blend(s.total_tokens, s.gap, s.t_start_s, STEP_S, 250, kind="weekly")


def test_seasonal_blend_round_trips_and_runs_at_run_time_as_offline(tmp_path: Path) -> None:
    s = synthetic_series(LONG, gap_at=(180,))
    m = _blended(s, DEFAULT_RIDGE_WEIGHT, "seasonal", 250)
    path = save_model(tmp_path / "fc", m)
    meta = json.loads(path.read_text())
    assert meta["ridge_blend"]["ridge"]["season_steps"] == 48
    origins = [260, 290]
    offline = lstm_predictions(m, s, origins, None)
    for loader in (load_model, load_runtime_model):
        m2, _ = loader(path)
        assert m2.blend is not None and m2.blend.ridge.season_steps == 48
        assert np.allclose(lstm_predictions(m2, s, origins, None), offline, rtol=1e-6)
    fc = Forecaster.from_config(ForecasterConfig(model_path=str(path), lookback_steps=8))
    for i in range(origins[-1]):
        if not s.gap[i]:
            fc.observe(i * STEP_S, s.context_tokens[i], s.generated_tokens[i], STEP_S)
        if i + 1 in origins:
            f = fc.forecast_tokens(STEP_S, now_s=(i + 1) * STEP_S)
            assert f.source == "lstm" and "seasonal ridge AR (weight 0.45)" in f.reason
            assert f.total_tokens == pytest.approx(offline[origins.index(i + 1)], rel=1e-5)
    # with less than a day of history the seasonal ridge would read repeated first steps:
    # the LSTM runs alone until then, and says so
    young = Forecaster.from_config(ForecasterConfig(model_path=str(path), lookback_steps=8))
    for i in range(200, 230):
        young.observe(i * STEP_S, s.context_tokens[i], s.generated_tokens[i], STEP_S)
    f = young.forecast_tokens(STEP_S, now_s=230 * STEP_S)
    assert f.source == "lstm" and "ridge blend waits for 49 steps of history" in f.reason
    # a file whose coefficients do not fit its season is refused
    meta["ridge_blend"]["ridge"]["season_steps"] = 0
    path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="ridge_blend"):
        load_runtime_model(path)


def test_blend_block_without_season_steps_reads_as_plain() -> None:
    b = _blended().blend
    d = b.to_json()
    del d["ridge"]["season_steps"]  # files written before the seasonal ridge
    b2 = RidgeBlend.from_json(d)
    assert b2.ridge.season_steps == 0 and b2.ridge.lags == b.ridge.lags


def test_shipped_model_carries_its_blend() -> None:
    if not DEFAULT_MODEL.exists():
        pytest.skip("no shipped default model")
    m, meta = load_runtime_model(DEFAULT_MODEL)
    assert m.blend is not None and m.blend.fine and m.blend.weight == FINE_RIDGE_WEIGHT
    assert meta["ridge_blend"]["info"]["step_s"] == meta["step_s"]
    assert m.blend.ridge.sub_steps == m.hyper.sub_steps
    assert model_paths(DEFAULT_MODEL)[1].exists()
