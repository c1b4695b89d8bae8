"""GPU frame rate of the ablation models whose speed the paper compares, measured in one run.

    python -m polarbev.benchmark.view_transforms --json transforms.json --markdown transforms.md

The paper's claims: the height-based transform runs 2.75x as fast as the depth-based one (22 vs 8
FPS on a 2080 Ti), and the polar grid as fast as the rectangular one. Each model (``ablation/polar``:
height-based on the polar grid; ``ablation/depth``: depth-based, same backbone, input and grid;
``ablation/rectangular``: height-based on the Cartesian grid; all at 224x480, batch 1, six cameras)
runs with the fused kernels as the eager model under bfloat16 autocast and as the inference engine
(:func:`polarbev.inference.optimize`, CUDA graph) in bfloat16 and float16, timed by
:func:`polarbev.benchmark.suite.measure_case` (synchronised latency, host work included). The JSON and
markdown are rewritten after each model, so a run stopped by a time limit keeps what it measured.
"""

from __future__ import annotations

import argparse

import torch

from polarbev.benchmark.end_to_end import Case
from polarbev.benchmark.environment import environment
from polarbev.benchmark.report import write_results
from polarbev.benchmark.suite import measure_case

MODELS = {
    "height, polar": Case("ablation/polar", 3, 1),
    "depth, polar": Case("ablation/depth", 3, 1),
    "height, rectangular": Case("ablation/rectangular", 3, 1),
}
"""The compared models by label (the depth model ignores T)."""

VARIANTS = ("eager bf16 kernels", "engine bf16", "engine fp16")

RATIOS = (("height, polar", "depth, polar"), ("height, polar", "height, rectangular"))
"""(faster-claimed, other): the paper's two speed comparisons, reported as FPS ratios per variant."""


def measure_model(label: str, case: Case, device: torch.device) -> list[dict]:
    """One model's rows (one per variant that ran); a variant that fails (e.g. an engine that cannot be
    captured) is reported and left out, so the other variants still come back."""
    rows = []
    for variant in VARIANTS:
        try:
            (row,) = measure_case(case, (variant,), device)
        except Exception as error:  # one failing variant must not lose the run's other figures
            print(f"{label:<22} {variant:<20} failed: {type(error).__name__}: {error}", flush=True)
            continue
        rows.append(row)
        print(f"{label:<22} {variant:<20} {row['median_ms']:8.3f} ms  {row['fps']:7.1f} FPS", flush=True)
    return rows


def ratios(results: dict[str, list[dict]]) -> list[dict]:
    """FPS of the first model of each :data:`RATIOS` pair over the second's, per variant both have."""
    rows = []
    for first, second in RATIOS:
        if first not in results or second not in results:
            continue
        fps = {label: {row["variant"]: row["fps"] for row in results[label]} for label in (first, second)}
        for variant in fps[first].keys() & fps[second].keys():
            rows.append({"faster": first, "other": second, "variant": variant,
                         "ratio": fps[first][variant] / fps[second][variant]})  # fmt: skip
    return rows


def markdown(report: dict) -> str:
    """The run as markdown: environment, FPS per model and variant, the paper's ratios."""
    lines = ["# Height- vs depth-based transform, polar vs rectangular grid", "", "| fact | value |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in report["environment"].items()]
    missing = [label for label in MODELS if label not in report["models"]]
    if missing:
        lines += ["", f"Partial run: not yet measured: {', '.join(missing)}."]
    lines += ["", "| model | variant | median ms | FPS |", "|---|---|---|---|"]
    for label, rows in report["models"].items():
        lines += [f"| {label} | {row['variant']} | {row['median_ms']:.3f} | {row['fps']:.1f} |" for row in rows]
    lines += ["", "| comparison | variant | FPS ratio |", "|---|---|---|"]
    lines += [
        f"| {row['faster']} / {row['other']} | {row['variant']} | {row['ratio']:.2f}x |" for row in report["ratios"]
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", metavar="PATH", help="write every figure here as JSON (atomically)")
    parser.add_argument("--markdown", metavar="PATH", help="also write the tables here (atomically)")
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        parser.error("the view-transform benchmark needs a CUDA device")
    device = torch.device("cuda")
    report = {"environment": environment(device), "models": {}, "ratios": [], "complete": False}
    for label, case in MODELS.items():
        report["models"][label] = measure_model(label, case, device)
        report["ratios"] = ratios(report["models"])
        report["complete"] = len(report["models"]) == len(MODELS)
        write_results(report, args.json, args.markdown, markdown)  # after every model: a killed run keeps its figures
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
