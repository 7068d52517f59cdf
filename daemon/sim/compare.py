"""Run several policies on the same workload and compare them (the paper's Table VI, extended).

Every policy starts from the same initial state and sees the same trace and the same classifier
draws. Policies run in parallel processes (one per core).
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from daemon.config import CoolserveConfig
from daemon.core.policy import Policy, policy_by_name, with_static_mix
from daemon.profile import Profile
from daemon.sim.run import PolicyResult, SimOptions, run_policy
from simplant.traces import Trace

DEFAULT_POLICIES = ("baseline", "coolserve")


@dataclass
class Workload:
    trace: Trace
    history: Trace | None
    description: str


def default_workload(
    cfg: CoolserveConfig, profile: Profile, hours: float, seed: int, peak_frac: float = 0.6
) -> Workload:
    """The built-in synthetic day: peak 30-min demand at ``peak_frac`` of the rack's capacity
    (tokens/s): servers x one server's capacity as the sizing layer counts it (its TP8 pools,
    else its best whole-server mix of the allowed degrees), so it scales with the rack.

    The forecaster is warmed with the previous (synthetic, other seed) day, as a daemon that has
    been running would be.
    """
    from daemon.core.sizing_layer import rack_server_capacity_tokens_per_s
    from simplant.workload import synthetic_day

    cap = cfg.plant.rack.n_servers * rack_server_capacity_tokens_per_s(cfg, profile)
    peak = peak_frac * cap
    # The two days are independent (own seeds) and numpy releases the GIL in their bulk work:
    # two threads build them in ~0.7 s less, with identical arrays.
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(2) as ex:
        f_trace = ex.submit(synthetic_day, hours=hours, peak_total_tokens_per_s=peak, seed=seed)
        f_hist = ex.submit(
            synthetic_day, hours=24.0, peak_total_tokens_per_s=peak, seed=seed + 1000
        )
        trace, history = f_trace.result(), f_hist.result()
    return Workload(trace, history, trace.source)


def resolve_policies(
    names: Sequence[str], cfg: CoolserveConfig, profile: Profile, trace: Trace
) -> list[Policy]:
    """The named policies, best-static derived from ``trace``, each static pool mix resolved
    for the rack (:func:`daemon.core.policy.with_static_mix`; a ConfigError when none fits)."""
    out = []
    for n in names:
        if n == "best-static":
            from daemon.sim.best_static import derive_best_static

            out.append(derive_best_static(cfg, profile, trace))
        else:
            out.append(policy_by_name(n))
    r = cfg.plant.rack
    return [with_static_mix(p, cfg.tp.modes, profile.tps, r.gpus_per_server) for p in out]


def _worker(args: tuple) -> PolicyResult:
    cfg, policy, trace, opts, queue = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from daemon.highs_banner import silence_highs_banner

    silence_highs_banner()  # a spawned worker is a fresh process: its banner would reach stdout
    if queue is not None:
        opts.progress = lambda f, name=policy.name: queue.put((name, f))
    return run_policy(cfg, policy, trace, opts)


def run_policies(
    cfg: CoolserveConfig,
    policies: Sequence[Policy],
    workload: Workload,
    *,
    seed: int = 0,
    confusion: np.ndarray | None = None,
    workers: int | None = None,
    progress: bool = False,
    log_dir: str | None = None,
    start_method: str | None = None,
) -> list[PolicyResult]:
    """Each policy in its own process (``workers`` at a time, default one per core), or in
    this process when one worker or one policy. ``start_method``: multiprocessing's, default
    :func:`default_start_method`."""
    workers = workers or min(len(policies), os.cpu_count() or 1)
    opts = []
    for p in policies:
        o = SimOptions(seed=seed, confusion=confusion, history=workload.history)
        if log_dir is not None:
            o.decision_log_path = os.path.join(log_dir, f"decisions-{p.name}.jsonl")
        opts.append(o)
    if workers <= 1 or len(policies) == 1:
        bar = _Bar([p.name for p in policies]) if progress else None
        out = []
        for p, o in zip(policies, opts, strict=True):
            if bar:
                o.progress = lambda f, name=p.name: bar.update(name, f)
            out.append(run_policy(cfg, p, workload.trace, o))
        if bar:
            bar.close()
        return out
    ctx = mp.get_context(start_method or default_start_method())
    manager = ctx.Manager() if progress else None
    queue = manager.Queue() if manager else None
    bar = _Bar([p.name for p in policies]) if progress else None
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as ex:
        futs = [
            ex.submit(_worker, (cfg, p, workload.trace, o, queue))
            for p, o in zip(policies, opts, strict=True)
        ]
        while not all(f.done() for f in futs):
            if queue is not None:
                try:
                    while True:
                        name, f = queue.get(timeout=0.2)
                        bar.update(name, f)
                except Exception:
                    pass
            else:
                time.sleep(0.2)
        results = [f.result() for f in futs]
    if bar:
        bar.close()
    if manager:
        manager.shutdown()
    return results


def default_start_method(platform: str = sys.platform) -> str:
    """``fork`` on Linux (the workers start at once, sharing the parent's imports); ``spawn``
    elsewhere: Python documents fork as unsafe on macOS, whose system libraries may start
    threads, and Windows has no fork."""
    return "fork" if platform.startswith("linux") else "spawn"


class _Bar:
    """A one-line progress bar on stderr (only when it is a terminal)."""

    def __init__(self, names: list[str]) -> None:
        self.done = dict.fromkeys(names, 0.0)
        self.tty = sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def update(self, name: str, frac: float) -> None:
        self.done[name] = frac
        if not self.tty:
            return
        f = sum(self.done.values()) / len(self.done)
        n = int(30 * f)
        sys.stderr.write(
            f"\r[{'#' * n}{'.' * (30 - n)}] {100 * f:5.1f}%  {time.perf_counter() - self.t0:5.1f}s "
            + " ".join(f"{k}:{100 * v:3.0f}%" for k, v in self.done.items())
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def _pct(new: float, old: float) -> float:
    if not (math.isfinite(new) and math.isfinite(old)) or old == 0:
        return float("nan")
    return 100.0 * (old - new) / old


def savings(result: dict[str, Any], ref: dict[str, Any]) -> dict[str, float]:
    """Savings of ``result`` relative to ``ref`` (positive = less energy / cooler)."""
    return {
        "compute_energy_pct": _pct(result["compute_energy_wh"], ref["compute_energy_wh"]),
        "cooling_energy_pct": _pct(result["cooling_energy_wh"], ref["cooling_energy_wh"]),
        "total_energy_pct": _pct(
            result["compute_energy_wh"] + result["cooling_energy_wh"],
            ref["compute_energy_wh"] + ref["cooling_energy_wh"],
        ),
        "mean_gpu_temp_pct": _pct(result["mean_gpu_temp_c"], ref["mean_gpu_temp_c"]),
        "latency_p50_change_pct": -_pct(result["latency_p50_s"], ref["latency_p50_s"]),
        **{
            f"latency_p50_{k}_change_pct": -_pct(
                result.get(f"latency_p50_{k}_s", math.nan), ref.get(f"latency_p50_{k}_s", math.nan)
            )
            for k in ("short_prompt", "long_prompt")
        },
    }


def summarize(results: list[PolicyResult], n_gpus: int) -> dict[str, Any]:
    """The ``--json`` object: per-policy metrics, savings vs baseline (and best-static, oracle)."""
    by = {r.policy: r.metrics for r in results}
    out: dict[str, Any] = {"policies": {}}
    for name, m in by.items():
        mm = dict(m)
        mm["compute_energy_wh_per_gpu"] = m["compute_energy_wh"] / n_gpus
        mm["cooling_energy_wh_per_gpu"] = m["cooling_energy_wh"] / n_gpus
        out["policies"][name] = mm
        out[name] = mm
    if "baseline" in by:
        out["savings_vs_baseline"] = {
            n: savings(m, by["baseline"]) for n, m in by.items() if n != "baseline"
        }
        if "coolserve" in out["savings_vs_baseline"]:
            out["savings_vs_baseline"].update(out["savings_vs_baseline"]["coolserve"])
    if "best-static" in by:
        out["savings_vs_best_static"] = {
            n: savings(m, by["best-static"]) for n, m in by.items() if n != "best-static"
        }
    if "oracle" in by and "coolserve" in by and "baseline" in by:
        b = by["baseline"]
        tot = lambda m: m["compute_energy_wh"] + m["cooling_energy_wh"]  # noqa: E731
        o_save = tot(b) - tot(by["oracle"])
        c_save = tot(b) - tot(by["coolserve"])
        out["oracle_share_of_saving"] = c_save / o_save if o_save > 0 else float("nan")
    if "mpc-only" in by and "baseline" in by:
        out["mpc_vs_pid_cooling_energy_pct"] = _pct(
            by["mpc-only"]["cooling_energy_wh"], by["baseline"]["cooling_energy_wh"]
        )
    if "coolserve" in by and "coolserve-pid" in by:  # the paper's comparison: same IT power
        out["mpc_vs_pid_under_hierarchy_pct"] = _pct(
            by["coolserve"]["cooling_energy_wh"], by["coolserve-pid"]["cooling_energy_wh"]
        )
    out["wall_s_by_policy"] = {r.policy: r.wall_s for r in results}
    return out
