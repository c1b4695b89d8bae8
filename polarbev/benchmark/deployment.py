"""The deployment suite: what a restart costs and what the AOTInductor package runs at.

- **Restart** (``ms`` = seconds from a new Python process's start to its first output, ``torch``
  import included; one process per variant): the AOTInductor package loaded by
  :func:`polarbev.inference.load_package` in a process that imports no model code;
  ``optimize(compile=True)`` in a second process that finds the compile cache the first compile
  left (:mod:`polarbev.inference.compile_cache`), once with its own empty ``TORCHINDUCTOR_CACHE_DIR``
  (only polarbev's cache can serve it: a cache copied to another machine) and once with this
  process's (PyTorch's own caches warm too: a restart on the same machine); and the same with empty
  caches (cold start).
- **Frame rate**: the compiled float16 engine and the float16 package of a random 224x480 model,
  and the float16 engine and package of the shipped demo checkpoint on a rendered sample with
  vehicles, all fed uint8 frames from pinned host memory (upload, normalisation and output copy
  timed), with the package's agreement with the eager float32 model.

The package is built once per source hash under the cache root (minutes; untimed).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from polarbev import runtime
from polarbev.benchmark import end_to_end
from polarbev.benchmark.registry import BenchCase, Context, Measured, Variant
from polarbev.benchmark.timing import Timing, latency
from polarbev.inference import agreement, load_package, package_engine
from polarbev.model import PolarBEV
from polarbev.sources import source_hash

SUITE = "deployment"

CASE = end_to_end.Case("fast_224x480", 2, 1)
"""The deployed configuration: 224x480, T = 2, batch 1."""

PACKAGE = "AOTInductor package fp16" + end_to_end.HOST_FRAMES
COLD = "optimize(compile=True), empty compile cache"
WARM = "optimize(compile=True), second process"
SAME_MACHINE = "optimize(compile=True), second process, torch's caches warm too"
FRESH = "AOTInductor package, fresh process"
RESTART_METHOD = "process start to first output"

COMPILE_PROCESS = """
import json, sys, time
import torch
from polarbev import runtime
from polarbev.benchmark import end_to_end
from polarbev.inference import optimize
imported = time.time()
case = end_to_end.Case("{preset}", {iterations}, {batch})
model = end_to_end.random_model(case, torch.device("cuda"))
images, lidar2img = end_to_end.host_frames(case.config, case.batch, pin=True, count=1)[0]
built = time.time()
engine = optimize(model, images, lidar2img, dtype=torch.float16, compile=True)
engine(images, lidar2img)
torch.cuda.synchronize()
print(json.dumps({{"ready": time.time(), "imported": imported, "built": built}}))
"""
"""A process that builds the compiled engine and runs it once (``{preset}``, ``{iterations}``, ``{batch}``)."""

PACKAGE_PROCESS = """
import json, sys, time
import torch
from polarbev.inference import load_package
engine = load_package(sys.argv[1])
cuda = engine.device.type == "cuda"
images = torch.zeros(engine.spec.images, dtype=torch.uint8)
images = images.pin_memory() if cuda else images
lidar2img = torch.eye(4).expand(engine.spec.lidar2img).contiguous()
engine(images, lidar2img)
if cuda:
    torch.cuda.synchronize()
ready = time.time()
print(json.dumps({"ready": ready, "modules": sorted(name for name in sys.modules if name.startswith("polarbev"))}))
"""
"""A process that loads a package and runs it once (argv[1]: the package)."""


@dataclass(frozen=True)
class Workspace:
    """Where a run's processes keep their caches, and the package."""

    root: Path
    package: Path


def built_package(context: Context, name: str, model: PolarBEV, frames: tuple[torch.Tensor, torch.Tensor]) -> Path:
    """The package ``name`` of ``model`` for the shape of ``frames`` (uint8 images, lidar2img) under
    the cache root, built now (in the GPU's default float16) if the current sources have none."""
    package = context.cache_root / "deployment" / f"{name}-{source_hash()}.pt2"
    if not package.is_file():
        package_engine(model, *frames, package)
    return package


def workspace(context: Context) -> Workspace:
    """A fresh folder for this run's compile caches, and the package of :data:`CASE`'s random model."""
    root = context.cache_root / "deployment" / f"run-{os.getpid()}-{time.time_ns()}"
    root.mkdir(parents=True)
    frames = end_to_end.host_frames(CASE.config, CASE.batch, pin=False, count=1)[0]
    name = f"{CASE.preset}-T{CASE.iterations}-B{CASE.batch}"
    return Workspace(root, built_package(context, name, end_to_end.random_model(CASE, context.device), frames))


def process_seconds(code: str, arguments: list[str], environment: dict[str, str]) -> tuple[float, dict]:
    """Seconds from starting ``python -c code arguments`` to the ``ready`` time it prints, and its JSON line."""
    started = time.time()
    result = subprocess.run(
        [sys.executable, "-c", code, *arguments],
        env={**os.environ, **environment},
        capture_output=True,
        text=True,
        timeout=900,
    )
    if result.returncode != 0:
        raise RuntimeError(f"the timed process failed: {result.stderr[-2000:]}")
    report = json.loads(result.stdout.strip().splitlines()[-1])
    return report["ready"] - started, report


def restart_variant(
    name: str, compile_cache: Callable[[Workspace], Path] | None, inductor_cache: str | None
) -> Variant:
    """A process building the compiled engine with the cache root ``compile_cache(workspace)`` and its
    own empty inductor cache (None: this process's, as a restart on the same machine finds it);
    ``compile_cache`` None: a process loading the package."""

    def measure(context: Context, shared: Workspace) -> Measured:
        environment = {} if inductor_cache is None else {"TORCHINDUCTOR_CACHE_DIR": str(shared.root / inductor_cache)}
        if compile_cache is None:
            seconds, report = process_seconds(PACKAGE_PROCESS, [str(shared.package)], environment)
            facts = {"polarbev_modules": report["modules"]}
        else:
            environment[runtime.CACHE_VARIABLE] = str(compile_cache(shared))
            code = COMPILE_PROCESS.format(preset=CASE.preset, iterations=CASE.iterations, batch=CASE.batch)
            seconds, report = process_seconds(code, [], environment)
            facts = {"optimize_s": report["ready"] - report["built"], "model_s": report["built"] - report["imported"]}
        return Measured(Timing(seconds * 1e3, seconds * 1e3, 1, RESTART_METHOD), facts)

    return Variant(name, measure)


def restart_case() -> BenchCase:
    """The package in a fresh process, and the compiled engine in a second process: one that finds
    the cache this run's first compile of the engine left (the frame-rate case's, in this process)."""
    return BenchCase(
        SUITE,
        f"{CASE.label} restart",
        (
            restart_variant(FRESH, None, "inductor-package"),
            restart_variant(WARM, lambda shared: runtime.cache_dir(), "inductor-second"),
            restart_variant(SAME_MACHINE, lambda shared: runtime.cache_dir(), None),
        ),
        unit="starts/s",
        headline=FRESH,
        setup=workspace,
    )


def cold_case() -> BenchCase:
    """The compiled engine in a process with empty caches (the restart without this package's cache)."""
    return BenchCase(
        SUITE,
        f"{CASE.label} cold start",
        (restart_variant(COLD, lambda shared: shared.root / "empty", "inductor-cold"),),
        unit="starts/s",
        setup=workspace,
    )


@dataclass(frozen=True)
class FrameRateShared:
    """A model with its host frames and eager float32 outputs, and its package."""

    prepared: end_to_end.Prepared
    package: Path


def prepare_frame_rate(context: Context) -> FrameRateShared:
    """:data:`CASE`'s random model and its package."""
    return FrameRateShared(end_to_end.prepare_random(CASE, context.device), workspace(context).package)


def prepare_demo_checkpoint(context: Context) -> FrameRateShared:
    """The shipped demo checkpoint on the demo's first validation sample (it has vehicles, so the
    package's vehicle IoU is measured) and its package."""
    prepared = end_to_end.prepare_demo_checkpoint(context)
    return FrameRateShared(prepared, built_package(context, "demo-checkpoint", prepared.model, prepared.frames[0]))


def engine_baseline(engine: str) -> Variant:
    """The engine ``engine`` names (:func:`polarbev.benchmark.end_to_end.build_engine`) from the host frames."""
    variant = end_to_end.engine_variant(engine, from_host_frames=True)
    return Variant(variant.name, lambda context, shared: variant.measure(context, shared.prepared))


def measure_package(context: Context, shared: FrameRateShared) -> Measured:
    engine = load_package(shared.package)
    frames = shared.prepared.frames
    facts = agreement(shared.prepared.expected, engine(*frames[0]))
    return Measured(latency(lambda index: engine(*frames[index % len(frames)]), context.device), facts)


def frame_rate_case(name: str, engine: str, setup: Callable[[Context], FrameRateShared]) -> BenchCase:
    """The engine ``engine`` names against the package, both from uint8 pinned host frames."""
    baseline = engine_baseline(engine)
    return BenchCase(
        SUITE,
        name,
        (baseline, Variant(PACKAGE, measure_package)),
        unit="FPS",
        baselines=(baseline.name,),
        headline=PACKAGE,
        setup=setup,
    )


def cases(quick: bool) -> list[BenchCase]:
    """The suite's cases (all run under ``--quick``), in the order they must run: the first frame-rate
    case builds the package and compiles the engine, which the restart case's processes then find;
    the shipped checkpoint's case measures the package's vehicle IoU. Building them builds nothing."""
    return [
        frame_rate_case(f"{CASE.label} package", "engine fp16 compiled", prepare_frame_rate),
        restart_case(),
        frame_rate_case("shipped demo checkpoint, demo val sample B=1 package", "engine fp16", prepare_demo_checkpoint),
        cold_case(),
    ]
