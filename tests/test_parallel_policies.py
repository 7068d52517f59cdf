"""Policies in worker processes: the start method per platform, and the same figures either way."""

from __future__ import annotations

from daemon.config import config_from_mapping
from daemon.profile import load_default_profile
from daemon.sim.compare import (
    default_start_method,
    default_workload,
    resolve_policies,
    run_policies,
)


def test_fork_only_on_linux():
    assert default_start_method("linux") == "fork"
    assert default_start_method("darwin") == "spawn"  # fork is unsafe on macOS
    assert default_start_method("win32") == "spawn"


def test_spawned_workers_give_the_same_figures_as_forked_and_in_process():
    cfg = config_from_mapping({})
    prof = load_default_profile()
    work = default_workload(cfg, prof, 0.05, 0)
    pols = resolve_policies(["baseline", "coolserve"], cfg, prof, work.trace)

    def figures(**kw):
        res = run_policies(cfg, pols, work, seed=0, **kw)
        return [(r.policy, {k: v for k, v in r.metrics.items() if k != "wall_s"}) for r in res]

    spawned = figures(workers=2, start_method="spawn")
    assert spawned == figures(workers=2, start_method="fork")
    assert spawned == figures(workers=1)
    assert [p for p, _ in spawned] == ["baseline", "coolserve"]
