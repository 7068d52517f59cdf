"""Series readers, aggregation, gap masking, metrics and baselines of daemon.forecast."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from daemon.forecast.baselines import RidgeAR, persistence_predict, seasonal_naive_predict
from daemon.forecast.metrics import mape_pct, nrmse_pct, score
from daemon.forecast.series import (
    SeriesError,
    TokenSeries,
    aggregate,
    load_series,
    origin_window,
    read_azure_csv,
    read_generic_csv,
)

SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _series(ctx, gen=None, gap=None, step_s=600.0, t0_s=0.0) -> TokenSeries:
    ctx = np.asarray(ctx, dtype=float)
    gen = np.zeros_like(ctx) if gen is None else np.asarray(gen, dtype=float)
    gap = np.zeros(len(ctx), dtype=bool) if gap is None else np.asarray(gap, dtype=bool)
    return TokenSeries(t0_s, step_s, ctx, gen, gap)


def test_aggregate_sums_and_marks_partial_steps_as_gaps() -> None:
    s = _series([1, 2, 3, 4, 5, 6, 7], gen=[1] * 7, gap=[0, 0, 0, 0, 1, 0, 0], t0_s=600.0)
    a = aggregate(s, 1800.0)
    # Steps start at 0, 1800, 3600: the first lacks the 0-600 window, the second holds a gap,
    # the third lacks its last window -> all three are gaps.
    assert a.t0_s == 0.0 and len(a) == 3
    assert a.gap.tolist() == [True, True, True]
    s2 = _series([1, 2, 3, 4, 5, 6], gen=[1] * 6, gap=[0, 0, 0, 0, 1, 0])
    a2 = aggregate(s2, 1800.0)
    assert a2.gap.tolist() == [False, True]
    assert a2.context_tokens[0] == 6 and a2.generated_tokens[0] == 3
    with pytest.raises(SeriesError, match="whole multiple"):
        aggregate(s2, 1000.0)


def test_origin_window_is_causal_and_holds_trailing_gaps() -> None:
    v = np.array([10.0, 20.0, 0.0, 40.0, 0.0, 0.0, 70.0])
    gap = np.array([0, 0, 1, 0, 1, 1, 0], dtype=bool)
    from daemon.forecast.series import interpolate_gaps

    filled = interpolate_gaps(v, gap)
    # Origin 6 (predicting step 6): steps 4, 5 are a trailing gap -> held at step 3's 40,
    # never interpolated towards the unseen 70 and never read as 0.
    w = origin_window(filled, gap, 6, 5)
    assert w.tolist() == [20.0, 30.0, 40.0, 40.0, 40.0]
    v2 = v.copy()
    v2[6] = 1e9  # the target itself must not change the inputs
    assert origin_window(interpolate_gaps(v2, gap), gap, 6, 5).tolist() == w.tolist()
    # Before the series start, the first value repeats.
    assert origin_window(filled, gap, 2, 4).tolist() == [10.0, 10.0, 10.0, 20.0]


def test_metrics_exclude_masked_targets() -> None:
    y = np.array([100.0, 200.0, 50.0])
    p = np.array([110.0, 180.0, 1e6])
    mask = np.array([True, True, False])
    assert mape_pct(y, p, mask) == pytest.approx(10.0)
    assert nrmse_pct(y, p, mask) == pytest.approx(100 * np.sqrt((100 + 400) / 2) / 150)
    with pytest.raises(ValueError):
        score(y, p, np.zeros(3, dtype=bool))


def test_persistence_and_seasonal_naive_on_synthetic_series() -> None:
    day = 48
    t = np.arange(5 * day)
    y = 1000 + 500 * np.sin(2 * np.pi * t / day)
    gap = np.zeros(len(y), dtype=bool)
    targets = np.arange(3 * day, 5 * day)
    sn = seasonal_naive_predict(y, gap, targets, day)
    assert np.allclose(sn, y[targets])  # exact for a purely periodic series
    pp = persistence_predict(y, gap, targets)
    assert np.allclose(pp, y[targets - 1])
    # A gap just before a target: persistence uses the last valid step, not the gap's value.
    gap[100] = True
    y2 = y.copy()
    y2[100] = 0.0
    assert persistence_predict(y2, gap, np.array([101]))[0] == y[99]


def test_ridge_recovers_an_ar1_log_difference_process() -> None:
    rng = np.random.default_rng(0)
    n, phi = 600, 0.6
    d = np.zeros(n)
    for i in range(1, n):
        d[i] = phi * d[i - 1] + 0.05 * rng.standard_normal()
    y = np.expm1(10 + np.cumsum(d))
    gap = np.zeros(n, dtype=bool)
    ts = 600.0 * np.arange(n + 1)
    m = RidgeAR(lags=1, alpha=0.0, use_tod=False).fit(y, gap, ts[:n], 600.0, np.arange(1, 500))
    assert m.coef[0] / m.sd[0] == pytest.approx(phi, abs=0.1)
    pred = m.predict(y, gap, ts, 600.0, np.arange(500, n))
    assert mape_pct(y[500:], pred) < mape_pct(y[500:], y[499:-1])  # beats persistence


def test_generic_csv_missing_rows_are_gaps(tmp_path: Path) -> None:
    f = tmp_path / "s.csv"
    f.write_text(
        "t_start_s,context_tokens,generated_tokens,gap\n"
        "0,10,1,0\n600,20,2,0\n1800,40,4,0\n2400,50,5,1\n"
    )
    s = read_generic_csv(f)
    assert s.step_s == 600.0 and len(s) == 5
    assert s.gap.tolist() == [False, False, True, False, True]
    a = load_series(f, 1200.0)
    assert a.gap.tolist() == [False, True, True]
    assert a.total_tokens[0] == 33


def test_azure_reader_aggregates_and_masks_partial_edges(tmp_path: Path) -> None:
    f = tmp_path / "a.csv"
    f.write_text(
        "TIMESTAMP,ContextTokens,GeneratedTokens\n"
        "2023-11-16 18:17:03.9799600,100,10\n"
        "2023-11-16 18:31:00.0000000,200,20\n"
        "2023-11-16 18:40:00.5000000,300,30\n"
        "2023-11-16 19:05:00.0000000,400,40\n"
    )
    s = read_azure_csv(f, 1800.0)
    assert s.t0_s == 18 * 3600.0  # 18:00, seconds from that day's midnight
    assert s.context_tokens.tolist() == [100.0, 500.0, 400.0]
    assert s.gap.tolist() == [True, False, True]
    with pytest.raises(SeriesError, match="unrecognised"):
        bad = tmp_path / "b.csv"
        bad.write_text("x,y\n1,2\n")
        load_series(bad, 1800.0)


def test_servegen_m_small_30min_has_masked_gaps() -> None:
    csv = SHARED / "servegen" / "servegen_language_10min.csv"
    if not csv.exists():
        pytest.skip("shared ServeGen data not present")
    s = load_series(csv, 1800.0, "m-small")
    assert len(s) == 672 and s.step_s == 1800.0
    assert 0 < s.gap.sum() < 40
    with pytest.raises(SeriesError, match="no rows for model"):
        load_series(csv, 1800.0, "m-nope")


SG = "model,t_start_s,input_tokens,output_tokens,gap\n"
GEN = "t_start_s,context_tokens,generated_tokens,gap\n"


@pytest.mark.parametrize(
    "text,message",
    [
        (SG + "m-small,0,abc,1,0\nm-small,600,1,1,0\n", "line 2: input_tokens 'abc' is not a"),
        (SG + "m-small,0,1,1,0\nm-small,0x,1,1,0\n", "line 3: t_start_s '0x' is not a number"),
        (SG + "m-small,0,1\nm-small,600,1,1,0\n", "line 2: 3 fields, the header has 5"),
        (GEN + "0,1,1\n1800,1,1,0\n", "line 2: 3 fields, the header has 4"),
        (GEN + "0,1,1,0\n\n1800,x,1,0\n", "line 4: context_tokens 'x' is not a number"),
        (GEN + "nan,1,1,0\n1800,1,1,0\n3600,1,1,0\n", "line 2: t_start_s 'nan' is not a finite"),
        (GEN + "0,1,1,0\ninf,1,1,0\n", "line 3: t_start_s 'inf' is not a finite"),
    ],
)
def test_bad_series_rows_are_refused_with_their_line(
    tmp_path: Path, text: str, message: str
) -> None:
    f = tmp_path / "s.csv"
    f.write_text(text)
    with pytest.raises(SeriesError, match=message):
        load_series(f, 1800.0)


def test_non_utf8_series_file_is_refused_with_its_line(tmp_path: Path) -> None:
    f = tmp_path / "s.csv"
    f.write_bytes(b"TIMESTAMP,ContextTokens,GeneratedTokens\n2023-11-16 18:15:46.68,\xff,1\n")
    with pytest.raises(SeriesError, match="line 2: not UTF-8 text"):
        load_series(f, 1800.0)


def test_series_with_a_bom_reads(tmp_path: Path) -> None:
    f = tmp_path / "s.csv"
    f.write_text("\ufeff" + GEN + "0,1,1,0\n600,2,2,0\n", encoding="utf-8")
    assert len(load_series(f, 600.0)) == 2


@pytest.mark.parametrize("step_s", [float("nan"), float("inf"), 0.0, -600.0])
def test_a_bad_step_is_refused(tmp_path: Path, step_s: float) -> None:
    f = tmp_path / "s.csv"
    f.write_text(GEN + "0,1,1,0\n600,2,2,0\n")
    with pytest.raises(SeriesError, match="step_s must be a finite number > 0"):
        load_series(f, step_s)
    a = tmp_path / "a.csv"
    a.write_text("TIMESTAMP,ContextTokens,GeneratedTokens\n2023-11-16 18:15:46.68,1,1\n")
    with pytest.raises(SeriesError, match="step_s must be a finite number > 0"):
        load_series(a, step_s)
