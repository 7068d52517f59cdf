"""The simulated day reclassifies under-predicted jobs while they stream, as the proxy does."""

from __future__ import annotations

import numpy as np
import pytest

import daemon.sim.run as sim_run
from daemon.config import config_from_mapping
from daemon.core.policy import COOLSERVE
from daemon.job_classes import classify_tokens_array, combine_classes
from daemon.profile import load_default_profile
from daemon.sim.compare import default_workload
from daemon.sim.run import SimOptions, run_policy

ALL_SHORT = np.tile([1.0, 0.0, 0.0], (3, 1))  # a classifier that calls every job short


@pytest.fixture(scope="module")
def day():
    prof = load_default_profile()
    # a tight slowdown tolerance: L needs a higher clock than S and M (1200 vs 997 MHz on TP8)
    cfg = config_from_mapping({"dvfs": {"max_slowdown_frac": 0.05}})
    return cfg, prof, default_workload(cfg, prof, 0.25, 0).trace


def _mean_clock_mhz(res) -> float:
    return float(np.mean([s.mean_busy_clock_mhz for s in res.samples]))


def test_under_predicted_jobs_get_the_clock_their_tokens_need(day, monkeypatch) -> None:
    cfg, prof, tr = day
    short = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, confusion=ALL_SHORT), prof)
    exact = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, confusion=np.eye(3)), prof)
    true = classify_tokens_array(tr.context_tokens, tr.generated_tokens, cfg.classes)
    predicted = combine_classes(tr.context_tokens, np.zeros(len(tr), np.int8), cfg.classes)
    can_rise = int((true > predicted).sum())
    n = short.metrics["reclassified_jobs"]
    # a job that passes its bound and ends within the same 5-s step is not seen running past
    # it (its clock would have mattered for the rest of that step only): 44 % are caught here
    assert 0.3 * can_rise < n <= can_rise
    assert exact.metrics["reclassified_jobs"] == 0
    # without it, the short-prompt lane's pools would serve long outputs at the S clock
    monkeypatch.setattr(sim_run, "_raise_outgrown", lambda *a, **k: 0)
    unraised = run_policy(cfg, COOLSERVE, tr, SimOptions(seed=0, confusion=ALL_SHORT), prof)
    assert _mean_clock_mhz(short) > _mean_clock_mhz(unraised) + 5.0
    assert short.metrics["compute_energy_wh"] > unraised.metrics["compute_energy_wh"]
