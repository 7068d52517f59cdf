"""How much compute energy can the default day save while its median latency stays within +5 %?

An upper bound for every policy that runs the rack as equal TP8 pools: for each hour of the
default day, each number of powered servers k and each clock f, one TP8 pool is simulated in
the serving model (``simplant.serving_model.PoolBank``) with every k-th request of the hour
(the even split that Algorithm 1 gives equal pools), after a 10-min warm-up. Per (hour, k, f)
it records the rack's compute energy (k pools × 8 GPUs at ``P_GPU(f, U)`` + server base power,
standby for the rest) and how many requests finish within ``(1 + tol) × baseline day median``.
The pooled day median stays within ``+tol`` iff at least half of all requests finish within
that bound, a sum over hours, so choosing one (k, f) per hour is a knapsack, solved here by a
Lagrangian sweep (exact on the convex hull; a lower bound on the saving elsewhere is not
claimed). The baseline is the paper's: every server on, 1312 MHz.

Everything a real schedule adds (switching transients, forecast error, queue carry-over
between hours) only makes it worse, so the result bounds what the daemon can reach with equal
pools.

With prompt lanes (``max_compute_saving_pct_with_lanes``; off with ``--no-lanes``): per (hour,
k) also the k pools split into a long-prompt lane (prompts >= ``lanes.prompt_threshold_tokens``)
at the lowest clock and a short-prompt lane at the lowest or the baseline clock, the long lane
sized by ``split_lanes`` from the hour's work share (and one pool fewer or more). These are a few
schedules of a larger space, so this figure is what the best of *those* schedules reaches
knowing the whole day (a bound for a controller limited to them, not for lanes in general).

    .venv/bin/python bench/p50_frontier.py --json
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import functools  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CLOCKS_MHZ = (997, 1117, 1200, 1312, 1417, 1530)
BASELINE_CLOCK_MHZ = 1312
WARMUP_S = 600.0
DT_S = 5.0


@functools.cache
def _day():
    """(config, the default day's trace), built once per worker process."""
    from daemon.config import config_from_mapping
    from daemon.profile import load_default_profile
    from daemon.sim.compare import default_workload

    cfg = config_from_mapping({})
    return cfg, default_workload(cfg, load_default_profile(), 24.0, 0).trace


def _one_pool(hour: int, sel: np.ndarray, f: int) -> tuple[np.ndarray, np.ndarray, float]:
    """One TP8 pool serving the requests ``sel`` (trace indices) at clock ``f`` for an hour:
    (latencies, counted mask, GPU energy J over the hour)."""
    from simplant.gpu_power import gpu_power_w
    from simplant.serving_model import PoolBank, ServingModel

    cfg, tr = _day()
    model = ServingModel(cfg.plant.serving)
    h0 = hour * 3600.0
    arr = tr.arrival_s[sel] - (h0 - WARMUP_S)
    ctx = tr.context_tokens[sel].astype(float)
    gen = tr.generated_tokens[sel].astype(float)
    counted = tr.arrival_s[sel] >= h0
    bank = PoolBank(model, 1)
    bank.set_pool(0, 8, True)
    lat = np.full(len(arr), np.nan)
    clock = np.array([float(f)])
    gpu_j, t, j = 0.0, 0.0, 0
    end = WARMUP_S + 3600.0
    while t < end + 1800.0:
        jj = int(np.searchsorted(arr, t + DT_S))
        if jj > j:
            idx = np.arange(j, jj)
            bank.admit_many(0, idx, np.maximum(arr[idx], t), ctx[idx], gen[idx])
            j = jj
        r = bank.advance(t, DT_S, clock)
        lat[r.job_ids.astype(int)] = r.latency_s
        if WARMUP_S <= t < end:
            p = gpu_power_w(clock, r.utilization, cfg.plant.gpu_power)
            gpu_j += float(p.sum()) * cfg.plant.rack.gpus_per_server * DT_S
        t += DT_S
        if t > end and not np.isnan(lat[counted]).any():
            break
    return lat, counted, gpu_j


def _hour_table(
    hour: int,
    servers: tuple[int, ...],
    clocks: tuple[int, ...],
    thr_s: tuple[float, ...],
    lanes_too: bool = True,
):
    """Rows for one hour of the day: every (servers k, clock f) with equal pools, and (with
    lanes) every k split into a long-prompt lane at the lowest clock and a short-prompt lane at
    the lowest or the baseline clock, each lane's pools sharing its requests evenly. Only the
    first pool of a group is simulated; its figures count for each pool of the group."""
    from daemon.controllers.prompt_lanes import split_lanes

    cfg, tr = _day()
    rack = cfg.plant.rack
    lanes = cfg.lanes
    h0, h1 = hour * 3600.0, (hour + 1) * 3600.0
    in_hour = np.where((tr.arrival_s >= h0 - WARMUP_S) & (tr.arrival_s < h1))[0]
    is_long = tr.context_tokens[in_hour] >= lanes.prompt_threshold_tokens
    work = tr.context_tokens[in_hour] + lanes.gen_token_weight * tr.generated_tokens[in_hour]
    long_share = float(work[is_long].sum() / work.sum())
    rows = []

    def row(k, groups, **tag):
        within, n, gpu_j, p50 = [0] * len(thr_s), 0, 0.0, []
        for sel, n_pools, f in groups:  # sel: the requests of the group's first pool
            lat, counted, e = _one_pool(hour, sel, f)
            lc = lat[counted]
            within = [
                w + n_pools * int(np.sum(lc <= x)) for w, x in zip(within, thr_s, strict=True)
            ]
            n += n_pools * int(counted.sum())
            gpu_j += n_pools * e
            p50.extend([lc] * n_pools)
        base_j = 3600.0 * (
            k * rack.server_base_power_w + (rack.n_servers - k) * rack.server_standby_power_w
        )
        rows.append(
            {
                "hour": hour,
                "servers": k,
                **tag,
                "requests": n,
                "within": within,
                "kwh": (gpu_j + base_j) / 3.6e6,
                "p50_s": float(np.nanmedian(np.concatenate(p50))),
            }
        )

    for k in servers:
        for f in clocks:
            row(k, [(in_hour[in_hour % k == 0], k, f)], clock_mhz=f, lanes=None)
    if lanes_too:
        lo, base = min(clocks), BASELINE_CLOCK_MHZ
        for k in servers:
            s = split_lanes({f"p{i:02d}": 1.0 for i in range(k)}, long_share)
            if s is None:
                continue
            nl = len(s.long_pools)
            for n_long in sorted({max(1, nl - 1), nl, min(k - 1, nl + 1)}):
                for f_short in (lo, base):
                    row(
                        k,
                        [
                            (in_hour[is_long][0::n_long], n_long, lo),
                            (in_hour[~is_long][0 :: k - n_long], k - n_long, f_short),
                        ],
                        clock_mhz=lo,
                        lanes={
                            "long_pools": n_long,
                            "short_pools": k - n_long,
                            "short_mhz": f_short,
                        },
                    )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--tol-frac",
        default="0.05,0.10,0.15,0.20,0.25",
        help="allowed p50 increases, comma-separated (the first is the headline)",
    )
    ap.add_argument(
        "--baseline-p50-s",
        type=float,
        default=3.6355,
        help="the baseline's day median (coolserve simulate --policies baseline)",
    )
    ap.add_argument("--min-servers", type=int, default=4)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-lanes", action="store_true", help="equal pools only (faster)")
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line")
    args = ap.parse_args(argv)
    lanes_too = not args.no_lanes
    from daemon.config import config_from_mapping

    n = config_from_mapping({}).plant.rack.n_servers
    servers = tuple(range(n, args.min_servers - 1, -1))
    tols = tuple(float(x) for x in args.tol_frac.split(","))
    thr = tuple((1.0 + t) * args.baseline_p50_s for t in tols)
    t0 = time.monotonic()
    with ProcessPoolExecutor(args.workers) as ex:
        tables = list(
            ex.map(
                _hour_table,
                range(24),
                [servers] * 24,
                [CLOCKS_MHZ] * 24,
                [thr] * 24,
                [lanes_too] * 24,
            )
        )
    by_hour = {t[0]["hour"]: t for t in tables}
    base = {
        h: next(
            r
            for r in rs
            if r["servers"] == n and r["clock_mhz"] == BASELINE_CLOCK_MHZ and r["lanes"] is None
        )
        for h, rs in by_hour.items()
    }
    n_req = sum(b["requests"] for b in base.values())
    e0 = sum(b["kwh"] for b in base.values())

    def sweep(allowed) -> list[dict]:
        out = []
        for i, tol in enumerate(tols):
            best = None
            for lam in np.linspace(0.0, 5e-3, 2001):  # kWh per request within the bound
                pick = {
                    h: min(
                        (r for r in rs if allowed(r)), key=lambda r: r["kwh"] - lam * r["within"][i]
                    )
                    for h, rs in by_hour.items()
                }
                e = sum(p["kwh"] for p in pick.values())
                share = sum(p["within"][i] for p in pick.values()) / n_req
                if share >= 0.5 and (best is None or e < best[0]):
                    best = (e, share, pick)
            out.append(
                {
                    "p50_tol_pct": 100.0 * tol,
                    "p50_bound_s": thr[i],
                    "max_compute_saving_pct": None if best is None else 100.0 * (1 - best[0] / e0),
                    "within_share": None if best is None else best[1],
                    "schedule": []
                    if best is None
                    else [
                        {
                            "hour": h,
                            "servers": p["servers"],
                            "clock_mhz": p["clock_mhz"],
                            **({"lanes": p["lanes"]} if p["lanes"] else {}),
                        }
                        for h, p in sorted(best[2].items())
                    ],
                }
            )
        return out

    frontier = sweep(lambda r: r["lanes"] is None)
    frontier_lanes = sweep(lambda r: True) if lanes_too else []
    result = {
        "baseline_kwh": e0,
        "baseline_p50_s": args.baseline_p50_s,
        "max_compute_saving_pct": frontier[0]["max_compute_saving_pct"],
        "p50_tol_pct": frontier[0]["p50_tol_pct"],
        "frontier": frontier,
        "max_compute_saving_pct_with_lanes": (
            frontier_lanes[0]["max_compute_saving_pct"] if frontier_lanes else None
        ),
        "frontier_with_lanes": frontier_lanes,
        "wall_s": time.monotonic() - t0,
    }
    if not args.json:
        print(f"baseline {e0:.1f} kWh; best equal-pool schedule per allowed p50 increase:")
        for f in frontier:
            sv = f["max_compute_saving_pct"]
            print(f"  +{f['p50_tol_pct']:4.1f} % p50: " + ("n/a" if sv is None else f"{sv:.1f} %"))
        for f in frontier_lanes:
            sv = f["max_compute_saving_pct"]
            print(
                f"  with prompt lanes, +{f['p50_tol_pct']:4.1f} % p50: "
                + ("n/a" if sv is None else f"{sv:.1f} %")
            )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
