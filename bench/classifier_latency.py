"""Classifier latency: batch-1 per-request wall time, and throughput of the async micro-batching
front end under a burst. Prints one JSON object as its last line with --json.

    .venv/bin/python bench/classifier_latency.py [--model PATH_OR_DIR] [--n 500] [--json]

Targets (issue 6): default classifier p99 <= 5 ms; transformer p99 <= 40 ms at 256 tokens.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from daemon.classify.factory import load_model, load_model_path  # noqa: E402
from daemon.classify.features import RequestFeatures  # noqa: E402
from daemon.classify.interface import AsyncClassifier, RequestClassifier  # noqa: E402
from daemon.config import ClassifierConfig  # noqa: E402

VAL = ROOT / ".." / "shared" / "data" / "sharegpt-prompts" / "val.jsonl"


def _prompts(n: int) -> list[str]:
    if VAL.is_file():
        lines = VAL.read_text().splitlines()[:n]
        return [json.loads(x)["prompt"] for x in lines]
    base = ["What is 2+2?", "Write an essay about the sea.", "Explain TCP slow start. " * 20]
    return [base[i % 3] for i in range(n)]


async def _burst(ac: AsyncClassifier, texts: list[str]) -> float:
    t0 = time.perf_counter()
    await asyncio.gather(*(ac.classify(RequestFeatures(t)) for t in texts))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default=None)
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--max-length", type=int, default=256)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--quantize", choices=["none", "dynamic_int8"], default="dynamic_int8")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cfg = ClassifierConfig(max_length_tokens=a.max_length, torch_threads=a.threads)
    model = (
        load_model_path(a.model, a.max_length, a.threads, a.quantize)
        if a.model
        else load_model(cfg)
    )
    rc = RequestClassifier(model)
    texts = _prompts(a.n)
    for t in texts[:5]:
        rc.classify(RequestFeatures(t))
    lat = []
    for t in texts:
        t0 = time.perf_counter()
        rc.classify(RequestFeatures(t))
        lat.append((time.perf_counter() - t0) * 1000)
    n_before = len(rc.stats.sizes)
    ac = AsyncClassifier(rc, batch_window_s=0.001, max_batch=32)
    burst_s = asyncio.run(_burst(ac, texts))
    ac.close()
    res = {
        "classifier": model.name,
        "quantize": getattr(model, "quantize", None),
        "n": len(texts),
        "batch1_p50_ms": float(np.percentile(lat, 50)),
        "batch1_p99_ms": float(np.percentile(lat, 99)),
        "batch1_max_ms": float(np.max(lat)),
        "burst_requests_per_s": len(texts) / burst_s,
        "burst_mean_batch": float(np.mean(rc.stats.sizes[n_before:])),
    }
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")


if __name__ == "__main__":
    main()
