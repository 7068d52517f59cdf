"""A short simulated stretch of the default day under coolserve, with its decision log (tests)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from daemon.config import config_from_mapping
from daemon.core.decision_log import read_decisions
from daemon.core.policy import COOLSERVE
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload
from daemon.sim.run import PolicyResult, SimOptions, run_policy


def run_coolserve(
    tmp_path: Path, hours: float, config: dict[str, Any] | None = None
) -> tuple[PolicyResult, list[dict[str, Any]]]:
    """Run ``hours`` of the default day (seed 0, with its history) under coolserve; returns the
    result and the decision records in order."""
    cfg = config_from_mapping(config or {})
    prof = load_default_profile()
    work = default_workload(cfg, prof, hours, 0)
    log = tmp_path / "decisions.jsonl"
    opts = SimOptions(seed=0, decision_log_path=str(log), history=work.history)
    res = run_policy(cfg, COOLSERVE, work.trace, opts, prof)
    return res, list(read_decisions(log))
