"""The classifier contract: class probabilities of a request's generated length, and the async
micro-batching front end the proxy awaits.

Layers, from the text model outwards (:class:`RequestClassifier`):

1. a text model (:class:`Classifier`: TF-IDF default, transformer, or the length rule) gives
   P(S), P(M), P(L) of the *generated* length;
2. the client's observed output lengths are blended in (:mod:`daemon.classify.client_history`);
3. ``max_tokens`` is applied as a hard bound (:func:`apply_max_tokens`).

The job class combines the known context with the predicted generated class
(:meth:`ClassProbs.job_class`, :func:`daemon.job_classes.combine_class`).

:class:`AsyncClassifier` runs all of that on a worker thread, never on the event loop, and
classifies requests that arrive within ``batch_window_s`` of each other (or ``max_batch`` of
them) as one batch.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Sequence
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from daemon.classify.features import RequestFeatures
from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds, JobClass, combine_class

if TYPE_CHECKING:
    from daemon.classify.client_history import ClientHistory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ClassProbs:
    """Probabilities over the generated-length class S/M/L (sum 1) and what produced them."""

    s: float
    m: float
    l: float  # noqa: E741
    source: str = ""

    @classmethod
    def from_array(cls, p: np.ndarray, source: str = "") -> ClassProbs:
        return cls(float(p[0]), float(p[1]), float(p[2]), source)

    def as_array(self) -> np.ndarray:
        return np.array([self.s, self.m, self.l])

    @property
    def predicted(self) -> JobClass:
        """Most probable generated-length class (ties go to the longer class: safer clock)."""
        p = self.as_array()
        return JobClass(int(np.flatnonzero(p >= p.max() - 1e-12)[-1]))

    def job_class(self, context_tokens: int, t: ClassThresholds = DEFAULT_THRESHOLDS) -> JobClass:
        """Job class (Table III) from the known context and the predicted generated class."""
        return combine_class(context_tokens, self.predicted, t)

    def job_class_probs(
        self, context_tokens: int, t: ClassThresholds = DEFAULT_THRESHOLDS
    ) -> np.ndarray:
        """P(job class S/M/L) given the known context length."""
        out = np.zeros(3)
        for k, pk in enumerate(self.as_array()):
            out[int(combine_class(context_tokens, JobClass(k), t))] += pk
        return out


@runtime_checkable
class Classifier(Protocol):
    """A text model: one row of P(S), P(M), P(L) per request. Called from one worker thread."""

    name: str

    def predict_proba(self, batch: Sequence[RequestFeatures]) -> np.ndarray: ...


def apply_max_tokens(
    p: np.ndarray, max_tokens: int | None, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> np.ndarray:
    """Apply ``max_tokens`` as a hard bound on the generated-length class.

    The output has at most ``max_tokens`` tokens, so a class whose lower bound exceeds it is
    impossible (max_tokens < 100: only S; < 350: not L). A reply that would have been longer is
    *truncated* at ``max_tokens``, which lies in the highest possible class, so the mass of the
    impossible classes moves to that class (not renormalised over all possible classes).
    """
    q = np.array(p, dtype=float)
    if max_tokens is None:
        return q
    if max_tokens < t.s_generated_tokens:
        top = 0
    elif max_tokens < t.m_generated_tokens:
        top = 1
    else:
        return q
    q[top] += q[top + 1 :].sum()
    q[top + 1 :] = 0.0
    return q


@dataclass
class BatchStats:
    batches: int = 0
    requests: int = 0
    largest_batch: int = 0
    fallbacks: int = 0
    sizes: list[int] = field(default_factory=list)


class RequestClassifier:
    """Text model + client history + ``max_tokens`` bound; synchronous, thread-safe."""

    def __init__(
        self,
        model: Classifier,
        history: ClientHistory | None = None,
        thresholds: ClassThresholds = DEFAULT_THRESHOLDS,
        fallback: Classifier | None = None,
    ) -> None:
        self.model = model
        self.history = history
        self.thresholds = thresholds
        self.fallback = fallback
        self.stats = BatchStats()
        self._lock = threading.Lock()

    @property
    def name(self) -> str:
        return self.model.name

    def classify_batch(self, batch: Sequence[RequestFeatures]) -> list[ClassProbs]:
        if not batch:
            return []
        source = self.model.name
        try:
            p = np.asarray(self.model.predict_proba(batch), dtype=float)
            if p.shape != (len(batch), 3) or not np.all(np.isfinite(p)):
                raise ValueError(f"classifier {source} returned an array of shape {p.shape}")
        except Exception:
            if self.fallback is None:
                raise
            log.exception("classifier %s failed; using %s", source, self.fallback.name)
            self.stats.fallbacks += 1
            source = self.fallback.name
            p = np.asarray(self.fallback.predict_proba(batch), dtype=float)
        out = []
        for req, row in zip(batch, p, strict=True):
            q = row / row.sum()
            src = source
            if self.history is not None and req.client_id is not None:
                q2 = self.history.blend(req.client_id, q)
                if q2 is not q:
                    src = f"{source}+history"
                q = q2
            if req.max_tokens is not None:
                q = apply_max_tokens(q, req.max_tokens, self.thresholds)
            out.append(ClassProbs.from_array(q, src))
        with self._lock:
            st = self.stats
            st.batches += 1
            st.requests += len(batch)
            st.largest_batch = max(st.largest_batch, len(batch))
            if len(st.sizes) < 10_000:
                st.sizes.append(len(batch))
        return out

    def classify(self, req: RequestFeatures) -> ClassProbs:
        return self.classify_batch([req])[0]

    def observe(self, client_id: str | None, generated_tokens: int) -> None:
        """Record a finished response's generated length for its client (online learning)."""
        if self.history is not None and client_id is not None:
            self.history.observe(client_id, generated_tokens)


class AsyncClassifier:
    """The proxy's entry point: ``await classify(features) -> ClassProbs``.

    Requests are collected for at most ``batch_window_s`` after the first one (or until
    ``max_batch`` are waiting), then classified as one batch on a worker thread, so the event
    loop only appends to a list and sets futures. ``batch_window_s=0`` batches by the worker's
    own pace instead: a request that finds the worker idle is classified at the loop's next
    turn (with whatever arrived in the same turn); requests arriving while a batch runs wait
    for it and then go as the next batch. No request then waits for a timer.
    """

    def __init__(
        self,
        pipeline: RequestClassifier,
        batch_window_s: float = 0.0,
        max_batch: int = 32,
        executor: Executor | None = None,
    ) -> None:
        if batch_window_s < 0 or max_batch < 1:
            raise ValueError("batch_window_s must be >= 0 and max_batch >= 1")
        self.pipeline = pipeline
        self.batch_window_s = batch_window_s
        self.max_batch = max_batch
        self._own_executor = executor is None
        self._executor = executor or ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="coolserve-classify"
        )
        self._pending: list[tuple[RequestFeatures, asyncio.Future[ClassProbs]]] = []
        self._timer: asyncio.Handle | None = None
        self._running = 0  # batches handed to the worker and not yet delivered

    @property
    def name(self) -> str:
        return self.pipeline.name

    @property
    def stats(self) -> BatchStats:
        return self.pipeline.stats

    async def classify(self, req: RequestFeatures) -> ClassProbs:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[ClassProbs] = loop.create_future()
        self._pending.append((req, fut))
        if len(self._pending) >= self.max_batch:
            self._flush(loop)
        elif self._timer is not None:
            pass  # a flush is already due
        elif self.batch_window_s > 0:
            self._timer = loop.call_later(self.batch_window_s, self._flush, loop)
        elif not self._running:  # worker idle: at the loop's next turn
            self._timer = loop.call_soon(self._flush, loop)
        return await fut

    def observe(self, client_id: str | None, generated_tokens: int) -> None:
        self.pipeline.observe(client_id, generated_tokens)

    def _flush(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        batch, self._pending = self._pending, []
        if not batch:
            return
        reqs = [r for r, _ in batch]
        waiters = [f for _, f in batch]
        done = loop.run_in_executor(self._executor, self.pipeline.classify_batch, reqs)
        self._running += 1

        def _deliver(d: asyncio.Future[list[ClassProbs]]) -> None:
            self._running -= 1
            if self.batch_window_s == 0 and self._pending and self._timer is None:
                self._flush(loop)  # what arrived while this batch ran is the next batch
            if d.cancelled():
                for w in waiters:
                    w.cancel()
                return
            exc = d.exception()
            for i, w in enumerate(waiters):
                if w.done():
                    continue
                if exc is not None:
                    w.set_exception(exc)
                else:
                    w.set_result(d.result()[i])

        done.add_done_callback(_deliver)

    def close(self) -> None:
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)
