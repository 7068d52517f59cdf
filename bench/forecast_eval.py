"""Forecaster benchmarks on ServeGen (reads ../shared/data; nothing is copied).

``--mode seeds``: train the configured LSTM recipe with several seed sets on the training
range and report test-tail MAPE / nRMSE (mean and each) next to the baselines.
``--mode substep``: the next-10-min forecast through the runtime Forecaster (see _substep).
``--mode blend``: the ridge weight of the LSTM + ridge AR blend, by the same rolling folds.
``--mode protocols``: the shipped model under the causal gap fill and the README's interpolation.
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

from daemon.forecast.baselines import persistence_predict
from daemon.forecast.evaluate import (
    apply_blend,
    chronological_split,
    evaluate,
    lstm_predictions,
)
from daemon.forecast.lstm import LstmHyper, TrainConfig, train_lstm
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
    if args.variants:
        for v in json.loads(args.variants):
            h = {k: tuple(x) if isinstance(x, list) else x for k, x in v.get("hyper", {}).items()}
            h.setdefault("step_s", args.step_s)
            h.setdefault("lookback_steps", args.lookback)
            grid.append((LstmHyper(**h), v.get("cfg", {}), tuple(v.get("pool", ()))))
    else:
        for target, loss, tod in itertools.product(
            ("level", "ratio"), ("mse", "l1", "huber"), (0, 1)
        ):
            feats = ("log_ctx", "log_gen") + (("tod_sin", "tod_cos") if tod else ())
            norm = "zscore" if target == "level" else "relative"
            h = LstmHyper(args.step_s, args.lookback, feats, norm, target=target)
            grid.append((h, {"loss": loss}, ()))
    rows = []
    pm, pr = [], []
    for fe in fold_ends:
        tg = np.arange(fe, fe + block)
        sc = score(
            series.total_tokens[tg],
            persistence_predict(series.total_tokens, series.gap, tg),
            ~series.gap[tg],
        )
        pm.append(sc["mape_pct"])
        pr.append(sc["nrmse_pct"])
    base = {
        "persistence_val_mape_pct": float(np.mean(pm)),
        "persistence_val_nrmse_pct": float(np.mean(pr)),
    }
    print(json.dumps(base), flush=True)
    for hyper, extra, pool in grid:
        fine = hyper.sub_steps > 1  # a finer input step: train on that series
        src = load_series(CSV, hyper.in_step_s, args.model_name) if fine else series
        extra_s = [load_series(CSV, hyper.in_step_s, name) for name in pool]
        cfg = TrainConfig(seeds=tuple(range(args.n_seeds)), threads=args.threads, **extra)
        ms, rs = [], []
        for fe in fold_ends:
            end = fe * hyper.sub_steps if fine else fe
            m = train_lstm(src, hyper, cfg, train_end=end, extra_series=extra_s)
            tg = np.arange(fe, fe + block)
            p = lstm_predictions(m, series, tg, src if fine else None)
            sc = score(series.total_tokens[tg], p, ~series.gap[tg])
            ms.append(sc["mape_pct"])
            rs.append(sc["nrmse_pct"])
        row = {
            "target": hyper.target,
            "normalization": hyper.normalization,
            "tod": hyper.use_tod,
            "lookback_steps": hyper.lookback_steps,
            "input_step_s": hyper.in_step_s,
            "hidden": hyper.hidden,
            "horizon_steps": hyper.horizon_steps,
            "cfg": extra,
            "pool": list(pool),
            "val_mape_pct": float(np.mean(ms)),
            "val_nrmse_pct": float(np.mean(rs)),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    best = min(rows, key=lambda r: r["val_mape_pct"] + r["val_nrmse_pct"])
    return {
        **base,
        "mode": "select",
        "fold_ends": fold_ends,
        "block_steps": block,
        "rows": rows,
        "best_by_val_mape_plus_nrmse": best,
    }


BLEND_WEIGHTS = (0.0, 0.1, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.8, 1.0)


def _blend(series, args) -> dict:
    """Weight of the ridge AR in the geometric blend with the LSTM, by the rolling folds of
    ``--mode select`` (inside the training range only). The LSTM is the shipped model's recipe
    (hyper-parameters from its metadata), retrained per fold; the ridge is fitted per fold on
    the same range (``fit_blend``). Weight 0 is the LSTM alone, 1 the ridge alone."""
    from daemon.forecast.blend import fit_blend
    from daemon.forecast.forecaster import DEFAULT_MODEL
    from daemon.forecast.model_file import _hyper_of, read_metadata

    hyper, _, _ = _hyper_of(read_metadata(DEFAULT_MODEL))
    split = chronological_split(len(series))
    end = split.train_end
    block = round(end * 0.125)
    fold_ends = [end - 3 * block, end - 2 * block, end - block]
    fine = hyper.sub_steps > 1
    src = load_series(CSV, hyper.in_step_s, args.model_name) if fine else series
    inp = src if fine else None  # the LSTM's (and a fine ridge's) finer input series
    cfg = TrainConfig(seeds=tuple(range(args.n_seeds)), threads=args.threads)
    y, gap = series.total_tokens, series.gap
    per_w: dict[float, list[dict[str, float]]] = {w: [] for w in BLEND_WEIGHTS}
    for fe in fold_ends:
        m = train_lstm(src, hyper, cfg, train_end=fe * hyper.sub_steps if fine else fe)
        tg = np.arange(fe, fe + block)
        lstm = lstm_predictions(m, series, tg, inp)
        b = fit_blend(
            y, gap, series.t_start_s, series.step_s, fe, kind=args.blend_kind, input_series=inp
        )
        ridge = b.ridge_forecast(series, tg, inp)
        for w in BLEND_WEIGHTS:
            p = lstm if w == 0 else ridge if w == 1 else (lstm ** (1 - w)) * ridge**w
            per_w[w].append(score(y[tg], p, ~gap[tg]))
        print(json.dumps({"fold_end": fe, "done": True}), flush=True)
    rows = [
        {
            "ridge_weight": w,
            "val_mape_pct": float(np.mean([r["mape_pct"] for r in rs])),
            "val_nrmse_pct": float(np.mean([r["nrmse_pct"] for r in rs])),
            "folds": rs,
        }
        for w, rs in per_w.items()
    ]
    best = min(rows, key=lambda r: r["val_mape_pct"] + r["val_nrmse_pct"])
    return {
        "mode": "blend",
        "blend_kind": args.blend_kind,
        "ridge_kind_fitted": b.info["kind"],
        "hyper": {k: v for k, v in hyper.__dict__.items()},
        "n_seeds": args.n_seeds,
        "fold_ends": fold_ends,
        "block_steps": block,
        "rows": rows,
        "best_ridge_weight": best["ridge_weight"],
    }


def _protocols(series, args) -> dict:
    """The shipped model on the test tail under two gap conventions: coolserve's causal fill
    (``forecast eval``) and the ServeGen README's, which interpolates gap inputs linearly with
    the value after the gap (so it can read the target itself; persistence there is the
    README's 15.2 / 30.3). Gap targets are masked in both."""
    import dataclasses

    from daemon.forecast.evaluate import baseline_predictions
    from daemon.forecast.forecaster import DEFAULT_MODEL
    from daemon.forecast.model_file import load_runtime_model
    from daemon.forecast.series import interpolate_gaps

    def interpolated(s):
        return dataclasses.replace(
            s,
            context_tokens=interpolate_gaps(s.context_tokens, s.gap),
            generated_tokens=interpolate_gaps(s.generated_tokens, s.gap),
            gap=np.zeros(len(s), dtype=bool),
        )

    model, _ = load_runtime_model(args.model or DEFAULT_MODEL)
    h = model.hyper
    fine = load_series(CSV, h.in_step_s, args.model_name) if h.sub_steps > 1 else None
    split = chronological_split(len(series))
    te = split.test
    y, mask = series.total_tokens[te], ~series.gap[te]
    out: dict[str, object] = {"mode": "protocols", "n_test_scored": int(mask.sum())}
    for name, s30, inp in (
        ("causal", series, fine),
        ("readme_interpolated", interpolated(series), None if fine is None else interpolated(fine)),
    ):
        preds, _ = baseline_predictions(s30, split, te)
        alone = lstm_predictions(model, s30, te, inp, blend=False)
        preds = {"lstm": apply_blend(model, s30, te, alone, inp), "lstm_alone": alone, **preds}
        out[name] = {k: score(y, p, mask) for k, p in preds.items() if k != "seasonal_naive"}
    return out


def _seeds(series, args) -> dict:
    split = chronological_split(len(series))
    hyper = LstmHyper(
        args.step_s, args.lookback, tuple(args.features), args.normalization, target=args.target
    )
    runs = []
    for r in range(args.repeats):
        seeds = tuple(range(r * args.n_seeds, (r + 1) * args.n_seeds))
        cfg = TrainConfig(seeds=seeds, loss=args.loss, threads=args.threads, refit_full=args.refit)
        t0 = time.monotonic()
        extra_s = [load_series(CSV, args.step_s, name) for name in args.pool]
        m = train_lstm(series, hyper, cfg, train_end=split.train_end, extra_series=extra_s)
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
        "pool": args.pool,
        "runs": runs,
        "lstm_mean": mean,
        "persistence": runs[0]["persistence"],
        "seasonal_naive": runs[0]["seasonal_naive"],
        "ridge": runs[0]["ridge"],
    }


def _substep(args) -> dict:
    """Sub-step horizon through the runtime Forecaster, scored at the data's 10-min resolution.

    Observes the 10-min series one window at a time; at every 10-min boundary of the test tail
    asks ``forecast_tokens(600)`` of the 30-min forecaster (uniform split of its step forecast,
    blended offline with 10-min persistence at several weights) and of a forecaster running a
    model trained at the 10-min step on the same time range. Also asks
    ``forecast_tokens(1800)`` at 30-min boundaries, which must reproduce the offline score.
    """
    from daemon.config import ForecasterConfig
    from daemon.forecast.forecaster import Forecaster
    from daemon.forecast.model_file import load_model
    from daemon.forecast.series import aggregate, read_servegen_csv

    s10 = aggregate(read_servegen_csv(CSV, args.model_name), 600.0)
    s30 = aggregate(s10, args.step_s)
    split = chronological_split(len(s30))
    fcfg = ForecasterConfig(
        model_path=args.model,
        step_s=args.step_s,
        lookback_steps=None if args.model else args.lookback,
        features=tuple(args.features),
        observation_s=600.0,
        substep_recent_weight=0.0,
    )
    if args.model:
        model, _ = load_model(args.model, args.step_s, None, tuple(args.features))  # its own H
    else:
        hyper = LstmHyper(
            args.step_s,
            args.lookback,
            tuple(args.features),
            args.normalization,
            target=args.target,
        )
        cfg = TrainConfig(seeds=tuple(range(args.n_seeds)), loss=args.loss, threads=args.threads)
        model = train_lstm(s30, hyper, cfg, train_end=split.train_end)
    fc = Forecaster(fcfg, model, "bench")
    k = round(args.step_s / 600.0)
    val10_start, test10_start = split.val_start * k, split.train_end * k
    # A model at the 10-min step itself, trained on the same time range (val = its last 15 %).
    h10 = LstmHyper(
        600.0, args.lookback, tuple(args.features), args.normalization, target=args.target
    )
    c10 = TrainConfig(seeds=tuple(range(args.n_seeds)), loss=args.loss, threads=args.threads)
    model10 = train_lstm(s10, h10, c10, train_end=test10_start)
    fc10 = Forecaster(
        ForecasterConfig(
            step_s=600.0,
            lookback_steps=args.lookback,
            features=tuple(args.features),
            observation_s=600.0,
            substep_recent_weight=0.0,
        ),
        model10,
        "bench-10min",
    )
    q10: list[float] = []
    y10, p10, pers10, m10 = [], [], [], []
    y30, p30, m30 = [], [], []
    last_valid = None
    for i in range(len(s10)):
        t = s10.t0_s + i * 600.0
        if i >= val10_start:
            f = fc.forecast_tokens(600.0, now_s=t)
            q10.append(fc10.forecast_tokens(600.0, now_s=t).total_tokens)
            y10.append(s10.total_tokens[i])
            p10.append(f.total_tokens)
            pers10.append(last_valid if last_valid is not None else np.nan)
            m10.append(not s10.gap[i] and last_valid is not None)
        if i >= test10_start and i % k == 0:
            f30 = fc.forecast_tokens(args.step_s, now_s=t)
            j = i // k
            y30.append(s30.total_tokens[j])
            p30.append(f30.total_tokens)
            m30.append(not s30.gap[j])
        if not s10.gap[i]:
            fc.observe(t, s10.context_tokens[i], s10.generated_tokens[i], 600.0)
            fc10.observe(t, s10.context_tokens[i], s10.generated_tokens[i], 600.0)
            last_valid = s10.total_tokens[i]
        else:
            last_valid = None  # the recent-rate window is not covered: no blend, no persistence
    y10, p10, pers10, m10 = np.array(y10), np.array(p10), np.array(pers10), np.array(m10)
    is_val = np.arange(len(y10)) < (test10_start - val10_start)
    out = {
        "mode": "substep",
        "runtime_30min_test": score(np.array(y30), np.array(p30), np.array(m30)),
    }
    for w in (0.0, 0.25, 0.5, 0.75, 1.0):
        blend = np.exp(w * np.log(np.maximum(pers10, 1e-9)) + (1 - w) * np.log(p10))
        out[f"10min_weight_{w:g}"] = {
            "val": score(y10, blend, m10 & is_val),
            "test": score(y10, blend, m10 & ~is_val),
        }
    q = np.array(q10)
    out["10min_model"] = {"val": score(y10, q, m10 & is_val), "test": score(y10, q, m10 & ~is_val)}
    out["n_val_10min"] = int((m10 & is_val).sum())
    out["n_test_10min"] = int((m10 & ~is_val).sum())
    out["note"] = "weight 0 = uniform split of the 30-min forecast, 1 = 10-min persistence"
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--mode", choices=["seeds", "select", "substep", "blend", "protocols"], default="seeds"
    )
    ap.add_argument("--model-name", default="m-small")
    ap.add_argument("--step-s", type=float, default=1800.0)
    ap.add_argument("--lookback", type=int, default=48)
    ap.add_argument("--features", nargs="+", default=["log_ctx", "log_gen"])
    ap.add_argument("--normalization", default="window_mean")
    ap.add_argument("--target", default="ratio")
    ap.add_argument("--loss", default="l1")
    ap.add_argument("--n-seeds", type=int, default=3, help="ensemble size per run")
    ap.add_argument("--repeats", type=int, default=3, help="independent runs (seed sets)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--model", default=None, help="substep/protocols mode: model file (substep: else train)"
    )
    ap.add_argument("--pool", nargs="*", default=[], help="extra ServeGen models to train on")
    ap.add_argument(
        "--blend-kind",
        choices=["fine", "seasonal", "plain"],
        default="fine",
        help="blend mode: ridge",
    )
    ap.add_argument("--refit", action="store_true", help="refit on train + val (seeds mode)")
    ap.add_argument("--variants", default=None, help='select mode: JSON [{"hyper":{},"cfg":{}}]')
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if not CSV.exists():
        print(json.dumps({"skipped": f"{CSV} not found"}))
        return 0
    series = load_series(CSV, args.step_s, args.model_name)
    t0 = time.monotonic()
    if args.mode == "select":
        out = _select(series, args)
    elif args.mode == "substep":
        out = _substep(args)
    elif args.mode == "blend":
        out = _blend(series, args)
    elif args.mode == "protocols":
        out = _protocols(series, args)
    else:
        out = _seeds(series, args)
    out["wall_s"] = time.monotonic() - t0
    out["model_name"] = args.model_name
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
