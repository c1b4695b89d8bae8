"""Training and evaluation of PolarBEV: the loop, checkpoints, distributed set-up, commands."""

from polarbev.training.checkpoint import CheckpointError, load_checkpoint, load_model, save_checkpoint
from polarbev.training.config import TrainConfig
from polarbev.training.evaluation import evaluate, evaluation_label_sets, format_results
from polarbev.training.loop import Trainer, build_model_config, train

__all__ = [
    "CheckpointError",
    "TrainConfig",
    "Trainer",
    "build_model_config",
    "evaluate",
    "evaluation_label_sets",
    "format_results",
    "load_checkpoint",
    "load_model",
    "save_checkpoint",
    "train",
]
