"""Observed token demand and the forecast the sizing and TP layers read.

The front end (proxy live, driver in the dry run) reports every finished job's context and
generated tokens; they are summed per ``step_s`` bucket (by finish time: causal, and most jobs
finish within seconds of arriving). :class:`DemandForecast` turns that history into the
``forecast(now_s, horizon_s)`` callable the daemon uses, through the configured forecaster and
its fallbacks; :class:`OracleDemand` is the dry run's bound that knows the true future.
"""

from __future__ import annotations

import math

import numpy as np


class DemandHistory:
    """Token totals per ``step_s`` bucket, from finished jobs; the last ``max_steps`` kept."""

    def __init__(self, step_s: float = 600.0, max_steps: int = 4032) -> None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.step_s = step_s
        self.max_steps = max_steps  # 4032 x 600 s: four weeks, far more than any forecaster reads
        self._ctx: dict[int, float] = {}
        self._gen: dict[int, float] = {}

    def observe(self, t_s: float, context_tokens: float, generated_tokens: float) -> None:
        b = int(t_s // self.step_s)
        if b not in self._ctx:
            self._ctx[b] = self._gen[b] = 0.0
            if len(self._ctx) > self.max_steps + self.max_steps // 8 + 1:
                self._trim(b)
        self._ctx[b] += context_tokens
        self._gen[b] += generated_tokens

    def _trim(self, newest: int) -> None:
        """Drop buckets more than ``max_steps`` before ``newest`` (amortised: runs once per
        ``max_steps / 8`` new buckets)."""
        keep_from = newest - self.max_steps + 1
        for b in [b for b in self._ctx if b < keep_from]:
            del self._ctx[b], self._gen[b]

    def complete_steps(
        self, now_s: float, since_s: float | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_start_s, ctx, gen) of every bucket that ended before ``now_s`` (and, with
        ``since_s``, starts at or after it); buckets without a finished job count 0."""
        last = int(now_s // self.step_s)  # the current bucket is still open
        if not self._ctx:
            return np.zeros(0), np.zeros(0), np.zeros(0)
        first = min(self._ctx)
        if since_s is not None and since_s > first * self.step_s:
            first = math.ceil(since_s / self.step_s - 1e-9)
        idx = np.arange(first, max(first, last))
        ctx = np.array([self._ctx.get(int(i), 0.0) for i in idx])
        gen = np.array([self._gen.get(int(i), 0.0) for i in idx])
        return idx * self.step_s, ctx, gen


class OracleDemand:
    """The true future token demand of a known trace (the dry run's oracle bound only)."""

    def __init__(self, arrival_s: np.ndarray, total_tokens: np.ndarray) -> None:
        self._t = np.asarray(arrival_s, dtype=float)
        self._cum = np.concatenate([[0.0], np.cumsum(np.asarray(total_tokens, dtype=float))])

    def __call__(self, now_s: float, horizon_s: float) -> tuple[float, str]:
        i0 = int(np.searchsorted(self._t, now_s, side="left"))
        i1 = int(np.searchsorted(self._t, now_s + horizon_s, side="left"))
        tokens = float(self._cum[i1] - self._cum[i0])
        # a horizon running past the end of the trace: the rate over the part it covers
        covered = min(horizon_s, float(self._t[-1]) - now_s) if self._t.size else 0.0
        if 0.0 < covered < horizon_s:
            tokens *= horizon_s / covered
        return tokens, "oracle"
