"""The classifier hook of the proxy: request -> class probabilities over S/M/L.

:class:`RequestClassifier` is what the proxy awaits per request; an implementation must never
block the event loop (run model inference in an executor, batch concurrent requests).
:class:`LengthClassifier` is the fallback used until a learned classifier is configured: it is
pure arithmetic on the request (microseconds), so it runs inline.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

from daemon.job_classes import (
    DEFAULT_THRESHOLDS,
    ClassThresholds,
    JobClass,
    combine_class,
    generated_class,
)


@dataclass(frozen=True, slots=True)
class ClassifyRequest:
    """What the proxy knows about a request when it arrives."""

    endpoint: str  # "completions" | "chat"
    model: str
    prompt_text: str
    prompt_tokens: int  # estimate (chars / 4, or the token-id count)
    max_tokens: int | None
    client_id: str | None = None
    body: Mapping[str, Any] | None = None  # the decoded request body (read-only)


@dataclass(frozen=True, slots=True)
class ClassPrediction:
    probs: tuple[float, float, float]  # P(S), P(M), P(L)
    job_class: JobClass  # the class the proxy dispatches with


@runtime_checkable
class RequestClassifier(Protocol):
    """Optionally also ``observe(client_id, generated_tokens)``: the proxy calls it after each
    completed request of a client (online per-client history)."""

    async def classify(self, req: ClassifyRequest) -> ClassPrediction: ...


def _one_hot(c: JobClass) -> tuple[float, float, float]:
    p = [0.0, 0.0, 0.0]
    p[int(c)] = 1.0
    return (p[0], p[1], p[2])


class LengthClassifier:
    """Fallback: generated length = min(max_tokens, ``expected_gen_tokens``), context known.

    ``expected_gen_tokens`` (default 128, an M job) is the assumed output of a request that does
    not bound it; ``max_tokens`` only ever lowers it, since it is an upper bound on the output.
    """

    def __init__(
        self, expected_gen_tokens: int = 128, thresholds: ClassThresholds = DEFAULT_THRESHOLDS
    ) -> None:
        self.expected_gen_tokens = expected_gen_tokens
        self.thresholds = thresholds

    def predict(self, req: ClassifyRequest) -> ClassPrediction:
        gen = self.expected_gen_tokens
        if req.max_tokens is not None:
            gen = min(gen, req.max_tokens)
        gcls = generated_class(gen, self.thresholds)
        c = combine_class(req.prompt_tokens, gcls, self.thresholds)
        return ClassPrediction(_one_hot(c), c)

    async def classify(self, req: ClassifyRequest) -> ClassPrediction:
        return self.predict(req)

    def unbounded_confusion(self) -> list[list[float]]:
        """Its confusion (rows true, columns predicted generated-length class S/M/L) on requests
        without ``max_tokens``, such as a dry run's synthetic clients: always the class of
        ``expected_gen_tokens``."""
        row = list(_one_hot(generated_class(self.expected_gen_tokens, self.thresholds)))
        return [row, row, row]


class AsyncClassifierAdapter:
    """:class:`RequestClassifier` over ``daemon.classify``'s ``AsyncClassifier``.

    The inner classifier (``await inner.classify(RequestFeatures) -> ClassProbs``) batches
    requests on a worker thread; its generated-length prediction is combined with the known
    prompt length here (Table III), and completed requests feed its client history.
    """

    def __init__(self, inner: Any, thresholds: ClassThresholds = DEFAULT_THRESHOLDS) -> None:
        from daemon.classify.features import RequestFeatures

        self.inner = inner
        self.thresholds = thresholds
        self._features = RequestFeatures

    async def classify(self, req: ClassifyRequest) -> ClassPrediction:
        endpoint = "/v1/chat/completions" if req.endpoint == "chat" else "/v1/completions"
        if req.body is not None:
            feats = self._features.from_openai_body(
                endpoint, req.body, client_id=req.client_id, prompt_tokens=req.prompt_tokens
            )
        else:
            feats = self._features(
                text=req.prompt_text,
                prompt_tokens=req.prompt_tokens,
                max_tokens=req.max_tokens,
                endpoint=endpoint,
                model=req.model,
                client_id=req.client_id,
            )
        p = await self.inner.classify(feats)
        probs = (float(p.s), float(p.m), float(p.l))
        return ClassPrediction(
            probs, combine_class(req.prompt_tokens, p.predicted, self.thresholds)
        )

    def observe(self, client_id: str | None, generated_tokens: int) -> None:
        self.inner.observe(client_id, generated_tokens)

    def close(self) -> None:
        close = getattr(self.inner, "close", None)
        if close is not None:
            close()


def classifier_from_config(
    cfg: Any, thresholds: ClassThresholds = DEFAULT_THRESHOLDS, expected_gen_tokens: int = 128
) -> RequestClassifier:
    """The configured learned classifier (``daemon.classify``), else the length fallback.

    Falls back (with a warning) when the classifier package or its model cannot be loaded, so
    the proxy always classifies.
    """
    try:
        from daemon.classify.factory import build_classifier

        return AsyncClassifierAdapter(build_classifier(cfg, thresholds), thresholds)
    except Exception as e:
        logging.getLogger("coolserve.proxy").warning(
            "classifier unavailable (%s: %s); using the length fallback", type(e).__name__, e
        )
        return LengthClassifier(expected_gen_tokens, thresholds)
