"""The benchmark's one printed table (markdown) and its JSON file."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from polarbev.atomic import atomic_write_text
from polarbev.inference.agreement import describe


def _rate_table(rows: list[dict], unit: str) -> list[str]:
    lines = [
        f"| case | variant | median ms | {unit} | x reference | peak GPU MiB |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        memory = "" if row["peak_memory_mib"] is None else f"{row['peak_memory_mib']:.0f}"
        lines.append(
            f"| {row['case']} | {row['variant']} | {row['median_ms']:.3f} | {row['fps']:.1f} | "
            f"{row['speedup']:.2f}x | {memory} |"
        )
    return lines


def _stage_table(stages: dict[str, dict[str, float]]) -> list[str]:
    columns = list(stages)
    names = list(next(iter(stages.values())))
    lines = ["| stage | " + " | ".join(f"{column} ms" for column in columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for name in [*names, "sum"]:
        values = [sum(stages[c].values()) if name == "sum" else stages[c][name] for c in columns]
        lines.append(f"| {name} | " + " | ".join(f"{value:.3f}" for value in values) + " |")
    return lines


def _training_table(rows: list[dict]) -> list[str]:
    lines = [
        "| case | image | mode | GPU-only samples/s | ms/step | loader-fed samples/s | loader/GPU-only | "
        "first step s | peak MiB/sample | cameras | workers |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        gpu, fed = row["gpu_only"], row["data_loader"]
        memory = gpu.get("peak_memory_per_sample_mib")
        lines.append(
            f"| {row['case']} {row['precision']} | {row['image']} | {row['mode']} | {gpu['samples_per_s']:.1f} | "
            f"{gpu['step_ms']:.1f} | {fed['samples_per_s']:.1f} | {1 - row['data_bound_fraction']:.2f} | "
            f"{row['first_step_s']:.1f} | {'' if memory is None else f'{memory:.0f}'} | {row['camera_size']} | "
            f"{row['workers']} |"
        )
    return lines


def markdown(results: dict) -> str:
    """The whole run as markdown: environment, frame rates, throughput, stages, agreement,
    training rate, CPU section, profile."""
    env = results["environment"]
    lines = ["# polarbev bench", "", "| fact | value |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in env.items()]
    sections = (
        ("fps", "Batch-1 frame rate (synchronised latency per frame, host work included)", "FPS"),
        ("throughput", "Batch-8 throughput", "samples/s"),
        ("cpu", "CPU, batch 1", "FPS"),
        ("compiled", "The engine through torch.compile (T = 2, B = 1)", "FPS"),
    )
    for key, title, unit in sections:
        if results.get(key):
            lines += ["", f"## {title}", "", *_rate_table(results[key], unit)]
    if results.get("stages"):
        lines += ["", "## Stage breakdown (224x480, T = 2, B = 1)", "", *_stage_table(results["stages"])]
    if results.get("agreement"):
        lines += ["", "## The engine against the eager fp32 model", ""]
        for sample, engines in results["agreement"].items():
            lines += [f"- {sample}:", *(f"  - {engine}: {describe(scores)}" for engine, scores in engines.items())]
    if results.get("training"):
        lines += ["", "## Training step (the trainer's own: fused AdamW, schedule, metrics on the device)", ""]
        lines += _training_table(results["training"])
    if results.get("profile"):
        lines += ["", "## Top kernels of the float16 engine (torch.profiler, 10 forwards)", "", "```"]
        lines += [results["profile"], "```"]
    return "\n".join(lines) + "\n"


def write_results(
    results: dict,
    json_path: str | Path | None,
    markdown_path: str | Path | None,
    render: Callable[[dict], str] = markdown,
) -> None:
    """Write the JSON and the markdown ``render(results)`` (each atomically) where asked; ``render``
    is this module's :func:`markdown` unless a benchmark brings its own tables."""
    if json_path is not None:
        atomic_write_text(json_path, json.dumps(results, indent=2))
    if markdown_path is not None:
        atomic_write_text(markdown_path, render(results))
