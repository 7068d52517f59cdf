"""The bench scripts refuse sizes they cannot run with an argparse error (rc 2), no traceback."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    "script,args,message",
    [
        ("serving_speed.py", ["--steps", "200", "--json"], "--steps must be > 200"),
        ("serving_speed.py", ["--load", "nan"], "--load must be a finite number > 0"),
        ("controllers.py", ["--json", "--n", "0", "--n-milp", "0"], "--n must be >= 1"),
        ("controllers.py", ["--n-mpc", "0"], "--n-mpc must be >= 1"),
        ("plant_speed.py", ["--hours", "0"], "--hours must be finite and cover one 1-s step"),
        ("plant_speed.py", ["--hours", "-1"], "--hours must be finite and cover one 1-s step"),
        ("plant_speed.py", ["--setpoint-period-s", "0"], "--setpoint-period-s must be >= 1"),
        ("simulate_speed.py", ["--policies", "foo"], "--policies: unknown policy foo; choose"),
        ("simulate_speed.py", ["--hours", "inf"], "--hours must be a finite number > 0"),
        ("forecast_idle.py", ["--idle-h", "30"], "--idle-h: each value must be within 0-24"),
        ("forecast_idle.py", ["--troughs", "0.5"], "--troughs: each factor must be within"),
        ("stress_workloads.py", ["--scenarios", "nope"], "--scenarios: unknown nope; choose"),
    ],
)
def test_bad_sizes_are_argparse_errors(script: str, args: list[str], message: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run(
        [sys.executable, str(ROOT / "bench" / script), *args],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 2, p.stderr
    assert message in p.stderr and "Traceback" not in p.stderr
