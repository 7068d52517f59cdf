"""The classifier hook of the proxy: request -> class probabilities over S/M/L.

:class:`RequestClassifier` is what the proxy awaits per request; an implementation must never
block the event loop (run model inference in an executor, batch concurrent requests).
:class:`LengthClassifier` is the fallback used until a learned classifier is configured: it is
pure arithmetic on the request (microseconds), so it runs inline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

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


@dataclass(frozen=True, slots=True)
class ClassPrediction:
    probs: tuple[float, float, float]  # P(S), P(M), P(L)
    job_class: JobClass  # the class the proxy dispatches with


@runtime_checkable
class RequestClassifier(Protocol):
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
