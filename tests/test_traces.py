"""Trace readers (Azure and generic CSV), their errors, aggregation, summary and the CLI."""

from __future__ import annotations

import json
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from daemon.cli import main
from simplant.traces import (
    Trace,
    TraceError,
    aggregate,
    read_azure_csv,
    read_csv,
    summarize,
    write_azure_csv,
)

HEADER = "TIMESTAMP,ContextTokens,GeneratedTokens\n"
GOOD_ROWS = [
    "2023-11-16 18:15:46.6805900,374,44",
    "2023-11-16 18:15:50.9951690,396,109",
    "2023-11-16 18:15:51.2224670,879,55",
    "2023-11-16 18:16:51.3910170,91,16",
]
AZURE_CONV = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "azure-llm-2023"


def _write(tmp_path: Path, text: str, name: str = "t.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_reads_azure_rows(tmp_path: Path) -> None:
    tr = read_azure_csv(_write(tmp_path, HEADER + "\n".join(GOOD_ROWS) + "\n"))
    assert len(tr) == 4
    assert tr.arrival_s.dtype == np.float64 and tr.context_tokens.dtype == np.int32
    assert tr.arrival_s[0] == 0.0
    assert tr.arrival_s[1] == pytest.approx(4.314579, abs=1e-9)
    assert tr.arrival_s[3] == pytest.approx(64.710427, abs=1e-9)
    assert tr.context_tokens.tolist() == [374, 396, 879, 91]
    assert tr.generated_tokens.tolist() == [44, 109, 55, 16]
    assert tr.start_timestamp == datetime(2023, 11, 16, 18, 15, 46, 680590)
    with pytest.raises(ValueError):
        tr.arrival_s[0] = 1.0  # read-only


def test_spaces_around_fields_are_accepted(tmp_path: Path) -> None:
    text = HEADER + " 2023-11-16 18:15:46.6805900 , 374 ,44\n2023-11-16 18:15:47.0, 5,6 \n"
    tr = read_azure_csv(_write(tmp_path, text))
    assert tr.context_tokens.tolist() == [374, 5] and tr.generated_tokens.tolist() == [44, 6]
    assert tr.arrival_s[1] == pytest.approx(0.31941)


def test_blank_lines_and_crlf_are_accepted(tmp_path: Path) -> None:
    text = HEADER + "\r\n".join(GOOD_ROWS[:2]) + "\r\n\r\n" + GOOD_ROWS[2] + "\n\n"
    tr = read_azure_csv(_write(tmp_path, text))
    assert len(tr) == 3


@pytest.mark.parametrize(
    ("rows", "line", "fragment"),
    [
        ([GOOD_ROWS[0], "2023-11-16 18:15:4x.1,3,4"], 3, "bad timestamp"),
        ([GOOD_ROWS[0], GOOD_ROWS[1], "2023-11-16 18:15:52.0,-5,4"], 4, "negative"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,12.5,4"], 3, "not a whole number"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,12,abc"], 3, "not a number"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,,4"], 3, "empty"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,12"], 3, "expected 3 comma-separated fields"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,1,2,3"], 3, "got 4"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:52.0,99999999999,4"], 3, "larger than"),
        ([GOOD_ROWS[1], GOOD_ROWS[2], GOOD_ROWS[0]], 4, "goes back"),
        # an offset on one row, local time on the next: no common time axis
        (["2023-11-16 18:15:46.68+05:00,374,44", GOOD_ROWS[1]], 3, "has no time-zone offset"),
        ([GOOD_ROWS[0], "2023-11-16 18:15:50.99+01:00,13,4"], 3, "has a time-zone offset"),
    ],
)
def test_malformed_rows_name_file_and_line(
    tmp_path: Path, rows: list[str], line: int, fragment: str
) -> None:
    p = _write(tmp_path, HEADER + "\n".join(rows) + "\n")
    with pytest.raises(TraceError) as e:
        read_azure_csv(p)
    msg = str(e.value)
    assert str(p) in msg
    assert f"line {line}:" in msg
    assert fragment in msg


def test_offsets_on_every_row_are_one_utc_axis(tmp_path: Path) -> None:
    rows = ["2023-11-16 18:15:46+05:00,3,4", "2023-11-16 14:15:47+01:00,3,4"]  # 1 s apart in UTC
    tr = read_azure_csv(_write(tmp_path, HEADER + "\n".join(rows) + "\n"))
    assert tr.arrival_s.tolist() == pytest.approx([0.0, 1.0])


def test_line_numbers_count_blank_lines(tmp_path: Path) -> None:
    p = _write(tmp_path, HEADER + GOOD_ROWS[0] + "\n\n\n2023-11-16 18:15:52.0,x,4\n")
    with pytest.raises(TraceError, match="line 5:"):
        read_azure_csv(p)


def test_missing_column_and_empty_files(tmp_path: Path) -> None:
    with pytest.raises(TraceError, match=r"line 1: missing column 'GeneratedTokens'"):
        read_azure_csv(_write(tmp_path, "TIMESTAMP,ContextTokens\n2023-11-16 18:15:46,3\n"))
    with pytest.raises(TraceError, match="no data rows"):
        read_azure_csv(_write(tmp_path, HEADER, "h.csv"))
    with pytest.raises(TraceError, match="empty file"):
        read_azure_csv(_write(tmp_path, "", "e.csv"))
    with pytest.raises(TraceError, match="no such file"):
        read_azure_csv(tmp_path / "absent.csv")


def test_unsorted_rows_sort_stably_when_asked(tmp_path: Path) -> None:
    rows = [GOOD_ROWS[1], GOOD_ROWS[0], "2023-11-16 18:15:46.6805900,7,8"]
    tr = read_azure_csv(_write(tmp_path, HEADER + "\n".join(rows) + "\n"), on_unsorted="sort")
    assert tr.context_tokens.tolist() == [374, 7, 396]  # equal times keep file order
    assert tr.arrival_s[0] == 0.0 and np.all(np.diff(tr.arrival_s) >= 0)
    assert tr.start_timestamp == datetime(2023, 11, 16, 18, 15, 46, 680590)  # earliest row


def test_generic_csv_seconds_and_extra_columns(tmp_path: Path) -> None:
    text = "id,t,prompt,out\na,10.5,5,6\nb,11.0,7,8\nc,13.25,9,10\n"
    tr = read_csv(_write(tmp_path, text), "t", "prompt", "out", time_format="seconds")
    assert tr.arrival_s.tolist() == [0.0, 0.5, 2.75]
    assert tr.context_tokens.tolist() == [5, 7, 9] and tr.start_timestamp is None
    ms = read_csv(_write(tmp_path, text, "m.csv"), "t", "prompt", "out", "milliseconds")
    assert ms.arrival_s[-1] == pytest.approx(2.75e-3)


def test_generic_csv_strptime_and_quoted_fields(tmp_path: Path) -> None:
    text = 'when,ctx,gen,note\n16/11/2023 18:00:00,5,6,"a, b"\n16/11/2023 18:00:02,7,8,"c"\n'
    tr = read_csv(_write(tmp_path, text), "when", "ctx", "gen", time_format="%d/%m/%Y %H:%M:%S")
    assert tr.arrival_s.tolist() == [0.0, 2.0]
    assert tr.start_timestamp == datetime(2023, 11, 16, 18)
    bad = text.replace("16/11/2023 18:00:02", "2023-11-16 18:00:02")
    with pytest.raises(TraceError, match=r"line 3: .*does not match format"):
        read_csv(_write(tmp_path, bad, "b.csv"), "when", "ctx", "gen", "%d/%m/%Y %H:%M:%S")


def test_generic_csv_bad_seconds(tmp_path: Path) -> None:
    p = _write(tmp_path, "t,c,g\n1.0,5,6\nnan,7,8\n")
    with pytest.raises(TraceError, match=r"line 3: column 't': 'nan' is not finite"):
        read_csv(p, "t", "c", "g", time_format="seconds")
    with pytest.raises(ValueError, match="time_format"):
        read_csv(p, "t", "c", "g", time_format="fortnights")


def test_trace_rejects_inconsistent_arrays() -> None:
    with pytest.raises(TraceError, match="not sorted"):
        Trace(np.array([1.0, 0.0]), np.array([1, 2]), np.array([1, 2]), "x")
    with pytest.raises(TraceError, match="one length"):
        Trace(np.array([0.0]), np.array([1, 2]), np.array([1]), "x")
    with pytest.raises(TraceError, match="0..2147483647"):
        Trace(np.array([0.0]), np.array([2**33]), np.array([1]), "x")  # no silent wrap
    with pytest.raises(TraceError, match="0..2147483647"):
        Trace(np.array([0.0]), np.array([-1]), np.array([1]), "x")
    with pytest.raises(TraceError, match="whole numbers"):
        Trace(np.array([0.0]), np.array([1.5]), np.array([1]), "x")


def test_aggregate_sums_per_step() -> None:
    tr = Trace(
        np.array([0.0, 0.5, 1.0, 2.9, 3.0]),
        np.array([1, 2, 3, 4, 5]),
        np.array([10, 20, 30, 40, 50]),
        "x",
    )
    agg = aggregate(tr, 1.0)
    assert agg.t_start_s.tolist() == [0.0, 1.0, 2.0, 3.0]
    assert agg.context_tokens.tolist() == [3, 3, 4, 5]
    assert agg.generated_tokens.tolist() == [30, 30, 40, 50]
    assert agg.requests.tolist() == [2, 1, 1, 1]
    part = aggregate(tr, 2.0, t0_s=0.5, span_s=2.5)  # [0.5, 2.5) and [2.5, 3.0)
    assert part.requests.tolist() == [2, 1]
    with pytest.raises(ValueError):
        aggregate(tr, 0.0)


def test_summarize_shares_and_rates() -> None:
    t = np.arange(0.0, 120.0, 0.5)  # 2 req/s for two minutes
    ctx = np.tile([100, 500, 2000], 80)
    gen = np.tile([50, 50, 50], 80)
    s = summarize(Trace(t, ctx, gen, "x"))
    assert s["requests"] == 240
    assert s["peak_1min_rate_req_per_s"] == pytest.approx(2.0)
    assert s["class_shares"] == pytest.approx({"S": 1 / 3, "M": 1 / 3, "L": 1 / 3})
    assert s["context_tokens"]["p50"] == 500.0


def test_write_read_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    t = np.sort(rng.random(500)) * 3600
    tr = Trace(t, rng.integers(1, 9000, 500), rng.integers(1, 900, 500), "x")
    p = tmp_path / "rt.csv"
    write_azure_csv(tr, p, start=datetime(2024, 3, 1, 12))
    back = read_azure_csv(p)
    np.testing.assert_allclose(back.arrival_s, tr.arrival_s - tr.arrival_s[0], atol=2e-7)
    assert back.context_tokens.tolist() == tr.context_tokens.tolist()
    assert back.generated_tokens.tolist() == tr.generated_tokens.tolist()


def test_real_azure_conv_matches_its_readme() -> None:
    path = AZURE_CONV / "AzureLLMInferenceTrace_conv.csv"
    if not path.exists():
        pytest.skip("shared Azure data not present")
    s = summarize(read_azure_csv(path))
    assert s["requests"] == 19_366
    assert s["context_tokens"]["p50"] == 1020 and s["generated_tokens"]["p99"] == 601
    assert s["class_shares"]["S"] == pytest.approx(0.036, abs=0.001)
    assert s["class_shares"]["L"] == pytest.approx(0.572, abs=0.001)


def test_cli_trace_stats_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    p = _write(tmp_path, HEADER + "\n".join(GOOD_ROWS) + "\n")
    assert main(["trace", "stats", str(p), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["requests"] == 4
    assert out["span_s"] == pytest.approx(64.710427)
    assert set(out["class_shares"]) == {"S", "M", "L"}
    assert {"p50", "p90", "p99"} <= set(out["context_tokens"])


def test_cli_trace_stats_generic_and_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = _write(tmp_path, "t,c,g\n0,5,6\n2,7,8\n")
    args = ["trace", "stats", str(p), "--format", "csv", "--time-col", "t"]
    args += ["--context-col", "c", "--generated-col", "g", "--time-format", "seconds", "--json"]
    assert main(args) == 0
    assert json.loads(capsys.readouterr().out)["requests"] == 2
    bad = _write(tmp_path, HEADER + GOOD_ROWS[0] + "\n2023-11-16 18:15:52.0,-1,1\n", "b.csv")
    assert main(["trace", "stats", str(bad), "--json"]) == 2
    assert "line 3:" in capsys.readouterr().err
    assert main(["trace", "stats", "--json"]) == 2


@pytest.mark.parametrize(
    ("rows", "why"),
    [
        (["0,1,1", "5,1,1", "3599,1,1"], "line 2: column 'TIMESTAMP': bad timestamp '0'"),
        (["2023-11-16 18:00:00,1,1", "1234567890,1,1"], "line 3: .* bad timestamp '1234567890'"),
        (
            ["1600-01-01 00:00:00,1,1", "1600-01-01 00:00:10,1,1"],
            "line 2: .* out of range \\(years 1678-2261\\)",
        ),
        (["2023-11-16 18:00:00,1,1", "2300-01-01 00:00:00,1,1"], "line 3: .* out of range"),
    ],
)
def test_numbers_and_dates_numpy_would_wrap_are_refused(
    tmp_path: Path, rows: list[str], why: str
) -> None:
    """numpy reads a bare number as a year and wraps dates outside 1678-2262 silently."""
    p = tmp_path / "t.csv"
    p.write_text("TIMESTAMP,ContextTokens,GeneratedTokens\n" + "\n".join(rows) + "\n")
    with pytest.raises(TraceError, match=why):
        read_azure_csv(p)


def test_a_one_row_trace_has_a_one_minute_peak_and_no_mean_rate(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "one.csv"
    p.write_text("TIMESTAMP,ContextTokens,GeneratedTokens\n2023-11-16 18:15:46.68,374,44\n")
    assert main(["trace", "stats", str(p), "--json"]) == 0
    s = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert s["peak_1min_rate_req_per_s"] == pytest.approx(1 / 60)
    assert s["peak_1min_total_tokens_per_s"] == pytest.approx(418 / 60)
    assert s["mean_rate_req_per_s"] is None and s["total_tokens_per_s"] is None
    assert main(["trace", "stats", str(p)]) == 0  # the text form prints n/a
    assert "mean n/a req/s" in capsys.readouterr().out


def test_csv_mapping_flags_are_refused_with_the_azure_format(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "s.csv"
    p.write_text("TIMESTAMP,ContextTokens,GeneratedTokens\n0,1,1\n5,1,1\n")
    assert main(["trace", "stats", str(p), "--time-format", "seconds"]) == 2
    assert "--time-format apply with --format csv" in capsys.readouterr().err
    args = ["trace", "stats", str(p), "--format", "csv", "--time-format", "seconds", "--json"]
    assert main(args) == 0


def test_whitespace_only_lines_are_blank_lines(tmp_path: Path) -> None:
    p = tmp_path / "ws.csv"
    p.write_text(HEADER + GOOD_ROWS[0] + "\n   \n" + GOOD_ROWS[1] + "\n\t\n")
    assert len(read_azure_csv(p)) == 2
    p.write_text(HEADER + GOOD_ROWS[0] + "\n  \n2023-11-16 18:15:50,1\n")
    with pytest.raises(TraceError, match="line 4: expected 3 comma-separated fields, got 2"):
        read_azure_csv(p)
