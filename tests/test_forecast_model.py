"""LSTM training, the versioned model file (round trip, refusal) and the forecast CLI."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from daemon.forecast.lstm import LstmHyper, TrainConfig, level_logs, train_lstm
from daemon.forecast.model_file import ModelFileError, load_model, model_paths, save_model
from daemon.forecast.series import TokenSeries

STEP_S = 1800.0


def synthetic_series(n: int = 150, seed: int = 0, gap_at: tuple[int, ...] = ()) -> TokenSeries:
    rng = np.random.default_rng(seed)
    t = np.arange(n)
    level = 1e6 * (1.5 + np.sin(2 * np.pi * t / 48)) * np.exp(0.1 * rng.standard_normal(n))
    gap = np.zeros(n, dtype=bool)
    gap[list(gap_at)] = True
    ctx = np.where(gap, 0.0, level)
    return TokenSeries(0.0, STEP_S, ctx, 0.1 * ctx, gap, "synthetic")


def tiny_model(series: TokenSeries | None = None, features=("log_ctx", "log_gen")):
    s = series or synthetic_series()
    hyper = LstmHyper(step_s=STEP_S, lookback_steps=8, features=features, hidden=8)
    return train_lstm(s, hyper, TrainConfig(epochs=3, patience=3, seeds=(0, 1)), train_end=120)


@functools.cache
def default_tiny_model():
    """One tiny model shared by the tests that only need *a* model (trained once per session)."""
    return tiny_model()


def test_tiny_training_run_completes_and_predicts_positive_totals() -> None:
    s = synthetic_series()
    m = tiny_model(s, ("log_ctx", "log_gen", "tod_sin", "tod_cos"))
    assert len(m.models) == 2 and m.info["train_origins"] > 0
    p = m.predict_totals(level_logs(s), s.gap, s.t0_s, np.arange(120, 150))
    assert p.shape == (30,) and np.all(np.isfinite(p)) and np.all(p > 0)


def test_gap_targets_are_not_trained_on_and_gap_inputs_not_zero() -> None:
    s = synthetic_series(gap_at=(60, 61, 62))
    logs = level_logs(s)
    # The filled log levels at the gap are between their neighbours, never log1p(0) = 0.
    assert np.all(logs[60:63, 0] > 10)
    m = tiny_model(s)
    # Origins whose target is a gap are dropped from training.
    assert m.info["train_origins"] + m.info["val_origins"] == 119 - 3


def test_model_file_round_trip(tmp_path: Path) -> None:
    s = synthetic_series()
    m = default_tiny_model()
    out = save_model(tmp_path / "fc", m, {"series": s.summary()}, {"lstm": {"mape_pct": 1.0}})
    assert out.suffix == ".json" and model_paths(out)[1].exists()
    meta = json.loads(out.read_text())
    assert meta["format_version"] == 1 and meta["step_s"] == STEP_S
    assert meta["lookback_steps"] == 8 and meta["features"] == ["log_ctx", "log_gen"]
    assert set(meta["scaler"]) == {"x_mean", "x_std", "y_mean", "y_std"}
    numerics = meta["training"]["numerics"]  # where the weights were computed
    assert numerics["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert numerics["threads"] == 1 and numerics["cpu"] and isinstance(numerics["kernel_env"], dict)
    m2, _ = load_model(model_paths(out)[1], STEP_S, 8, ("log_ctx", "log_gen"))
    o = np.arange(120, 150)
    a = m.predict_totals(level_logs(s), s.gap, s.t0_s, o)
    b = m2.predict_totals(level_logs(s), s.gap, s.t0_s, o)
    assert np.allclose(a, b, rtol=1e-6)


def test_model_file_mismatch_is_refused_with_a_clear_message(tmp_path: Path) -> None:
    out = save_model(tmp_path / "fc.json", default_tiny_model())
    with pytest.raises(ModelFileError, match=r"step_s is 1800.0 in the model, 600 in forecaster"):
        load_model(out, 600.0, 8, ("log_ctx", "log_gen"))
    with pytest.raises(ModelFileError, match="lookback_steps is 8 in the model, 48"):
        load_model(out, STEP_S, 48, ("log_ctx", "log_gen"))
    with pytest.raises(ModelFileError, match="features are"):
        load_model(out, STEP_S, 8, ("log_ctx", "log_gen", "tod_sin", "tod_cos"))
    meta = json.loads(out.read_text())
    meta["format_version"] = 99
    out.write_text(json.dumps(meta))
    with pytest.raises(ModelFileError, match="format version 99 is not supported"):
        load_model(out)
    meta["format_version"] = 1
    out.write_text(json.dumps(meta))
    model_paths(out)[1].write_bytes(b"garbage")
    with pytest.raises(ModelFileError, match="SHA-256"):
        load_model(out)
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.json")


def test_cli_train_and_eval_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from daemon.cli import main

    s = synthetic_series(200, gap_at=(170,))
    f = tmp_path / "s.csv"
    rows = ["t_start_s,context_tokens,generated_tokens,gap"]
    for i in range(len(s)):
        rows.append(f"{i * STEP_S},{s.context_tokens[i]},{s.generated_tokens[i]},{int(s.gap[i])}")
    f.write_text("\n".join(rows) + "\n")
    model = tmp_path / "m.json"

    def common(lookback: int = 8) -> list[str]:
        args = ["--series", str(f), "--lookback", str(lookback), "--epochs", "2"]
        return [*args, "--n-seeds", "1", "--json"]

    assert main(["forecast", "train", *common(), "--model-out", str(model)]) == 0
    capsys.readouterr()
    assert main(["forecast", "eval", *common(), "--model", str(model)]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("lstm", "persistence", "seasonal_naive", "ridge"):
        assert set(res[k]) == {"mape_pct", "nrmse_pct"} and np.isfinite(res[k]["mape_pct"])
    assert res["n_test"] == 40 and res["n_test_scored"] == 39  # the gap target is masked
    assert res["test_tail_seen_in_training"] is False
    # A model that does not match the requested lookback is refused with the reason.
    assert main(["forecast", "eval", *common(16), "--model", str(model)]) == 2
    assert "lookback_steps is 8 in the model, 16" in capsys.readouterr().err


def _generic_csv(path: Path, n: int) -> Path:
    s = synthetic_series(n)
    rows = ["t_start_s,context_tokens,generated_tokens,gap"]
    rows += [f"{i * STEP_S},{s.context_tokens[i]},{s.generated_tokens[i]},0" for i in range(n)]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_cli_eval_of_a_short_series_names_the_file_and_the_minimum(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from daemon.cli import main

    f = tmp_path / "a.csv"
    f.write_text(
        "TIMESTAMP,ContextTokens,GeneratedTokens\n"
        "2023-11-16 18:15:46.68,10,1\n2023-11-16 18:45:46.68,10,1\n2023-11-16 19:15:46.68,10,1\n"
    )
    assert main(["forecast", "eval", "--series", str(f), "--json"]) == 2
    err = capsys.readouterr().err
    assert f"series file {f}: 3 steps of 1800 s are too short" in err
    assert "need at least 10 steps (5 h)" in err
    short = _generic_csv(tmp_path / "s.csv", 9)
    assert main(["forecast", "eval", "--series", str(short), "--json"]) == 2
    assert "9 steps of 1800 s are too short" in capsys.readouterr().err


@pytest.mark.parametrize(
    "flag,value,message",
    [
        ("--step-s", "nan", "argument --step-s: must be a finite number > 0, got 'nan'"),
        ("--step-s", "-600", "argument --step-s: must be a finite number > 0"),
        ("--input-step-s", "inf", "argument --input-step-s: must be a finite number > 0"),
        ("--lookback", "1", "argument --lookback: must be >= 2, got 1"),
        ("--epochs", "0", "argument --epochs: must be >= 1"),
        ("--n-seeds", "0", "argument --n-seeds: must be >= 1"),
        ("--hidden", "x", "argument --hidden: must be an integer, got 'x'"),
    ],
)
def test_cli_bad_numeric_flags_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], flag: str, value: str, message: str
) -> None:
    from daemon.cli import main

    f = _generic_csv(tmp_path / "s.csv", 20)
    with pytest.raises(SystemExit) as e:
        main(["forecast", "eval", "--series", str(f), flag, value, "--json"])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_cli_missing_model_names_the_path_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from daemon.cli import main

    f = _generic_csv(tmp_path / "s.csv", 20)
    given = tmp_path / "x.csv"
    for action in ("eval", "reblend"):
        assert main(["forecast", action, "--series", str(f), "--model", str(given)]) == 2
        err = capsys.readouterr().err
        assert f"forecast model {given}: its metadata file {tmp_path / 'x.json'} not found" in err
