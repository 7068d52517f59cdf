"""Forecaster benchmarks on ServeGen (reads ../shared/data; nothing is copied).

``--mode seeds``: train the configured LSTM recipe with several seed sets on the training
range and report test-tail MAPE / nRMSE (mean and each) next to the baselines.
``--mode select``: choose among a small grid of LSTM variants by rolling-origin validation
*inside the training range only* (the test tail is never read), printing each variant's mean
validation MAPE / nRMSE over the folds.
Last line of stdout: one JSON object.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from daemon.forecast.evaluate import chronological_split, evaluate
from daemon.forecast.lstm import LstmHyper, TrainConfig, level_logs, train_lstm
from daemon.forecast.metrics import score
from daemon.forecast.series import load_series

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "servegen"
CSV = DATA / "servegen_language_10min.csv"


def _select(series, args) -> dict:
    split = chronological_split(len(series))
    end = split.train_end
    block = round(end * 0.125)
    fold_ends = [end - 3 * block, end - 2 * block, end - block]
    grid = []
    for target, loss, tod in itertools.product(("level", "ratio"), ("mse", "l1", "huber"), (0, 1)):
        feats = ("log_ctx", "log_gen") + (("tod_sin", "tod_cos") if tod else ())
        norm = "zscore" if target == "level" else "relative"
        grid.append((LstmHyper(args.step_s, args.lookback, feats, norm, target=target), loss))
    rows = []
    for hyper, loss in grid:
        cfg = TrainConfig(seeds=tuple(range(args.n_seeds)), loss=loss, threads=args.threads)
        ms, rs = [], []
        for fe in fold_ends:
            m = train_lstm(series, hyper, cfg, train_end=fe)
            tg = np.arange(fe, fe + block)
            p = m.predict_totals(level_logs(series), series.gap, series.t0_s, tg)
            sc = score(series.total_tokens[tg], p, ~series.gap[tg])
            ms.append(sc["mape_pct"])
            rs.append(sc["nrmse_pct"])
        row = {
            "target": hyper.target,
            "normalization": hyper.normalization,
            "loss": loss,
            "tod": hyper.use_tod,
            "val_mape_pct": float(np.mean(ms)),
            "val_nrmse_pct": float(np.mean(rs)),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = min(rows, key=lambda r: r["val_mape_pct"] + r["val_nrmse_pct"])
    return {
        "mode": "select",
        "fold_ends": fold_ends,
        "block_steps": block,
        "rows": rows,
        "best_by_val_mape_plus_nrmse": best,
    }


def _seeds(series, args) -> dict:
    split = chronological_split(len(series))
    hyper = LstmHyper(
        args.step_s, args.lookback, tuple(args.features), args.normalization, target=args.target
    )
    runs = []
    for r in range(args.repeats):
        seeds = tuple(range(r * args.n_seeds, (r + 1) * args.n_seeds))
        cfg = TrainConfig(seeds=seeds, loss=args.loss, threads=args.threads)
        t0 = time.monotonic()
        m = train_lstm(series, hyper, cfg, train_end=split.train_end)
        wall = time.monotonic() - t0
        ev = evaluate(series, m, split)
        runs.append(
            {
                "seeds": list(seeds),
                "train_wall_s": wall,
                **{k: ev[k] for k in ("lstm", "persistence", "seasonal_naive", "ridge")},
            }
        )
        print(json.dumps(runs[-1]), flush=True)
    mean = {k: float(np.mean([x["lstm"][k] for x in runs])) for k in ("mape_pct", "nrmse_pct")}
    return {
        "mode": "seeds",
        "hyper": hyper.__dict__,
        "loss": args.loss,
        "runs": runs,
        "lstm_mean": mean,
        "persistence": runs[0]["persistence"],
        "seasonal_naive": runs[0]["seasonal_naive"],
        "ridge": runs[0]["ridge"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--mode", choices=["seeds", "select"], default="seeds")
    ap.add_argument("--model-name", default="m-small")
    ap.add_argument("--step-s", type=float, default=1800.0)
    ap.add_argument("--lookback", type=int, default=48)
    ap.add_argument("--features", nargs="+", default=["log_ctx", "log_gen"])
    ap.add_argument("--normalization", default="zscore")
    ap.add_argument("--target", default="level")
    ap.add_argument("--loss", default="huber")
    ap.add_argument("--n-seeds", type=int, default=3, help="ensemble size per run")
    ap.add_argument("--repeats", type=int, default=3, help="independent runs (seed sets)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not CSV.exists():
        print(json.dumps({"skipped": f"{CSV} not found"}))
        return 0
    series = load_series(CSV, args.step_s, args.model_name)
    t0 = time.monotonic()
    out = _select(series, args) if args.mode == "select" else _seeds(series, args)
    out["wall_s"] = time.monotonic() - t0
    out["model_name"] = args.model_name
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
