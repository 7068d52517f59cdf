"""Reading labelled prompt files (the ShareGPT-prompts JSONL format) for training and eval.

Each line is a JSON object with at least ``prompt`` (str) and ``generated_tokens`` (int); ``id``
(``<conversation>_<turn>``) and ``prompt_tokens`` are used when present. The label is the
generated-length class (S < 100, M < 350, L >= 350 by default thresholds).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds, generated_class


@dataclass(frozen=True)
class Example:
    prompt: str
    generated_tokens: int
    prompt_tokens: int | None = None
    id: str = ""

    @property
    def conversation(self) -> str:
        """Conversation id (the part of ``id`` before the last ``_``), used as a client proxy."""
        return self.id.rsplit("_", 1)[0] if "_" in self.id else self.id


class DataError(ValueError):
    """A data file is missing or malformed; the message names the file and line."""


def _count(v: object, key: str) -> int:
    """A token count: a non-negative integer (3.0 is 3; 2.9, -5, NaN, true, "12" are refused)."""
    if isinstance(v, float) and math.isfinite(v) and v.is_integer():
        v = int(v)
    if not isinstance(v, int) or isinstance(v, bool) or v < 0:
        raise ValueError(f"{key!r} must be a non-negative integer, got {json.dumps(v)[:40]}")
    return v


def _example(row: object) -> Example:
    if not isinstance(row, dict) or "prompt" not in row or row.get("generated_tokens") is None:
        raise ValueError("expected a JSON object with 'prompt' and 'generated_tokens'")
    if not isinstance(row["prompt"], str):
        raise ValueError(f"'prompt' must be a string, got {type(row['prompt']).__name__}")
    pt = row.get("prompt_tokens")
    return Example(
        prompt=row["prompt"],
        generated_tokens=_count(row["generated_tokens"], "generated_tokens"),
        prompt_tokens=None if pt is None else _count(pt, "prompt_tokens"),
        id=str(row.get("id", "")),
    )


def load_examples(path: str | Path, max_examples: int | None = None) -> list[Example]:
    """Read a JSONL file of examples (the first ``max_examples``, >= 1, if given); raises
    :class:`DataError` with the offending line."""
    if max_examples is not None and max_examples < 1:
        raise ValueError(f"max_examples must be >= 1, got {max_examples}")
    p = Path(path)
    if not p.is_file():
        raise DataError(f"data file {p} does not exist")
    out: list[Example] = []
    with p.open("rb") as f:
        for n, raw in enumerate(f, 1):
            try:
                line = raw.decode("utf-8-sig" if n == 1 else "utf-8")
            except UnicodeDecodeError as e:
                raise DataError(f"{p}:{n}: not UTF-8 text ({e.reason} at byte {e.start})") from None
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise DataError(f"{p}:{n}: not JSON ({e})") from None
            try:
                out.append(_example(row))
            except ValueError as e:
                raise DataError(f"{p}:{n}: {e}") from None
            if max_examples is not None and len(out) >= max_examples:
                break
    if not out:
        raise DataError(f"data file {p} holds no examples")
    return out


def labels(examples: list[Example], t: ClassThresholds = DEFAULT_THRESHOLDS) -> np.ndarray:
    """Generated-length class codes (0=S, 1=M, 2=L) of the examples, int64."""
    return np.array([int(generated_class(e.generated_tokens, t)) for e in examples], dtype=np.int64)


def default_val_path(train_path: str | Path) -> Path | None:
    """``val.jsonl`` beside a ``train.jsonl``, if it exists."""
    cand = Path(train_path).with_name("val.jsonl")
    return cand if cand.is_file() and cand != Path(train_path) else None
