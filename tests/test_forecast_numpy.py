"""The daemon's numpy LSTM reproduces the torch model of the same file, and needs no torch."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from daemon.forecast.lstm import LstmHyper, TrainConfig, level_logs, train_lstm
from daemon.forecast.lstm_numpy import NumpyLstm
from daemon.forecast.model_file import ModelFileError, load_model, load_runtime_model, save_model
from tests.test_forecast_model import synthetic_series

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "features,layers",
    [(("log_ctx", "log_gen"), 1), (("log_ctx", "log_gen", "tod_sin", "tod_cos"), 2)],
)
def test_numpy_runtime_matches_torch(tmp_path: Path, features, layers) -> None:
    s = synthetic_series()
    hyper = LstmHyper(step_s=1800.0, lookback_steps=8, features=features, hidden=8, layers=layers)
    m = train_lstm(s, hyper, TrainConfig(epochs=2, patience=2, seeds=(0, 1)), train_end=120)
    path = save_model(tmp_path / "m", m)
    torch_m, _ = load_model(path)
    np_m, _ = load_runtime_model(path, step_s=1800.0)
    assert isinstance(np_m, NumpyLstm) and np_m.n_models == 2 and np_m.info == torch_m.info
    origins = np.arange(100, 150)
    a = torch_m.predict_totals(level_logs(s), s.gap, s.t0_s, origins)
    b = np_m.predict_totals(level_logs(s), s.gap, s.t0_s, origins)
    np.testing.assert_allclose(b, a, rtol=1e-5)
    from daemon.forecast.windows import raw_windows

    x, dt, _ = raw_windows(hyper, level_logs(s), s.gap, s.t0_s, origins[:3])
    steps = hyper.horizon_steps
    np.testing.assert_allclose(
        np_m.predict_log_ratio(x, dt, steps), torch_m.predict_log_ratio(x, dt, steps), atol=1e-5
    )


def test_runtime_loader_checks_like_the_torch_loader(tmp_path: Path) -> None:
    s = synthetic_series()
    hyper = LstmHyper(step_s=1800.0, lookback_steps=8, hidden=8)
    m = train_lstm(s, hyper, TrainConfig(epochs=1, patience=1, seeds=(0,)), train_end=120)
    path = save_model(tmp_path / "m", m)
    with pytest.raises(ModelFileError, match="lookback_steps is 8 in the model, 48"):
        load_runtime_model(path, lookback_steps=48)
    # weights that do not fit the metadata's architecture are refused with the reason
    meta = path.read_text().replace('"hidden": 8', '"hidden": 16')
    path.write_text(meta)
    with pytest.raises(ModelFileError, match="inconsistent with its weights"):
        load_runtime_model(path)


def test_the_daemon_forecasts_without_importing_torch() -> None:
    code = (
        "import sys\n"
        "from daemon.config import config_from_mapping\n"
        "from daemon.forecast.forecaster import Forecaster\n"
        "fc = Forecaster.from_config(config_from_mapping({}).forecaster, strict=True)\n"
        "for i in range(200):\n"
        "    fc.observe(i * 600.0, 9e5 + 1e4 * (i % 7), 1e5, 600.0)\n"
        "f = fc.forecast_tokens(1800.0)\n"
        "assert f.source == 'lstm', f.reason\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
        "print('ok')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
