"""The output folder of a training run: what it holds, and the refusal to start a new run over one.

A new run into a folder that already holds a run (its checkpoint, its metrics log, any ``*.pt``)
would overwrite what was saved, so it is refused unless it continues that run (``resume`` from a
checkpoint in the folder) or is asked to replace it (``overwrite``); a replacing run removes the
old run's files before it writes its own, so no old rows mix into the new run's curves.
"""

from __future__ import annotations

import logging
from pathlib import Path

from polarbev.errors import OptionError, RunFolderError
from polarbev.training.config import TrainConfig

LOGGER = logging.getLogger(__name__)

CHECKPOINT_NAME = "last.pt"
METRICS_NAME = "metrics.jsonl"
PLOT_NAME = "training_curves.png"
RUN_FILES = (CHECKPOINT_NAME, METRICS_NAME, PLOT_NAME)
"""The files a training run writes into its output folder."""


def held_run_files(folder: Path) -> list[str]:
    """The names of the run files in ``folder``: those of :data:`RUN_FILES` there, then any other
    checkpoint (``*.pt``); empty for a missing or fresh folder."""
    if not folder.is_dir():
        return []
    held = [name for name in RUN_FILES if (folder / name).is_file()]
    return held + sorted(path.name for path in folder.glob("*.pt") if path.is_file() and path.name not in held)


def continues_in_place(cfg: TrainConfig) -> bool:
    """Whether ``cfg`` resumes from a checkpoint inside its own output folder (it continues that run)."""
    return cfg.resume is not None and Path(cfg.resume).resolve().parent == Path(cfg.output_dir).resolve()


def check_run_folder(cfg: TrainConfig) -> None:
    """Refuse a run of ``cfg`` that would overwrite another run saved in its output folder.

    Reads the folder only: nothing is written or deleted.

    Raises:
        RunFolderError: the folder holds a run that ``cfg`` neither continues nor ``overwrite``s;
            the message names the folder, its run files and the ways on.
        OptionError: ``overwrite`` with a ``resume`` from a checkpoint of the folder's own run.
    """
    folder = Path(cfg.output_dir)
    if continues_in_place(cfg):
        if cfg.overwrite:
            raise OptionError(
                f"--overwrite contradicts --resume {cfg.resume}: the checkpoint belongs to the run in {folder} "
                "that --overwrite would replace; give one of them"
            )
        return
    held = held_run_files(folder)
    if not held or cfg.overwrite:
        return
    files = ", ".join(held)
    if cfg.resume is not None:
        raise RunFolderError(
            f"{folder} already holds another training run ({files}), which resuming {cfg.resume} there would "
            f"overwrite: continue in the checkpoint's own folder with --output-dir {Path(cfg.resume).parent}, "
            f"or replace {folder}'s run with --overwrite"
        )
    checkpoint = CHECKPOINT_NAME if CHECKPOINT_NAME in held else next((n for n in held if n.endswith(".pt")), None)
    if checkpoint is None:
        raise RunFolderError(
            f"{folder} already holds files of a training run ({files}) but no checkpoint to continue from: "
            "replace them with --overwrite, or choose another --output-dir"
        )
    raise RunFolderError(
        f"{folder} already holds a training run ({files}): continue it with --resume {folder / checkpoint}, "
        "or replace it with --overwrite (or choose another --output-dir)"
    )


def remove_old_run(folder: Path) -> list[Path]:
    """Delete the :data:`RUN_FILES` of an earlier run in ``folder`` (a run that replaces it starts);
    other checkpoints (``*.pt`` that training did not write) are kept, with a warning. Only while the
    caller holds the folder's lock. Returns the deleted files."""
    removed = [folder / name for name in RUN_FILES if (folder / name).is_file()]
    for path in removed:
        path.unlink()
    if removed:
        LOGGER.info("replacing the run in %s: deleted %s", folder, ", ".join(path.name for path in removed))
    kept = [name for name in held_run_files(folder) if name not in RUN_FILES]
    if kept:
        LOGGER.warning("kept %s in %s: checkpoints polarbev train did not write", ", ".join(kept), folder)
    return removed
