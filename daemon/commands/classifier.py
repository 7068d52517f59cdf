"""``coolserve classifier train|eval|predict``: fit, measure and try the job classifier."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from daemon.cli import int_at_least, positive_float


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("classifier", help="train / evaluate the job classifier (S/M/L)")
    sp = p.add_subparsers(dest="action", metavar="ACTION")
    sp.required = True

    t = sp.add_parser("train", help="fine-tune a transformer (--base) or fit the TF-IDF model")
    t.add_argument("--data", required=True, metavar="FILE.jsonl")
    t.add_argument(
        "--kind",
        choices=["transformer", "tfidf"],
        default=None,
        help="default: transformer if --base is given, else tfidf",
    )
    t.add_argument("--base", metavar="MODEL_DIR", help="local model dir or cached hub id")
    t.add_argument("--out", metavar="PATH", help="output dir (transformer) or .npz/.json (tfidf)")
    t.add_argument("--val", metavar="FILE.jsonl", help="default: val.jsonl beside --data")
    t.add_argument("--epochs", type=positive_float, default=1.0)
    t.add_argument("--max-examples", type=int_at_least(1), default=None, help="read the first N")
    t.add_argument(
        "--max-length", type=int_at_least(1), default=128, help="transformer input tokens"
    )
    t.add_argument("--batch-size", type=int_at_least(1), default=16)
    t.add_argument("--lr", type=positive_float, default=5e-5)
    t.add_argument("--l2", type=float, default=1e-4, help="tfidf L2 penalty")
    t.add_argument("--seed", type=int_at_least(0), default=0)
    t.add_argument("--threads", type=int_at_least(0), default=0, help="torch threads (0: default)")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=run_train)

    e = sp.add_parser("eval", help="accuracy, macro F1, confusion and batch-1 latency")
    e.add_argument("--data", required=True, metavar="FILE.jsonl")
    e.add_argument("--model", metavar="PATH_OR_DIR", help="default: the configured classifier")
    e.add_argument(
        "--max-examples", type=int_at_least(1), default=None, help="evaluate the first N"
    )
    e.add_argument(
        "--latency-examples",
        type=int_at_least(0),
        default=None,
        help="time only the first N requests (default: all; 0: no timing, the latency and CPU "
        "figures are null)",
    )
    e.add_argument(
        "--max-length", type=int_at_least(1), default=None, help="transformer input tokens"
    )
    e.add_argument(
        "--threads", type=int_at_least(0), default=None, help="torch threads (0: default)"
    )
    e.add_argument(
        "--simulate",
        action="store_true",
        help="add SIMULATED max_tokens and client-history results",
    )
    e.add_argument("--json", action="store_true")
    e.set_defaults(func=run_eval)

    q = sp.add_parser("predict", help="class probabilities of one prompt")
    q.add_argument("text")
    q.add_argument("--model", metavar="PATH_OR_DIR")
    q.add_argument("--max-tokens", type=int_at_least(0), default=None)
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=run_predict)


def _cfg(args: argparse.Namespace):
    from daemon.config import load_config

    return load_config(args.config)


def _model(
    args: argparse.Namespace, cfg, max_length: int | None = None, threads: int | None = None
):
    from daemon.classify.factory import load_model, load_model_path
    from daemon.cli import CommandError

    c = cfg.classifier
    ml = max_length or c.max_length_tokens
    th = c.torch_threads if threads is None else threads
    try:
        if args.model:
            return load_model_path(args.model, ml, th, c.quantize)
        return load_model(c.model_copy(update={"max_length_tokens": ml, "torch_threads": th}))
    except (ValueError, FileNotFoundError) as ex:
        raise CommandError(str(ex)) from None


def _examples(path: str, max_examples: int | None):
    from daemon.classify.dataset import DataError, load_examples
    from daemon.cli import CommandError

    try:
        return load_examples(path, max_examples)
    except DataError as ex:
        raise CommandError(str(ex)) from None


def run_train(args: argparse.Namespace) -> int:
    from daemon.classify.dataset import default_val_path
    from daemon.cli import CommandError, print_json

    cfg = _cfg(args)
    kind = args.kind or ("transformer" if args.base else "tfidf")
    train = _examples(args.data, args.max_examples)
    val_path = args.val or default_val_path(args.data)
    val = _examples(str(val_path), None) if val_path else None
    summary = {"data": str(args.data), "val_data": str(val_path) if val_path else None}
    if kind == "transformer":
        if not args.base:
            raise CommandError("--base MODEL_DIR is required to train a transformer classifier")
        if args.threads:
            import torch

            torch.set_num_threads(args.threads)
        from daemon.classify.transformer import train_transformer

        out = args.out or "runs/classifier/transformer"
        try:
            meta = train_transformer(
                train,
                args.base,
                out,
                val=val,
                epochs=args.epochs,
                max_length=args.max_length,
                batch_size=args.batch_size,
                lr=args.lr,
                seed=args.seed,
                thresholds=cfg.classes,
                log=lambda s: print(s, file=sys.stderr, flush=True),
                summary=summary,
                serve_max_length=cfg.classifier.max_length_tokens,
                serve_quantize=cfg.classifier.quantize,
            )
        except ValueError as ex:
            raise CommandError(str(ex)) from None
    else:
        from daemon.classify.confusion import metrics
        from daemon.classify.dataset import labels
        from daemon.classify.tfidf import (
            TfidfClassifier,
            TfidfOptions,
            finalize,
            train_tfidf,
            write_model_dict,
        )

        out = args.out or "runs/classifier/tfidf.npz"
        if Path(out).suffix not in (".npz", ".json"):
            raise CommandError(f"--out {out}: a TF-IDF model file must end in .npz or .json")
        model = train_tfidf(
            [e.prompt for e in train],
            labels(train, cfg.classes),
            TfidfOptions(l2=args.l2),
            summary=summary,
        )
        finalize(model, None)
        if val:
            pv = TfidfClassifier(model).predict_text([e.prompt for e in val]).argmax(axis=1)
            model["meta"]["val_metrics"] = metrics(labels(val, cfg.classes), pv)
        write_model_dict(model, out)
        meta = model["meta"]
    res = {"kind": kind, "out": str(out), "val_metrics": meta.get("val_metrics")}
    if args.json:
        print_json(res)
    else:
        print(f"wrote {out}; val: {meta.get('val_metrics')}")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from daemon.classify.evaluate import evaluate, simulate_client_history, simulate_max_tokens
    from daemon.cli import print_json

    cfg = _cfg(args)
    clf = _model(args, cfg, args.max_length, args.threads)
    ex = _examples(args.data, args.max_examples)
    res, probs = evaluate(clf, ex, cfg.classes, args.latency_examples)
    res["classifier"] = clf.name
    res["model"] = args.model or cfg.classifier.model_path or "shipped default"
    try:
        import torch

        res["torch_threads"] = torch.get_num_threads() if clf.name == "transformer" else None
    except ImportError:  # pragma: no cover
        pass
    if args.simulate:
        res["simulated_max_tokens"] = simulate_max_tokens(probs, ex, cfg.classes)
        res["simulated_client_history"] = simulate_client_history(
            probs, ex, cfg.classes, cfg.classifier.history_k_half, cfg.classifier.history_decay
        )
    if args.json:
        print_json(res)
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from daemon.classify.features import RequestFeatures
    from daemon.classify.interface import RequestClassifier
    from daemon.cli import print_json

    cfg = _cfg(args)
    rc = RequestClassifier(_model(args, cfg), None, cfg.classes)
    p = rc.classify(RequestFeatures(text=args.text, max_tokens=args.max_tokens))
    out = {"S": p.s, "M": p.m, "L": p.l, "predicted": p.predicted.name, "source": p.source}
    if args.json:
        print_json(out)
    else:
        print(out)
    return 0
