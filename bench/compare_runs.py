"""Tabulate a before/after comparison written by ``bench/device_run.sh`` (``PART=compare``).

Reads, from the folder given, ``bench_ops_graph_{before,after}.json`` (bench_ops.py --graph-only)
and prints the fused ops' CUDA-graph times as a markdown table (after / before per op, dtype, batch
and pass). The training step is compared by ``python -m polarbev.benchmark.training`` in one run
(eager against compiled).

    python bench/compare_runs.py OUT_FOLDER
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def _load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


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
    print("\n".join(graph_table(folder)))


if __name__ == "__main__":
    main()
