"""`coolserve simulate` / `trace synth` refuse unusable flag values before any work, naming the
flag (no traceback), and an unusable --report directory before the run, not after it."""

from __future__ import annotations

from pathlib import Path

import pytest

from daemon.cli import main

HEADER = "TIMESTAMP,ContextTokens,GeneratedTokens\n"


@pytest.mark.parametrize(
    ("args", "why"),
    [
        (["--hours", "inf"], "--hours must be > 0 and at most 744; got inf"),
        (["--hours", "1e9"], "--hours must be > 0 and at most 744"),
        (["--hours", "nan"], "--hours must be > 0"),
        (["--hours", "0.1", "--peak-frac", "0"], "--peak-frac must be > 0"),
        (["--hours", "0.1", "--seed", "-1"], "--seed must be >= 0; got -1"),
        (["--hours", "0.1", "--workers", "0"], "--workers must be >= 1"),
        (["--sort"], "--sort applies with --trace"),
    ],
)
def test_simulate_refuses_bad_flags(args, why, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", *args, "--json", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("coolserve: error: ") and why in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "why"),
    [
        (["--hours", "inf"], "--hours must be > 0 and at most 744"),
        (["--seed", "-1"], "--seed must be >= 0"),
        (["--peak-tokens-per-s", "nan"], "--peak-tokens-per-s must be > 0"),
        (["--start-hour", "nan"], "--start-hour must be finite"),
    ],
)
def test_trace_synth_refuses_bad_flags(
    tmp_path: Path, args, why, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["trace", "synth", "--out", str(tmp_path / "x.csv"), *args]) == 2
    assert why in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_an_unusable_report_directory_is_refused_before_the_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "a-file"
    f.write_text("x")
    for target, why in [(f, "is a file, not a directory"), (f / "sub", "Not a directory")]:
        assert main(["simulate", "--hours", "0.1", "--report", str(target), "--quiet"]) == 2
        assert f"--report {target}: " in (err := capsys.readouterr().err) and why in err


def test_peak_frac_is_refused_with_a_trace_and_sort_reads_an_unsorted_one(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    p = tmp_path / "t.csv"
    rows = ["2023-11-16 18:00:10,300,40", "2023-11-16 18:00:00,200,30", "2023-11-16 18:00:20,90,9"]
    p.write_text(HEADER + "\n".join(rows) + "\n")
    base = ["simulate", "--trace", str(p), "--policies", "baseline", "--json", "--quiet"]
    assert main([*base, "--peak-frac", "0.5"]) == 2
    assert "not with --trace" in capsys.readouterr().err
    assert main(base) == 2
    assert "pass --sort to `coolserve simulate`" in capsys.readouterr().err
    assert main([*base, "--sort"]) == 0
    assert '"requests":3' in capsys.readouterr().out.strip().splitlines()[-1].replace(" ", "")
