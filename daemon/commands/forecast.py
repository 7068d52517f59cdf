"""``coolserve forecast train|eval``: train the LSTM token-demand forecaster, score it.

``train`` fits on the chronological training range (all but the last 20 %, unless ``--all``)
and writes the versioned model pair (``.json`` + ``.safetensors``) with the held-out metrics in
its metadata. ``eval`` scores a model (``--model``, else the configured one; if none is
available, one trained in the same run) on the held-out tail next to persistence, seasonal
naive and ridge AR, and prints one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from daemon.cli import CommandError, int_at_least, positive_float

DEFAULT_OUT = "runs/forecast/lstm_30min.json"
# = daemon.forecast.blend's constants (not imported at start: the CLI starts without numpy)
DEFAULT_RIDGE_WEIGHT = 0.45
PLAIN_RIDGE_WEIGHT = 0.3
FINE_RIDGE_WEIGHT = 0.6
BLEND_KINDS = ("fine", "seasonal", "plain")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("forecast", help="train / evaluate the token-demand forecaster")
    fsub = p.add_subparsers(dest="forecast_action", metavar="ACTION")
    fsub.required = True

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--series",
            required=True,
            metavar="FILE",
            help="ServeGen 10-min CSV, Azure per-request CSV, or t_start_s,context_tokens,"
            "generated_tokens[,gap] CSV",
        )
        q.add_argument("--model-name", default="m-small", help="ServeGen model rows to use")
        q.add_argument(
            "--step-s", type=positive_float, default=None, help="forecast step (default: config)"
        )
        q.add_argument(
            "--input-step-s",
            type=positive_float,
            default=None,
            help="LSTM input step (default: config, else 600 s if it divides the step and the "
            "data has that resolution, else the step)",
        )
        q.add_argument(
            "--lookback",
            type=int_at_least(2),
            default=None,
            help="input steps in the window (default: config, else one day)",
        )
        q.add_argument(
            "--features", nargs="+", default=None, help="input features (default: config)"
        )
        q.add_argument(
            "--hidden",
            type=int_at_least(1),
            default=None,
            help="LSTM units (default: 32 with a finer input step, else 64; chosen by rolling "
            "validation folds, docs/predictors.md)",
        )
        q.add_argument("--epochs", type=int_at_least(1), default=150)
        q.add_argument("--patience", type=int_at_least(0), default=25)
        q.add_argument("--seed", type=int_at_least(0), default=0, help="first seed of the ensemble")
        q.add_argument("--n-seeds", type=int_at_least(1), default=3, help="ensemble size")
        q.add_argument("--loss", choices=["mse", "l1", "huber"], default="l1")
        q.add_argument(
            "--normalization",
            choices=["window_mean", "relative", "zscore"],
            default="window_mean",
            help="input reference (zscore = absolute levels, target the level)",
        )
        q.add_argument("--threads", type=int_at_least(1), default=1, help="torch CPU threads")
        q.add_argument(
            "--ridge-blend-weight",
            type=float,
            default=None,
            help="weight of a ridge AR fitted on the training range in the geometric blend "
            f"with the LSTM (default: {FINE_RIDGE_WEIGHT:g} for the fine ridge, "
            f"{DEFAULT_RIDGE_WEIGHT:g} for the seasonal one, {PLAIN_RIDGE_WEIGHT:g} for the plain "
            "one, chosen by rolling validation folds; 0: the LSTM alone)",
        )
        q.add_argument(
            "--ridge-blend-kind",
            choices=list(BLEND_KINDS),
            default="fine",
            help="the blend's ridge: fine (the seasonal ridge read at the LSTM's finer input "
            "step, with the last step's shape; default, seasonal when the input step is not "
            "finer), seasonal (4 lags, time of day, the levels a day back) or plain (the ridge "
            "baseline's model)",
        )
        q.add_argument("--json", action="store_true", help="print one JSON object")

    t = fsub.add_parser("train", help="train and save a model")
    common(t)
    t.add_argument("--model-out", default=DEFAULT_OUT, metavar="PATH")
    t.add_argument(
        "--all", action="store_true", help="train on the whole series (no held-out test tail)"
    )
    t.set_defaults(func=run_train)
    b = fsub.add_parser(
        "reblend",
        help="refit the ridge blend of a trained model on its own training range (the LSTM "
        "weights are kept) and score it",
    )
    common(b)
    b.add_argument("--model", required=True, metavar="PATH", help="the trained model")
    b.add_argument("--model-out", default=None, metavar="PATH", help="default: --model")
    b.set_defaults(func=run_reblend)
    e = fsub.add_parser("eval", help="score a model against the baselines on the held-out tail")
    common(e)
    e.add_argument("--model", default=None, metavar="PATH", help="model (default: configured)")
    e.set_defaults(func=run_eval)


AUTO_INPUT_STEP_S = 600.0  # the finest step of the ServeGen data


def _settings(args: argparse.Namespace):
    from daemon.config import load_config

    fc = load_config(args.config).forecaster
    step_s = args.step_s if args.step_s is not None else fc.step_s
    features = tuple(args.features) if args.features is not None else tuple(fc.features)
    return fc, step_s, features


def _scored(fc, series, model, split, inp) -> dict[str, object]:
    """``evaluate`` under the configured plausibility guard, as the daemon runs the model."""
    from daemon.forecast.evaluate import evaluate

    return evaluate(series, model, split, inp, fc.max_step_ratio, fc.max_window_dip)


def _load(args: argparse.Namespace, step_s: float):
    from daemon.forecast.series import SeriesError, load_series

    try:
        return load_series(args.series, step_s, args.model_name)
    except SeriesError as e:
        raise CommandError(str(e)) from None


def _split(args: argparse.Namespace, series):
    """The chronological split of ``series``; a series too short for one is a CommandError."""
    from daemon.forecast.evaluate import chronological_split, min_split_steps

    try:
        return chronological_split(len(series))
    except ValueError:
        m = min_split_steps()
        raise CommandError(
            f"series file {args.series}: {len(series)} steps of {series.step_s:g} s are too "
            f"short for a held-out test tail: need at least {m} steps "
            f"({m * series.step_s / 3600:g} h)"
        ) from None


def _input_series(args: argparse.Namespace, fc, step_s: float, features: tuple[str, ...]):
    """(input step, series at that step) for training: explicit, configured, else auto."""
    from daemon.forecast.series import SeriesError, load_series

    explicit = args.input_step_s if args.input_step_s is not None else fc.input_step_s
    if explicit is not None:
        return float(explicit), _load(args, float(explicit))
    auto = AUTO_INPUT_STEP_S
    if auto < step_s and step_s % auto == 0 and "tod_sin" not in features:
        try:
            return auto, load_series(args.series, auto, args.model_name)
        except SeriesError:
            pass  # the data is coarser than 10 min: train on the step itself
    return step_s, _load(args, step_s)


def _lookback(args: argparse.Namespace, fc, input_step_s: float) -> int:
    from daemon.forecast.series import DAY_S

    if args.lookback is not None:
        return args.lookback
    if fc.lookback_steps is not None:
        return fc.lookback_steps
    return max(2, round(DAY_S / input_step_s))


def _train(args, series, step_s, lookback, features, train_end):
    from daemon.forecast.lstm import LstmHyper, TrainConfig, train_lstm

    try:
        hyper = LstmHyper(
            step_s=step_s,
            lookback_steps=lookback,
            features=features,
            normalization=args.normalization,
            target="level" if args.normalization == "zscore" else "ratio",
            input_step_s=None if series.step_s == step_s else series.step_s,
            hidden=args.hidden or (64 if series.step_s == step_s else 32),
        )
        cfg = TrainConfig(
            epochs=args.epochs,
            patience=args.patience,
            seeds=tuple(range(args.seed, args.seed + args.n_seeds)),
            loss=args.loss,
            threads=args.threads,
        )
        return train_lstm(series, hyper, cfg, train_end=train_end)
    except ValueError as e:
        raise CommandError(f"cannot train: {e}") from None


def _attach_blend(args: argparse.Namespace, model, series, inp, train_end: int) -> None:
    """Fit the ridge blend on the first ``train_end`` steps of ``series`` (the forecast step);
    a fine ridge reads ``inp``, the model's input series."""
    from daemon.forecast.blend import fit_blend

    w = args.ridge_blend_weight
    if w == 0:
        model.blend = None
        return
    try:
        model.blend = fit_blend(
            series.total_tokens,
            series.gap,
            series.t_start_s,
            series.step_s,
            train_end,
            w,
            kind=args.ridge_blend_kind,
            input_series=inp if model.hyper.sub_steps > 1 else None,
        )
    except ValueError as e:
        raise CommandError(f"cannot fit the ridge blend: {e}") from None


def run_reblend(args: argparse.Namespace) -> int:
    """Refit the blend of ``--model`` on the steps before its ``training.train_end_s``."""
    from daemon.cli import print_json
    from daemon.forecast.model_file import ModelFileError, load_model, save_model

    fc, step_s, _ = _settings(args)
    try:
        model, meta = load_model(args.model, step_s)
    except ModelFileError as e:
        raise CommandError(str(e)) from None
    series = _load(args, step_s)
    inp = _load(args, model.hyper.in_step_s) if model.hyper.sub_steps > 1 else series
    training = dict(meta.get("training", {}))
    trained_on = training.get("series", {}).get("source")
    if trained_on != inp.source:
        raise CommandError(
            f"forecast model {args.model} was trained on {trained_on}, not on {inp.source}: "
            "refit its blend on the data it was trained on"
        )
    if "train_end_s" not in training:
        raise CommandError(f"forecast model {args.model} does not record its training range")
    train_end = round((float(training["train_end_s"]) - series.t0_s) / step_s)
    _attach_blend(args, model, series, inp, train_end)
    training["args"] = {
        **training.get("args", {}),
        "ridge_blend_weight": args.ridge_blend_weight,
        "ridge_blend_kind": args.ridge_blend_kind,
    }
    split = _split(args, series)
    held_out = bool(training.get("held_out_test")) and train_end <= split.train_end
    metrics = _scored(fc, series, model, split, inp) if held_out else {}
    model.info = training  # save_model writes the model's own training record
    out = save_model(args.model_out or args.model, model, None, metrics)
    result = {
        "model": str(out),
        "blend": model.blend.info if model.blend else None,
        "lstm_ridge_blend_weight": model.blend.weight if model.blend else 0.0,
        **{k: metrics[k] for k in ("lstm", "lstm_alone", "blend_ridge") if k in metrics},
    }
    if args.json:
        print_json(result)
    else:
        print(f"wrote {out} (blend weight {result['lstm_ridge_blend_weight']:g})")
    return 0


def run_train(args: argparse.Namespace) -> int:
    from daemon.cli import print_json
    from daemon.forecast.evaluate import input_train_end
    from daemon.forecast.model_file import save_model
    from daemon.forecast.series import aggregate

    fc, step_s, features = _settings(args)
    in_step, inp = _input_series(args, fc, step_s, features)
    series = aggregate(inp, step_s)  # the scored steps, from the data already read
    split = _split(args, series)
    train_end = len(inp) if args.all else input_train_end(series, split, inp)
    model = _train(args, inp, step_s, _lookback(args, fc, in_step), features, train_end)
    _attach_blend(args, model, series, inp, len(series) if args.all else split.train_end)
    training = {
        "series": inp.summary(),
        "train_steps": train_end,
        "train_end_s": inp.t0_s + train_end * inp.step_s,
        "held_out_test": not args.all,
        "loss": args.loss,
        "args": {
            k: getattr(args, k)
            for k in (
                "series",
                "model_name",
                "epochs",
                "patience",
                "seed",
                "n_seeds",
                "all",
                "ridge_blend_weight",
                "ridge_blend_kind",
            )
        },
    }
    metrics = {} if args.all else _scored(fc, series, model, split, inp)
    out = save_model(args.model_out, model, training, metrics)
    result = {
        "model": str(out),
        "train_wall_s": model.info["train_wall_s"],
        "ensemble_val_mape_pct": model.info["ensemble_val_mape_pct"],
        **(
            {
                k: metrics[k]
                for k in ("lstm", "lstm_alone", "blend_ridge", "persistence", "ridge")
                if k in metrics
            }
            if metrics
            else {}
        ),
        "lstm_ridge_blend_weight": model.blend.weight if model.blend else 0.0,
    }
    if args.json:
        print_json(result)
    else:
        print(f"wrote {out} in {result['train_wall_s']:.1f} s")
        for k in ("lstm", "lstm_alone", "blend_ridge", "persistence", "ridge"):
            if k in result:
                m = result[k]
                print(f"  {k:12s} test MAPE {m['mape_pct']:.2f} %  nRMSE {m['nrmse_pct']:.2f} %")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from daemon.cli import print_json
    from daemon.forecast.evaluate import input_train_end
    from daemon.forecast.forecaster import resolve_model_path
    from daemon.forecast.model_file import (
        ModelFileError,
        load_model,
        model_paths,
        not_found_message,
    )

    fc, step_s, features = _settings(args)
    lookback = args.lookback if args.lookback is not None else fc.lookback_steps
    in_step_req = args.input_step_s if args.input_step_s is not None else fc.input_step_s
    series = _load(args, step_s)
    inp = None
    split = _split(args, series)
    path = Path(args.model) if args.model else resolve_model_path(fc)
    note: dict[str, object] = {}
    model = None
    if path is not None and model_paths(path)[0].exists():
        try:
            model, meta = load_model(path, step_s, lookback, features, in_step_req)
        except ModelFileError as e:
            if args.model:
                raise CommandError(str(e)) from None
            note["configured_model_refused"] = str(e)  # not asked for: train one instead
        if model is not None:
            tr = meta.get("training", {})
            inp = _load(args, model.hyper.in_step_s)
            seen = tr.get("train_end_s", float("inf")) > series.t0_s + split.train_end * step_s
            same = tr.get("series", {}).get("source") == series.source
            note = {
                "model": str(model_paths(path)[0]),
                "test_tail_seen_in_training": bool(seen and same),
            }
    elif args.model:
        raise CommandError(not_found_message(path))
    if model is None:
        in_step, inp = _input_series(args, fc, step_s, features)
        end = input_train_end(series, split, inp)
        model = _train(args, inp, step_s, _lookback(args, fc, in_step), features, end)
        _attach_blend(args, model, series, inp, split.train_end)
        note.update({"model": "trained in this run", "train_wall_s": model.info["train_wall_s"]})
    if not fc.ridge_blend:
        model.blend = None  # forecaster.ridge_blend: false — score the LSTM as the daemon runs it
    try:
        result = {
            **_scored(fc, series, model, split, inp),
            **note,
        }
    except ValueError as e:
        raise CommandError(f"cannot evaluate: {e}") from None
    result["lstm_input_step_s"] = model.hyper.in_step_s
    if args.json:
        print_json(result)
    else:
        for k in ("lstm", "lstm_alone", "blend_ridge", "persistence", "seasonal_naive", "ridge"):
            if k not in result:
                continue
            m = result[k]
            if m["mape_pct"] is None:
                print(f"{k:15s} n/a ({m.get('note', '')})")
                continue
            print(f"{k:15s} MAPE {m['mape_pct']:6.2f} %  nRMSE {m['nrmse_pct']:6.2f} %")
        print(f"step {step_s:g} s, {result['n_test']} test steps, model: {note['model']}")
    return 0
