"""Parameter count of a model, part by part (the ``polarbev params`` command)."""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace

from torch import nn

from polarbev.config import PRESETS, preset, with_iterations
from polarbev.model.polarbev import PolarBEV
from polarbev.options import POSITIVE_INT


def parameter_breakdown(model: nn.Module) -> dict[str, int]:
    """Trainable parameters of each top-level child of ``model`` and their ``total``."""
    parts = {
        name: sum(p.numel() for p in child.parameters() if p.requires_grad) for name, child in model.named_children()
    }
    parts["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return parts


def format_breakdown(parts: dict[str, int]) -> str:
    """A two-column table of parameter counts in millions."""
    width = max(len(name) for name in parts)
    return "\n".join(f"{name:<{width}}  {count / 1e6:8.3f} M" for name, count in parts.items())


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--preset", default="default", choices=sorted(PRESETS), help="configuration preset (default: %(default)s)"
    )
    parser.add_argument(
        "--iterations",
        type=POSITIVE_INT,
        default=None,
        help="override the number of iterations T (default: the preset's)",
    )
    parser.add_argument(
        "--cameras", type=POSITIVE_INT, default=None, help="override the number of cameras (default: the preset's)"
    )


def run(args: argparse.Namespace) -> int:
    logging.getLogger("polarbev.model.image_encoder").setLevel(logging.ERROR)
    config = preset(args.preset)
    if args.iterations is not None:
        config = with_iterations(config, args.iterations)
    if args.cameras is not None:
        config = replace(config, model=replace(config.model, num_cameras=args.cameras))
    transform = "depth-based" if config.model.view_transform == "depth" else f"T = {config.model.num_iterations}"
    print(f"preset {args.preset}: {transform}, grid {config.grid.kind} {config.query_shape}")
    print(format_breakdown(parameter_breakdown(PolarBEV(config))))
    return 0
