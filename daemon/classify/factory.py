"""Build the configured classifier: text model, client history, fallback, async front end."""

from __future__ import annotations

from pathlib import Path

from daemon.classify.client_history import ClientHistory
from daemon.classify.interface import AsyncClassifier, Classifier, RequestClassifier
from daemon.classify.length_rule import LengthRuleClassifier
from daemon.config import ClassifierConfig
from daemon.job_classes import DEFAULT_THRESHOLDS, ClassThresholds


def load_model_path(
    path: str | Path,
    max_length_tokens: int = 256,
    torch_threads: int = 0,
    quantize: str = "dynamic_int8",
) -> Classifier:
    """A directory with ``config.json`` (or a hub id in the local cache) -> transformer;
    a ``.npz`` / ``.json`` file -> TF-IDF."""
    p = Path(path)
    if p.suffix in (".npz", ".json") and p.is_file():
        from daemon.classify.tfidf import TfidfClassifier

        return TfidfClassifier.load(p)
    if p.is_dir() and not (p / "config.json").is_file():
        raise ValueError(f"classifier model directory {p} has no config.json")
    if p.suffix in (".npz", ".json"):
        raise ValueError(f"classifier model file {p} does not exist")
    from daemon.classify.transformer import TransformerClassifier

    return TransformerClassifier(
        p if p.exists() else str(path), max_length_tokens, torch_threads, quantize=quantize
    )


def load_model(cfg: ClassifierConfig) -> Classifier:
    """The text model the config names (the shipped TF-IDF model when ``model_path`` is None)."""
    if cfg.kind == "length":
        return LengthRuleClassifier()
    if cfg.kind == "transformer":
        if not cfg.model_path:
            raise ValueError(
                "classifier.kind is 'transformer' but classifier.model_path is not set "
                "(a fine-tuned model directory, see `coolserve classifier train`)"
            )
        from daemon.classify.transformer import TransformerClassifier

        return TransformerClassifier(
            cfg.model_path, cfg.max_length_tokens, cfg.torch_threads, quantize=cfg.quantize
        )
    from daemon.classify.tfidf import TfidfClassifier

    return TfidfClassifier.load(cfg.model_path)


def build_request_classifier(
    cfg: ClassifierConfig, thresholds: ClassThresholds = DEFAULT_THRESHOLDS
) -> RequestClassifier:
    history = (
        ClientHistory(
            k_half=cfg.history_k_half,
            decay=cfg.history_decay,
            max_clients=cfg.history_max_clients,
            thresholds=thresholds,
        )
        if cfg.client_history
        else None
    )
    fallback = LengthRuleClassifier() if cfg.fallback_on_error and cfg.kind != "length" else None
    return RequestClassifier(load_model(cfg), history, thresholds, fallback)


def build_classifier(
    cfg: ClassifierConfig, thresholds: ClassThresholds = DEFAULT_THRESHOLDS
) -> AsyncClassifier:
    """The proxy's classifier: ``await build_classifier(cfg).classify(RequestFeatures(...))``."""
    return AsyncClassifier(
        build_request_classifier(cfg, thresholds),
        batch_window_s=cfg.batch_window_ms / 1000.0,
        max_batch=cfg.max_batch,
    )
