"""Evaluation over a split: vehicle IoU and panoptic quality per label set (SPEC section 7)."""

from __future__ import annotations

import contextlib
from collections.abc import Iterable, Mapping
from dataclasses import replace

import torch
from tqdm.auto import tqdm

from polarbev.config import SETTING1, SETTING2, BEVGridConfig, PolarBEVConfig, Rasterisation, VisibilityMode
from polarbev.errors import InputValueError
from polarbev.metrics import IoUMetric, PanopticMetric, all_reduce_sum
from polarbev.model import PolarBEV
from polarbev.postprocess import predict_instances

LabelSets = Mapping[str, tuple[BEVGridConfig, VisibilityMode]]

PAPER_GRIDS = {"setting1": SETTING1, "setting2": SETTING2}
VISIBILITY_NAMES = {"mask": "with masking", "keep": "without masking", "ignore": "invisible ignored"}


def evaluation_label_sets(
    config: PolarBEVConfig,
    modes: Iterable[VisibilityMode] = ("mask", "keep"),
    rasterisation: Rasterisation | None = None,
) -> LabelSets:
    """Label sets ``"<grid>/<mode>"`` a model can be scored on: the paper's settings 1 and 2 where the
    model's polar grid covers them, and the model's own grid when it has the cells of neither; every
    grid rasterises its labels in the ``rasterisation`` convention (None: the model grid's,
    ``config.bev.rasterisation``)."""
    labels = rasterisation or config.bev.rasterisation
    grids = {name: bev for name, bev in PAPER_GRIDS.items() if _covers(config, bev)}
    if not any(config.bev.same_cells(bev) for bev in grids.values()):
        grids = {"model": config.bev, **grids}
    return {
        f"{name}/{mode}": (replace(bev, rasterisation=labels), mode) for name, bev in grids.items() for mode in modes
    }


def _covers(config: PolarBEVConfig, bev: BEVGridConfig) -> bool:
    if config.grid.kind == "rectangular":
        return bev.same_cells(config.bev)
    return bev.half_diagonal <= config.max_radius + 1e-6


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    """Autocast to ``precision`` (fp32 / bf16 / fp16) on ``device``; fp32 is a no-op."""
    if precision == "fp32":
        return contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    return torch.autocast(device_type=device.type, dtype=dtype)


def move_batch(batch: dict, device: torch.device) -> dict:
    """The tensors of a collated batch (nested dicts included) on ``device``."""
    moved = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            moved[key] = value.to(device, non_blocking=True)
        elif isinstance(value, dict):
            moved[key] = move_batch(value, device)
        else:
            moved[key] = value
    return moved


@torch.no_grad()
def evaluate(
    model: PolarBEV,
    batches: Iterable[dict],
    label_sets: LabelSets,
    device: torch.device,
    precision: str = "fp32",
    progress: bool = False,
) -> dict[str, dict[str, float | str]]:
    """Score ``model`` on every batch (collated samples whose ``targets`` hold each label set).

    Counters are pooled over the batches and, under ``torch.distributed``, over the ranks (every
    rank must call this). ``progress`` shows a progress bar over the batches (turn it on for one
    rank only). Returns ``{label_set: {"iou", "pq", "sq", "rq", "pixels_tp", ..., "labels"}}``, the
    scores as fractions and counts, and ``"labels"`` the label set's rasterisation convention
    (``"paper"`` or ``"exact"``).

    Raises:
        InputValueError: ``batches`` held no sample (on any rank): scores over nothing are not 0.0,
            they are undefined (an empty split, or ``max_samples`` 0?).
    """
    if not label_sets:
        raise InputValueError("evaluate: label_sets is empty; expected at least one label set to score")
    was_training = model.training
    model.eval()
    iou = {name: IoUMetric() for name in label_sets}
    panoptic = {name: PanopticMetric() for name in label_sets}
    try:
        total = len(batches)  # type: ignore[arg-type]
    except TypeError:
        total = None
    samples = 0
    for batch in tqdm(batches, desc="eval", total=total, unit="batch", leave=False, disable=not progress):
        samples += len(batch["images"])
        batch = move_batch(batch, device)
        with autocast(device, precision):
            outputs = model(batch["images"], batch["lidar2img"])
        polar = {name: value.float() for name, value in outputs["polar"].items()}
        for name, (bev, _) in label_sets.items():
            maps = model.resample(polar, bev)
            target = batch["targets"][name]
            iou[name].update(maps["segmentation"], target["segmentation"])
            instances = predict_instances(maps["segmentation"], maps["centerness"], maps["offset"])
            panoptic[name].update(instances, target["instance"], target["segmentation"])
    model.train(was_training)
    if int(all_reduce_sum(torch.tensor([samples]))[0]) == 0:  # pooled: every rank raises alike
        raise InputValueError(
            "evaluate: the batches held 0 samples; expected at least one sample to score (an empty split, or "
            "max_samples 0?)"
        )
    results = {}
    for name, (bev, _) in label_sets.items():
        scores = iou[name].compute()
        panoptic_scores = panoptic[name].compute()
        results[name] = {
            "iou": scores["iou"],
            **{key: panoptic_scores[key] for key in ("pq", "sq", "rq")},
            "pixels_tp": scores["tp"],
            "pixels_fp": scores["fp"],
            "pixels_fn": scores["fn"],
            "instances_tp": panoptic_scores["tp"],
            "instances_fp": panoptic_scores["fp"],
            "instances_fn": panoptic_scores["fn"],
            "labels": bev.rasterisation,
        }
    return results


def format_results(results: Mapping[str, Mapping[str, float | str]]) -> str:
    """A markdown table of the paper's rows: IoU per grid and visibility mode, PQ / SQ / RQ, and the
    rasterisation convention of the labels (``"labels"`` of :func:`evaluate`; "unrecorded" for scores
    from before it was recorded)."""
    lines = ["| grid | vehicles | IoU | PQ | SQ | RQ | labels |", "|---|---|---|---|---|---|---|"]
    for name, scores in results.items():
        grid, mode = name.split("/")
        lines.append(
            f"| {grid} | {VISIBILITY_NAMES[mode]} | {100 * scores['iou']:.1f} | {100 * scores['pq']:.1f} "
            f"| {100 * scores['sq']:.1f} | {100 * scores['rq']:.1f} | {scores.get('labels', 'unrecorded')} |"
        )
    return "\n".join(lines)
