"""``polarbev train``: train on a nuScenes-format dataset (``torchrun`` for several GPUs)."""

from __future__ import annotations

import argparse
import json
import logging

from polarbev.config import PRESETS
from polarbev.training.arguments import add_data_arguments, parse_overrides
from polarbev.training.config import TrainConfig
from polarbev.training.evaluation import format_results
from polarbev.training.loop import train


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data_arguments(parser)
    parser.add_argument("--output-dir", required=True, help="checkpoints, metrics.jsonl and training_curves.png")
    parser.add_argument("--train-split", default="train")
    parser.add_argument("--val-split", default="val")
    parser.add_argument("--preset", default="default", choices=sorted(PRESETS), help="model configuration preset")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a preset field, e.g. --set model.num_iterations=3 (repeatable)",
    )
    parser.add_argument(
        "--visibility",
        choices=("mask", "keep", "ignore"),
        default="mask",
        help="training labels: drop (mask), keep, or ignore vehicles of visibility 1",
    )
    parser.add_argument("--steps", type=int, default=30_000, help="optimiser steps")
    parser.add_argument(
        "--global-batch",
        type=int,
        default=16,
        help="samples per optimiser step over all processes (gradient accumulation); 0 = no accumulation",
    )
    parser.add_argument("--max-lr", type=float, default=4e-3)
    parser.add_argument("--weight-decay", type=float, default=1e-7)
    parser.add_argument("--grad-clip", type=float, default=5.0)
    parser.add_argument("--log-every", type=int, default=10)
    parser.add_argument("--val-every", type=int, default=1000)
    parser.add_argument("--checkpoint-every", type=int, default=1000)
    parser.add_argument("--max-val-samples", type=int, default=None, help="validate on the first N samples only")
    parser.add_argument("--max-minutes", type=float, default=None, help="stop and save after this wall time")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--resume", default=None, help="checkpoint to continue from exactly")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        dataroot=args.dataroot,
        output_dir=args.output_dir,
        version=args.version,
        train_split=args.train_split,
        val_split=args.val_split,
        preset=args.preset,
        overrides=parse_overrides(args.overrides),
        visibility=args.visibility,
        steps=args.steps,
        batch_size=args.batch_size,
        global_batch=args.global_batch or None,
        max_lr=args.max_lr,
        weight_decay=args.weight_decay,
        grad_clip=args.grad_clip,
        precision=args.precision,
        num_workers=args.workers,
        log_every=args.log_every,
        val_every=args.val_every,
        checkpoint_every=args.checkpoint_every,
        max_minutes=args.max_minutes,
        max_val_samples=args.max_val_samples,
        seed=args.seed,
        resume=args.resume,
        device=args.device,
        progress=not args.no_progress,
    )


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        result = train(config_from_args(args))
    except KeyboardInterrupt:
        return 130
    if result["checkpoint"]:
        print(format_results(result["validation"]))
        print(json.dumps({key: value for key, value in result.items() if key != "validation"}, indent=2))
    return 0
