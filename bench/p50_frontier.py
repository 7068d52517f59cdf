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
between hours) only makes it worse, so the result bounds what the daemon can reach.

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


def _hour_table(
    hour: int, servers: tuple[int, ...], clocks: tuple[int, ...], thr_s: tuple[float, ...]
):
    """Rows (hour, k, f, requests, within per bound, kwh, p50_s) for one hour of the day."""
    from simplant.gpu_power import gpu_power_w
    from simplant.serving_model import PoolBank, ServingModel

    cfg, tr = _day()
    rack = cfg.plant.rack
    model = ServingModel(cfg.plant.serving)
    h0, h1 = hour * 3600.0, (hour + 1) * 3600.0
    in_hour = np.where((tr.arrival_s >= h0 - WARMUP_S) & (tr.arrival_s < h1))[0]
    rows = []
    for k in servers:
        sel = in_hour[in_hour % k == 0]
        arr = tr.arrival_s[sel] - (h0 - WARMUP_S)
        ctx = tr.context_tokens[sel].astype(float)
        gen = tr.generated_tokens[sel].astype(float)
        counted = tr.arrival_s[sel] >= h0
        for f in clocks:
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
                    gpu_j += float(p.sum()) * rack.gpus_per_server * DT_S
                t += DT_S
                if t > end and not np.isnan(lat[counted]).any():
                    break
            lc = lat[counted]
            base_j = 3600.0 * (
                k * rack.server_base_power_w + (rack.n_servers - k) * rack.server_standby_power_w
            )
            rows.append(
                {
                    "hour": hour,
                    "servers": k,
                    "clock_mhz": f,
                    "requests": int(counted.sum()) * k,
                    "within": [int(np.sum(lc <= x)) * k for x in thr_s],
                    "kwh": (gpu_j * k + base_j) / 3.6e6,
                    "p50_s": float(np.nanmedian(lc)),
                }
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
    ap.add_argument("--json", action="store_true", help="one JSON object as the last line")
    args = ap.parse_args(argv)
    from daemon.config import config_from_mapping

    n = config_from_mapping({}).plant.rack.n_servers
    servers = tuple(range(n, args.min_servers - 1, -1))
    tols = tuple(float(x) for x in args.tol_frac.split(","))
    thr = tuple((1.0 + t) * args.baseline_p50_s for t in tols)
    t0 = time.monotonic()
    with ProcessPoolExecutor(args.workers) as ex:
        tables = list(ex.map(_hour_table, range(24), [servers] * 24, [CLOCKS_MHZ] * 24, [thr] * 24))
    by_hour = {t[0]["hour"]: t for t in tables}
    base = {
        h: next(r for r in rs if r["servers"] == n and r["clock_mhz"] == BASELINE_CLOCK_MHZ)
        for h, rs in by_hour.items()
    }
    n_req = sum(b["requests"] for b in base.values())
    e0 = sum(b["kwh"] for b in base.values())
    frontier = []
    for i, tol in enumerate(tols):
        best = None
        for lam in np.linspace(0.0, 5e-3, 2001):  # kWh per request within the bound
            pick = {
                h: min(rs, key=lambda r: r["kwh"] - lam * r["within"][i])
                for h, rs in by_hour.items()
            }
            e = sum(p["kwh"] for p in pick.values())
            share = sum(p["within"][i] for p in pick.values()) / n_req
            if share >= 0.5 and (best is None or e < best[0]):
                best = (e, share, pick)
        frontier.append(
            {
                "p50_tol_pct": 100.0 * tol,
                "p50_bound_s": thr[i],
                "max_compute_saving_pct": None if best is None else 100.0 * (1 - best[0] / e0),
                "within_share": None if best is None else best[1],
                "schedule": []
                if best is None
                else [
                    {"hour": h, "servers": p["servers"], "clock_mhz": p["clock_mhz"]}
                    for h, p in sorted(best[2].items())
                ],
            }
        )
    result = {
        "baseline_kwh": e0,
        "baseline_p50_s": args.baseline_p50_s,
        "max_compute_saving_pct": frontier[0]["max_compute_saving_pct"],
        "p50_tol_pct": frontier[0]["p50_tol_pct"],
        "frontier": frontier,
        "wall_s": time.monotonic() - t0,
    }
    if not args.json:
        print(f"baseline {e0:.1f} kWh; best equal-pool schedule per allowed p50 increase:")
        for f in frontier:
            sv = f["max_compute_saving_pct"]
            print(f"  +{f['p50_tol_pct']:4.1f} % p50: " + ("n/a" if sv is None else f"{sv:.1f} %"))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
