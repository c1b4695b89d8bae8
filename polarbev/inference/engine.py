"""The inference engine: a rewritten copy of a PolarBEV model for fast fixed-shape inference."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import time
from collections.abc import Callable, Iterator

import torch
from torch import nn

from polarbev import runtime
from polarbev.errors import InputValueError
from polarbev.inference.compile_cache import CachedCompile, CompileCache, tagged
from polarbev.inference.folding import fold_batchnorms
from polarbev.inference.graphs import CapturedCall
from polarbev.inference.heads import MergedHeads, split_heads
from polarbev.inference.ring_conv_choice import choose_ring_conv_kernels
from polarbev.model import PolarBEV
from polarbev.model.finite import check_finite_weights
from polarbev.model.ring_layers import RingConv2d, fuse_epilogues
from polarbev.model.validation import check_runner_inputs, model_spec
from polarbev.runtime import set_backend

LOGGER = logging.getLogger(__name__)

FOLD_TOLERANCE = 1e-3
"""Largest change of the segmentation logits that BatchNorm folding may make, relative to their
largest magnitude, on the example inputs (a correct fold changes them by about 1e-6)."""

Tensors = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""The engine's flat outputs: Cartesian (B, 5, X, Y) and polar (B, 5, A, R) head maps stacked as
:data:`polarbev.inference.heads.HEAD_CHANNELS`, and the heights (B, T, A, R) metres."""


class InferenceEngine(nn.Module):
    """A PolarBEV model rewritten for inference; build it with :func:`optimize`.

    Call it like the model: ``engine(images, lidar2img)`` with images (B, N, 3, H, W) either uint8
    RGB pixels 0..255 (moved to the engine's device and ImageNet-normalised there in float32 with
    ``config.image``'s mean and std, then cast to the engine's dtype) or ImageNet-normalised of any
    floating dtype, and lidar2img (B, N, 4, 4) float32 or float64, on any device (they are copied
    into the engine's input buffers, converted). It returns the model's dict: ``segmentation``
    (B, 2, X, Y), ``offset`` (B, 2, X, Y), ``centerness`` (B, 1, X, Y), ``polar`` (the same maps on
    the (A, R) grid) and ``heights`` (B, T, A, R) metres, in the engine's dtype (heights float32).
    The head maps are views of one stacked tensor per grid. ``auxiliary`` is always an empty
    list: the auxiliary heads only supervise training, and the engine does not run them.

    With a CUDA graph, each input shape (B, N) is captured once, on its first call (a second or
    so; the example inputs' shape is captured by :func:`optimize`), and replayed afterwards. The
    capture times cuDNN's convolution algorithms first (``cudnn.benchmark`` for its duration only),
    so the graph keeps the fastest. The outputs are fresh tensors when ``copy_outputs`` (the
    default); otherwise they are the graph's static outputs, overwritten by the next call of the
    same shape. Host inputs are copied in synchronously, so their buffers may be reused at once.

    Every call checks its inputs as the model does (:func:`polarbev.model.validation.check_runner_inputs`
    with ``input_spec``: shapes, B >= 1, N, dtypes, no meta tensors, finite calibration where it is on
    the CPU) before anything is copied or run. The model's weights are checked to be finite
    (:func:`polarbev.model.finite.check_finite_weights`) before they are folded.

    ``folded_batchnorms`` is the number of BatchNorms folded into their convolutions and
    ``unfolded_batchnorms`` the number left in the rewritten model (0 for every PolarBEV variant).
    """

    def __init__(
        self,
        model: PolarBEV,
        example_images: torch.Tensor,
        example_lidar2img: torch.Tensor,
        *,
        dtype: torch.dtype | None,
        channels_last: bool,
        cuda_graph: bool | None,
        compile: bool,
        copy_outputs: bool,
        time_ring_convs: bool,
        compile_cache: bool,
    ) -> None:
        super().__init__()
        weight = model.image_encoder.stem[0].weight
        self.device = weight.device
        self.dtype = dtype or weight.dtype
        if not isinstance(self.dtype, torch.dtype) or not self.dtype.is_floating_point:
            raise InputValueError(f"dtype must be a floating-point dtype (a torch.dtype), got {self.dtype!r}")
        on_cuda = self.device.type == "cuda"
        self.cuda_graph = on_cuda if cuda_graph is None else cuda_graph
        if self.cuda_graph and not on_cuda:
            raise InputValueError(f"cuda_graph=True needs a model on a CUDA device, this one is on {self.device}")
        self.channels_last = channels_last
        self.copy_outputs = copy_outputs
        self.config = model.config
        self.input_spec = dataclasses.replace(model_spec(self.config), device=self.device, subject="this engine")
        check_runner_inputs(example_images, example_lidar2img, self.input_spec)
        check_finite_weights(model, "the model given to optimize")
        fold_dtype = torch.float64 if weight.dtype == torch.float64 else torch.float32
        images = model.normalize(example_images.to(self.device), fold_dtype).to(fold_dtype)  # as _convert does
        self.model, self.folded_batchnorms = rewrite(model, images, example_lidar2img.to(self.device, torch.float32))
        self.unfolded_batchnorms = sum(isinstance(module, nn.BatchNorm2d) for module in self.model.modules())
        self._cast(self.dtype, self.channels_last)
        if self.model.depth_transform is None:  # the height-based transform's input-independent start
            with torch.inference_mode():
                positional, content, height_logit = self.model.initial_queries(1)
            self.register_buffer("positional", positional.clone(), persistent=False)
            self.register_buffer("content", content.clone(memory_format=torch.channels_last), persistent=False)
            self.register_buffer("height_logit", height_logit.clone(), persistent=False)
        time_ring_convs = time_ring_convs and on_cuda and runtime.backend() == "auto"
        cache = None
        if compile and compile_cache:
            fields = {"config": self.config, "images": list(example_images.shape), "dtype": self.dtype,
                      "channels_last": channels_last, "cuda_graph": self.cuda_graph,
                      "time_ring_convs": time_ring_convs, "backend": runtime.backend()}  # fmt: skip
            cache = CompileCache(fields, self.device)
        cached = cache.load() if cache is not None else None
        convs = [module for module in self.model.modules() if isinstance(module, RingConv2d)]
        if cached is not None and len(cached.ring_conv_kernels) == len(convs):
            for conv, kernel in zip(convs, cached.ring_conv_kernels, strict=True):
                conv.use_kernel = kernel
            self.ring_conv_choices = cached.ring_conv_choices
        else:
            self.ring_conv_choices = self._choose_ring_convs(example_images, example_lidar2img, time_ring_convs)
        self.run: Callable[[torch.Tensor, torch.Tensor], Tensors] = self.forward_tensors
        if compile:
            self.run = tagged(torch.compile(self.forward_tensors, dynamic=False))
        self._graphs: dict[tuple[int, int], CapturedCall] = {}
        started = time.perf_counter()
        self._check_range(self(example_images, example_lidar2img))
        if compile:
            LOGGER.info("compiled engine ready in %.1f s", time.perf_counter() - started)
        if cache is not None and cached is None:
            cache.save(CachedCompile([conv.use_kernel for conv in convs], self.ring_conv_choices))

    def _choose_ring_convs(
        self, example_images: torch.Tensor, example_lidar2img: torch.Tensor, time_ring_convs: bool
    ) -> list[dict]:
        """Time every ring-conv shape when ``time_ring_convs`` (:func:`choose_ring_conv_kernels`) and
        return its rows; [] (every ring conv runs the kernel) otherwise."""
        if not time_ring_convs:
            return []
        example = self._convert(example_images, example_lidar2img, self.dtype)
        return choose_ring_conv_kernels(self.model, lambda: self.forward_tensors(*example), self.device)

    def _cast(self, dtype: torch.dtype, channels_last: bool) -> None:
        """Weights to ``dtype`` and, with ``channels_last``, 4-D weights to NHWC; the geometry buffers
        stay float32 (:meth:`polarbev.PolarBEV.keep_geometry_float32`)."""
        self.model.to(dtype)
        self.model.keep_geometry_float32()
        if channels_last:
            self.model.to(memory_format=torch.channels_last)

    def _check_range(self, outputs: dict[str, object]) -> None:
        """``ValueError`` when the engine's outputs on the example inputs are not finite while the
        model's were (the fold check ran them): float16 overflows past 65504, bfloat16 does not."""
        maps = [outputs["segmentation"], outputs["offset"], outputs["centerness"], outputs["heights"]]
        if not all(bool(torch.isfinite(value).all()) for value in maps):
            raise InputValueError(
                f"the {self.dtype} engine's outputs on the example inputs are not finite (an activation beyond "
                "the dtype's range); use dtype=torch.bfloat16 or torch.float32"
            )

    def _convert(
        self, images: torch.Tensor, lidar2img: torch.Tensor, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Images in ``dtype`` (uint8 pixels normalised first, on the engine's device) and float32
        calibration, on the engine's device."""
        images = self.model.normalize(images.to(self.device), dtype)  # uint8 pixels only; floats pass through
        return images.to(dtype), lidar2img.to(self.device, torch.float32)

    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) images -> (B, N, H/8, W/8, C) channels-last features."""
        return self.model.encode_images(images).contiguous()

    def sample(self, features: torch.Tensor, lidar2img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The view transform: features (B, N, Hf, Wf, C) (C + D for the depth-based one), lidar2img
        (B, N, 4, 4) -> content (B, C, A, R) and heights (B, T, A, R) metres. The T sampling iterations
        start from the stored initial queries; the depth-based transform splats (heights (B, 0, A, R))."""
        start = None
        if self.model.depth_transform is None:
            batch = features.shape[0]
            start = (self.positional, self.content.expand(batch, -1, -1, -1), self.height_logit.expand(batch, -1))
        content, heights, _ = self.model.view_transform(features, lidar2img, start, auxiliary=False)
        return content, heights

    def decode(self, content: torch.Tensor) -> torch.Tensor:
        """The BEV encoder-decoder: (B, C, A, R) -> (B, C, A, R)."""
        return self.model.bev_encoder(content)

    def head_maps(self, bev: torch.Tensor) -> torch.Tensor:
        """The merged heads: (B, C, A, R) -> (B, 5, A, R) stacked polar maps."""
        return self.model.heads(bev)

    def to_cartesian(self, polar: torch.Tensor) -> torch.Tensor:
        """(B, 5, A, R) stacked polar maps -> (B, 5, X, Y), in one resampling."""
        return self.model.to_cartesian(polar)

    def forward_tensors(self, images: torch.Tensor, lidar2img: torch.Tensor) -> Tensors:
        """The whole forward on tensors already in the engine's device and dtype (what the graph holds)."""
        content, heights = self.sample(self.encode(images), lidar2img)
        polar = self.head_maps(self.decode(content))
        return self.to_cartesian(polar), polar, heights

    def _graph_for(self, images: torch.Tensor, lidar2img: torch.Tensor) -> CapturedCall:
        """The captured forward for inputs of this (B, N), captured now if it is the first of its shape."""
        key = (images.shape[0], images.shape[1])
        if key not in self._graphs:
            LOGGER.info("capturing a CUDA graph for inputs of (B, N) = %s", key)
            with torch.inference_mode(), cudnn_flags(benchmark=True):  # the graph keeps the fastest algorithms
                self._graphs[key] = CapturedCall(self.run, self._convert(images, lidar2img, self.dtype))
        return self._graphs[key]

    @torch.inference_mode()
    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor) -> dict[str, object]:
        check_runner_inputs(images, lidar2img, self.input_spec)
        if images.dtype == torch.uint8:  # normalised on the device before the copy into the graph's input
            images = self._convert(images, lidar2img, self.dtype)[0]
        if self.cuda_graph:
            cartesian, polar, heights = self._graph_for(images, lidar2img)(images, lidar2img)
            if self.copy_outputs:
                cartesian, polar, heights = cartesian.clone(), polar.clone(), heights.clone()
        else:
            cartesian, polar, heights = self.run(*self._convert(images, lidar2img, self.dtype))
        outputs: dict[str, object] = split_heads(cartesian)
        outputs["auxiliary"] = []
        outputs["polar"] = split_heads(polar)
        outputs["heights"] = heights
        return outputs


@contextlib.contextmanager
def cudnn_flags(**changes: bool) -> Iterator[None]:
    """cuDNN's flags with ``changes`` (``benchmark``, ``allow_tf32``, ...) inside the block, the others as they are."""
    backend = torch.backends.cudnn
    flags = {
        "enabled": backend.enabled,
        "benchmark": backend.benchmark,
        "deterministic": backend.deterministic,
        "allow_tf32": backend.allow_tf32,
    }
    with backend.flags(**{**flags, **changes}):
        yield


@contextlib.contextmanager
def full_float32() -> Iterator[None]:
    """float32 convolutions and matrix products without TF32 inside the block (cuDNN's TF32 default
    would blur the fold check by about 1e-3)."""
    precision = torch.get_float32_matmul_precision()
    torch.set_float32_matmul_precision("highest")
    try:
        with cudnn_flags(allow_tf32=False):
            yield
    finally:
        torch.set_float32_matmul_precision(precision)


def rewrite(model: PolarBEV, images: torch.Tensor, lidar2img: torch.Tensor) -> tuple[PolarBEV, int]:
    """An eval-mode copy of ``model`` in the dtype of ``images`` with its BatchNorms folded into the
    convolutions before them, the ring convs' ReLUs and residual adds in their epilogues
    (:func:`polarbev.model.ring_layers.fuse_epilogues`), the three heads merged
    (:class:`MergedHeads`) and no auxiliary heads; ``model`` is untouched. Returns the copy and the
    number of BatchNorms folded.

    ``images`` and ``lidar2img`` (float32 or float64, on the model's device) drive the search for conv-BN
    pairs, and the folded copy must reproduce the original's segmentation logits on them within
    :data:`FOLD_TOLERANCE` (``RuntimeError`` otherwise).
    """
    rewritten = copy.deepcopy(model).to(images.dtype).eval().requires_grad_(False)
    # not inference mode: folded weights must stay ordinary tensors; the reference ops: the check needs
    # no kernel, and the kernels would autotune for float32 shapes the engine never runs
    with torch.no_grad(), full_float32(), set_backend("reference"):
        expected = rewritten(images, lidar2img)["segmentation"]
        pairs = fold_batchnorms(rewritten, lambda: rewritten(images, lidar2img))
        fused = fuse_epilogues(rewritten)
        folded = rewritten(images, lidar2img)["segmentation"]
    change = float((folded - expected).abs().max() / expected.abs().max().clamp_min(1e-12))
    if not change <= FOLD_TOLERANCE:
        raise RuntimeError(
            f"folding {len(pairs)} BatchNorms changed the segmentation logits by {change:.2e} (relative), more than "
            f"{FOLD_TOLERANCE:g}: a folded convolution's output must have another reader"
        )
    LOGGER.info(
        "folded %d BatchNorms into their convolutions and fused %d ring-conv epilogues (logits changed by %.1e "
        "relative)",
        len(pairs),
        fused,
        change,
    )
    rewritten.heads = MergedHeads(rewritten.heads)
    rewritten.auxiliary_heads = nn.ModuleList()
    return rewritten, len(pairs)


def optimize(
    model: PolarBEV,
    example_images: torch.Tensor,
    example_lidar2img: torch.Tensor,
    *,
    dtype: torch.dtype | None = None,
    channels_last: bool = True,
    cuda_graph: bool | None = None,
    compile: bool = False,
    copy_outputs: bool = True,
    time_ring_convs: bool = True,
    compile_cache: bool = True,
) -> InferenceEngine:
    """Build an :class:`InferenceEngine` for ``model`` on the model's device; ``model`` is untouched.

    Args:
        model: a :class:`polarbev.PolarBEV` (trained weights: its BatchNorm statistics are folded).
        example_images: (B, N, 3, H, W) images (uint8 pixels or normalised floats) of the shape the
            engine will mostly see.
        example_lidar2img: (B, N, 4, 4) matching calibration.
        dtype: the engine's weights and activations (default: the model's). ``torch.bfloat16`` or
            ``torch.float16`` on a GPU are the fast choices; the cell geometry and the projections
            stay float32.
        channels_last: NHWC weights and activations (default; faster on the CPU and the GPU).
        cuda_graph: capture the whole forward in a CUDA graph per input shape (default: on CUDA;
            ``True`` on another device raises ``ValueError``).
        compile: run the forward through ``torch.compile`` (inside the graph when there is one).
        copy_outputs: with a CUDA graph, return fresh output tensors (default) rather than the
            graph's static outputs, which the next call overwrites.
        time_ring_convs: on CUDA under backend ``auto``, time the fused ring-conv kernel against the
            reference (cuDNN) for every ring-conv shape of the model and keep the faster per shape
            (:func:`polarbev.inference.ring_conv_choice.choose_ring_conv_kernels`; a second or so;
            the rows are in ``engine.ring_conv_choices``). Off: every ring conv runs the kernel.
        compile_cache: with ``compile``, save the compile artefacts and ring-conv choices under the
            cache root and reuse an earlier process's (:mod:`polarbev.inference.compile_cache`), so
            that a second process's compile finds its graphs cached. The log says whether it compiles
            from scratch or reuses, and how long the build took.

    The engine equals the eager model within the rounding of ``dtype``: in float32, logits within
    about 1e-4 of the eager model's (tested on CPU and GPU).
    """
    return InferenceEngine(
        model,
        example_images,
        example_lidar2img,
        dtype=dtype,
        channels_last=channels_last,
        cuda_graph=cuda_graph,
        compile=compile,
        copy_outputs=copy_outputs,
        time_ring_convs=time_ring_convs,
        compile_cache=compile_cache,
    )
