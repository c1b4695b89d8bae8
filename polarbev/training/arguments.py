"""Command-line arguments shared by ``polarbev train`` and ``polarbev eval``, and config overrides."""

from __future__ import annotations

import argparse
import ast
from typing import Any


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder (real or synthetic)")
    parser.add_argument("--version", default="v1.0-trainval", help="dataset version folder, e.g. v1.0-mini")
    parser.add_argument("--batch-size", type=int, default=2, help="samples per process and forward pass")
    parser.add_argument("--workers", type=int, default=4, help="DataLoader worker processes")
    parser.add_argument("--precision", choices=("fp32", "bf16", "fp16"), default="fp32", help="autocast precision")
    parser.add_argument("--device", default="auto", help="auto (this rank's GPU, else CPU), cpu, cuda, cuda:1, ...")


def parse_value(text: str) -> Any:
    """A Python literal (number, bool, None, tuple, list) or, failing that, the string itself."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def parse_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """``["model.num_iterations=3", "grid.num_angular=200"]`` -> ``{"model": {...}, "grid": {...}}``."""
    overrides: dict[str, dict[str, Any]] = {}
    for item in items:
        key, separator, value = item.partition("=")
        section, dot, name = key.partition(".")
        if not separator or not dot or not name:
            raise SystemExit(f"--set expects SECTION.FIELD=VALUE (e.g. model.num_iterations=3), got {item!r}")
        overrides.setdefault(section, {})[name] = parse_value(value)
    return overrides
