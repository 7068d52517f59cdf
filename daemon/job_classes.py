"""Job size classes S/M/L (paper Table III) and the rule that assigns them.

Table III reads S: ctx < 256 and gen < 100; M: ctx < 1024 and gen < 350; L otherwise
(gen >= 350 or ctx >= 1024). S is contained in M, so a job is S if it meets S, else M if it
meets M, else L. docs/workload.md ("Reading Table III") says why this reading was chosen.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator


class JobClass(IntEnum):
    S = 0
    M = 1
    L = 2

    @classmethod
    def parse(cls, name: str) -> JobClass:
        try:
            return cls[name.strip().upper()]
        except KeyError:
            raise ValueError(f"unknown job class {name!r}; expected one of S, M, L") from None


CLASSES: tuple[JobClass, ...] = (JobClass.S, JobClass.M, JobClass.L)


class ClassThresholds(BaseModel):
    """Token thresholds of Table III (upper bounds, exclusive)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    s_context_tokens: int = Field(256, ge=1)
    s_generated_tokens: int = Field(100, ge=1)
    m_context_tokens: int = Field(1024, ge=1)
    m_generated_tokens: int = Field(350, ge=1)

    @model_validator(mode="after")
    def _s_within_m(self) -> ClassThresholds:
        if self.s_context_tokens > self.m_context_tokens:
            raise ValueError("s_context_tokens must be <= m_context_tokens (S lies within M)")
        if self.s_generated_tokens > self.m_generated_tokens:
            raise ValueError("s_generated_tokens must be <= m_generated_tokens (S lies within M)")
        return self


DEFAULT_THRESHOLDS = ClassThresholds()


def classify_tokens(
    context_tokens: int, generated_tokens: int, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> JobClass:
    """The true class of a job from its context and generated token counts."""
    if context_tokens < t.s_context_tokens and generated_tokens < t.s_generated_tokens:
        return JobClass.S
    if context_tokens < t.m_context_tokens and generated_tokens < t.m_generated_tokens:
        return JobClass.M
    return JobClass.L


def classify_tokens_array(
    context_tokens: np.ndarray,
    generated_tokens: np.ndarray,
    t: ClassThresholds = DEFAULT_THRESHOLDS,
) -> np.ndarray:
    """Vectorised :func:`classify_tokens`; returns int8 codes (0=S, 1=M, 2=L)."""
    ctx = np.asarray(context_tokens)
    gen = np.asarray(generated_tokens)
    out = np.full(ctx.shape, int(JobClass.L), dtype=np.int8)
    m = (ctx < t.m_context_tokens) & (gen < t.m_generated_tokens)
    out[m] = int(JobClass.M)
    s = (ctx < t.s_context_tokens) & (gen < t.s_generated_tokens)
    out[s] = int(JobClass.S)
    return out


def generated_class(generated_tokens: int, t: ClassThresholds = DEFAULT_THRESHOLDS) -> JobClass:
    """Class by generated length alone (S < 100, M < 350, L >= 350), as the classifier predicts."""
    if generated_tokens < t.s_generated_tokens:
        return JobClass.S
    if generated_tokens < t.m_generated_tokens:
        return JobClass.M
    return JobClass.L


def generated_classes(
    generated_tokens: np.ndarray, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> np.ndarray:
    """Vectorised :func:`generated_class`; int8 codes (0=S, 1=M, 2=L)."""
    gen = np.asarray(generated_tokens)
    out = np.full(gen.shape, int(JobClass.L), dtype=np.int8)
    out[gen < t.m_generated_tokens] = int(JobClass.M)
    out[gen < t.s_generated_tokens] = int(JobClass.S)
    return out


def combine_classes(
    context_tokens: np.ndarray, predicted_gen: np.ndarray, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> np.ndarray:
    """Vectorised :func:`combine_class` (int8 codes in and out)."""
    ctx = np.asarray(context_tokens)
    cls = np.asarray(predicted_gen).astype(np.int8)  # a copy
    cls[(ctx >= t.s_context_tokens) & (cls < int(JobClass.M))] = int(JobClass.M)
    cls[ctx >= t.m_context_tokens] = int(JobClass.L)
    return cls


def combine_class(
    context_tokens: int, predicted_gen_class: JobClass, t: ClassThresholds = DEFAULT_THRESHOLDS
) -> JobClass:
    """Job class from the known context length and a predicted generated-length class.

    The context is known exactly when a request arrives; only the output length is predicted.
    """
    if context_tokens >= t.m_context_tokens:
        return JobClass.L
    if context_tokens >= t.s_context_tokens:
        return max(JobClass.M, predicted_gen_class)
    return predicted_gen_class
