"""The blend's fine ridge: the seasonal ridge read at the LSTM's 10-min input step, with the
shape of the last 30-min step. Causality, the shape signal, the model file, run time = offline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from daemon.config import ForecasterConfig
from daemon.forecast.blend import (
    DEFAULT_RIDGE_WEIGHT,
    FINE_RIDGE_WEIGHT,
    fit_blend,
)
from daemon.forecast.evaluate import chronological_split, evaluate, lstm_predictions
from daemon.forecast.fine_ridge import FineRidgeAR
from daemon.forecast.forecaster import Forecaster
from daemon.forecast.metrics import mape_pct
from daemon.forecast.model_file import ModelFileError, load_model, load_runtime_model, save_model
from daemon.forecast.series import TokenSeries, aggregate, step_origins
from tests.test_forecast_fine_input import fine_series, tiny_fine_model

IN_S = 600.0
N = 900  # 10-min steps: 6.25 days, 300 steps of 30 min


def test_fine_ridge_reads_only_input_steps_before_the_origin() -> None:
    s = fine_series(N, gap_at=(500, 501))
    r = FineRidgeAR(3, 48).fit(s.total_tokens, s.gap, s.t_start_s, IN_S, range(3, 750, 3))
    assert r.min_history_steps == 3 * 49 and r.coef.shape == (4 + 2 + 2 + 3,)
    o = np.array([780, 810])
    want = r.predict(s.total_tokens, s.gap, s.t_start_s, IN_S, o)
    assert np.all(np.isfinite(want)) and np.all(want > 0)
    later = s.total_tokens.copy()
    later[780:] *= 5.0  # the target window and everything after it
    assert r.predict(later, s.gap, s.t_start_s, IN_S, o[:1]) == pytest.approx(want[:1])
    for k in (1, 144):  # the last input step (shape) and a day before the target (season)
        earlier = s.total_tokens.copy()
        earlier[780 - k] *= 3.0
        assert r.predict(earlier, s.gap, s.t_start_s, IN_S, o[:1])[0] != pytest.approx(want[0])
    # a gap just before the origin is held at the last valid input step, not read as 0
    g = s.gap.copy()
    g[779] = True
    held = s.total_tokens.copy()
    held[779] = 0.0
    p = r.predict(held, g, s.t_start_s, IN_S, o[:1])[0]
    assert np.isfinite(p) and p > 0.2 * want[0]
    for bad in ({"sub_steps": 1}, {"season_steps": 1}, {"shape_steps": 7}):
        with pytest.raises(ValueError, match="fine ridge"):
            FineRidgeAR(**{"sub_steps": 3, "season_steps": 48, **bad})


def _ramps(n_steps: int = 300, seed: int = 1) -> TokenSeries:
    """10-min data whose next 30-min level follows the slope inside the last 30 minutes,
    a signal the 30-min sums cannot see (the sum of a symmetric ramp is even in its slope)."""
    rng = np.random.default_rng(seed)
    lv, logs = 12.0, []
    for _ in range(n_steps):
        b = rng.normal(0.0, 0.3)
        logs += [lv - b, lv, lv + b]
        lv += 1.5 * b + rng.normal(0.0, 0.02) - 0.05 * (lv - 12.0)
    v = np.exp(np.array(logs))
    return TokenSeries(0.0, IN_S, v, np.zeros_like(v), np.zeros(len(v), dtype=bool), "ramps")


def test_the_shape_of_the_last_step_is_what_the_fine_ridge_adds() -> None:
    s = _ramps()
    fit_o, test_o = range(3, 750, 3), np.arange(750, 897, 3)
    y = np.array([s.total_tokens[o : o + 3].sum() for o in test_o])
    err = {}
    for shape in (0, 2):
        r = FineRidgeAR(3, 48, shape_steps=shape)
        r.fit(s.total_tokens, s.gap, s.t_start_s, IN_S, fit_o)
        err[shape] = mape_pct(y, r.predict(s.total_tokens, s.gap, s.t_start_s, IN_S, test_o))
    assert err[2] < 0.5 * err[0]


def _fine_blended(s10: TokenSeries, train_end_30: int):
    s30 = aggregate(s10, 1800.0)
    m = tiny_fine_model(s10, 3 * train_end_30)
    m.blend = fit_blend(
        s30.total_tokens, s30.gap, s30.t_start_s, s30.step_s, train_end_30, kind="fine",
        input_series=s10,
    )  # fmt: skip
    return m, s30


def test_fit_blend_fine_reads_the_input_series_and_falls_back_without_one() -> None:
    s10 = fine_series(N)
    s30 = aggregate(s10, 1800.0)
    b = fit_blend(
        s30.total_tokens, s30.gap, s30.t_start_s, 1800.0, 250, kind="fine", input_series=s10
    )
    assert b.fine and b.weight == FINE_RIDGE_WEIGHT and b.info["kind"] == "fine"
    assert (b.info["sub_steps"], b.info["input_step_s"], b.ridge.season_steps) == (3, 600.0, 48)
    assert step_origins(s30.t_start_s[[1, 249]], s10).tolist() == [3, 747]
    same = fit_blend(s30.total_tokens, s30.gap, s30.t_start_s, 1800.0, 250, kind="fine")
    assert not same.fine and same.info["kind"] == "seasonal"
    assert same.weight == DEFAULT_RIDGE_WEIGHT
    with pytest.raises(ValueError, match="finer input series"):
        b.ridge_forecast(s30, np.arange(260, 270), None)


def test_fine_blend_round_trips_and_runs_at_run_time_as_offline(tmp_path: Path) -> None:
    s10 = fine_series(N, gap_at=(600,))
    m, s30 = _fine_blended(s10, 250)
    path = save_model(tmp_path / "fine", m)
    meta = json.loads(path.read_text())
    assert meta["ridge_blend"]["ridge"]["kind"] == "fine"
    origins = [260, 280, 299]
    offline = lstm_predictions(m, s30, origins, s10)
    alone = lstm_predictions(m, s30, origins, s10, blend=False)
    assert not np.allclose(offline, alone, rtol=1e-3)
    for loader in (load_model, load_runtime_model):
        m2, _ = loader(path)
        assert m2.blend is not None and m2.blend.fine
        assert np.allclose(lstm_predictions(m2, s30, origins, s10), offline, rtol=1e-6)
    cfg = ForecasterConfig(model_path=str(path), use_default_substep_model=False)
    fc = Forecaster.from_config(cfg, strict=True)
    for i in range(3 * origins[-1]):
        if not s10.gap[i]:
            fc.observe(i * IN_S, s10.context_tokens[i], s10.generated_tokens[i], IN_S)
        if (i + 1) % 3 == 0 and (i + 1) // 3 in origins:
            f = fc.forecast_tokens(1800.0, now_s=(i + 1) * IN_S)
            assert f.source == "lstm" and "fine seasonal ridge AR (weight 0.6)" in f.reason
            assert f.total_tokens == pytest.approx(offline[origins.index((i + 1) // 3)], rel=1e-5)
    two = fc.forecast_tokens(3600.0, now_s=3 * origins[-1] * IN_S)
    assert two.source == "lstm" and np.isfinite(two.total_tokens) and two.total_tokens > 0
    # with less than a day of input steps the LSTM runs alone, and says why
    young = Forecaster.from_config(cfg, strict=True)
    for i in range(600, 720):
        young.observe(i * IN_S, s10.context_tokens[i], s10.generated_tokens[i], IN_S)
    f = young.forecast_tokens(1800.0, now_s=720 * IN_S)
    assert f.source == "lstm" and "waits for 147 600 s input steps of history" in f.reason
    # the evaluation scores the fine blend and each part on the same targets
    out = evaluate(s30, m, chronological_split(len(s30)), s10)
    assert out["lstm"] != out["lstm_alone"] and "blend_ridge" in out
    # a fine ridge that reads another input step than the model's is refused
    meta["ridge_blend"]["ridge"]["sub_steps"] = 2
    path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="reads 2 input steps per step, the model 3"):
        load_runtime_model(path)
    meta["ridge_blend"]["ridge"].update(sub_steps=3, shape_steps=1)  # coefficients do not fit
    path.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="ridge_blend"):
        load_model(path)


def test_cli_reblend_refits_the_blend_and_keeps_the_lstm(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from daemon.cli import main

    s = fine_series(N, gap_at=(610,))
    f = tmp_path / "s10.csv"
    rows = ["t_start_s,context_tokens,generated_tokens,gap"]
    rows += [
        f"{i * IN_S},{s.context_tokens[i]},{s.generated_tokens[i]},{int(s.gap[i])}"
        for i in range(len(s))
    ]
    f.write_text("\n".join(rows) + "\n")
    model = tmp_path / "m.json"
    common = ["--series", str(f), "--step-s", "1800", "--input-step-s", "600", "--json"]
    train = ["--lookback", "12", "--epochs", "2", "--n-seeds", "1", "--hidden", "8"]
    argv = ["forecast", "train", *common, *train, "--ridge-blend-kind", "seasonal"]
    assert main([*argv, "--model-out", str(model)]) == 0
    capsys.readouterr()
    weights = model.with_suffix(".safetensors").read_bytes()
    before = json.loads(model.read_text())
    assert before["ridge_blend"]["info"]["kind"] == "seasonal"
    assert main(["forecast", "reblend", *common, "--model", str(model)]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["blend"]["kind"] == "fine" and res["lstm_ridge_blend_weight"] == FINE_RIDGE_WEIGHT
    after = json.loads(model.read_text())
    assert after["ridge_blend"]["ridge"]["kind"] == "fine"
    assert after["training"]["train_end_s"] == before["training"]["train_end_s"]
    assert after["training"]["args"]["ridge_blend_kind"] == "fine"
    assert model.with_suffix(".safetensors").read_bytes() == weights  # the LSTM is kept
    assert main(["forecast", "eval", *common, "--model", str(model)]) == 0
    ev = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert ev["lstm"] == pytest.approx(res["lstm"]) and ev["lstm_ridge_blend_weight"] == 0.6
    # a model trained on other data is not reblended on this file
    other = tmp_path / "other.csv"
    other.write_text(f.read_text())
    assert (
        main(["forecast", "reblend", *common[:-1], "--series", str(other), "--model", str(model)])
        == 2
    )
    assert "was trained on" in capsys.readouterr().err
