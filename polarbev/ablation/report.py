"""The ablation tables as JSON and Markdown, in the paper's layout and the training's memory:
row | IoU | PQ | params (M) | FPS | train MiB/sample | paper."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from polarbev.ablation.plan import Run
from polarbev.ablation.runner import Results
from polarbev.ablation.store import write_json
from polarbev.ablation.tables import ALL, Table
from polarbev.atomic import atomic_write_text

PENDING = "—"
"""A measured cell of a row whose run has not finished yet."""
NOT_MEASURED = "n/a"
"""A cell of a finished row whose run did not measure that value (``train MiB/sample`` off CUDA, or in a
``result.json`` from before rows recorded it)."""
COMPILED = {True: "through torch.compile", False: "eagerly", None: "not recorded"}
"""How a row's training step ran, by the ``compiled`` of its ``training`` record (None: not recorded)."""
PAPER_UNITS = {"iou": "IoU {:g}", "pq": "PQ {:g}", "params_m": "{:g} M", "fps": "{:g} FPS"}
"""How the paper column writes each reported value."""


def table_record(table: Table, runs: list[Run], results: Results, context: dict[str, Any]) -> dict[str, Any]:
    """The JSON document of ``table``: ``context`` (command, dataset, budget, environment) and a row per
    table row with its label, its run, and, once the run finished, IoU and PQ in percent on the run's
    ``label_set`` in the label convention ``labels`` (None when unrecorded), ``params_m`` (millions),
    ``fps``, ``train_mib_per_sample`` (the peak CUDA memory of its training per sample of a forward
    pass, MiB; None off CUDA or for a ``result.json`` from before rows recorded it), how it was timed
    and trained, and the ``environment`` it ran in (None for a ``result.json`` from before rows
    recorded one); ``paper`` holds the paper's reported values (same units) where known,
    ``shared_with`` the other rows of the same run."""
    run_of = {row: run for run in runs for row in run.rows}
    rows = []
    for row in table.rows:
        run = run_of[row.name]
        entry: dict[str, Any] = {
            "row": row.name,
            "label": row.describe(run.config),
            "run": run.name,
            "shared_with": [name for name in run.rows if name != row.name],
            "paper": row.paper,
        }
        result = results.get(run.name)
        if result is not None:
            validation = result["validation"]
            entry |= {
                "folder": result["folder"],
                "label_set": validation["label_set"],
                "labels": validation.get("labels"),
                "iou": 100 * validation["iou"],
                "pq": 100 * validation["pq"],
                "params_m": result["params"] / 1e6,
                "fps": result["timing"]["fps"],
                "train_mib_per_sample": result["training"].get("peak_memory_per_sample_mib"),
                "timing": result["timing"],
                "training": result["training"],
                "environment": result.get("environment"),
            }
        rows.append(entry)
    return {"table": table.name, "title": table.title, "note": table.note, "context": context, "rows": rows}


def _cell(entry: dict[str, Any], key: str, digits: int) -> str:
    """``entry[key]`` with ``digits`` decimals; :data:`PENDING` before the run finished, :data:`NOT_MEASURED`
    when it did not measure the value."""
    if key not in entry:
        return PENDING
    return NOT_MEASURED if entry[key] is None else f"{entry[key]:.{digits}f}"


def _paper_cell(paper: dict[str, float]) -> str:
    return ", ".join(PAPER_UNITS[key].format(value) for key, value in paper.items())


def _timing_text(timing: dict[str, Any]) -> str:
    """How a row's FPS was measured, e.g. ``6 cameras, engine bf16 on cuda:0 (NVIDIA H100), CUDA graph``."""
    text = f"{timing['cameras']} cameras, {timing['variant']} on {timing['device']}"
    if timing["cuda_graph"]:
        text += ", CUDA graph"
    if timing["engine_error"]:
        text += f" (the inference engine could not be built: {timing['engine_error']})"
    return text


def _facts(environment: dict[str, Any], with_date: bool = False) -> str:
    """An environment as ``key value, ...``; the date only ``with_date`` (it differs from row to row)."""
    return ", ".join(
        f"{key} {value}" for key, value in environment.items() if value is not None and (with_date or key != "date_utc")
    )


def _environment_notes(record: dict[str, Any]) -> list[str]:
    """A note for each environment other than the header's that rows of ``record`` ran in (a table
    resumed on another machine or after an upgrade), and one for the rows whose environment is unrecorded."""
    groups: dict[str | None, list[str]] = {}
    for entry in record["rows"]:
        if "environment" in entry:
            facts = None if entry["environment"] is None else _facts(entry["environment"])
            groups.setdefault(facts, []).append(f"`{entry['row']}`")
    header = _facts(record["context"]["environment"])
    notes = []
    for facts, names in groups.items():
        if facts is None:
            notes.append(f"{', '.join(names)}: environment not recorded (a result.json from before rows recorded it).")
        elif facts != header:
            notes.append(f"{', '.join(names)}: trained and timed in another environment than the header's: {facts}.")
    return notes


def _memory_notes(rows: list[dict[str, Any]]) -> list[str]:
    """How the finished ``rows``' training steps ran (compiled or eager: it changes their memory), and
    what :data:`NOT_MEASURED` means when a row's memory is missing."""
    finished = [entry for entry in rows if "train_mib_per_sample" in entry]
    ways: dict[str, list[str]] = {}
    for entry in finished:
        ways.setdefault(COMPILED[entry["training"].get("compiled")], []).append(f"`{entry['row']}`")
    notes = [f"Training step of {', '.join(names)}: {way}." for way, names in ways.items()]
    if any(entry["train_mib_per_sample"] is None for entry in finished):
        notes.append(
            f"{NOT_MEASURED}: memory not measured (trained off CUDA, or a result.json from before rows recorded it)."
        )
    return notes


def _notes(record: dict[str, Any]) -> list[str]:
    """The notes under a table: the table's own, the label set, how FPS was timed, how the training
    steps ran, the rows' environments where they differ from the header's, shared runs, pending rows."""
    rows = record["rows"]
    notes = [record["note"]] if record["note"] else []
    label_sets = sorted({entry["label_set"] for entry in rows if "label_set" in entry})
    if label_sets:
        conventions = sorted({entry.get("labels") or "unrecorded" for entry in rows if "label_set" in entry})
        notes.append(
            f"IoU and PQ (percent): the run's final validation, label set {', '.join(label_sets)} (the model's own "
            "BEV grid, visibility-1 vehicles masked, as `polarbev train` names it), labels rasterised in the "
            f"{' / '.join(conventions)} convention (`polarbev.data.labels`)."
        )
    timings: dict[str, list[str]] = {}
    for entry in rows:
        if "timing" in entry:
            timings.setdefault(_timing_text(entry["timing"]), []).append(f"`{entry['row']}`")
    notes += [f"FPS of {', '.join(names)}: batch 1, random inputs, {text}." for text, names in timings.items()]
    notes += _memory_notes(rows)
    notes += _environment_notes(record)
    for entry in rows:
        if entry["shared_with"]:
            others = ", ".join(f"`{name}`" for name in entry["shared_with"])
            folder = entry.get("folder", f"runs/{entry['run']}")
            notes.append(f"`{entry['row']}` has the configuration of {others}: one run, `{folder}`.")
    if any("iou" not in entry for entry in rows):
        notes.append(f"{PENDING}: the row's run has not finished yet.")
    return notes


def table_markdown(record: dict[str, Any]) -> str:
    """One table of :func:`table_record` as a Markdown section: the paper's columns and the training's
    memory per sample, then the notes."""
    lines = [
        f"## {record['title']} (`{record['table']}`)",
        "",
        "| row | IoU | PQ | params (M) | FPS | train MiB/sample | paper |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for entry in record["rows"]:
        cells = [_cell(entry, "iou", 2), _cell(entry, "pq", 2), _cell(entry, "params_m", 2), _cell(entry, "fps", 1)]
        cells.append(_cell(entry, "train_mib_per_sample", 0))
        lines.append(f"| {entry['label']} (`{entry['row']}`) | {' | '.join(cells)} | {_paper_cell(entry['paper'])} |")
    lines += ["", *(f"- {note}" for note in _notes(record))]
    return "\n".join(lines) + "\n"


def header_markdown(context: dict[str, Any]) -> str:
    """What every report file starts with: the command, the dataset, the budget, the environment of the
    command that wrote it (which is every row's unless a table's notes say otherwise)."""
    facts = _facts(context["environment"], with_date=True)
    settings = context["settings"]
    validation = f"the first {settings['max_val_samples']} val samples" if settings["max_val_samples"] else "val"
    per_step = settings["global_batch"] or settings["batch_size"]
    recipe = (
        f"{settings['batch_size']} samples per pass, {per_step} per optimiser step, {settings['precision']} "
        f"training, seed {settings['seed']}"
    )
    return "\n".join(
        [
            "# PolarBEV ablations",
            "",
            f"- Command: `{context['command']}`",
            f"- Dataset: `{settings['dataroot']}`, version {settings['version']}; trained on train, validated on "
            f"{validation}",
            f"- Budget of every row: {context['budget']}; {recipe}",
            f"- Base: preset `{context['base']}`; each row applies its change "
            "(`polarbev.config.ABLATION_VARIANTS`) to it",
            "- Each row's numbers come from its own training run (rows with equal configurations share one), "
            "trained, validated and timed by this command; params: trainable parameters of the model; "
            "train MiB/sample: the peak CUDA memory allocated during the row's training (weights, optimiser "
            "state, activations, validation; of its last session when it was resumed) divided by the "
            f"{settings['batch_size']} samples per forward pass.",
            f"- Environment of this command (each row's, unless its table's notes name another): {facts}",
            "",
        ]
    )


def write_reports(output: Path, name: str, records: list[dict[str, Any]], context: dict[str, Any]) -> list[Path]:
    """``OUTPUT/<table>.md`` and ``.json`` for each of ``records``, and ``OUTPUT/all.md`` with every
    table when ``name`` (the ``TABLE`` argument) is ``all``; all written atomically. Returns the paths."""
    header = header_markdown(context)
    written = []
    for record in records:
        written.append(atomic_write_text(output / f"{record['table']}.md", header + "\n" + table_markdown(record)))
        written.append(write_json(output / f"{record['table']}.json", record))
    if name == ALL:
        sections = "\n".join(table_markdown(record) for record in records)
        written.append(atomic_write_text(output / f"{ALL}.md", header + "\n" + sections))
    return written
