"""Training curves from logged rows (a list of dicts or a JSONL file)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from polarbev.viz.figures import save_figure


def load_rows(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a JSONL log, one JSON object per non-empty line."""
    with Path(path).open() as file:
        return [json.loads(line) for line in file if line.strip()]


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def plot_training_curves(
    rows: Iterable[Mapping[str, Any]] | str | Path,
    path: str | Path,
    keys: Sequence[str] | None = None,
    x_key: str = "step",
    title: str | None = None,
    dpi: int = 100,
) -> Path:
    """Plot logged metrics against ``x_key`` and save a PNG, one panel per metric.

    Args:
        rows: dicts such as ``{"step": 100, "loss": 1.3, "val_iou": 0.21}`` (rows may hold
            different keys: training and validation rows interleave), or the path of a JSONL log.
        path: where the PNG goes (written atomically).
        keys: the metrics to plot; default every numeric key but ``x_key``, in first-seen order.
            Keys containing "loss" whose values are all positive get a log scale.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    rows = load_rows(rows) if isinstance(rows, (str, Path)) else list(rows)
    if keys is None:
        keys = list(dict.fromkeys(k for row in rows for k, v in row.items() if k != x_key and _is_number(v)))
    if not keys:
        raise ValueError(f"no numeric metrics to plot besides {x_key!r} in {len(rows)} rows")
    columns = min(3, len(keys))
    rows_of_panels = math.ceil(len(keys) / columns)
    figure = Figure(figsize=(4.0 * columns, 3.0 * rows_of_panels), dpi=dpi, layout="constrained")
    axes = figure.subplots(rows_of_panels, columns, squeeze=False).ravel()
    for axis, key in zip(axes, keys, strict=False):
        points = [(row[x_key], row[key]) for row in rows if _is_number(row.get(key)) and _is_number(row.get(x_key))]
        if points:
            xs, ys = zip(*points, strict=True)
            axis.plot(xs, ys, marker="o" if len(points) < 20 else None, ms=3, lw=1.2)
            if "loss" in key and min(ys) > 0:
                axis.set_yscale("log")
        axis.set_title(key, fontsize=10)
        axis.set_xlabel(x_key)
        axis.grid(alpha=0.3)
    for axis in axes[len(keys) :]:
        axis.set_axis_off()
    if title:
        figure.suptitle(title)
    return save_figure(figure, path)
