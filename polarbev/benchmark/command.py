"""``polarbev bench``: end-to-end frame rate, throughput, stage times, the engine's agreement with
the eager model, the training-step rate and a CPU section, in one run, one table and one JSON."""

from __future__ import annotations

import argparse
import logging
import sys

import torch

from polarbev.benchmark import suite
from polarbev.benchmark.environment import environment
from polarbev.benchmark.report import markdown, write_results
from polarbev.demo import pick_device
from polarbev.options import OUTPUT_PATH, DeviceOption


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=OUTPUT_PATH, metavar="PATH", help="write every figure here as JSON (atomically)")
    parser.add_argument("--markdown", type=OUTPUT_PATH, metavar="PATH", help="also write the printed table here")
    parser.add_argument(
        "--device",
        type=DeviceOption(),
        default="auto",
        help="auto (CUDA when available), cuda, cuda:1 or cpu (default: %(default)s)",
    )
    parser.add_argument(
        "--quick", action="store_true", help="only 224x480 T=2 at batch 1 (and the tiny preset on the CPU)"
    )
    parser.add_argument(
        "--compile", action="store_true", help="also time the engine through torch.compile (both sizes, T=2)"
    )
    parser.add_argument("--no-training", action="store_true", help="skip the training-step rate")
    parser.add_argument("--no-cpu", action="store_true", help="skip the CPU section")
    parser.add_argument(
        "--cache-dir",
        type=OUTPUT_PATH,
        help="where the synthetic dataset of the training rate goes (default: the polarbev cache)",
    )


def run(args: argparse.Namespace) -> int:
    logging.getLogger("polarbev").setLevel(logging.ERROR)  # random-init warnings of the benchmarked models
    device = pick_device(args.device)
    torch.backends.cudnn.benchmark = True
    results: dict = {"environment": environment(device)}

    def record(key: str, value: object) -> None:  # written after each section, so a cut-short run keeps its part
        results[key] = value
        write_results(results, args.json, args.markdown)

    if device.type == "cuda":  # the targets' figures first, so that a run cut short still has them
        record("fps", suite.fps_rows(device, quick=args.quick))
        record("agreement", suite.agreement_rows(device, args.cache_dir))
        record("stages", suite.stage_breakdown(device))
        record("profile", suite.kernel_profile(device))
        if not args.quick:
            record("throughput", suite.throughput_rows(device))
        if not args.no_training:
            record("training", suite.training_rows(device, args.cache_dir, quick=args.quick))
    if not args.no_cpu or device.type == "cpu":
        record("cpu", suite.cpu_rows(quick=args.quick))
    if args.compile and device.type == "cuda":
        record("compiled", suite.compiled_rows(device))
    sys.stdout.write(markdown(results))
    return 0
