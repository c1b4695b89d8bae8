"""Tabulate a before/after comparison written by ``bench/device_run.sh`` (``PART=compare``).

Reads, from the folder given, ``train_step_{before,after}_{round}.json`` (bench_train_step.py)
and ``bench_ops_graph_{before,after}.json`` (bench_ops.py --graph-only), and prints two markdown
tables: the training step per precision (every round, and after / before of the medians over
rounds), and the fused ops' CUDA-graph times (after / before per op, dtype, batch and pass).

    python bench/compare_runs.py OUT_FOLDER
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def train_step_table(folder: Path) -> list[str]:
    """Rows: precision, each side's per-round step times (ms), the ratio of the medians."""
    steps: dict[str, dict[str, list[float]]] = {}
    for side in ("before", "after"):
        for path in sorted(folder.glob(f"train_step_{side}_*.json")):
            for row in json.loads(path.read_text())["rows"]:
                steps.setdefault(row["precision"], {}).setdefault(side, []).append(row["step_ms"])
    lines = ["| training step | before ms (rounds) | after ms (rounds) | after / before |", "|---|---|---|---|"]
    for precision, sides in steps.items():
        before, after = sides.get("before", []), sides.get("after", [])
        ratio = f"{statistics.median(after) / statistics.median(before):.3f}" if before and after else ""
        cells = [", ".join(f"{value:.1f}" for value in values) for values in (before, after)]
        lines.append(f"| {precision} | {cells[0]} | {cells[1]} | {ratio} |")
    return lines


def graph_table(folder: Path) -> list[str]:
    """Rows: op, dtype, batch, pass, graph ms before and after (atomic and deterministic), ratios."""
    before, after = _load(folder / "bench_ops_graph_before.json"), _load(folder / "bench_ops_graph_after.json")
    if before is None or after is None:
        return ["(graph times missing)"]
    lines = [
        "| op | dtype | B | pass | triton graph ms before / after | after / before "
        "| deterministic graph ms before / after | after / before |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for old, new in zip(before["rows"], after["rows"], strict=True):
        cells = [old["op"], old["dtype"], str(old["batch"]), old["pass"]]
        for key in ("triton_graph_ms", "triton_deterministic_graph_ms"):
            first, second = old.get(key), new.get(key)
            if first is None or second is None:
                cells += ["", ""]
            else:
                cells += [f"{first:.4f} / {second:.4f}", f"{second / first:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    folder = Path(sys.argv[1])
    print("\n".join([*train_step_table(folder), "", *graph_table(folder)]))


if __name__ == "__main__":
    main()
