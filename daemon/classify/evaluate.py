"""Measured quality and latency of a classifier, plus clearly labelled simulations of the
request signals the data lacks (``max_tokens``, client history).

Latency is per request at batch 1 through :class:`RequestClassifier` (feature extraction, model,
blending), wall clock, after a few warm-up requests; the calling thread's CPU time is reported
beside it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from daemon.classify.client_history import ClientHistory
from daemon.classify.confusion import metrics
from daemon.classify.dataset import Example, labels
from daemon.classify.features import RequestFeatures
from daemon.classify.interface import Classifier, RequestClassifier, apply_max_tokens
from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds, generated_class


def evaluate(
    clf: Classifier,
    examples: Sequence[Example],
    thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
    latency_examples: int | None = None,
    warmup: int = 5,
) -> tuple[dict[str, Any], np.ndarray]:
    """Metrics at batch 1 over ``examples``; returns (result dict, probabilities n x 3).

    Latency is timed over the first ``latency_examples`` (None: all; 0: none, and the latency
    and CPU figures are NaN)."""
    if not examples:
        raise ValueError("no examples to evaluate")
    if latency_examples is not None and latency_examples < 0:
        raise ValueError(f"latency_examples must be >= 0, got {latency_examples}")
    rc = RequestClassifier(clf, None, thresholds)
    reqs = [RequestFeatures(text=e.prompt, prompt_tokens=e.prompt_tokens) for e in examples]
    n_lat = len(reqs) if latency_examples is None else min(latency_examples, len(reqs))
    for r in reqs[: warmup if n_lat else 0]:
        rc.classify(r)
    probs = np.zeros((len(reqs), 3))
    lat_ms = np.zeros(n_lat)
    cpu_ms = np.zeros(n_lat)
    for i, r in enumerate(reqs):
        c0, t0 = time.thread_time(), time.perf_counter()
        probs[i] = rc.classify(r).as_array()
        if i < n_lat:
            lat_ms[i] = (time.perf_counter() - t0) * 1000.0
            cpu_ms[i] = (time.thread_time() - c0) * 1000.0
    y = labels(list(examples), thresholds)
    out: dict[str, Any] = metrics(y, probs.argmax(axis=1))
    out["latency_p50_ms"] = _percentile(lat_ms, 50)
    out["latency_p99_ms"] = _percentile(lat_ms, 99)
    out["latency_n"] = n_lat
    # CPU time of the calling thread: separates the classifier's cost from waiting for a core on
    # a loaded machine (torch's intra-op threads are not counted; wall latency is the target).
    out["cpu_p50_ms"] = _percentile(cpu_ms, 50)
    out["cpu_p99_ms"] = _percentile(cpu_ms, 99)
    out["majority_accuracy"] = float(np.bincount(y, minlength=3).max() / len(y))
    return out, probs


def _percentile(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def simulate_max_tokens(
    probs: np.ndarray,
    examples: Sequence[Example],
    thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
    seed: int = 0,
) -> dict[str, Any]:
    """SIMULATED: the data has no ``max_tokens``. Two scenarios, truth = class of the truncated
    reply ``min(generated, max_tokens)``:

    * ``api_caps``: half the requests set no cap, the rest one of 64/128/256/512/1024/2048;
    * ``tight_caps``: every request caps at ``ceil(generated * u)``, u ~ U(1, 3) (a client that
      knows roughly how much it needs).
    """
    rng = np.random.default_rng(seed)
    gen = np.array([e.generated_tokens for e in examples])
    caps_choice = np.array([64, 128, 256, 512, 1024, 2048])
    scen = {
        "api_caps": np.where(
            rng.random(len(gen)) < 0.5, -1, caps_choice[rng.integers(0, 6, len(gen))]
        ),
        "tight_caps": np.ceil(gen * rng.uniform(1.0, 3.0, len(gen))).astype(int),
    }
    out: dict[str, Any] = {"simulated": True}
    for name, caps in scen.items():
        eff = np.where(caps < 0, gen, np.minimum(gen, caps))
        y = np.array([int(generated_class(int(g), thresholds)) for g in eff])
        p2 = np.array(
            [
                apply_max_tokens(p, None if c < 0 else int(c), thresholds)
                for p, c in zip(probs, caps, strict=True)
            ]
        )
        out[name] = {
            "text_only_accuracy": float((probs.argmax(1) == y).mean()),
            "with_max_tokens_accuracy": float((p2.argmax(1) == y).mean()),
        }
    return out


def simulate_client_history(
    probs: np.ndarray,
    examples: Sequence[Example],
    thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
    k_half: float = 4.0,
    decay: float = 0.98,
) -> dict[str, Any]:
    """SIMULATED: each conversation id plays one client; its turns arrive in order, each is
    classified with the history so far, then its true length is observed. Reports accuracy over
    all examples and over those whose client had been seen before."""
    order = sorted(
        range(len(examples)),
        key=lambda i: (examples[i].conversation, _turn(examples[i].id)),
    )
    hist = ClientHistory(k_half=k_half, decay=decay, thresholds=thresholds)
    y = labels(list(examples), thresholds)
    pred_h = np.zeros(len(examples), dtype=int)
    seen = np.zeros(len(examples), dtype=bool)
    for i in order:
        c = examples[i].conversation
        seen[i] = hist.counts(c).sum() > 0
        pred_h[i] = int(hist.blend(c, probs[i]).argmax())
        hist.observe(c, examples[i].generated_tokens)
    pt = probs.argmax(1)
    return {
        "simulated": True,
        "clients": len({e.conversation for e in examples}),
        "repeat_requests": int(seen.sum()),
        "text_only_accuracy": float((pt == y).mean()),
        "with_history_accuracy": float((pred_h == y).mean()),
        "repeat_text_only_accuracy": float((pt[seen] == y[seen]).mean()) if seen.any() else None,
        "repeat_with_history_accuracy": (
            float((pred_h[seen] == y[seen]).mean()) if seen.any() else None
        ),
    }


def _turn(id_: str) -> int:
    tail = id_.rsplit("_", 1)[-1]
    return int(tail) if tail.isdigit() else 0
