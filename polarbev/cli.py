"""The ``polarbev`` command line: one sub-command per job around the model.

Each sub-command lives in its own module, imported only when it runs, which defines
``add_arguments(parser: argparse.ArgumentParser) -> None`` and
``run(args: argparse.Namespace) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "params": ("polarbev.model.summary", "print the parameter count of a preset, part by part"),
    "synthetic": ("polarbev.data.command", "write a synthetic nuScenes-format dataset"),
    "train": ("polarbev.training.train_command", "train on a nuScenes-format dataset (torchrun for several GPUs)"),
    "eval": ("polarbev.training.eval_command", "score a checkpoint: IoU and PQ/SQ/RQ, the paper's table rows"),
    "export": ("polarbev.export_command", "export a model to ONNX (reference path) and torch.export, checked"),
    "demo": ("polarbev.demo", "train briefly on synthetic data (or load a checkpoint) and draw the paper's figure"),
}
"""Sub-command name -> (module, one-line help)."""


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    """The full parser; only the ``selected`` sub-command's module is imported (others keep
    their help line but no options), so ``polarbev train`` never imports the exporter."""
    parser = argparse.ArgumentParser(prog="polarbev", description="PolarBEV: camera-only BEV perception.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sub = subparsers.add_parser(name, help=help_text, description=help_text)
        sub.set_defaults(_module=module_name)
        if name == selected:
            importlib.import_module(module_name).add_arguments(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    selected = next((word for word in argv if word in COMMANDS), None)
    args = build_parser(selected).parse_args(argv)
    return int(importlib.import_module(args._module).run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
