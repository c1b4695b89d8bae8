"""The training step of ``polarbev train``: accumulated forward/backward passes, clipping, AdamW, schedule.

:class:`TrainingStep` is the one step function that :class:`polarbev.training.Trainer` runs and that
``polarbev bench`` times. With ``compile``, the model's forward and the loss each run through
``torch.compile`` (the model's with ``fullgraph=True`` in one process, so that no graph break sits
on the hot path); the fused ops' registered autograd formulas give the compiled graph its backward.
The optimiser is AdamW, fused into one kernel per parameter group on CUDA.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from typing import Any

import torch
from torch import nn

from polarbev.inference.compile_cache import tagged
from polarbev.training.config import TrainConfig
from polarbev.training.evaluation import autocast, move_batch
from polarbev.training.optim import build_optimizer, build_scheduler

LOGGER = logging.getLogger(__name__)

LABEL_SET = "train"
"""The label set of a batch's ``targets`` that the loss reads."""
CUDA_COMPILE_BACKEND = "inductor"
CPU_COMPILE_BACKEND = "aot_eager"
"""``torch.compile`` backends by device: inductor (generated Triton kernels) on CUDA; on the CPU
AOTAutograd without code generation, so a CPU run compiles for checking only, not for speed.
Inductor's CPU backward of this model aborts the process ("double free or corruption") with
torch 2.13: its multi-threaded vectorised C++ for an ``index_add`` along the last dimension of a
channels-last gradient (the backward of the decoder's angular resize, an ``index_select``) writes
past its buffer (pytorch/pytorch#191837); six lines of plain torch reproduce it."""
COMPILE_TIME = {"cuda": "1-3 minutes", "cpu": "under a minute"}
"""About how long the first compiled step takes, by device type, as the log announces it."""

Batch = dict[str, Any]


def compile_by_default(device: torch.device) -> bool:
    """Whether a run that does not choose compiles its step: on CUDA (inductor's GPU kernels), not on the CPU."""
    return device.type == "cuda"


def compile_backend(device: torch.device) -> str:
    """The ``torch.compile`` backend of the step on ``device`` (:data:`CUDA_COMPILE_BACKEND`, else
    :data:`CPU_COMPILE_BACKEND`)."""
    return CUDA_COMPILE_BACKEND if device.type == "cuda" else CPU_COMPILE_BACKEND


class TrainingStep:
    """One optimiser step per call over ``accumulate`` micro-batches, with no host sync.

    Args:
        model: the model to train (the one whose weights are saved).
        wrapped: what the forward runs: ``model`` itself, or its DDP wrapper.
        criterion: :class:`polarbev.losses.PolarBEVLoss` (it holds learnt uncertainty weights).
        optimizer, scheduler, scaler: stepped once per call (the scaler only scales under fp16).
        accumulate: forward/backward passes per optimiser step.
        precision: ``fp32``, ``bf16`` or ``fp16`` (autocast).
        grad_clip: the largest gradient norm over the model's and the loss's parameters.
        compile: run the forward and the loss through ``torch.compile`` (:func:`compile_backend`).
    """

    def __init__(
        self,
        model: nn.Module,
        wrapped: nn.Module,
        criterion: nn.Module,
        optimizer: torch.optim.Optimizer,
        scheduler: torch.optim.lr_scheduler.LRScheduler,
        scaler: torch.amp.GradScaler,
        accumulate: int,
        precision: str,
        grad_clip: float,
        compile: bool,
    ) -> None:
        self.model, self.wrapped, self.criterion = model, wrapped, criterion
        self.optimizer, self.scheduler, self.scaler = optimizer, scheduler, scaler
        self.accumulate, self.precision, self.grad_clip = accumulate, precision, grad_clip
        self.device = next(model.parameters()).device
        self.parameters = [*wrapped.parameters(), *criterion.parameters()]
        self.distributed = wrapped is not model
        self.compiled = compile
        self.steps_done = 0
        self.forward: Callable[..., dict[str, Any]] = wrapped
        self.loss: Callable[..., tuple[torch.Tensor, dict[str, torch.Tensor]]] = criterion
        if compile:
            backend = compile_backend(self.device)
            # DDP splits the graph at its gradient buckets (so that all-reduces overlap the backward)
            # tagged: PyTorch's caches never serve a compile of an older polarbev's kernels
            self.forward = tagged(torch.compile(wrapped, backend=backend, fullgraph=not self.distributed))
            self.loss = tagged(torch.compile(criterion, backend=backend, fullgraph=True))

    @classmethod
    def for_run(
        cls, model: nn.Module, wrapped: nn.Module, criterion: nn.Module, cfg: TrainConfig, accumulate: int
    ) -> TrainingStep:
        """The step of the run ``cfg``: AdamW (:func:`~polarbev.training.optim.build_optimizer`), the one-cycle
        schedule over ``cfg.steps``, a gradient scaler under fp16, compiled as ``cfg.compile`` says (None:
        :func:`compile_by_default`)."""
        device = next(model.parameters()).device
        parameters = [*wrapped.parameters(), *criterion.parameters()]
        optimizer = build_optimizer(parameters, cfg.weight_decay, fused=device.type == "cuda")
        compile = compile_by_default(device) if cfg.compile is None else cfg.compile
        return cls(
            model,
            wrapped,
            criterion,
            optimizer,
            build_scheduler(optimizer, cfg.max_lr, cfg.steps),
            torch.amp.GradScaler(device.type, enabled=cfg.precision == "fp16"),
            accumulate,
            cfg.precision,
            cfg.grad_clip,
            compile,
        )

    def __call__(self, batches: Iterator[Batch]) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """Forward/backward the next ``accumulate`` batches of ``batches`` (moved to the device here),
        clip, step the optimiser, the scaler and the schedule.

        Returns the loss parts (0-dim means over the micro-batches, as the criterion weighs them) and
        the gradient norm before clipping, all still on the device (nothing is read).
        """
        if self.compiled and self.steps_done == 0:
            LOGGER.info(
                "compiling the training step (torch.compile, %s backend): the first step takes about %s",
                compile_backend(self.device),
                COMPILE_TIME.get(self.device.type, "a few minutes"),
            )
        self.optimizer.zero_grad(set_to_none=True)
        means: dict[str, torch.Tensor] = {}
        for micro in range(self.accumulate):
            batch = move_batch(next(batches), self.device)
            last = micro == self.accumulate - 1
            sync = contextlib.nullcontext() if last or not self.distributed else self.wrapped.no_sync()
            with sync:
                with autocast(self.device, self.precision):
                    outputs = self.forward(batch["images"], batch["lidar2img"])
                loss, parts = self.loss(outputs, batch["targets"][LABEL_SET])
                self.scaler.scale(loss / self.accumulate).backward()
            for name, value in parts.items():
                means[name] = means.get(name, 0.0) + value.detach() / self.accumulate
        self.scaler.unscale_(self.optimizer)
        grad_norm = torch.nn.utils.clip_grad_norm_(self.parameters, self.grad_clip)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.steps_done += 1
        return means, grad_norm
