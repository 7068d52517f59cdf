"""Reading labelled prompt files (the ShareGPT-prompts JSONL format) for training and eval.

Each line is a JSON object with at least ``prompt`` (str) and ``generated_tokens`` (int); ``id``
(``<conversation>_<turn>``) and ``prompt_tokens`` are used when present. The label is the
generated-length class (S < 100, M < 350, L >= 350 by default thresholds).
"""

from __future__ import annotations

import json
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


def load_examples(path: str | Path, max_examples: int | None = None) -> list[Example]:
    """Read a JSONL file of examples; raises :class:`DataError` with the offending line."""
    p = Path(path)
    if not p.is_file():
        raise DataError(f"data file {p} does not exist")
    out: list[Example] = []
    with p.open(encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
                out.append(
                    Example(
                        prompt=str(row["prompt"]),
                        generated_tokens=int(row["generated_tokens"]),
                        prompt_tokens=(
                            int(row["prompt_tokens"])
                            if row.get("prompt_tokens") is not None
                            else None
                        ),
                        id=str(row.get("id", "")),
                    )
                )
            except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
                raise DataError(
                    f"{p}:{n}: expected a JSON object with 'prompt' and 'generated_tokens' ({e})"
                ) from None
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
