"""The cheap fallback: class probabilities from the prompt's word count alone.

A table P(S, M, L | word-count bin) fitted on the ShareGPT train split (counts + 1 smoothing;
fitted numbers, no data shipped). Prompt length barely predicts reply length (Spearman 0.06), so
this is close to the class prior: 46.3 % on the val split (always-M: 44 %). It is used when no
model is configured or loadable, and when a model fails at request time.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from daemon.classify.features import RequestFeatures

#: Lower edges of the word-count bins (words = whitespace-separated tokens of the prompt).
WORD_BIN_EDGES = (0, 4, 8, 16, 32, 64, 128, 256)

#: P(S, M, L | bin), fitted on sharegpt-prompts/train.jsonl (12,448 prompts).
LENGTH_RULE_TABLE = (
    (0.370, 0.385, 0.246),
    (0.216, 0.490, 0.294),
    (0.142, 0.499, 0.359),
    (0.130, 0.456, 0.414),
    (0.152, 0.404, 0.444),
    (0.175, 0.389, 0.436),
    (0.137, 0.446, 0.418),
    (0.205, 0.439, 0.357),
)

#: Confusion counts of the argmax of this table on sharegpt-prompts/val.jsonl (rows true S/M/L).
LENGTH_RULE_VAL_CONFUSION = ((0, 185, 36), (0, 542, 148), (0, 464, 177))


class LengthRuleClassifier:
    name = "length"

    def __init__(self) -> None:
        t = np.asarray(LENGTH_RULE_TABLE, dtype=float)
        self._table = t / t.sum(axis=1, keepdims=True)
        self._edges = np.asarray(WORD_BIN_EDGES)

    def predict_text(self, texts: Sequence[str]) -> np.ndarray:
        n = np.array([len(t.split()) for t in texts])
        return self._table[np.searchsorted(self._edges, n, side="right") - 1]

    def predict_proba(self, batch: Sequence[RequestFeatures]) -> np.ndarray:
        return self.predict_text([r.text for r in batch])
