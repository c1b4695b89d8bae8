"""Checkpoints: atomic writes, and loads that never run code from the file."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

from polarbev.atomic import atomic_write
from polarbev.config import PolarBEVConfig
from polarbev.model import PolarBEV

FORMAT = "polarbev-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "config", "model", "step")


class CheckpointError(ValueError):
    """A file that is not a readable polarbev checkpoint."""


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Save ``state`` (tensors, numbers, strings, lists, dicts) atomically with the format tag."""
    payload = {"format": FORMAT, "format_version": FORMAT_VERSION, **state}
    return atomic_write(path, lambda file: torch.save(payload, file))


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Uses ``torch.load(weights_only=True)``: only tensors and plain containers are unpickled.
    Raises ``FileNotFoundError`` for a missing file and :class:`CheckpointError` naming the file
    for a truncated, corrupt or foreign one.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, OSError, ValueError) as error:
        raise CheckpointError(
            f"{path} is not a readable polarbev checkpoint (truncated, corrupt, or holding objects other than "
            f"tensors and plain containers): {error}"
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


def load_model(checkpoint: str | Path, device: str | torch.device = "cpu") -> PolarBEV:
    """The model of a checkpoint written by :func:`polarbev.training.train`, in eval mode on ``device``."""
    state = load_checkpoint(checkpoint)
    model = PolarBEV(PolarBEVConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.to(device).eval()
