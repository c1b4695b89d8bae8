"""Checkpoints: atomic writes, and loads that never run code from the file."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import torch

from polarbev.atomic import atomic_write
from polarbev.config import PolarBEVConfig
from polarbev.errors import PolarBEVError
from polarbev.model import PolarBEV
from polarbev.model.finite import check_finite_weights

FORMAT = "polarbev-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "config", "model", "step")


class CheckpointError(PolarBEVError, ValueError):
    """A file that is not a readable polarbev checkpoint."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Save ``state`` (tensors, numbers, strings, lists, dicts) atomically with the format tag.

    Raises:
        DiskFullError: no space (or quota) for the file; the previous one at ``path`` is intact and
            no temporary file is left (:func:`polarbev.atomic.atomic_write`).
    """
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, **state}
    return atomic_write(path, lambda file: torch.save(payload, file))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Uses ``torch.load(weights_only=True)``: only tensors and plain containers are unpickled.
    Raises ``FileNotFoundError`` for a missing file and :class:`CheckpointError` naming the file
    for a truncated, corrupt or foreign one, in one line (never PyTorch's advice to load the file
    with ``weights_only`` off, which would run code from it).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        with warnings.catch_warnings():  # a foreign pickle's protocol warning asks to file a PyTorch issue
            warnings.filterwarnings("ignore", message="Detected pickle protocol", category=UserWarning)
            state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # whatever torch.load raises, the file is not a readable checkpoint
        raise CheckpointError(
            f"{path} is not a readable polarbev checkpoint: expected a file written by `polarbev train` "
            f"(tensors and plain containers, loadable with torch.load(weights_only=True)); {_load_failure(error)}"
        ) from error
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        found = sorted(state)[:8] if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"{path} is not a polarbev checkpoint (expected format {FORMAT!r}; found {found})")
    if state.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {state.get('format_version')}, expected 1")
    missing = [key for key in REQUIRED_KEYS if key not in state]
    if missing:
        raise CheckpointError(f"{path} lacks the checkpoint fields {missing}")
    return state


def _load_failure(error: BaseException) -> str:
    """One line on why ``torch.load`` failed: the exception type and the first sentence of its
    message (after PyTorch's ``WeightsUnpickler error:`` preamble, which advises unsafe loading)."""
    text = str(error)
    marker = "WeightsUnpickler error:"
    if marker in text:
        text = text[text.index(marker) + len(marker) :]
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    detail = lines[0].split(". ")[0].rstrip(".") if lines else ""
    if "weights_only" in detail or "WeightsUnpickler" in detail:
        detail = ""
    name = type(error).__name__
    if isinstance(error, EOFError):
        detail = detail or "the file ends early"
    return f"reading it failed with {name}: {detail}" if detail else f"reading it failed with {name}"


def _shape(value: object) -> object:
    return tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__


def _weights_mismatch(path: Path, weights: dict[str, Any], model: PolarBEV) -> str | None:
    """One line on how ``weights`` do not fit ``model``'s state dict (keys, shapes), or None if they fit."""
    expected = model.state_dict()
    differ = [
        key
        for key, value in weights.items()
        if key in expected and (not isinstance(value, torch.Tensor) or value.shape != expected[key].shape)
    ]
    missing = [key for key in expected if key not in weights]
    unexpected = [key for key in weights if key not in expected]
    if not (differ or missing or unexpected):
        return None
    parts = [f"{len(differ)} tensors differ in shape"]
    if differ:
        key = differ[0]
        parts[0] += f", e.g. {key}: checkpoint {_shape(weights[key])}, config {tuple(expected[key].shape)}"
    parts.append(f"{len(missing)} missing" + (f", e.g. {missing[0]}" if missing else ""))
    parts.append(f"{len(unexpected)} unexpected" + (f", e.g. {unexpected[0]}" if unexpected else ""))
    return f"{path}: the weights do not fit the model its config describes ({'; '.join(parts)})"


def load_model(checkpoint: str | Path, device: str | torch.device = "cpu") -> PolarBEV:
    """The model of a checkpoint written by :func:`polarbev.training.train`, in eval mode on ``device``.

    Weights stored in another floating dtype (e.g. a half-precision copy) are cast into the float32
    parameters. Raises :class:`CheckpointError` in one line, naming the file, for a config the model
    cannot be built from and for weights that do not fit that model (counts of the tensors that differ
    in shape, are missing or unexpected, with the first of each), and
    :class:`polarbev.errors.NonFiniteWeightsError` naming the file and the tensors for weights that
    hold NaN or infinite values (:func:`polarbev.model.finite.check_finite_weights`).
    """
    path = Path(checkpoint)
    state = load_checkpoint(path)
    try:
        config = PolarBEVConfig.from_dict(state["config"])
        model = PolarBEV(config, weights_from_checkpoint=True)
    except (ValueError, TypeError, AttributeError) as error:
        reason = " ".join(str(error).split()) or type(error).__name__
        raise CheckpointError(f"{path}: its config does not describe a PolarBEV model: {reason}") from error
    weights = state["model"]
    if not isinstance(weights, dict):
        raise CheckpointError(f"{path}: 'model' must be a state dict (name -> tensor), got {type(weights).__name__}")
    mismatch = _weights_mismatch(path, weights, model)
    if mismatch:
        raise CheckpointError(mismatch)
    check_finite_weights(weights, str(path))
    model.load_state_dict(weights)
    return model.to(device).eval()
