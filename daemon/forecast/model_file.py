"""Versioned forecast model file: ``NAME.json`` (metadata) + ``NAME.safetensors`` (weights).

The JSON holds the format name and version, the settings that must match the daemon's config
(``step_s``, ``lookback_steps``, ``features``), the architecture, the scaler, a summary of the
training data and the metrics measured when the model was trained. The weights are a plain
safetensors state dict (``m<i>.<param>`` for ensemble member ``i``), checked by SHA-256.
Either file's path may be given; the other is found beside it.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

from daemon.forecast.blend import RidgeBlend
from daemon.forecast.lstm_numpy import NumpyLstm
from daemon.forecast.windows import LstmHyper, Scaler

if TYPE_CHECKING:  # torch only for training and offline evaluation
    from daemon.forecast.lstm import TrainedLstm

FORMAT = "coolserve-forecast-lstm"
FORMAT_VERSION = 1


class ModelFileError(ValueError):
    """A model file that is missing, corrupt, or does not match the configuration."""


def model_paths(path: str | Path) -> tuple[Path, Path]:
    """(metadata .json, weights .safetensors) for a path naming either file or their stem."""
    p = Path(path)
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_suffix(".json"), p.with_suffix(".safetensors")


def not_found_message(path: str | Path) -> str:
    """The error for a model whose metadata file is missing, naming the path as given."""
    meta_p = model_paths(path)[0]
    if meta_p == Path(path):
        return f"forecast model metadata {meta_p} not found"
    return f"forecast model {path}: its metadata file {meta_p} not found"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def save_model(
    path: str | Path,
    model: TrainedLstm,
    training: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
) -> Path:
    """Write the model pair; returns the metadata path."""
    import torch
    from safetensors.torch import save_file

    meta_p, w_p = model_paths(path)
    meta_p.parent.mkdir(parents=True, exist_ok=True)
    tensors = {
        f"m{i}.{k}": v.detach().contiguous().clone()
        for i, m in enumerate(model.models)
        for k, v in m.state_dict().items()
    }
    save_file(tensors, str(w_p))
    h = model.hyper
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "step_s": h.step_s,
        "input_step_s": h.in_step_s,
        "lookback_steps": h.lookback_steps,
        "features": list(h.features),
        "normalization": h.normalization,
        "target": h.target,
        "architecture": {
            "kind": "seq2seq-lstm",
            "hidden": h.hidden,
            "layers": h.layers,
            "horizon_steps": h.horizon_steps,
            "n_models": len(model.models),
        },
        "scaler": model.scaler.to_json(),
        "training": {**(training or {}), **model.info},
        "metrics": metrics or {},
        **({"ridge_blend": model.blend.to_json()} if model.blend is not None else {}),
        "weights_file": w_p.name,
        "weights_sha256": _sha256(w_p),
        "torch_version": torch.__version__,
    }
    meta_p.write_text(json.dumps(meta, indent=1, default=float) + "\n")
    return meta_p


def read_metadata(path: str | Path) -> dict[str, Any]:
    meta_p, _ = model_paths(path)
    try:
        meta = json.loads(meta_p.read_text())
    except FileNotFoundError:
        raise ModelFileError(not_found_message(path)) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ModelFileError(f"forecast model metadata {meta_p} is unreadable: {e}") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ModelFileError(f"{meta_p} is not a coolserve forecast model (format != {FORMAT!r})")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{meta_p}: model file format version {meta.get('format_version')!r} is not supported "
            f"(this coolserve reads version {FORMAT_VERSION}); "
            "retrain with `coolserve forecast train`"
        )
    return meta


def model_input_step_s(meta: dict[str, Any]) -> float:
    """The model's input step (s); files without the field have input step == step."""
    return float(meta.get("input_step_s", meta.get("step_s", -1)))


def check_compatible(
    meta: dict[str, Any],
    step_s: float,
    lookback_steps: int,
    features: tuple[str, ...],
    where: str,
    input_step_s: float | None = None,
) -> None:
    """Raise :class:`ModelFileError` listing every setting where model and config differ.

    ``input_step_s`` None: the configuration accepts any input step that divides ``step_s``.
    """
    diffs = []
    if float(meta.get("step_s", -1)) != float(step_s):
        diffs.append(
            f"step_s is {meta.get('step_s')} in the model, {step_s:g} in forecaster.step_s"
        )
    if input_step_s is not None and model_input_step_s(meta) != float(input_step_s):
        diffs.append(
            f"input_step_s is {model_input_step_s(meta):g} in the model, {input_step_s:g} in "
            "forecaster.input_step_s"
        )
    if int(meta.get("lookback_steps", -1)) != int(lookback_steps):
        diffs.append(
            f"lookback_steps is {meta.get('lookback_steps')} in the model, "
            f"{lookback_steps} in forecaster.lookback_steps"
        )
    if tuple(meta.get("features", ())) != tuple(features):
        diffs.append(
            f"features are {meta.get('features')} in the model, {list(features)} in "
            "forecaster.features"
        )
    if diffs:
        raise ModelFileError(
            f"forecast model {where} does not match the configuration: " + "; ".join(diffs)
        )


def _open(
    path: str | Path,
    step_s: float | None,
    lookback_steps: int | None,
    features: tuple[str, ...] | None,
    input_step_s: float | None,
) -> tuple[dict[str, Any], Path, Path]:
    """Metadata (checked against the given settings) and the verified weights path."""
    meta_p, w_p = model_paths(path)
    meta = read_metadata(path)
    if step_s is not None or lookback_steps is not None or features is not None:
        check_compatible(
            meta,
            meta["step_s"] if step_s is None else step_s,
            meta["lookback_steps"] if lookback_steps is None else lookback_steps,
            tuple(meta["features"]) if features is None else features,
            str(meta_p),
            input_step_s,
        )
    w_p = meta_p.parent / meta.get("weights_file", w_p.name)
    if not w_p.exists():
        raise ModelFileError(f"forecast model weights {w_p} not found (metadata {meta_p})")
    if _sha256(w_p) != meta.get("weights_sha256"):
        raise ModelFileError(f"forecast model weights {w_p} do not match the SHA-256 in {meta_p}")
    return meta, meta_p, w_p


def _blend_of(meta: dict[str, Any], meta_p: Path, sub_steps: int) -> RidgeBlend | None:
    """The optional ``ridge_blend`` block (see daemon/forecast/blend.py); a fine ridge must
    read the model's own input step (``sub_steps`` input steps per forecast step)."""
    d = meta.get("ridge_blend")
    if d is None:
        return None
    try:
        b = RidgeBlend.from_json(d)
    except (KeyError, TypeError, ValueError) as e:
        raise ModelFileError(f"forecast model {meta_p}: bad ridge_blend block: {e}") from None
    if b.fine and b.ridge.sub_steps != sub_steps:
        raise ModelFileError(
            f"forecast model {meta_p}: its fine ridge blend reads {b.ridge.sub_steps} input steps "
            f"per step, the model {sub_steps}"
        )
    return b


def _hyper_of(meta: dict[str, Any]) -> tuple[LstmHyper, Scaler, int]:
    arch = meta["architecture"]
    hyper = LstmHyper(
        step_s=float(meta["step_s"]),
        lookback_steps=int(meta["lookback_steps"]),
        features=tuple(meta["features"]),
        normalization=meta["normalization"],
        hidden=int(arch["hidden"]),
        layers=int(arch["layers"]),
        horizon_steps=int(arch["horizon_steps"]),
        target=meta["target"],
        input_step_s=(
            None if model_input_step_s(meta) == float(meta["step_s"]) else model_input_step_s(meta)
        ),
    )
    return hyper, Scaler(**meta["scaler"]), int(arch["n_models"])


def load_model(
    path: str | Path,
    step_s: float | None = None,
    lookback_steps: int | None = None,
    features: tuple[str, ...] | None = None,
    input_step_s: float | None = None,
) -> tuple[TrainedLstm, dict[str, Any]]:
    """Load a model pair for torch (training, evaluation), refusing it (ModelFileError) if it
    does not match the given settings."""
    from safetensors.torch import load_file

    from daemon.forecast.lstm import Seq2SeqLstm, TrainedLstm

    meta, meta_p, w_p = _open(path, step_s, lookback_steps, features, input_step_s)
    try:
        hyper, scaler, n_models = _hyper_of(meta)
        tensors = load_file(str(w_p))
        models = []
        for i in range(n_models):
            m = Seq2SeqLstm(hyper)
            pre = f"m{i}."
            m.load_state_dict({k[len(pre) :]: v for k, v in tensors.items() if k.startswith(pre)})
            m.eval()
            models.append(m)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ModelFileError(
            f"forecast model {meta_p} is inconsistent with its weights: {e}"
        ) from None
    trained = TrainedLstm(hyper, scaler, models, dict(meta.get("training", {})))
    trained.blend = _blend_of(meta, meta_p, hyper.sub_steps)
    return trained, meta


def load_runtime_model(
    path: str | Path,
    step_s: float | None = None,
    lookback_steps: int | None = None,
    features: tuple[str, ...] | None = None,
    input_step_s: float | None = None,
) -> tuple[NumpyLstm, dict[str, Any]]:
    """:func:`load_model` for the daemon: the same checks, a numpy model, no torch."""
    from safetensors.numpy import load_file

    meta, meta_p, w_p = _open(path, step_s, lookback_steps, features, input_step_s)
    try:
        hyper, scaler, n_models = _hyper_of(meta)
        model = NumpyLstm.from_tensors(hyper, scaler, load_file(str(w_p)), n_models)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise ModelFileError(
            f"forecast model {meta_p} is inconsistent with its weights: {e}"
        ) from None
    model.info = dict(meta.get("training", {}))
    model.blend = _blend_of(meta, meta_p, hyper.sub_steps)
    return model, meta
