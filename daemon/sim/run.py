"""Run one policy through a simulated day: the daemon on simulated adapters, virtual time.

The driver here plays the parts of the world and of the clients: every ``dt_s`` it admits the
trace's arrivals through the daemon's job path (what the proxy does live), steps the simulated
rack, and reports finished jobs back. Everything that decides is the daemon's own code.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from adapters.cooling.sim import SimCoolingUnit
from adapters.gpu.sim import V100_DEFAULT_MHZ, SimGpuBackend
from adapters.serving.sim_inprocess import SimServingBackend
from daemon.config import CoolserveConfig
from daemon.controllers.prompt_lanes import job_work
from daemon.core.clock import Clock, run_virtual
from daemon.core.decision_log import DecisionLog
from daemon.core.demand import DemandHistory, OracleDemand
from daemon.core.policy import Policy
from daemon.core.service import Adapters, Daemon
from daemon.job_classes import JobClass, combine_classes, generated_classes
from daemon.profile import Profile, load_default_profile
from simplant.traces import Trace
from simplant.world import SimWorld, WorldSample


@dataclass
class SimOptions:
    dt_s: float = 5.0  # jobs still start at their own arrival time inside a step
    sample_s: float = 30.0
    drain_grace_s: float = 900.0
    seed: int = 0
    confusion: np.ndarray | None = None  # true gen class -> predicted (row-stochastic)
    decision_log_path: str | None = None
    history: Trace | None = None  # the previous day, so forecasters start with history
    progress: Callable[[float], None] | None = None  # fraction done
    # Called with the simulated world just before each sample is taken (benchmarks that need
    # per-GPU state, e.g. bench/cooling_bound.py --along); must not change the world.
    on_sample: Callable[[SimWorld], None] | None = None


@dataclass
class PolicyResult:
    policy: str
    metrics: dict[str, Any]
    samples: list[WorldSample]
    tp_schedule: list[dict[str, Any]]
    decisions_by_layer: dict[str, int]
    exhaust_mean_c: list[float]
    wall_s: float
    latencies_s: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))


def _predicted_gen_class(
    true_gen_cls: np.ndarray, confusion: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    cum = np.cumsum(confusion, axis=1)
    u = rng.random(true_gen_cls.size)
    return (u[:, None] > cum[true_gen_cls][:, :-1]).sum(axis=1).astype(np.int8)


def _raise_outgrown(
    world: SimWorld,
    jobs: Any,
    cur_cls: np.ndarray,
    true_cls: np.ndarray,
    watch: np.ndarray,
    gen_all: np.ndarray,
    cfg: CoolserveConfig,
    now_s: float,
) -> int:
    """Running jobs whose generated tokens have passed their class's bound get the class those
    tokens imply, and the clock it needs, as the proxy's reclassification does live
    (``DaemonJobRouter.progress``). ``watch``: jobs whose class can still rise. Returns how many
    jobs' classes rose (``cur_cls`` and ``watch`` are updated)."""
    ids, left = world.bank.tokens_left()
    m = watch[ids]
    if not m.any():
        return 0
    ids = ids[m]
    so_far = gen_all[ids] - left[m]
    grown = np.maximum(cur_cls[ids], generated_classes(so_far, cfg.classes))
    up = grown > cur_cls[ids]
    if not up.any():
        return 0
    ids, grown = ids[up], grown[up]
    cur_cls[ids] = grown
    watch[ids] = grown < true_cls[ids]
    jobs.reclassify_batch(ids, grown, now_s)
    return int(ids.size)


class _PoolIds:
    """pool index -> pool id, surviving pool removal (finished jobs may outlive their pool)."""

    def __init__(self, jobs) -> None:
        self._jobs = jobs
        self._ids: list[str] = []

    def __getitem__(self, i: int) -> str:
        while len(self._ids) <= i:
            e = self._jobs.by_index[len(self._ids)]
            self._ids.append(e.pool_id if e is not None else "")
        return self._ids[i]


def make_forecast(cfg: CoolserveConfig, history: DemandHistory, oracle: OracleDemand | None):
    """The daemon's forecast callable: the oracle, or the configured forecaster + fallbacks."""
    if oracle is not None:
        return oracle
    from daemon.core.forecast_source import HistoryForecaster

    return HistoryForecaster(cfg, history)


def _single_thread_torch() -> None:
    """One simulated rack per core: if torch is loaded (the forecaster runs in numpy and does
    not need it), one thread per policy process; several would only contend."""
    import sys

    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)


def _latency_by_prompt(
    latency_s: np.ndarray, done: np.ndarray, ctx_tokens: np.ndarray, threshold_tokens: int
) -> dict[str, float]:
    """p50 / p99 (s) and share of requests with prompts below / at least ``threshold_tokens``
    (the lanes' threshold, for every policy): who pays for a lower median (docs/evaluation.md)."""
    out: dict[str, float] = {}
    long = ctx_tokens >= threshold_tokens
    for name, sel in (("short_prompt", ~long), ("long_prompt", long)):
        lat = latency_s[done & sel]
        nan = float("nan")
        out[f"latency_p50_{name}_s"] = float(np.median(lat)) if lat.size else nan
        out[f"latency_p99_{name}_s"] = float(np.percentile(lat, 99)) if lat.size else nan
        out[f"{name}_share"] = float(sel.mean()) if sel.size else nan
    return out


def run_policy(
    cfg: CoolserveConfig,
    policy: Policy,
    trace: Trace,
    opts: SimOptions | None = None,
    profile: Profile | None = None,
) -> PolicyResult:
    """Simulate ``trace`` under ``policy``; deterministic for a given seed."""
    opts = opts or SimOptions()
    profile = profile or load_default_profile()
    _single_thread_torch()
    t0 = time.perf_counter()
    res = run_virtual(_run(cfg, policy, trace, opts, profile))
    res.wall_s = time.perf_counter() - t0
    return res


async def _run(
    cfg: CoolserveConfig, policy: Policy, trace: Trace, opts: SimOptions, profile: Profile
) -> PolicyResult:
    lim = cfg.limits
    r = cfg.plant.rack
    max_pools = r.n_servers * (r.gpus_per_server // min(cfg.tp.modes))
    world = SimWorld(
        cfg.plant,
        max_pools=max_pools,
        default_clock_mhz=V100_DEFAULT_MHZ,
        initial_supply_c=lim.supply_min_c,
        initial_airflow_m3s=lim.airflow_max_m3s,
        limits_gpu_c=lim.gpu_max_c,
        limits_cold_c=lim.cold_max_c,
        limits_return_c=lim.return_max_c,
    )
    serving = SimServingBackend(world, startup_s=0.0)
    cooling = SimCoolingUnit(
        world, (lim.supply_min_c, lim.supply_max_c), (lim.airflow_min_m3s, lim.airflow_max_m3s)
    )
    gpu = SimGpuBackend(world, default_mhz=V100_DEFAULT_MHZ)
    history = DemandHistory(step_s=600.0)
    if opts.history is not None and len(opts.history):
        h = opts.history  # the previous day: ends where this one starts
        shift = 24 * 3600.0 * max(1, int(-(-h.span_s // 86400.0)))
        b = np.floor((h.arrival_s - shift) / history.step_s).astype(np.int64)
        b0 = int(b.min())
        tot_c = np.bincount(b - b0, weights=h.context_tokens)
        tot_g = np.bincount(b - b0, weights=h.generated_tokens)
        for k in range(tot_c.size):
            history.observe((b0 + k) * history.step_s, tot_c[k], tot_g[k])
    oracle = OracleDemand(trace.arrival_s, trace.total_tokens) if policy.oracle else None
    log = DecisionLog(opts.decision_log_path, append=False, flush_each=False)
    clock = Clock()
    daemon = Daemon(
        cfg, policy, Adapters(gpu, cooling, serving), profile,
        make_forecast(cfg, history, oracle), log, clock, history=history,
    )  # fmt: skip
    await daemon.start()
    serving.startup_s = cfg.tp.reconfig_cost_s

    rng = np.random.default_rng(opts.seed)
    n = len(trace)
    arr = trace.arrival_s
    ctx_all = trace.context_tokens.astype(np.int64)
    gen_all = trace.generated_tokens.astype(np.int64)
    true_gen = generated_classes(gen_all, cfg.classes)
    confusion = np.eye(3) if policy.oracle or opts.confusion is None else opts.confusion
    pred_gen = _predicted_gen_class(true_gen, confusion, rng) if not policy.oracle else true_gen
    job_cls = combine_classes(ctx_all, pred_gen, cfg.classes)
    true_cls = combine_classes(ctx_all, true_gen, cfg.classes)
    watch = job_cls < true_cls  # under-predicted: their class rises as they stream
    reclassified = 0
    bounds = np.array([profile.latency_bound_s[JobClass(c)] for c in range(3)])
    finish_s = np.full(n, np.nan)
    admit_s = np.full(n, np.nan)
    job_pidx = np.full(n, -1, dtype=np.int32)
    in_flight = 0

    samples: list[WorldSample] = []
    span = float(arr[-1]) + opts.dt_s if n else 0.0
    horizon = math.ceil(span / opts.dt_s) * opts.dt_s
    dt = opts.dt_s
    next_sample = 0.0
    next_progress = 0.0
    i_next = 0
    pending: deque[int] = deque()
    jobs = daemon.jobs
    lane_thr = jobs.lane_threshold_tokens
    lane_gen_w = jobs.lane_gen_token_weight
    prio_of = jobs.priorities if jobs.priority_mode != "fcfs" else None  # FCFS: none to send
    pool_ids = _PoolIds(jobs)
    t = 0.0
    end_t = horizon + opts.drain_grace_s
    energy_wh: tuple[float, float, float] | None = None  # billed over the day only
    while t < end_t:
        # arrivals in [t, t + dt): through the daemon's job path, as the proxy would
        i_end = int(np.searchsorted(arr, t + dt, side="left")) if t < horizon else i_next
        i_new = i_next
        if pending:
            todo = np.concatenate(
                [np.asarray(pending, dtype=np.int64), np.arange(i_next, i_end, dtype=np.int64)]
            )
            pending.clear()
        else:
            todo = np.arange(i_next, i_end, dtype=np.int64)
        i_next = i_end
        if i_end > i_new:
            daemon.observe_arrivals(t, float(ctx_all[i_new:i_end].sum()))
        if todo.size:
            pidx = jobs.admit_batch(todo, job_cls[todo], t, ctx_all[todo])
            held = pidx < 0
            if held.any():  # no pool ready: the client retries (the proxy answers 503)
                pending.extend(todo[held].tolist())
                todo, pidx = todo[~held], pidx[~held]
            admit_s[todo] = t
            job_pidx[todo] = pidx
            in_flight += todo.size
            if todo.size:
                cnt = np.bincount(pidx)
                counts = {pool_ids[pi]: int(c) for pi, c in enumerate(cnt.tolist()) if c}
                slots = np.array(
                    [
                        serving.slot_of(pool_ids[pi]) if c else -1
                        for pi, c in enumerate(cnt.tolist())
                    ]
                )[pidx]
                seen_s = np.maximum(arr[todo], t)  # when the proxy would have seen it
                serving.submit_many(
                    counts,
                    slots,
                    todo,
                    seen_s,
                    ctx_all[todo],
                    gen_all[todo],
                    prio_of(ctx_all[todo], job_cls[todo], seen_s) if prio_of else None,
                )
        res = world.step(dt)
        t_after = t + dt
        fin = res.job_ids.astype(np.int64)
        if fin.size:
            finish_s[fin] = res.finish_s
            fp = job_pidx[fin]
            jobs.finish_batch(fin, t_after)
            per_pool = np.bincount(fp)  # admitted jobs have a pool index >= 0
            for pi in np.flatnonzero(per_pool).tolist():
                serving.jobs_done(pool_ids[pi], int(per_pool[pi]))
            in_flight -= fin.size
            daemon.observe_finished(t_after, float(ctx_all[fin].sum()), float(gen_all[fin].sum()))
            if lane_thr is not None:
                w = job_work(ctx_all[fin], gen_all[fin], lane_gen_w)
                w_long = float(w[ctx_all[fin] >= lane_thr].sum())
                jobs.record_lane_work(w_long, float(w.sum()) - w_long, t_after)
        if in_flight:
            reclassified += _raise_outgrown(
                world, jobs, job_cls, true_cls, watch, gen_all, cfg, t_after
            )
        if t_after >= next_sample and t_after <= horizon + 1e-9:
            if opts.on_sample is not None:
                opts.on_sample(world)
            samples.append(world.sample())
            next_sample += opts.sample_s
        if opts.progress is not None and t_after >= next_progress:
            opts.progress(min(1.0, t_after / end_t))
            next_progress += 600.0
        t = t_after
        if energy_wh is None and t >= horizon - 1e-9:
            energy_wh = (
                world.compute_energy_j / 3600.0,
                world.cooling_energy_j / 3600.0,
                world.fan_energy_j / 3600.0,
            )
        await asyncio.sleep(dt)
        if t >= horizon and in_flight == 0 and not pending:
            break
    await daemon.stop()
    log.close()
    if energy_wh is None:
        energy_wh = (
            world.compute_energy_j / 3600,
            world.cooling_energy_j / 3600,
            world.fan_energy_j / 3600,
        )

    done = ~np.isnan(finish_s)
    latency = finish_s - arr
    lat_done = latency[done]
    within = done & (latency <= bounds[true_cls])
    tp_schedule = [
        {
            "t_s": d.t_s,
            **{f"tp{m}": int(d.output.get("counts", {}).get(m, 0)) for m in cfg.tp.modes},
        }
        for d in log.tail("tp_window", n=10_000)
        if "counts" in d.output
    ]
    ex = np.array([s.exhaust_c for s in samples]) if samples else np.zeros((0, r.n_servers))
    # after the day: finishing its backlog (not billed above; reported so that a policy that
    # leaves one is seen to)
    tail_wh = (
        world.compute_energy_j / 3600.0 - energy_wh[0]
        + world.cooling_energy_j / 3600.0 - energy_wh[1]
        + world.fan_energy_j / 3600.0 - energy_wh[2]
    )  # fmt: skip
    metrics = {
        "compute_energy_wh": energy_wh[0],
        "cooling_energy_wh": energy_wh[1],
        "fan_energy_wh": energy_wh[2],
        "backlog_tail_energy_wh": max(0.0, tail_wh),
        "backlog_tail_s": max(0.0, t - horizon),
        "mean_gpu_temp_c": world.mean_gpu_temp_c,
        "max_gpu_temp_c": world.max_gpu_temp_c,
        "latency_p50_s": float(np.median(lat_done)) if lat_done.size else float("nan"),
        "latency_p99_s": float(np.percentile(lat_done, 99)) if lat_done.size else float("nan"),
        "latency_mean_s": float(lat_done.mean()) if lat_done.size else float("nan"),
        **_latency_by_prompt(latency, done, ctx_all, cfg.lanes.prompt_threshold_tokens),
        "slo_attainment": float(within.sum() / n) if n else 1.0,
        "thermal_violations": world.violations.samples,  # samples with any kind
        "thermal_violations_by_kind": {
            "gpu": world.violations.gpu,
            "cold": world.violations.cold,
            "return": world.violations.return_,
        },
        "requests": int(n),
        "dropped_requests": int(n - done.sum()),
        "classifier_accuracy": float((pred_gen == true_gen).mean()) if n else 1.0,
        # jobs whose class rose while they streamed (under-predicted, caught before they ended)
        "reclassified_jobs": reclassified,
    }
    return PolicyResult(
        policy=policy.name,
        metrics=metrics,
        samples=samples,
        tp_schedule=tp_schedule,
        decisions_by_layer=dict(log.counts),
        exhaust_mean_c=[float(x) for x in ex.mean(axis=0)] if ex.size else [],
        wall_s=0.0,
        latencies_s=lat_done,
    )
