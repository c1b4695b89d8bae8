"""The training loop: DDP-ready, mixed precision, gradient accumulation, exact resume."""

from __future__ import annotations

import contextlib
import itertools
import logging
import math
import signal
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from polarbev.atomic import remove_stale_temporaries
from polarbev.config import PolarBEVConfig, apply_overrides, preset
from polarbev.errors import DiskFullError, InputValueError
from polarbev.filelock import LockedError, file_lock
from polarbev.losses import PolarBEVLoss
from polarbev.model import PolarBEV
from polarbev.training.checkpoint import load_checkpoint, save_checkpoint
from polarbev.training.config import RESUME_FIXED_FIELDS, TrainConfig
from polarbev.training.data import build_datasets, evaluation_batches
from polarbev.training.distributed import (
    DistributedContext,
    init_distributed,
    max_over_ranks,
    shutdown_distributed,
    wrap_for_training,
)
from polarbev.training.evaluation import evaluate
from polarbev.training.interrupt import StopRequest, ignore_interrupts
from polarbev.training.metrics_log import MetricsLog
from polarbev.training.run_folder import (
    CHECKPOINT_NAME,
    METRICS_NAME,
    PLOT_NAME,
    check_run_folder,
    continues_in_place,
    remove_old_run,
)
from polarbev.training.sampler import ResumableShardedSampler
from polarbev.training.state import capture_rng_state, restore_rng_state, seed_everything
from polarbev.training.step import TrainingStep

LOGGER = logging.getLogger(__name__)

LOCK_NAME = ".polarbev-train.lock"
"""Held by the process that writes an output folder, for the whole run."""
PLOTTED_TRAINING_KEYS = ("total", "segmentation", "centerness", "offset", "lr", "samples_per_s")
"""Training-row metrics drawn in ``training_curves.png`` (with every validation IoU and PQ)."""


def build_model_config(cfg: TrainConfig) -> PolarBEVConfig:
    """The preset named by ``cfg.preset`` with ``cfg.overrides`` applied section by section
    (:func:`polarbev.config.apply_overrides`)."""
    return apply_overrides(preset(cfg.preset), cfg.overrides)


@dataclass
class Position:
    """Where the run stands: optimiser steps done and the data position of this rank."""

    step: int = 0
    epoch: int = 0
    sample: int = 0


@dataclass
class Throughput:
    """Samples per second: an exponential average over the intervals between :meth:`update` calls.

    Call it right after a host read of the device's values: the read waits for the queued work,
    so each interval is timed by the device's progress, not by how fast the host queues steps.
    """

    samples_per_step: int
    step: int
    rate: float = 0.0
    last: float = field(default_factory=time.monotonic)

    def update(self, step: int) -> float:
        """The average rate (samples/s) once the steps since the last update, up to ``step``, are done."""
        now = time.monotonic()
        current = (step - self.step) * self.samples_per_step / max(now - self.last, 1e-9)
        self.rate = current if self.rate == 0 else 0.9 * self.rate + 0.1 * current
        self.last, self.step = now, step
        return self.rate


class PendingMetrics:
    """Loss parts and gradient norms left on the device between host reads (one device sync per read).

    :meth:`record` reads nothing: it keeps the step's values, a (P + 1,) float32 tensor (the P loss
    parts, then the gradient norm), and ORs the step's non-finite loss parts into a (P,) mask, so a
    NaN or inf at any step of the interval is caught, not only at the step that is read.
    """

    def __init__(self, distributed: bool) -> None:
        self.distributed = distributed
        self.names: tuple[str, ...] = ()
        self.latest: torch.Tensor | None = None
        self.nonfinite: torch.Tensor | None = None
        self.first_step = self.last_step = 0

    def record(self, step: int, parts: dict[str, torch.Tensor], grad_norm: torch.Tensor) -> None:
        """Keep optimiser step ``step``'s 0-dim loss ``parts`` and ``grad_norm``, on the device."""
        values = torch.stack([*parts.values(), grad_norm]).float()
        nonfinite = ~torch.isfinite(values[:-1])
        if self.latest is None:
            self.names, self.first_step, self.nonfinite = tuple(parts), step, nonfinite
        else:
            self.nonfinite |= nonfinite
        self.latest, self.last_step = values, step

    def read(self) -> dict[str, float]:
        """The last recorded step's loss parts and ``grad_norm`` on the host, and a new interval.

        One device-to-host copy; under DDP the non-finite mask is max-reduced over the ranks first,
        so that all of them stop together. Empty (no sync) when no step was recorded since the last read.

        Raises:
            FloatingPointError: a loss part was non-finite at some step since the last read.
        """
        if self.latest is None:
            return {}
        flags = self.nonfinite.float()
        if self.distributed:
            torch.distributed.all_reduce(flags, op=torch.distributed.ReduceOp.MAX)
        host = torch.cat([self.latest, flags]).tolist()
        values = dict(zip((*self.names, "grad_norm"), host[: len(self.names) + 1], strict=True))
        bad = [name for name, flag in zip(self.names, host[len(self.names) + 1 :], strict=True) if flag]
        self.latest = self.nonfinite = None
        if bad:
            raise self._non_finite_error(bad, values)
        return values

    def _non_finite_error(self, bad: list[str], values: dict[str, float]) -> FloatingPointError:
        """The error naming the non-finite loss parts ``bad``, the interval's steps and the last step's ``values``."""
        if self.first_step == self.last_step:
            steps = f"step {self.last_step}"
        else:
            steps = f"one of steps {self.first_step}-{self.last_step}"
        return FloatingPointError(
            f"non-finite loss ({', '.join(bad)}) at {steps}; losses are read from the device every log_every "
            "steps and before validation and checkpoints (log every step to find the exact one); last step: "
            + ", ".join(f"{name}={value:.4g}" for name, value in values.items())
        )


def training_batches(
    loader: DataLoader, sampler: ResumableShardedSampler, position: Position
) -> Iterator[dict[str, Any]]:
    """Endless batches from ``position`` on; advances ``position.epoch`` / ``position.sample``."""
    while True:
        sampler.set_position(position.epoch, position.sample)
        for batch in loader:
            position.sample += len(batch["sample_token"])
            yield batch
        position.epoch += 1
        position.sample = 0


class Trainer:
    """One training run of :class:`TrainConfig` in this process (one rank under ``torchrun``)."""

    def __init__(self, cfg: TrainConfig, context: DistributedContext) -> None:
        self.cfg = cfg
        self.context = context
        self.device = context.device
        self.output_dir = Path(cfg.output_dir)
        if context.is_main:
            check_run_folder(cfg)
        resume_state = load_checkpoint(cfg.resume) if cfg.resume else None
        if resume_state:
            check_resumable(cfg, resume_state)
        self.model_config = (
            PolarBEVConfig.from_dict(resume_state["config"]) if resume_state else build_model_config(cfg)
        )
        seed_everything(cfg.seed + context.rank)
        self.train_set, self.val_set, self.label_sets = build_datasets(
            cfg, self.model_config, verbose=cfg.progress and context.is_main
        )
        self.sampler = ResumableShardedSampler(len(self.train_set), context.rank, context.world_size, cfg.seed)
        if len(self.sampler) < cfg.batch_size:
            raise ValueError(
                f"each process gets {len(self.sampler)} training samples, fewer than one batch of {cfg.batch_size}"
            )
        self.loader = DataLoader(
            self.train_set,
            batch_size=cfg.batch_size,
            sampler=self.sampler,
            num_workers=cfg.num_workers,
            collate_fn=_collate(),
            drop_last=True,
            pin_memory=self.device.type == "cuda",
            persistent_workers=cfg.num_workers > 0,  # no new worker processes (and their start-up) every epoch
            worker_init_fn=ignore_interrupts,
            generator=torch.Generator().manual_seed(cfg.seed + context.rank),  # keeps the global RNG untouched
        )
        self.model = PolarBEV(self.model_config, weights_from_checkpoint=resume_state is not None).to(self.device)
        self.criterion = PolarBEVLoss().to(self.device)
        self.accumulate = cfg.accumulation_steps(context.world_size)
        self.step = TrainingStep.for_run(
            self.model, wrap_for_training(self.model, context), self.criterion, cfg, self.accumulate
        )
        self.optimizer, self.scheduler, self.scaler = self.step.optimizer, self.step.scheduler, self.step.scaler
        self.position = Position()
        self.pending = PendingMetrics(context.distributed)
        self.log = MetricsLog(self.output_dir / METRICS_NAME)
        self.last_validation: dict[str, dict[str, float]] = {}
        self.validated_step: int | None = None
        self.saved_step: int | None = None
        self.stop = StopRequest()
        self.stop_signal: str | None = None
        if context.is_main:
            for name in (CHECKPOINT_NAME, METRICS_NAME):
                for stale in remove_stale_temporaries(self.output_dir / name):
                    LOGGER.info("removed %s, left by a save that was killed", stale)
            if not continues_in_place(cfg):
                remove_old_run(self.output_dir)
        if resume_state:
            self._restore(resume_state)

    # -- checkpoints ---------------------------------------------------------------------

    def _restore(self, state: dict[str, Any]) -> None:
        self.model.load_state_dict(state["model"])
        self.criterion.load_state_dict(state["criterion"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        positions = state["positions"]
        if len(positions) != self.context.world_size:
            raise ValueError(
                f"the checkpoint was written by {len(positions)} processes, this run has "
                f"{self.context.world_size}; resume with the same number"
            )
        self.position = Position(state["step"], *positions[self.context.rank])
        restore_rng_state(state["rng"][self.context.rank])
        self.last_validation = state.get("validation", {})
        if self.context.is_main:
            self.log.truncate_after(self.position.step)
        LOGGER.info("resumed from step %d", self.position.step)

    def save(self) -> Path | None:
        """Write ``last.pt`` (rank 0 only; every rank must call, for the state gathering).

        Raises:
            FloatingPointError: a loss since the last read was non-finite; nothing is written, so
                ``last.pt`` stays the last model trained on finite losses.
        """
        self.pending.read()
        position = [self.position.epoch, self.position.sample]
        rng = capture_rng_state()
        positions, rngs = [position], [rng]
        if self.context.distributed:
            positions = [None] * self.context.world_size
            rngs = [None] * self.context.world_size
            torch.distributed.all_gather_object(positions, position)
            torch.distributed.all_gather_object(rngs, rng)
        self.saved_step = self.position.step
        if not self.context.is_main:
            return None
        return save_checkpoint(
            self.output_dir / CHECKPOINT_NAME,
            {
                "config": self.model_config.to_dict(),
                "train": self.cfg.to_dict(),
                "model": self.model.state_dict(),
                "criterion": self.criterion.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict(),
                "step": self.position.step,
                "positions": positions,
                "rng": rngs,
                "validation": self.last_validation,
            },
        )

    # -- steps -------------------------------------------------------------------------

    def optimiser_step(self, batches: Iterator[dict[str, Any]]) -> None:
        """One :class:`TrainingStep` on the next ``accumulate`` batches, with no host sync.

        The loss components (means over the micro-batches) and the gradient norm go to
        :attr:`pending`, still on the device; :meth:`PendingMetrics.read` checks and reads them.
        """
        means, grad_norm = self.step(batches)
        self.position.step += 1
        self.pending.record(self.position.step, means, grad_norm)

    def validate(self) -> dict[str, dict[str, float]] | None:
        """Score the model on the validation split, once the pending losses are read and found finite.

        Returns None, and records nothing, when Ctrl-C cut the pass short (one process; under DDP
        the ranks pool their counters, so every rank finishes the pass).
        """
        self.pending.read()
        batches = evaluation_batches(self.val_set, self.context, self.cfg.batch_size, self.cfg.num_workers)
        if not self.context.distributed:
            batches = itertools.takewhile(lambda _: not self.stop.requested, batches)
        progress = self.cfg.progress and self.context.is_main
        try:
            results = evaluate(self.model, batches, self.label_sets, self.device, self.cfg.precision, progress=progress)
        except InputValueError:
            if self.stop.requested and not self.context.distributed:
                return None  # cut short before its first batch: no samples scored
            raise
        if self.stop.requested and not self.context.distributed:
            return None
        self.last_validation, self.validated_step = results, self.position.step
        self._log({"step": self.position.step, **_flatten(results)})
        return results

    def stop_agreed(self, now: bool = False) -> bool:
        """Whether SIGINT or SIGTERM asked this run to stop now, after the step just done; sets
        :attr:`stop_signal` to the signal's name.

        One process: the flag, every step. Under DDP all ranks must stop at the same step, and with
        the same exit status, so the signal numbers (0: none) are max-reduced, at log steps only (a
        collective costs a device sync), or ``now`` (every rank must pass it at the same point): a
        run under ``torchrun`` stops within ``log_every`` steps of the signal, every rank naming
        SIGTERM if any rank got it.
        """
        if not self.context.distributed:
            self.stop_signal = self.stop.signal
            return self.stop_signal is not None
        if not now and self.position.step % self.cfg.log_every:
            return False
        local = signal.Signals[self.stop.signal] if self.stop.signal else 0
        agreed = max_over_ranks(local, self.device)
        self.stop_signal = signal.Signals(agreed).name if agreed else None
        return self.stop_signal is not None

    def run(self) -> dict[str, Any]:
        """Train up to ``cfg.steps``, logging, validating and saving on their intervals; see :func:`train`.

        Steps queue their work without waiting for the device: losses and gradient norms are read
        (and checked for NaN/inf) every ``log_every`` steps, before validation and checkpoints,
        and at the end, so a non-finite loss stops the run with ``FloatingPointError`` within
        ``log_every`` steps and is never saved.

        Ctrl-C (SIGINT) or SIGTERM lets the step in flight finish, skips the validation due (or cuts
        one in progress short, unrecorded, the final one too), saves the checkpoint and returns with
        ``stopped`` = "interrupted" and ``stop_signal`` naming the signal; resuming from that
        checkpoint continues exactly. Further signals while finishing, saving or plotting are noted
        and ignored.

        Raises:
            DiskFullError: a checkpoint, metrics row or plot could not be written for want of space;
                the previous checkpoint is intact and the message says how to resume from it.
        """
        cfg = self.cfg
        batches = training_batches(self.loader, self.sampler, self.position)
        progress = tqdm(
            total=cfg.steps,
            initial=self.position.step,
            desc="train",
            disable=not (cfg.progress and self.context.is_main),
        )
        throughput = Throughput(cfg.batch_size * self.accumulate * self.context.world_size, self.position.step)
        if self.device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(self.device)
        started = time.monotonic()
        stopped = "finished"
        with self.stop, self._resumable_on_full_disk():
            while self.position.step < cfg.steps:
                if cfg.max_minutes is not None and time.monotonic() - started > 60 * cfg.max_minutes:
                    stopped = "time limit"
                    break
                self.optimiser_step(batches)
                step = self.position.step
                progress.update(1)
                if step % cfg.log_every == 0 or step == cfg.steps:
                    self._log_training(progress, throughput, started)
                if self.stop_agreed():
                    stopped = "interrupted"
                    break
                if step % cfg.val_every == 0 or step == cfg.steps:
                    self.validate()
                if self.stop_agreed():
                    stopped = "interrupted"
                    break
                if step % cfg.checkpoint_every == 0:
                    self.save()
            progress.close()
            if stopped != "interrupted" and self.validated_step != self.position.step:
                self.validate()
            if stopped != "interrupted" and self.stop_agreed(now=True):
                stopped = "interrupted"  # during the final validation, which is then cut short and unrecorded
            if self.saved_step != self.position.step:
                self.save()
            checkpoint = self.output_dir / CHECKPOINT_NAME if self.context.is_main else None
            if stopped == "interrupted" and self.context.is_main:
                step, name = self.position.step, self.stop_signal
                LOGGER.warning("%s: stopped after step %d; saved %s (continue: --resume)", name, step, checkpoint)
            plot = self._plot()  # a signal now only prints its note: the run is saved and about to return
        return {
            "step": self.position.step,
            "stopped": stopped,
            "stop_signal": self.stop_signal if stopped == "interrupted" else None,
            "elapsed_s": time.monotonic() - started,
            "peak_memory_per_sample_mib": self.peak_memory_per_sample_mib(),
            "compiled": self.step.compiled,
            "validation": self.last_validation,
            "checkpoint": str(checkpoint) if checkpoint else None,
            "log": str(self.log.path),
            "plot": str(plot) if plot else None,
        }

    @contextlib.contextmanager
    def _resumable_on_full_disk(self) -> Iterator[None]:
        """Within the block, a :class:`DiskFullError` (a save, a metrics row, the plot) is raised again
        with the step the run stopped after and how to continue it from the checkpoint left intact."""
        try:
            yield
        except DiskFullError as error:
            checkpoint = self.output_dir / CHECKPOINT_NAME
            if checkpoint.is_file():
                note = f"continue from the checkpoint saved before with --resume {checkpoint} once space is freed"
            else:
                note = "no checkpoint of the run was saved"
            error.args = (f"{error}; training stopped after step {self.position.step}: {note}",)
            raise

    def peak_memory_per_sample_mib(self) -> float | None:
        """The most GPU memory allocated so far in :meth:`run` (weights, optimiser state, activations
        and validation) over the samples of one forward pass (``batch_size``), in MiB; None off CUDA."""
        if self.device.type != "cuda":
            return None
        return torch.cuda.max_memory_allocated(self.device) / 2**20 / self.cfg.batch_size

    def _log_training(self, progress: tqdm, throughput: Throughput, started: float) -> None:
        """Read the pending losses (one device sync) and log the current step's row.

        The row holds this step's loss parts (means over its micro-batches, as the criterion
        weighs them), ``grad_norm`` (before clipping) and ``lr``, not means over the log interval;
        ``samples_per_s`` averages over the recent intervals, ``elapsed_s`` is the run's wall time.
        """
        parts = self.pending.read()
        rate = throughput.update(self.position.step)
        progress.set_postfix(loss=f"{parts['total']:.3f}", samples_per_s=f"{rate:.1f}")
        elapsed = time.monotonic() - started
        lr = self.scheduler.get_last_lr()[0]
        self._log({"step": self.position.step, "samples_per_s": rate, "elapsed_s": elapsed, **parts, "lr": lr})

    def _log(self, row: dict[str, Any]) -> None:
        if self.context.is_main:
            self.log.write(row)

    def _plot(self) -> Path | None:
        """Draw ``training_curves.png`` from the metrics log (rank 0); None elsewhere, and when nothing
        was logged yet (a run stopped before its first log step)."""
        if not self.context.is_main:
            return None
        from polarbev.viz import plot_training_curves

        rows = self.log.rows()
        logged = {key for row in rows for key in row}
        keys = [key for key in PLOTTED_TRAINING_KEYS if key in logged]
        keys += sorted(key for key in logged if key.startswith("val/") and key.endswith(("/iou", "/pq")))
        if not keys:
            return None
        return Path(plot_training_curves(rows, self.output_dir / PLOT_NAME, keys=keys))


TRAINING_STATE = ("train", "criterion", "optimizer", "scheduler", "scaler", "positions", "rng")
"""Checkpoint fields a resume needs besides the model (a slim, weights-only checkpoint lacks them)."""


def check_resumable(cfg: TrainConfig, state: dict[str, Any]) -> None:
    """Raise ``ValueError`` if the checkpoint ``state`` cannot continue the run ``cfg``: it lacks the
    training state, or ``cfg`` differs from the run that wrote it in a :data:`RESUME_FIXED_FIELDS` field
    (every such field is named)."""
    missing = [key for key in TRAINING_STATE if key not in state]
    if missing:
        raise ValueError(f"{cfg.resume} cannot be resumed: it lacks the training state {missing} (weights only?)")
    checkpoint_train, current = state["train"], cfg.to_dict()
    changed = [name for name in RESUME_FIXED_FIELDS if checkpoint_train.get(name, current[name]) != current[name]]
    if changed:
        was = ", ".join(f"{name}={checkpoint_train[name]!r}" for name in changed)
        now = ", ".join(f"{name}={current[name]!r}" for name in changed)
        raise ValueError(f"{cfg.resume}: the checkpoint's run used {was}; this run has {now}, so it would not continue")


def _flatten(results: dict[str, dict[str, float]]) -> dict[str, float]:
    """``{"setting2/mask": {"iou": ...}}`` -> ``{"val/setting2/mask/iou": ...}`` (finite values only)."""
    return {
        f"val/{name}/{key}": value
        for name, scores in results.items()
        for key, value in scores.items()
        if isinstance(value, float) and math.isfinite(value)
    }


def _collate():
    from polarbev.data import collate

    return collate


def lock_output_folder(stack: contextlib.ExitStack, output_dir: Path) -> None:
    """Take the lock of a run's output folder, without waiting, until ``stack`` closes.

    Raises:
        LockedError: another run writes ``output_dir`` now.
    """
    try:
        stack.enter_context(file_lock(output_dir / LOCK_NAME, wait=False))
    except LockedError as error:
        message = f"{output_dir} is in use by another training run ({error}); choose another --output-dir"
        raise LockedError(message) from None


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) one run; under ``torchrun`` every process calls this.

    A new run into a folder that holds a run is refused (:func:`polarbev.training.run_folder.check_run_folder`;
    again under the folder's lock, by :class:`Trainer`), unless ``cfg.overwrite``.

    Returns the final step, why it stopped ("finished" / "time limit" / "interrupted") and, when a signal
    stopped it, ``stop_signal`` ("SIGINT" / "SIGTERM"; else None), the validation scores,
    the peak GPU memory per sample (:meth:`Trainer.peak_memory_per_sample_mib`), whether the step was
    ``compiled`` (:class:`polarbev.training.step.TrainingStep`), and the paths of the
    checkpoint, metrics log and curve plot (None on ranks > 0).
    """
    context = init_distributed(cfg.device)
    try:
        with contextlib.ExitStack() as stack:
            if context.is_main:
                check_run_folder(cfg)  # before the lock file is made: a refused run touches nothing
                lock_output_folder(stack, Path(cfg.output_dir))
            return Trainer(cfg, context).run()
    finally:
        if context.distributed:
            shutdown_distributed()
