"""The synthetic day: fitted parameters reproduce, envelope shape, mix, scale, determinism."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from daemon.cli import main
from simplant.traces import aggregate, read_azure_csv, summarize
from simplant.workload import (
    DiurnalEnvelope,
    fit_burst,
    fit_workload_params,
    mix_summary,
    render_params_module,
    synthetic_day,
)
from simplant.workload_params import PARAMS

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
HAS_DATA = (SHARED / "azure-llm-2023" / "AzureLLMInferenceTrace_code.csv").exists() and (
    SHARED / "servegen" / "diurnal_envelope_30min.csv"
).exists()


def _assert_close(a: object, b: object, path: str = "") -> None:
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), path
        for k in a:
            _assert_close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9), path
    else:
        assert a == b, path


@pytest.mark.skipif(not HAS_DATA, reason="../shared/data not present")
def test_shipped_params_are_the_fit_of_the_public_data() -> None:
    fitted = fit_workload_params(SHARED)
    _assert_close(fitted, PARAMS)
    namespace: dict[str, object] = {}
    exec(render_params_module(fitted), namespace)
    _assert_close(namespace["PARAMS"], PARAMS)


@pytest.mark.skipif(not HAS_DATA, reason="../shared/data not present")
def test_model_class_shares_equal_the_real_traces() -> None:
    for src in ("conv", "code"):
        real = summarize(
            read_azure_csv(SHARED / "azure-llm-2023" / f"AzureLLMInferenceTrace_{src}.csv")
        )
        model = mix_summary(f"azure-2023-{src}")
        assert model["class_shares"] == pytest.approx(real["class_shares"], abs=1e-5)
        assert model["mean_context_tokens"] == pytest.approx(
            real["context_tokens"]["mean"], rel=0.01
        )


def test_envelope_slot_means_and_shape() -> None:
    env = DiurnalEnvelope(PARAMS["envelope"])
    edges = np.arange(49) * 1800.0
    slot_means = np.diff(env.cumulative(edges)) / 1800.0
    np.testing.assert_allclose(slot_means, env.multipliers, rtol=1e-9)
    t = np.arange(0.0, 86_400.0, 60.0)
    r = env.rate(t)
    assert r.min() > 0
    assert 3.0 <= t[r.argmin()] / 3600 <= 5.0  # trough around 04:00
    assert 20.0 <= t[r.argmax()] / 3600 <= 22.0  # evening peak around 21:00
    assert r.max() / r.min() == pytest.approx(2.31, abs=0.15)
    # Continuous across midnight and periodic.
    assert env.rate(86_399.999) == pytest.approx(env.rate(0.0), rel=1e-3)
    assert env.cumulative(2 * 86_400.0) == pytest.approx(2 * 86_400.0)


@pytest.fixture(scope="module")
def day() -> object:
    return synthetic_day(hours=24.0, peak_total_tokens_per_s=10_000.0, seed=3)


def test_day_is_scaled_to_the_peak_slot(day) -> None:
    agg = aggregate(day, 1800.0, span_s=86_400.0)
    tok_per_s = (agg.context_tokens + agg.generated_tokens) / 1800.0
    # The day's mean is the peak over the largest slot multiplier (envelope mean 1).
    expected_mean = 10_000.0 / max(PARAMS["envelope"])
    assert tok_per_s.mean() == pytest.approx(expected_mean, rel=0.03)
    # The realised peak slot sits above the expected one (bursts, max over 48 slots): seeds
    # 0-5 give 1.03-1.21x.
    assert 0.95 * 10_000.0 <= tok_per_s.max() <= 1.3 * 10_000.0
    req = agg.requests.astype(float)
    assert 6 <= req.argmin() <= 10  # 03:00-05:00
    assert 39 <= req.argmax() <= 44  # 19:30-22:00


def test_day_class_shares_match_the_fitted_mix(day) -> None:
    target = mix_summary()["class_shares"]
    got = summarize(day)["class_shares"]
    assert got == pytest.approx(target, abs=0.01)
    assert target["S"] == pytest.approx(0.073, abs=0.002)
    assert target["L"] == pytest.approx(0.588, abs=0.002)


def test_day_is_deterministic_for_a_seed() -> None:
    a = synthetic_day(hours=2.0, peak_total_tokens_per_s=5000.0, seed=7)
    b = synthetic_day(hours=2.0, peak_total_tokens_per_s=5000.0, seed=7)
    c = synthetic_day(hours=2.0, peak_total_tokens_per_s=5000.0, seed=8)
    np.testing.assert_array_equal(a.arrival_s, b.arrival_s)
    np.testing.assert_array_equal(a.context_tokens, b.context_tokens)
    assert len(a) != len(c) or not np.array_equal(a.arrival_s, c.arrival_s)


def test_burstiness_matches_the_fitted_excess_variance() -> None:
    tr = synthetic_day(
        hours=24.0, peak_total_tokens_per_s=4000.0, seed=1, mix="azure-2023-code", envelope="flat"
    )
    src = PARAMS["sources"]["code"]

    def excess(window_s: float) -> float:
        n = aggregate(tr, window_s, span_s=86_400.0).requests.astype(float)
        return float((n.var() - n.mean()) / n.mean() ** 2)

    # Per minute: the fitted target; per 10 s: what the two gamma factors imply.
    assert excess(60.0) == pytest.approx(src["burst_excess_cv2"], rel=0.15)
    a, b = src["burst_slow_inv_shape"], src["burst_fast_inv_shape"]
    assert excess(10.0) == pytest.approx((1 + a) * (1 + b) - 1, rel=0.15)


def test_fit_burst_splits_variance_between_scales() -> None:
    a, b = fit_burst(excess_fast=2.763, excess_slow=1.077, ratio=6.0)
    assert (1 + a) * (1 + b) - 1 == pytest.approx(2.763)
    assert (1 + a) * (1 + b / 6) - 1 == pytest.approx(1.077)
    assert fit_burst(0.01, 0.05, 6.0) == (0.05, 0.0)  # no fast excess: slow factor only
    a, b = fit_burst(10.0, 0.1, 6.0)  # cannot match both: slow excess kept
    assert a == 0.0 and (1 + b / 6) - 1 == pytest.approx(0.1)


def test_start_hour_shifts_the_envelope() -> None:
    tr = synthetic_day(hours=1.0, peak_total_tokens_per_s=20_000.0, seed=0, start_tod_h=21.0)
    night = synthetic_day(hours=1.0, peak_total_tokens_per_s=20_000.0, seed=0, start_tod_h=4.0)
    assert len(tr) > 1.8 * len(night)
    assert tr.start_timestamp is not None and tr.start_timestamp.hour == 21


def test_bad_arguments_are_rejected() -> None:
    with pytest.raises(ValueError, match="peak_total_tokens_per_s"):
        synthetic_day(peak_total_tokens_per_s=0.0)
    with pytest.raises(ValueError, match="unknown mix"):
        synthetic_day(peak_total_tokens_per_s=1.0, mix="burstgpt")
    with pytest.raises(ValueError, match="unknown envelope"):
        synthetic_day(peak_total_tokens_per_s=1.0, envelope="weekly")


def test_synth_csv_round_trip(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "day.csv"
    args = ["trace", "synth", "--hours", "0.5", "--peak-tokens-per-s", "8000", "--seed", "2"]
    assert main([*args, "--start-hour", "20", "--out", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["out"] == str(out)
    back = read_azure_csv(out)
    ref = synthetic_day(hours=0.5, peak_total_tokens_per_s=8000.0, seed=2, start_tod_h=20.0)
    assert len(back) == len(ref)
    np.testing.assert_allclose(back.arrival_s, ref.arrival_s - ref.arrival_s[0], atol=2e-7)
    np.testing.assert_array_equal(back.context_tokens, ref.context_tokens)
    np.testing.assert_array_equal(back.generated_tokens, ref.generated_tokens)
    assert back.start_timestamp is not None and back.start_timestamp.hour == 20
    assert main(["trace", "stats", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["requests"] == len(ref)
