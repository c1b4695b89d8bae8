"""The data pipeline's time per sample in this checkout and in an older commit, side by side.

    python bench/compare_data_pipeline.py DATAROOT --old REV [--version v1.0-mini] [--samples 12]
        [--rounds 3] [--json PATH]

The older commit is checked out with ``git worktree`` into a temporary folder. Each round times
``dataset[i]`` over the same samples in one process per checkout (alternating old and new, so a
busy machine slows both alike), with the label sets of issue 18's measurement: setting 2 with
invisible vehicles masked and setting 1 with all vehicles. Only ``NuScenesBEV``'s public
constructor and indexing are used, so any commit since the dataset existed can be measured.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import json, sys, time
import polarbev
from polarbev.config import SETTING1, SETTING2, ImageConfig
from polarbev.data import NuScenesBEV
root, version, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
sets = {"setting2 mask": (SETTING2, "mask"), "setting1 keep": (SETTING1, "keep")}
dataset = NuScenesBEV(root, version, "train", image=ImageConfig(), label_sets=sets)
count = min(count, len(dataset))
for index in range(count):
    dataset[index]
start = time.perf_counter()
for index in range(count):
    dataset[index]
elapsed = time.perf_counter() - start
print(json.dumps({"ms_per_sample": 1e3 * elapsed / count, "samples": count, "module": polarbev.__file__}))
"""
"""Runs in a fresh interpreter with one checkout on ``PYTHONPATH``: a warm pass, then a timed one."""


def time_tree(tree: Path, dataroot: str, version: str, samples: int) -> float:
    """Milliseconds per sample of ``tree``'s pipeline (one child process, single-threaded numerics)."""
    kernels = tree / "polarbev" / "kernels"
    if not kernels.exists():  # the source tree maps kernels/ to polarbev.kernels as the installed package does
        kernels.symlink_to("../kernels")
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-c", CHILD, dataroot, version, str(samples)]
    done = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"timing {tree} failed:\n{done.stderr[-3000:]}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if not Path(result["module"]).is_relative_to(tree):
        raise RuntimeError(f"the child imported polarbev from {result['module']}, not from {tree}")
    return float(result["ms_per_sample"])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dataroot")
    parser.add_argument("--old", required=True, help="the commit to compare with (any git revision)")
    parser.add_argument("--version", default="v1.0-mini")
    parser.add_argument("--samples", type=int, default=12)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", metavar="PATH")
    args = parser.parse_args()
    new_commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    with tempfile.TemporaryDirectory() as folder:
        old_tree = Path(folder) / "old"
        subprocess.run(["git", "worktree", "add", "--detach", str(old_tree), args.old], cwd=ROOT, check=True)
        try:
            times: dict[str, list[float]] = {"old": [], "new": []}
            for round_index in range(args.rounds):
                for name, tree in (("old", old_tree), ("new", ROOT)):
                    times[name].append(time_tree(tree, str(Path(args.dataroot).resolve()), args.version, args.samples))
                old_ms, new_ms = times["old"][-1], times["new"][-1]
                print(f"round {round_index + 1}: old {old_ms:.1f} ms, new {new_ms:.1f} ms per sample")
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(old_tree)], cwd=ROOT, check=False)
    old, new = statistics.median(times["old"]), statistics.median(times["new"])
    report = {"old_commit": args.old, "new_commit": new_commit.stdout.strip(), "dataroot": args.dataroot,
              "samples": args.samples, "ms_per_sample": times, "median_old_ms": old, "median_new_ms": new,
              "speedup": old / new}  # fmt: skip
    print(f"median: old {old:.1f} ms, new {new:.1f} ms per sample: {old / new:.2f}x")
    if args.json:
        from polarbev.atomic import atomic_write_text

        atomic_write_text(args.json, json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
