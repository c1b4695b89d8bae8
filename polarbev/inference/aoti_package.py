"""Building an AOTInductor package of the inference engine (``polarbev export --aoti``).

:func:`package_engine` rewrites the model as :func:`polarbev.inference.optimize` does (BatchNorms
folded, heads merged, the chosen dtype, channels-last, the faster ring-conv path per layer shape),
traces the forward from uint8 pixels to the stacked head maps with ``torch.export``, and compiles it
with ``torch._inductor.aoti_compile_and_package`` (PyTorch's documented AOTInductor entry point).
The fused ops are ``torch.library.triton_op`` registrations, so their Triton kernels are compiled
into the package next to inductor's own: running it needs neither polarbev's code nor a compiler, only
the PyTorch version that built it (:mod:`polarbev.inference.aoti_runner`).
"""

from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import torch
from torch import nn

from polarbev.atomic import atomic_path
from polarbev.errors import InputValueError
from polarbev.inference.aoti_runner import SPEC_KEY, PackageSpec
from polarbev.inference.engine import InferenceEngine, Tensors, optimize
from polarbev.inference.heads import HEAD_CHANNELS
from polarbev.model import PolarBEV

LOGGER = logging.getLogger(__name__)


class PixelsToMaps(nn.Module):
    """What a package computes: uint8 images (B, N, 3, H, W) and float32 lidar2img (B, N, 4, 4) ->
    the engine's flat outputs (:data:`polarbev.inference.engine.Tensors`), the ImageNet
    normalisation (in float32, then the engine's dtype) included."""

    def __init__(self, engine: InferenceEngine) -> None:
        super().__init__()
        self.engine = engine

    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor) -> Tensors:
        normalised = self.engine.model.normalize(images, self.engine.dtype).to(self.engine.dtype)
        return self.engine.forward_tensors(normalised, lidar2img)


def _pixels(example_images: torch.Tensor, device: torch.device) -> torch.Tensor:
    """uint8 frames of ``example_images``' shape on ``device``: the examples themselves when they are
    pixels, fixed random pixels otherwise (the trace needs the shape and dtype only)."""
    if example_images.dtype == torch.uint8:
        return example_images.to(device)
    generator = torch.Generator().manual_seed(0)
    return torch.randint(0, 256, tuple(example_images.shape), generator=generator, dtype=torch.uint8).to(device)


def package_engine(
    model: PolarBEV,
    example_images: torch.Tensor,
    example_lidar2img: torch.Tensor,
    path: str | Path,
    *,
    dtype: torch.dtype | None = None,
    max_autotune: bool = False,
) -> PackageSpec:
    """Write the AOTInductor package of ``model``'s inference engine for the shape of
    ``example_images`` to ``path`` (``.pt2``, written atomically); ``model`` is untouched.

    Args:
        model: a trained :class:`polarbev.PolarBEV` on the device the package will run on.
        example_images: (B, N, 3, H, W) uint8 pixels (or normalised floats) of the one shape the
            package will take; they drive the BatchNorm fold check and the ring-conv timing.
        example_lidar2img: (B, N, 4, 4) matching calibration.
        path: where to write; must end in ``.pt2``.
        dtype: the engine's dtype (default: float16 on a GPU, the model's elsewhere).
        max_autotune: let inductor time alternative kernels for its matrix products and convolutions
            (inductor's ``max_autotune``; builds take minutes longer).

    Returns:
        The package's :class:`polarbev.inference.aoti_runner.PackageSpec`.

    Raises:
        InputValueError: ``path`` without the ``.pt2`` suffix, or what :func:`optimize` raises.
    """
    path = Path(path)
    if path.suffix != ".pt2":
        raise InputValueError(f"an AOTInductor package's name must end in .pt2, got {path}")
    device = next(model.parameters()).device
    if dtype is None:
        dtype = torch.float16 if device.type == "cuda" else next(model.parameters()).dtype
    engine = optimize(model, example_images, example_lidar2img, dtype=dtype, cuda_graph=False)
    pixels = _pixels(example_images, device)
    lidar2img = example_lidar2img.to(device, torch.float32)
    started = time.perf_counter()
    with torch.no_grad():
        program = torch.export.export(PixelsToMaps(engine).eval(), (pixels, lidar2img))
    LOGGER.info("traced the engine with torch.export in %.1f s", time.perf_counter() - started)
    spec = PackageSpec(
        images=tuple(pixels.shape),
        dtype=str(dtype).removeprefix("torch."),
        device=device.type,
        head_channels={name: (span.start, span.stop) for name, span in HEAD_CHANNELS.items()},
        config=json.loads(json.dumps(model.config.to_dict())),  # as the package's metadata holds it
        torch=torch.__version__,
    )
    options = {"aot_inductor.metadata": {SPEC_KEY: spec.to_json()}, "max_autotune": max_autotune}
    started = time.perf_counter()
    with atomic_path(path) as temporary:
        built = temporary.with_name(temporary.name + ".pt2")  # AOTInductor writes *.pt2 names only
        try:
            torch._inductor.aoti_compile_and_package(program, package_path=str(built), inductor_configs=options)
            os.replace(built, temporary)
        finally:
            built.unlink(missing_ok=True)
    LOGGER.info("compiled the AOTInductor package %s in %.1f s", path, time.perf_counter() - started)
    return spec
