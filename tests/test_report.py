"""The dry run's report: written from a short simulated run, rendered in headless Chromium."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    cmd = [
        sys.executable,
        "-m",
        "daemon",
        "simulate",
        "--hours",
        "0.25",
        "--policies",
        "baseline,coolserve",
        "--report",
        str(out),
        "--json",
        "--quiet",
        "--workers",
        "1",
        "--peak-frac",
        "0.3",
    ]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["report"] == str(out)
    (out / "stdout-summary.json").write_text(json.dumps(summary))
    return out


@pytest.mark.slow
def test_simulate_json_carries_every_key_the_contract_names(report_dir: Path):
    summary = json.loads((report_dir / "stdout-summary.json").read_text())
    per_policy = {
        "compute_energy_wh",
        "cooling_energy_wh",
        "mean_gpu_temp_c",
        "max_gpu_temp_c",
        "latency_p50_s",
        "latency_p99_s",
        "slo_attainment",
        "thermal_violations",
        "requests",
        "dropped_requests",
    }
    assert set(summary["policies"]) == {"baseline", "coolserve"}
    for name, pol in summary["policies"].items():
        assert per_policy <= set(pol), (name, per_policy - set(pol))
        assert pol["requests"] > 0 and 0.0 <= pol["slo_attainment"] <= 1.0
    saving = summary["savings_vs_baseline"]["coolserve"]
    assert {
        "compute_energy_pct",
        "cooling_energy_pct",
        "mean_gpu_temp_pct",
        "latency_p50_change_pct",
    } <= set(saving)
    assert summary["wall_s"] > 0


def test_report_wall_time_is_the_time_to_the_report_and_says_so():
    """Before: 'Wall time: 0.48 s' in the HTML beside wall_s 2.18 s in the JSON, unlabelled."""
    from daemon.sim.report import _wall_time

    text = _wall_time({"wall_s_simulation": 0.48, "wall_s": 2.18})
    assert "0.48 s" in text and "wall_s_simulation" in text and "2.18" not in text


@pytest.mark.slow
def test_report_wall_time_matches_the_json(report_dir: Path):
    summary = json.loads((report_dir / "stdout-summary.json").read_text())
    html = (report_dir / "report.html").read_text()
    sim = summary["wall_s_simulation"]
    assert 0 < sim <= summary["wall_s"]
    assert f"Wall time to this report: {sim:.4g} s" in html


@pytest.mark.slow
def test_report_files_and_content(report_dir: Path):
    html = (report_dir / "report.html").read_text()
    for name in (
        "fig3_day.png",
        "fig4_rise.png",
        "fig4_fall.png",
        "fig_exhaust.png",
        "timeseries.csv",
        "decisions-coolserve.jsonl",
    ):
        assert (report_dir / name).stat().st_size > 0, name
    for needle in (
        "Table VI",
        "Table V",
        "Fig. 3",
        "Fig. 4",
        "Spatial exhaust",
        "baseline",
        "coolserve",
        "data:image/png;base64,",
    ):
        assert needle in html, needle
    assert "&amp;" not in html  # every text escaped once (the policy table was escaped twice)
    srcs = re.findall(r'<img[^>]* src="([^"]*)"', html)
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)  # nothing to fetch
    header = (report_dir / "timeseries.csv").read_text().splitlines()[0]
    assert header.startswith("policy,t_s,") and "exhaust_c_0" in header


@pytest.mark.slow
def test_report_renders_in_headless_chromium(report_dir: Path, tmp_path: Path):
    chrome = _chromium()
    if chrome is None:
        pytest.fail("headless Chromium is not installed (tests/run.sh installs it)")
    shot = tmp_path / "shot.png"
    log = tmp_path / "chrome.log"
    cmd = [
        chrome,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'profile'}",
        "--enable-logging=stderr",
        "--v=0",
        f"--screenshot={shot}",
        "--window-size=1200,2400",
        (report_dir / "report.html").as_uri(),
    ]
    with log.open("w") as fh:
        r = subprocess.run(
            cmd,
            stdout=fh,
            stderr=subprocess.STDOUT,
            timeout=120,
            env={**os.environ, "HOME": str(tmp_path)},
        )
    text = log.read_text()
    assert r.returncode == 0, text[-2000:]
    assert shot.exists() and shot.stat().st_size > 20_000
    # the report has no scripts: any console line (Chromium logs console.error at INFO) is a fault
    console = [ln for ln in text.splitlines() if ":CONSOLE" in ln]
    assert not console, console
