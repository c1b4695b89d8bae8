"""``polarbev data-bench DATAROOT``: samples per second of the training data pipeline and where a
sample's time goes (image loading, each label set's rasterisation, the rest)."""

from __future__ import annotations

import argparse
import json

from polarbev.config import SETTING1, SETTING2, ImageConfig
from polarbev.options import INPUT_PATH, NON_NEGATIVE_INT, OUTPUT_PATH, POSITIVE_INT
from polarbev.runtime import available_cpus

LABEL_SETS = {"setting2 mask": (SETTING2, "mask"), "setting1 keep": (SETTING1, "keep")}
"""The label sets timed: the trainer's (setting 2, invisible vehicles masked) and the evaluation's
second grid (setting 1, all vehicles)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "root", type=INPUT_PATH, help="a nuScenes-format dataroot (e.g. written by `polarbev synthetic`)"
    )
    parser.add_argument("--version", default="v1.0-mini", help="dataset version folder (default: %(default)s)")
    parser.add_argument("--split", default="train", help="split to read (default: %(default)s)")
    parser.add_argument(
        "--workers",
        type=NON_NEGATIVE_INT,
        default=available_cpus(),
        help="loader processes (default: %(default)s, the cores)",
    )
    parser.add_argument("--batch-size", type=POSITIVE_INT, default=8, help="samples per batch (default: %(default)s)")
    parser.add_argument(
        "--batches", type=POSITIVE_INT, default=4, help="batches timed after one warm-up (default: %(default)s)"
    )
    parser.add_argument(
        "--samples", type=POSITIVE_INT, default=8, help="samples timed part by part (default: %(default)s)"
    )
    parser.add_argument(
        "--json", type=OUTPUT_PATH, metavar="PATH", help="also write the report here as JSON (atomically)"
    )


def run(args: argparse.Namespace) -> int:
    from polarbev.atomic import atomic_write_text
    from polarbev.data import NuScenesBEV
    from polarbev.data.throughput import pipeline_report

    dataset = NuScenesBEV(args.root, args.version, args.split, image=ImageConfig(), label_sets=LABEL_SETS)
    report = pipeline_report(dataset, args.workers, args.batch_size, args.batches, args.samples)
    print(f"{report['samples']} samples in {args.root} ({args.version}, {args.split}); ms per sample in one process:")
    for part, ms in report["ms_per_sample"].items():
        print(f"  {part:<22} {ms:8.1f}")
    rate = report["loader"]
    print(
        f"loader, {args.workers} workers, batch {args.batch_size}: {rate['samples_per_s']:.1f} samples/s "
        f"({rate['samples_per_s_per_worker']:.1f} per worker)"
    )
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2))
    return 0
