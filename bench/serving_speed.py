"""Time PoolBank.advance for 10-40 TP8/TP4/TP2 pools at ~85 % load (Azure-like token mix).

Prints one JSON object as its last line: advance_p50_us, advance_p99_us (wall time over all pool
counts), the same in thread CPU time (advance_cpu_*), per-pool-count medians and the mean number
of jobs in flight per pool. Arrivals per step follow the pools' capacities (~100 per step for 20
pools), so each step admits, prefills and finishes many jobs.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from simplant.serving_model import PoolBank, ServingModel


def _run(
    n_pools: int, steps: int, load: float, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    model = ServingModel()
    p = model.p
    bank = PoolBank(model, max_pools=n_pools)
    tps = np.array([(8, 4, 2)[i % 3] for i in range(n_pools)])
    for i, tp in enumerate(tps):
        bank.set_pool(i, int(tp), True)
    cap = np.array(
        [
            model.capacity_requests_per_s(int(tp), 1312.0, p.ref_ctx_tokens, p.ref_gen_tokens)
            for tp in tps
        ]
    )
    rng = np.random.default_rng(seed)
    clock = np.full(n_pools, 1312.0)
    times = np.empty(steps)
    cpu = np.empty(steps)
    ref = np.empty(steps)
    x = np.zeros(2000)
    jid = 0
    in_flight = 0.0
    for s in range(steps):
        now = float(s)
        counts = rng.poisson(load * cap)
        for i in np.flatnonzero(counts):
            for _ in range(int(counts[i])):
                ctx = int(rng.lognormal(6.8, 1.0))
                gen = int(rng.lognormal(4.3, 1.0)) + 1
                bank.admit(int(i), jid, now + float(rng.random()), min(ctx, 8000), min(gen, 1500))
                jid += 1
        c = time.thread_time_ns()
        t = time.perf_counter_ns()
        bank.advance(now, 1.0, clock)
        times[s] = (time.perf_counter_ns() - t) / 1e3
        cpu[s] = (time.thread_time_ns() - c) / 1e3
        t = time.perf_counter_ns()
        _ = x + 1.0  # reference op, same contention as advance
        ref[s] = (time.perf_counter_ns() - t) / 1e3
        in_flight += sum(bank.in_flight(i) for i in range(n_pools)) / n_pools
    return times, cpu, ref, in_flight / steps


WARMUP_STEPS = 200  # left out of the figures while the queues fill


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print one JSON object last")
    ap.add_argument(
        "--steps", type=int, default=1500, help=f"steps per run (> {WARMUP_STEPS} of warm-up)"
    )
    ap.add_argument("--load", type=float, default=0.85, help="arrivals / capacity")
    args = ap.parse_args()
    if args.steps <= WARMUP_STEPS:
        ap.error(f"--steps must be > {WARMUP_STEPS} (the first {WARMUP_STEPS} are warm-up)")
    if not (math.isfinite(args.load) and args.load > 0):
        ap.error(f"--load must be a finite number > 0, got {args.load}")
    out: dict[str, float] = {}
    all_t, all_c, all_r = [], [], []
    for n in (10, 20, 40):
        t, c, r, jobs = _run(n, args.steps, args.load, seed=n)
        t, c, r = t[WARMUP_STEPS:], c[WARMUP_STEPS:], r[WARMUP_STEPS:]
        all_r.append(r)
        all_t.append(t)
        all_c.append(c)
        out[f"p50_us_{n}_pools"] = round(float(np.percentile(t, 50)), 1)
        out[f"cpu_p50_us_{n}_pools"] = round(float(np.percentile(c, 50)), 1)
        out[f"jobs_per_pool_{n}_pools"] = round(jobs, 1)
    t = np.concatenate(all_t)
    c = np.concatenate(all_c)
    out["advance_p50_us"] = round(float(np.percentile(t, 50)), 1)
    out["advance_p99_us"] = round(float(np.percentile(t, 99)), 1)
    # Thread CPU time: robust to other processes on a shared machine.
    out["advance_cpu_p50_us"] = round(float(np.percentile(c, 50)), 1)
    out["advance_cpu_p99_us"] = round(float(np.percentile(c, 99)), 1)
    # x + 1.0 on 2,000 floats, timed beside every advance: ~0.6-1 us on an idle core. The ratio
    # says how loaded the machine was; advance_p50_us / ref_op_p50_us is machine-independent-ish.
    r = np.concatenate(all_r)
    out["ref_op_p50_us"] = round(float(np.percentile(r, 50)), 2)
    out["advance_p50_in_ref_ops"] = round(
        out["advance_p50_us"] / max(out["ref_op_p50_us"], 1e-3), 1
    )
    if not args.json:
        for k, v in out.items():
            print(f"{k}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
