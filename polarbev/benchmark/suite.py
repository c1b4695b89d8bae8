"""One run of the end-to-end benchmark: every case and variant, the stage breakdown, the engine's
agreement with the eager model, the training rate and the CPU section, as JSON-ready dicts."""

from __future__ import annotations

import gc
from collections.abc import Iterable

import torch

from polarbev import runtime
from polarbev.benchmark import training
from polarbev.benchmark.end_to_end import (
    COMPILED_VARIANT,
    CPU_CASES,
    CPU_VARIANTS,
    DTYPES,
    FPS_CASES,
    GPU_VARIANTS,
    THROUGHPUT_CASES,
    Case,
    input_sets,
    random_model,
    variant_call,
)
from polarbev.benchmark.stages import eager_breakdown, engine_breakdown
from polarbev.benchmark.timing import latency_ms
from polarbev.inference import agreement, optimize
from polarbev.model import PolarBEV
from polarbev.runtime import set_backend

STAGE_CASE = Case("fast_224x480", 2, 1)
"""The case whose stages are broken down and profiled."""
COMPILED_CASES = (STAGE_CASE, Case("large_448x960", 2, 1))
"""The cases timed through ``torch.compile`` (``polarbev bench --compile``): both input sizes at T = 2."""
ENGINE_DTYPE = torch.float16
"""The engine's dtype in the stage breakdown and the profile: float16 keeps the vehicle IoU against
the eager float32 model at 0.994 even with random weights, where bfloat16's 8-bit mantissa gives
0.967 (0.994 with trained weights; on the CPU). Its range suffices for PolarBEV's activations, and
:func:`polarbev.inference.optimize` refuses an engine whose outputs overflow."""
AGREEMENT_SCENES, AGREEMENT_SAMPLES_PER_SCENE = training.SCENES, training.SAMPLES_PER_SCENE
"""The synthetic dataset of the agreement sample, rendered at the model's input size (that of the
training rows at that size when they render no larger cameras)."""
NUSCENES_CAMERA_SIZE = (1600, 900)
"""(width, height) of the training rows' camera JPEGs: nuScenes' own, decoded as a user's loader decodes them."""


def _peak_memory_mib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def _release(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(device)


def measure_case(case: Case, variants: Iterable[str], device: torch.device) -> list[dict]:
    """One row per variant: median latency (ms, synchronised, host work included), frames per
    second (samples per second at B > 1), peak allocated GPU memory (MiB, the eager model's
    weights included) and the speed-up over the case's first variant."""
    model = random_model(case, device)
    inputs = input_sets(case, device)
    rows = []
    for variant in variants:
        _release(device)
        call = variant_call(variant, model, inputs)
        timing = latency_ms(call, device)
        rows.append(
            {
                "case": case.label,
                "image": f"{case.config.image.height}x{case.config.image.width}",
                "iterations": case.iterations,
                "batch": case.batch,
                "variant": variant,
                **timing,
                "fps": case.batch / timing["median_ms"] * 1e3,
                "peak_memory_mib": _peak_memory_mib(device),
                "speedup": rows[0]["median_ms"] / timing["median_ms"] if rows else 1.0,
            }
        )
        del call
    return rows


def stage_breakdown(device: torch.device, case: Case = STAGE_CASE) -> dict[str, dict[str, float]]:
    """Milliseconds per stage of the float16 engine (each stage's own CUDA graph: device time) and
    of the eager model under bfloat16 autocast (synchronised, host work included)."""
    model = random_model(case, device)
    images, lidar2img = input_sets(case, device, count=1)[0]
    engine = optimize(model, images, lidar2img, dtype=ENGINE_DTYPE)
    return {
        "engine fp16 (graph per stage)": engine_breakdown(engine, images, lidar2img),
        "eager bf16 kernels": eager_breakdown(model, images, lidar2img),
    }


def engine_agreement(
    model: PolarBEV, images: torch.Tensor, lidar2img: torch.Tensor, device: torch.device
) -> dict[str, dict[str, float]]:
    """The engine in each of float32, bfloat16 and float16 against the eager float32 model
    (reference ops on the CPU, kernels on CUDA) on one sample: :func:`polarbev.inference.agreement`
    (vehicle IoU of the argmax maps where the eager model finds vehicles, None where it finds none;
    the largest and mean logit differences and the largest of the other outputs), and how many
    BatchNorms the engine folded and left."""
    images, lidar2img = images.to(device), lidar2img.to(device)
    with torch.inference_mode(), set_backend("auto"):
        expected = model(images, lidar2img)
    scores = {}
    for name, dtype in DTYPES.items():
        engine = optimize(model, images, lidar2img, dtype=dtype)
        scores[f"engine {name}"] = {
            **agreement(expected, engine(images, lidar2img)),
            "folded_batchnorms": engine.folded_batchnorms,
            "unfolded_batchnorms": engine.unfolded_batchnorms,
        }
    return scores


def kernel_profile(device: torch.device, case: Case = STAGE_CASE, rows: int = 25) -> str:
    """``torch.profiler``'s table of the top kernels (device time) of 10 float16 engine forwards,
    run outside the graph so that each kernel shows."""
    from torch.profiler import ProfilerActivity, profile

    model = random_model(case, device)
    images, lidar2img = input_sets(case, device, count=1)[0]
    engine = optimize(model, images, lidar2img, dtype=ENGINE_DTYPE, cuda_graph=False)
    images = images.to(ENGINE_DTYPE)
    with torch.inference_mode():
        for _ in range(3):
            engine.forward_tensors(images, lidar2img)
        torch.cuda.synchronize(device)
        with profile(activities=[ProfilerActivity.CUDA]) as profiler:
            for _ in range(10):
                engine.forward_tensors(images, lidar2img)
            torch.cuda.synchronize(device)
    return profiler.key_averages().table(sort_by="cuda_time_total", row_limit=rows, max_name_column_width=90)


def fps_rows(device: torch.device, quick: bool) -> list[dict]:
    """The batch-1 frame-rate rows of every GPU variant (``quick``: 224x480 T = 2 only)."""
    return _rows(FPS_CASES[1:2] if quick else FPS_CASES, GPU_VARIANTS, device)


def throughput_rows(device: torch.device) -> list[dict]:
    """The batch-8 throughput rows of every GPU variant."""
    return _rows(THROUGHPUT_CASES, GPU_VARIANTS, device)


def _rows(cases: Iterable[Case], variants: tuple[str, ...], device: torch.device) -> list[dict]:
    rows = []
    for case in cases:
        rows += measure_case(case, variants, device)
        print("\n".join(format_row(row) for row in rows[-len(variants) :]), flush=True)
    return rows


def compiled_rows(device: torch.device) -> list[dict]:
    """The eager float32 reference, the float16 engine and the float16 engine with ``torch.compile``
    inside its graph, at batch 1 with T = 2 on both input sizes (compiling takes a minute or more per
    shape, so only these)."""
    rows = []
    for case in COMPILED_CASES:
        rows += measure_case(case, ("eager fp32 reference", "engine fp16", COMPILED_VARIANT), device)
    return rows


def cpu_rows(quick: bool) -> list[dict]:
    """The CPU section: the tiny preset and the default model at batch 1 (``quick``: tiny only)."""
    return _rows(CPU_CASES[:1] if quick else CPU_CASES, CPU_VARIANTS, torch.device("cpu"))


def format_row(row: dict) -> str:
    """One line of progress output for a measured row."""
    memory = "" if row["peak_memory_mib"] is None else f", peak {row['peak_memory_mib']:.0f} MiB"
    return (
        f"{row['case']:<34} {row['variant']:<28} {row['median_ms']:8.3f} ms  {row['fps']:8.1f} /s  "
        f"x{row['speedup']:.2f}{memory}"
    )


def synthetic_sample(dataroot, version: str, config) -> tuple[torch.Tensor, torch.Tensor]:
    """The first validation sample of a synthetic dataset: images (1, N, 3, H, W) uint8, lidar2img (1, N, 4, 4)."""
    from polarbev.data import NuScenesBEV, collate

    dataset = NuScenesBEV(dataroot, version, "val", image=config.image, label_sets={"bench": (config.bev, "mask")})
    batch = collate([dataset[0]])
    return batch["images"], batch["lidar2img"]


def agreement_rows(device: torch.device, cache_dir: str | None) -> dict[str, dict[str, dict[str, float]]]:
    """The engine (each dtype) against the eager float32 model on a synthetic sample: the shipped demo
    checkpoint on the demo's validation sample, and the default model (random weights) on a
    sample rendered at its input size."""
    from polarbev import demo
    from polarbev.training import load_model

    root = demo.cache_root(cache_dir)
    workers = runtime.available_cpus()
    trained = load_model(demo.SHIPPED_CHECKPOINT, device)
    dataroot = demo.ensure_dataset(root, demo.DatasetSpec(), workers, progress=False)
    images, lidar2img = synthetic_sample(dataroot, demo.VERSION, trained.config)
    rows = {"shipped demo checkpoint (tiny), demo val sample": engine_agreement(trained, images, lidar2img, device)}
    model = random_model(STAGE_CASE, device)
    dataroot = training.synthetic_dataset(model.config, root, AGREEMENT_SCENES, AGREEMENT_SAMPLES_PER_SCENE, workers)
    images, lidar2img = synthetic_sample(dataroot, demo.VERSION, model.config)
    rows["default model (random weights), 224x480 synthetic val sample"] = engine_agreement(
        model, images, lidar2img, device
    )
    return rows


def training_rows(device: torch.device, cache_dir: str | None, quick: bool) -> list[dict]:
    """The trainer's bf16 step of the default model at batch 8, eager and compiled, GPU-only and fed by
    its loader from 1600 x 900 JPEGs (:mod:`polarbev.benchmark.training`), at 224x480 and 448x960
    (``quick``: 224x480, 10 timed steps)."""
    from polarbev import demo

    return training.training_rows(
        device,
        demo.cache_root(cache_dir),
        names=training.TRAINING_CASES[:1] if quick else training.TRAINING_CASES,
        steps=10 if quick else 30,
        camera_size=NUSCENES_CAMERA_SIZE,
    )
