"""HiGHS's start-up banner stays off standard output (a --json command's stdout is JSON only)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(code: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )


def test_highs_prints_its_banner_unless_silenced():
    # the banner this is about (if a HiGHS release stops printing it, the test says so)
    loud = _run("import highspy; highspy.Highs(); print('after')")
    assert "Running HiGHS" in loud.stdout, loud.stdout
    quiet = _run(
        "from daemon.highs_banner import silence_highs_banner as s; s(); s(); print('before');"
        "import highspy; highspy.Highs(); print('after')"
    )
    assert quiet.returncode == 0 and quiet.stdout == "before\nafter\n", quiet.stdout


@pytest.mark.parametrize("workers", ["1", "2"])  # in the CLI's process / forked workers
def test_simulate_json_stdout_is_one_json_object(workers):
    argv = ["simulate", "--hours", "0.05", "--json", "--quiet", "--workers", workers]
    r = _run(f"import sys; from daemon.cli import main; sys.exit(main({argv!r}))")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)  # the whole of stdout, not only its last line
    assert set(out["policies"]) == {"baseline", "coolserve"}


def test_spawned_policy_workers_print_no_banner():
    r = _run(
        "from daemon.config import config_from_mapping\n"
        "from daemon.profile import load_default_profile\n"
        "from daemon.sim.compare import default_workload, resolve_policies, run_policies\n"
        "cfg = config_from_mapping({}); prof = load_default_profile()\n"
        "work = default_workload(cfg, prof, 0.05, 0)\n"
        "pols = resolve_policies(['coolserve', 'tp-only'], cfg, prof, work.trace)\n"
        "if __name__ == '__main__':\n"
        "    res = run_policies(cfg, pols, work, workers=2, start_method='spawn')\n"
        "    print('done', len(res))\n"
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout == "done 2\n", r.stdout
