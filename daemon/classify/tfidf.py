"""The default classifier: TF-IDF word and character n-grams + a few length/shape features,
multinomial logistic regression. Needs only numpy at request time.

Model file: ``.npz`` (``np.load(allow_pickle=False)``) or ``.json``, never a pickle. It holds the
vocabularies (newline-joined UTF-8), IDF weights, coefficients, the dense-feature scaling, and a
JSON metadata block: options, class names, training-data summary, the validation metrics and
confusion matrix measured at training time, and ``self_check`` predictions on fixed prompts so a
loader can prove it reproduces the training-time model.

Training (:func:`train_tfidf`) uses scipy's L-BFGS on the L2-regularised cross entropy; no
scikit-learn.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import zipfile
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from daemon.classify.features import RequestFeatures

FORMAT = "coolserve-tfidf-lr"
FORMAT_VERSION = 1
DEFAULT_MODEL_PATH = Path(__file__).resolve().parent / "models" / "tfidf_sharegpt.npz"
CLASS_NAMES = ("S", "M", "L")

_WORD_RE = re.compile(r"[a-z0-9]+(?:'[a-z]+)?|[?!:#*`{}()\[\];=<>|$%]")
_WS_RE = re.compile(r"\s+")
_CODE_RE = re.compile(r"```|;\s*$|\{\s*$|^\s*(def|class|import|function|public|#include)\b", re.M)

DENSE_NAMES = (
    "log1p_chars",
    "log1p_words",
    "log1p_question_marks",
    "log1p_lines",
    "has_code",
    "frac_digits",
    "ends_with_question",
    "short_prompt",
)


@dataclass(frozen=True)
class TfidfOptions:
    word_ngrams: int = 2
    char_min: int = 3
    char_max: int = 5
    use_chars: bool = True
    use_dense: bool = True
    min_df_words: int = 2
    min_df_chars: int = 5
    max_words: int = 40_000
    max_chars: int = 60_000
    max_text_chars: int = 4000  # head of the prompt that word n-grams are taken from
    max_char_text_chars: int = 1500  # head that character n-grams are taken from (latency)
    l2: float = 1e-4  # penalty on the mean cross entropy
    max_iter: int = 300


def words(text: str, opt: TfidfOptions) -> list[str]:
    toks = _WORD_RE.findall(text[: opt.max_text_chars].lower())
    out = list(toks)
    for n in range(2, opt.word_ngrams + 1):
        out.extend(" ".join(toks[i : i + n]) for i in range(len(toks) - n + 1))
    return out


def char_grams(text: str, opt: TfidfOptions) -> list[str]:
    s = " " + _WS_RE.sub(" ", text[: opt.max_char_text_chars].lower()).strip() + " "
    out: list[str] = []
    for n in range(opt.char_min, opt.char_max + 1):
        out += [s[i : i + n] for i in range(len(s) - n + 1)]
    return out


def dense_features(text: str) -> np.ndarray:
    """Length/shape features of a prompt (see :data:`DENSE_NAMES`), unscaled."""
    n_chars = len(text)
    n_words = len(text.split())
    digits = sum(map(str.isdigit, text[:4000]))
    stripped = text.rstrip()
    return np.array(
        [
            math.log1p(n_chars),
            math.log1p(n_words),
            math.log1p(text.count("?")),
            math.log1p(text.count("\n")),
            1.0 if _CODE_RE.search(text[:20000]) else 0.0,
            digits / max(1, min(n_chars, 4000)),
            1.0 if stripped.endswith("?") else 0.0,
            1.0 if n_words <= 6 else 0.0,
        ]
    )


def _tfidf_row(
    grams: Iterable[str], vocab: dict[str, int], idf: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    ids = np.fromiter(map(vocab.get, grams, itertools.repeat(-1)), dtype=np.int64)
    ids = ids[ids >= 0]
    if not len(ids):
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    idx, tf = np.unique(ids, return_counts=True)
    val = (1.0 + np.log(tf)) * idf[idx]
    val /= np.linalg.norm(val)
    return idx, val


class TfidfClassifier:
    """Loaded TF-IDF + LR model. ``predict_proba`` is numpy only and deterministic."""

    name = "tfidf"

    def __init__(self, model: dict[str, Any]) -> None:
        self.meta: dict[str, Any] = model["meta"]
        if self.meta.get("format") != FORMAT or self.meta.get("version") != FORMAT_VERSION:
            raise ValueError(
                f"not a {FORMAT} v{FORMAT_VERSION} model (got {self.meta.get('format')!r} "
                f"v{self.meta.get('version')!r})"
            )
        self.opt = TfidfOptions(**self.meta["options"])
        self.word_vocab = {w: i for i, w in enumerate(model["word_vocab"])}
        self.char_vocab = {w: i for i, w in enumerate(model["char_vocab"])}
        self.word_idf = np.asarray(model["word_idf"], dtype=float)
        self.char_idf = np.asarray(model["char_idf"], dtype=float)
        self.coef_word = np.asarray(model["coef_word"], dtype=float)
        self.coef_char = np.asarray(model["coef_char"], dtype=float)
        self.coef_dense = np.asarray(model["coef_dense"], dtype=float)
        self.dense_mean = np.asarray(model["dense_mean"], dtype=float)
        self.dense_std = np.asarray(model["dense_std"], dtype=float)
        self.intercept = np.asarray(model["intercept"], dtype=float)
        if self.coef_word.shape != (len(self.word_vocab), 3) or self.coef_char.shape != (
            len(self.char_vocab),
            3,
        ):
            raise ValueError("model file is inconsistent: coefficient shapes != vocabulary sizes")

    def logits_text(self, text: str) -> np.ndarray:
        z = self.intercept.copy()
        idx, val = _tfidf_row(words(text, self.opt), self.word_vocab, self.word_idf)
        if len(idx):
            z += val @ self.coef_word[idx]
        if self.opt.use_chars:
            idx, val = _tfidf_row(char_grams(text, self.opt), self.char_vocab, self.char_idf)
            if len(idx):
                z += val @ self.coef_char[idx]
        if self.opt.use_dense:
            z += ((dense_features(text) - self.dense_mean) / self.dense_std) @ self.coef_dense
        return z

    def predict_text(self, texts: Sequence[str]) -> np.ndarray:
        z = np.array([self.logits_text(t) for t in texts]).reshape(len(texts), 3)
        z -= z.max(axis=1, keepdims=True)
        e = np.exp(z)
        return e / e.sum(axis=1, keepdims=True)

    def predict_proba(self, batch: Sequence[RequestFeatures]) -> np.ndarray:
        return self.predict_text([r.text for r in batch])

    @classmethod
    def load(cls, path: str | Path | None = None) -> TfidfClassifier:
        """Load a model file; a missing one is FileNotFoundError, an unreadable or foreign one
        ValueError, both naming the file."""
        p = Path(path) if path else DEFAULT_MODEL_PATH
        model = read_model_dict(p)
        try:
            return cls(model)
        except KeyError as e:
            raise ValueError(f"classifier model file {p}: missing {e}") from None
        except (AttributeError, TypeError, ValueError) as e:
            raise ValueError(f"classifier model file {p}: {e}") from None


# --- file format -----------------------------------------------------------------------------

_ARRAYS = ("word_idf", "char_idf", "coef_word", "coef_char", "coef_dense")
_ARRAYS += ("dense_mean", "dense_std", "intercept")


def write_model_dict(model: dict[str, Any], path: str | Path) -> Path:
    """Write a model as ``.npz`` (compressed, no object arrays) or ``.json``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    if p.suffix == ".json":
        obj = {"meta": model["meta"], "word_vocab": list(model["word_vocab"])}
        obj["char_vocab"] = list(model["char_vocab"])
        obj.update({k: np.asarray(model[k]).tolist() for k in _ARRAYS})
        p.write_text(json.dumps(obj))
        return p
    if p.suffix != ".npz":
        raise ValueError(f"model path {p} must end in .npz or .json")
    enc = {
        "meta_json": np.frombuffer(json.dumps(model["meta"]).encode(), dtype=np.uint8),
        "word_vocab": np.frombuffer("\n".join(model["word_vocab"]).encode(), dtype=np.uint8),
        "char_vocab": np.frombuffer("\n".join(model["char_vocab"]).encode(), dtype=np.uint8),
    }
    for k in _ARRAYS:
        enc[k] = np.asarray(model[k], dtype=np.float32)
    with p.open("wb") as f:
        np.savez_compressed(f, **enc)
    return p


def _split_vocab(raw: np.ndarray) -> list[str]:
    s = raw.tobytes().decode()
    return s.split("\n") if s else []


def read_model_dict(path: Path) -> dict[str, Any]:
    """Read a ``.npz`` or ``.json`` model file into a plain dict (no pickle is ever loaded)."""
    if not path.is_file():
        raise FileNotFoundError(f"classifier model file {path} does not exist")
    try:
        if path.suffix == ".json":
            out = json.loads(path.read_bytes())
        elif not zipfile.is_zipfile(path):
            raise ValueError("not an .npz (zip) archive")
        else:
            with np.load(path, allow_pickle=False) as z:
                out = {"meta": json.loads(z["meta_json"].tobytes().decode())}
                out["word_vocab"] = _split_vocab(z["word_vocab"])
                out["char_vocab"] = _split_vocab(z["char_vocab"])
                for k in _ARRAYS:
                    out[k] = z[k]
    except KeyError as e:
        raise ValueError(f"classifier model file {path}: missing {e}") from None
    except (OSError, ValueError, zipfile.BadZipFile) as e:  # JSON, UTF-8, npz
        raise ValueError(f"classifier model file {path} is unreadable: {e}") from None
    if not isinstance(out, dict):
        raise ValueError(f"classifier model file {path}: not a JSON object")
    return out


# --- training (scipy at training time only) ---------------------------------------------------


def _fit_vocab(
    docs: list[list[str]], min_df: int, max_features: int
) -> tuple[list[str], np.ndarray]:
    df: Counter[str] = Counter()
    for d in docs:
        df.update(set(d))
    kept = [(g, c) for g, c in df.items() if c >= min_df]
    kept.sort(key=lambda gc: (-gc[1], gc[0]))  # deterministic: by df, then lexicographic
    kept = kept[:max_features]
    kept.sort(key=lambda gc: gc[0])
    vocab = [g for g, _ in kept]
    n = len(docs)
    idf = np.array([math.log((1 + n) / (1 + c)) + 1.0 for _, c in kept])
    return vocab, idf


def _matrix(docs: list[list[str]], vocab: list[str], idf: np.ndarray):
    from scipy import sparse

    index = {g: i for i, g in enumerate(vocab)}
    rows, cols, vals = [], [], []
    for r, d in enumerate(docs):
        idx, val = _tfidf_row(d, index, idf)
        rows.append(np.full(len(idx), r))
        cols.append(idx)
        vals.append(val)
    return sparse.csr_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
        shape=(len(docs), len(vocab)),
    )


def _fit_lr(x, y: np.ndarray, l2: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
    from scipy.optimize import minimize

    n, f = x.shape
    yoh = np.eye(3)[y]

    def fg(theta: np.ndarray) -> tuple[float, np.ndarray]:
        w = theta[: f * 3].reshape(f, 3)
        b = theta[f * 3 :]
        z = np.asarray(x @ w) + b
        z -= z.max(axis=1, keepdims=True)
        lse = np.log(np.exp(z).sum(axis=1, keepdims=True))
        logp = z - lse
        loss = -(yoh * logp).sum() / n + 0.5 * l2 * float((w * w).sum())
        g = (np.exp(logp) - yoh) / n
        gw = np.asarray(x.T @ g) + l2 * w
        return loss, np.concatenate([gw.ravel(), g.sum(axis=0)])

    res = minimize(
        fg, np.zeros(f * 3 + 3), jac=True, method="L-BFGS-B", options={"maxiter": max_iter}
    )
    return res.x[: f * 3].reshape(f, 3), res.x[f * 3 :]


SELF_CHECK_PROMPTS = (
    "What is the capital of France?",
    "Write a 2000 word essay on the history of the Roman Empire.",
    "Translate 'good morning' into Spanish.",
    "Explain how a transformer neural network works, step by step, with code examples in Python.",
)


def train_tfidf(
    texts: Sequence[str],
    y: np.ndarray,
    opt: TfidfOptions = TfidfOptions(),
    summary: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fit the model on texts and class codes; returns the model dict (see module docstring)."""
    from scipy import sparse

    y = np.asarray(y, dtype=np.int64)
    wdocs = [words(t, opt) for t in texts]
    wv, widf = _fit_vocab(wdocs, opt.min_df_words, opt.max_words)
    blocks = [_matrix(wdocs, wv, widf)]
    cv: list[str] = []
    cidf = np.zeros(0)
    if opt.use_chars:
        cdocs = [char_grams(t, opt) for t in texts]
        cv, cidf = _fit_vocab(cdocs, opt.min_df_chars, opt.max_chars)
        blocks.append(_matrix(cdocs, cv, cidf))
        del cdocs
    dense = np.array([dense_features(t) for t in texts])
    mean = dense.mean(axis=0)
    std = np.where(dense.std(axis=0) > 0, dense.std(axis=0), 1.0)
    if opt.use_dense:
        blocks.append(sparse.csr_matrix((dense - mean) / std))
    x = sparse.hstack(blocks, format="csr")
    w, b = _fit_lr(x, y, opt.l2, opt.max_iter)
    nw, nc = len(wv), len(cv)
    model: dict[str, Any] = {
        "meta": {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "classes": list(CLASS_NAMES),
            "options": asdict(opt),
            "dense_names": list(DENSE_NAMES),
            "train": {
                "n": len(texts),
                "class_counts": np.bincount(y, minlength=3).tolist(),
                **(summary or {}),
            },
        },
        "word_vocab": wv,
        "char_vocab": cv,
        "word_idf": widf,
        "char_idf": cidf,
        "coef_word": w[:nw],
        "coef_char": w[nw : nw + nc] if opt.use_chars else np.zeros((0, 3)),
        "coef_dense": w[nw + nc :] if opt.use_dense else np.zeros((len(DENSE_NAMES), 3)),
        "dense_mean": mean,
        "dense_std": std,
        "intercept": b,
    }
    return model


def finalize(model: dict[str, Any], val_metrics: dict[str, Any] | None) -> dict[str, Any]:
    """Round the arrays to float32 (as stored), then record val metrics and self-check outputs."""
    for k in _ARRAYS:
        model[k] = np.asarray(model[k], dtype=np.float32)
    if val_metrics is not None:
        model["meta"]["val_metrics"] = val_metrics
    clf = TfidfClassifier(model)
    model["meta"]["self_check"] = {
        "prompts": list(SELF_CHECK_PROMPTS),
        "probs": clf.predict_text(SELF_CHECK_PROMPTS).round(6).tolist(),
    }
    return model
