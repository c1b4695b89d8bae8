"""``polarbev export``: ONNX (reference path, dynamic batch) and ``torch.export`` of a model, with an
onnxruntime-vs-PyTorch check; or, with ``--aoti``, the AOTInductor package of its inference engine,
checked against the eager float32 model."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import torch

from polarbev.atomic import atomic_path
from polarbev.config import PRESETS, preset
from polarbev.devices import pick_device
from polarbev.options import INPUT_PATH, OUTPUT_PATH, DeviceOption, Number
from polarbev.runtime import set_backend

LOGGER = logging.getLogger(__name__)

CHECK_ATOL = 1e-3
"""Largest accepted max-abs difference between onnxruntime and PyTorch outputs (fp32)."""
CHECK_MIN_IOU = 0.99
"""Smallest accepted IoU between the onnxruntime (or the package's) and PyTorch segmentation argmax maps."""
PACKAGE_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32}
"""``--dtype``: the engine dtypes a package is built in."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from polarbev.export import DEFAULT_OPSET, MIN_OPSET, supported_opsets

    opsets = supported_opsets("dynamo")  # the wider range; export_onnx refuses the newest ones for torchscript
    opset = Number(int, low=opsets.start, high=opsets.stop - 1)

    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--checkpoint", type=INPUT_PATH, help="a checkpoint written by `polarbev train` (default: a fresh model)"
    )
    source.add_argument(
        "--preset", default="default", choices=sorted(PRESETS), help="config of a fresh model (default: %(default)s)"
    )
    parser.add_argument(
        "--output", type=OUTPUT_PATH, default="polarbev.onnx", help="ONNX file to write (default: %(default)s)"
    )
    parser.add_argument(
        "--exporter", default="dynamo", choices=("dynamo", "torchscript"), help="ONNX exporter (default: %(default)s)"
    )
    parser.add_argument(
        "--opset",
        type=opset,
        default=DEFAULT_OPSET,
        help=f"ONNX opset, {opset.low}..{opset.high} (GridSample needs {MIN_OPSET}; the torchscript exporter "
        f"stops at {supported_opsets('torchscript').stop - 1}) (default: %(default)s)",
    )
    parser.add_argument(
        "--torch-export",
        type=OUTPUT_PATH,
        metavar="PT2",
        help="also write a torch.export program (.pt2) here (default: none)",
    )
    parser.add_argument(
        "--device",
        type=DeviceOption(),
        help="device of the torch.export trace (cuda: fused ops as custom ops) or of the --aoti package: auto, "
        "cpu, cuda or cuda:N (default: cpu for the trace, auto for --aoti)",
    )
    parser.add_argument("--no-check", action="store_true", help="skip the comparison with PyTorch")
    package = parser.add_argument_group("AOTInductor package of the inference engine (instead of ONNX)")
    package.add_argument(
        "--aoti",
        type=OUTPUT_PATH,
        metavar="PT2",
        help="write the compiled engine for one input shape here (.pt2; load it with polarbev.inference.load_package "
        "or torch::inductor::AOTIModelPackageLoader); ONNX is not written",
    )
    package.add_argument(
        "--dtype",
        choices=sorted(PACKAGE_DTYPES),
        help="the engine's dtype (default: float16 on a GPU, float32 on the CPU)",
    )
    package.add_argument(
        "--batch", type=Number(int, low=1), default=1, help="the batch size B the package takes (default: %(default)s)"
    )
    package.add_argument(
        "--max-autotune", action="store_true", help="let inductor time alternative kernels (a longer build)"
    )


def stage(text: str) -> None:
    """Announce a slow stage (seconds to minutes) before it starts."""
    print(f"{text} ...", flush=True)


def _load_or_build(args: argparse.Namespace):
    """The model of ``--checkpoint``, or a fresh one of ``--preset``, in eval mode on the CPU."""
    if args.checkpoint:
        from polarbev.training import load_model

        stage(f"loading {args.checkpoint}")
        return load_model(args.checkpoint)
    from polarbev.model import PolarBEV

    stage(f"building a fresh {args.preset} model")
    return PolarBEV(preset(args.preset)).eval()


def run_package(args: argparse.Namespace) -> int:
    """``--aoti``: build, write and check the AOTInductor package."""
    device = pick_device(args.device or "auto")
    from polarbev.export import example_inputs
    from polarbev.inference import agreement, load_package, package_engine
    from polarbev.inference.agreement import describe

    model = _load_or_build(args).to(device)
    images, lidar2img = example_inputs(model.config, batch=args.batch, device=device, seed=1)
    pixels = ((images * 0.25 + 0.5).clamp(0, 1) * 255).to(torch.uint8)  # a spread of pixel values
    dtype = PACKAGE_DTYPES[args.dtype] if args.dtype else None
    stage(f"building the AOTInductor package on {device} (minutes: the export, inductor, the C++ build)")
    spec = package_engine(model, pixels, lidar2img, args.aoti, dtype=dtype, max_autotune=args.max_autotune)
    print(f"wrote {args.aoti}: {spec.dtype} engine on {spec.device} for images {spec.images} uint8")
    if args.no_check:
        return 0
    stage("checking the package against the eager float32 model")
    with torch.inference_mode(), set_backend("reference"):
        reference = model.float()(pixels, lidar2img)
    scores = agreement(reference, load_package(args.aoti)(pixels, lidar2img))
    print("package vs eager float32: " + describe(scores))
    if scores["vehicle_iou"] is not None and scores["vehicle_iou"] < CHECK_MIN_IOU:
        print(f"check FAILED: need a vehicle IoU >= {CHECK_MIN_IOU}")
        return 1
    return 0


def run(args: argparse.Namespace) -> int:
    if args.aoti:
        return run_package(args)
    device = pick_device(args.device or "cpu")
    stage("importing the exporters")
    from polarbev import export as exporters
    from polarbev.inference.agreement import describe

    model = _load_or_build(args)
    stage(f"exporting ONNX ({args.exporter} exporter, opset {args.opset}) to {args.output}")
    path = exporters.export_onnx(model, args.output, opset=args.opset, exporter=args.exporter)
    print(f"wrote {path} (opset {args.opset}, {args.exporter} exporter), inputs {exporters.input_shapes(model.config)}")
    status = 0
    if not args.no_check:
        stage("checking onnxruntime against PyTorch (batch 3)")
        report = exporters.compare_onnx(
            model, exporters.OnnxPolarBEV(path), *exporters.example_inputs(model.config, batch=3, seed=1)
        )
        worst = max(value for key, value in report.items() if key.startswith("max_abs_"))
        print("onnxruntime vs PyTorch (batch 3): " + describe(report, digits=3))
        iou = report["segmentation_iou"]  # None: PyTorch finds no vehicle, the logit differences alone decide
        if worst > CHECK_ATOL or (iou is not None and iou < CHECK_MIN_IOU):
            print(f"check FAILED: need max abs difference <= {CHECK_ATOL} and IoU >= {CHECK_MIN_IOU}")
            status = 1
    if args.torch_export:
        stage(f"tracing torch.export on {device}")
        program = exporters.export_program(model.to(device), exporters.example_inputs(model.config, device=device))
        with atomic_path(args.torch_export) as written:
            torch.export.save(program, written)
        ops = sorted(exporters.custom_ops_in(program)) or "none (reference path)"
        print(f"wrote {Path(args.torch_export)} (torch.export on {device}; polarbev custom ops: {ops})")
    return status
