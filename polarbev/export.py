"""Deployment export of PolarBEV: ONNX of the pure-torch reference path, and ``torch.export``.

ONNX: the exporter traces the model with ``POLARBEV_BACKEND=reference`` forced (the Triton kernels
have no ONNX form; the reference is plain convolutions, ``GridSample``, gathers and einsums). The
graph has a dynamic batch dimension and fixed cameras N and image size H x W (the learned
per-camera weights and the encoder geometry fix them). Two exporters are offered:

- ``"dynamo"`` (default, torch >= 2.5's ``torch.onnx.export(..., dynamo=True)``, needs
  ``onnxscript``), opset 18 (:data:`DEFAULT_OPSET`);
- ``"torchscript"`` (the legacy tracer), same opset.

Both give outputs within about 1e-5 of PyTorch on CPU (checked by :func:`compare_onnx`).
``GridSample`` needs opset >= 16.

``torch.export``: :func:`export_program` exports the model as it dispatches on its device: on CUDA
(backend ``auto``) the fused ops appear as the registered custom ops ``torch.ops.polarbev.*``;
on CPU the reference path is traced into plain aten ops.

Both exports see the flat tuple (segmentation (B, 2, X, Y) logits, offset (B, 2, X, Y) cells,
centerness (B, 1, X, Y)) of :class:`FlatOutputs` instead of the model's nested dict.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import json
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from polarbev.atomic import atomic_path
from polarbev.config import PolarBEVConfig
from polarbev.errors import InputTypeError, InputValueError
from polarbev.geometry import ring_rig_lidar2img
from polarbev.inference.agreement import vehicle_iou
from polarbev.model import PolarBEV
from polarbev.model.normalization import normalize_images, pixel_statistics
from polarbev.model.validation import InputSpec, check_inputs, check_runner_inputs
from polarbev.runtime import set_backend

Exporter = Literal["dynamo", "torchscript"]

DEFAULT_OPSET = 18
"""ONNX opset of the export: >= 16 for GridSample; 18 is what torch's dynamo exporter emits natively."""
MIN_OPSET = 16
"""The lowest opset the model exports to (GridSample)."""

INPUT_NAMES = ("images", "lidar2img")
OUTPUT_NAMES = ("segmentation", "offset", "centerness")
CONFIG_METADATA_KEY = "polarbev_config"
"""ONNX metadata entry holding the model's :class:`PolarBEVConfig` as JSON."""


class FlatOutputs(nn.Module):
    """``PolarBEV`` with its dict output flattened to ``(segmentation, offset, centerness)``.

    Forward: images (B, N, 3, H, W) ImageNet-normalised (or uint8 pixels, normalised first: see
    :class:`polarbev.PolarBEV`), lidar2img (B, N, 4, 4) ->
    segmentation (B, 2, X, Y) logits, offset (B, 2, X, Y) cells, centerness (B, 1, X, Y) in [0, 1].
    """

    def __init__(self, model: PolarBEV) -> None:
        super().__init__()
        self.model = model

    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        outputs = self.model(images, lidar2img)
        return outputs["segmentation"], outputs["offset"], outputs["centerness"]


def input_shapes(config: PolarBEVConfig, batch: int | str = "B") -> dict[str, tuple[int | str, ...]]:
    """The model's input shapes: images (batch, N, 3, H, W) and lidar2img (batch, N, 4, 4)."""
    cameras = config.model.num_cameras
    return {
        "images": (batch, cameras, 3, config.image.height, config.image.width),
        "lidar2img": (batch, cameras, 4, 4),
    }


def example_inputs(
    config: PolarBEVConfig, batch: int = 2, device: str | torch.device = "cpu", seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random normalised images and the stand-in ring rig of ``config.model.num_cameras`` cameras:
    images (batch, N, 3, H, W), lidar2img (batch, N, 4, 4), float32 on ``device``."""
    shapes = input_shapes(config, batch)
    generator = torch.Generator().manual_seed(seed)
    images = torch.randn(shapes["images"], generator=generator)
    size = (config.image.height, config.image.width)
    lidar2img = ring_rig_lidar2img(config.model.num_cameras, size).expand(batch, -1, -1, -1).contiguous()
    return images.to(device), lidar2img.to(device)


def supported_opsets(exporter: Exporter) -> range:
    """The ONNX opsets ``exporter`` writes the model in: from :data:`MIN_OPSET` (GridSample) to the newest
    that this torch.onnx supports (the legacy tracer stops earlier than the dynamo exporter)."""
    from torch.onnx import _constants

    newest = _constants.ONNX_MAX_OPSET if exporter == "dynamo" else _constants.ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET
    return range(MIN_OPSET, newest + 1)


def _check_export_arguments(model: object, opset: object, exporter: object) -> None:
    """Reject a ``model``, ``opset`` or ``exporter`` that :func:`export_onnx` cannot take, naming it."""
    if not isinstance(model, PolarBEV):
        raise InputTypeError(f"model must be a polarbev.PolarBEV, got {type(model).__name__}")
    if exporter not in ("dynamo", "torchscript"):
        raise InputValueError(f"exporter must be 'dynamo' or 'torchscript', got {exporter!r}")
    if isinstance(opset, bool) or not isinstance(opset, int):
        raise InputTypeError(f"opset must be an integer, got {type(opset).__name__} {opset!r}")
    opsets = supported_opsets(exporter)
    if opset not in opsets:
        raise InputValueError(
            f"opset must be in {opsets.start}..{opsets.stop - 1} for the {exporter} exporter (GridSample needs "
            f"{MIN_OPSET}; {opsets.stop - 1} is the newest this torch.onnx writes), got {opset}"
        )


def _check_example(model: PolarBEV, images: torch.Tensor, lidar2img: torch.Tensor) -> None:
    """Reject example inputs the model cannot take, naming the expected shapes."""
    try:
        check_inputs(images, lidar2img, model.config)
    except (InputValueError, InputTypeError) as error:
        expected = input_shapes(model.config)
        raise type(error)(f"cannot export with these inputs: {error} (the model expects {expected})") from error
    if images.shape[0] < 2:
        raise InputValueError(
            f"export with a batch of at least 2 examples, so the batch dimension stays dynamic; got "
            f"images {tuple(images.shape)}"
        )


def export_onnx(
    model: PolarBEV,
    path: str | Path,
    example: tuple[torch.Tensor, torch.Tensor] | None = None,
    opset: int = DEFAULT_OPSET,
    exporter: Exporter = "dynamo",
) -> Path:
    """Export ``model`` (reference backend, eval mode, on the CPU) to an ONNX file with a dynamic batch.
    Height-based models only (``ValueError`` for the depth-based transform; :func:`export_program` takes both).

    Args:
        example: (images, lidar2img) to trace with, batch >= 2; default :func:`example_inputs`.
        opset: ONNX opset in :func:`supported_opsets` (``exporter``): >= 16 (GridSample), at most the
            newest this torch.onnx writes.
        exporter: ``"dynamo"`` (needs ``onnxscript``) or ``"torchscript"``.

    Returns:
        ``path``. The file records the model's configuration under the metadata key
        :data:`CONFIG_METADATA_KEY`, which :class:`OnnxPolarBEV` reads.

    Raises:
        InputTypeError, InputValueError: an argument out of range or of the wrong type, named.
        InputValueError: also when the written file's opset is not ``opset`` (the exporter could not
            convert to it); nothing is written.
        DiskFullError: the disk filled while writing; a previous file at ``path`` is intact (the file
            is written beside it and renamed into place when complete, :func:`polarbev.atomic.atomic_path`).
    """
    _check_export_arguments(model, opset, exporter)
    if model.config.model.view_transform == "depth":
        raise ValueError(
            "ONNX export covers the height-based view transform only: the depth-based model's splat index "
            "(a sort and a searchsorted of the frustum points) has no ONNX conversion; export it with "
            "torch.export instead (polarbev.export.export_program)"
        )
    if exporter == "dynamo" and importlib.util.find_spec("onnxscript") is None:
        raise ImportError("the dynamo ONNX exporter needs onnxscript: pip install 'polarbev[export]'")
    path = Path(path)
    cpu_model = model if next(model.parameters()).device.type == "cpu" else copy.deepcopy(model).cpu()
    images, lidar2img = example if example is not None else example_inputs(model.config)
    images, lidar2img = cpu_model.normalize(images.cpu(), torch.float32).float(), lidar2img.cpu().float()
    _check_example(cpu_model, images, lidar2img)
    # The exporters restore the wrapper's training flag recursively afterwards: build it in eval mode.
    wrapper = FlatOutputs(cpu_model).eval()
    with atomic_path(path) as written, set_backend("reference"), torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        if exporter == "dynamo":
            batch = torch.export.Dim("batch", min=1, max=1024)
            program = torch.onnx.export(
                wrapper,
                (images, lidar2img),
                dynamo=True,
                opset_version=opset,
                input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES),
                dynamic_shapes=({0: batch}, {0: batch}),
                verbose=False,
            )
            program.save(str(written))
        else:
            torch.onnx.export(
                wrapper,
                (images, lidar2img),
                str(written),
                dynamo=False,
                opset_version=opset,
                input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES),
                dynamic_axes={name: {0: "batch"} for name in INPUT_NAMES + OUTPUT_NAMES},
            )
        _write_config_metadata(written, path, model.config, opset)
    return path


def _write_config_metadata(written: Path, path: Path, config: PolarBEVConfig, opset: int) -> None:
    """Record ``config`` in the ONNX file ``written`` (the temporary file of ``path``), after checking
    that it holds opset ``opset`` (``InputValueError`` naming ``path`` otherwise; nothing is kept)."""
    import onnx

    proto = onnx.load(str(written))
    found = next((item.version for item in proto.opset_import if item.domain in ("", "ai.onnx")), None)
    if found != opset:
        raise InputValueError(
            f"{path}: asked for ONNX opset {opset}, but the exporter wrote opset {found} (it could not convert "
            f"the model to {opset}); nothing was written; export with opset {found} or {DEFAULT_OPSET}"
        )
    entry = next((item for item in proto.metadata_props if item.key == CONFIG_METADATA_KEY), None)
    entry = entry or proto.metadata_props.add()
    entry.key, entry.value = CONFIG_METADATA_KEY, json.dumps(config.to_dict())
    onnx.save(proto, str(written))


class OnnxPolarBEV:
    """An onnxruntime session of an exported PolarBEV, with the model's input check before every run.

    ``runner(images, lidar2img)`` takes numpy arrays or torch tensors (on any device), images
    (B, N, 3, H, W) (ImageNet-normalised float32, or uint8 pixels normalised here with the stored
    config's mean and std) and lidar2img (B, N, 4, 4) float32 or float64 with the N, H, W fixed at
    export (any B >= 1), and returns a dict of numpy arrays: segmentation (B, 2, X, Y), offset
    (B, 2, X, Y), centerness (B, 1, X, Y). The inputs are checked as the model checks its own
    (:func:`polarbev.model.validation.check_runner_inputs` with ``input_spec``; the calibration's
    values too, on the CPU) before onnxruntime sees them: a wrong shape, an empty batch, a dtype the
    graph does not take or non-finite calibration is an ``InputValueError`` / ``InputTypeError``
    naming the argument, never a crash of the native runtime. ``input_shapes`` holds the graph's
    input shapes (the batch as a name), ``config`` the exported model's :class:`PolarBEVConfig`
    (None for a file without the polarbev metadata, which then takes normalised images only).
    """

    def __init__(self, path: str | Path, providers: list[str] | None = None) -> None:
        import onnxruntime

        self.path = Path(path)
        self.session = onnxruntime.InferenceSession(str(self.path), providers=providers or ["CPUExecutionProvider"])
        inputs = {item.name: item for item in self.session.get_inputs()}
        if set(inputs) != set(INPUT_NAMES):
            raise InputValueError(f"{self.path} has inputs {sorted(inputs)}, expected {list(INPUT_NAMES)}")
        self.input_shapes = {name: tuple(inputs[name].shape) for name in INPUT_NAMES}
        stored = self.session.get_modelmeta().custom_metadata_map.get(CONFIG_METADATA_KEY)
        self.config = PolarBEVConfig.from_dict(json.loads(stored)) if stored else None
        self._pixel_statistics = pixel_statistics(self.config.image) if self.config is not None else None
        _, cameras, _, height, width = self.input_shapes["images"]
        self.input_spec = graph_spec(cameras, height, width, torch.float32, torch.device("cpu"), "this ONNX model")
        self.input_spec = dataclasses.replace(self.input_spec, pixels=self.config is not None)

    def expected_shape(self, name: str) -> str:
        """The shape of input ``name`` as text, the dynamic batch shown as ``B``."""
        dims = [dim if isinstance(dim, int) else "B" for dim in self.input_shapes[name]]
        return "(" + ", ".join(str(dim) for dim in dims) + ")"

    def check(self, images: Any, lidar2img: Any) -> None:
        """Raise ``InputValueError`` / ``InputTypeError`` naming the argument when an input does not fit
        the exported graph (see the class docstring)."""
        check_runner_inputs(_as_tensor("images", images), _as_tensor("lidar2img", lidar2img), self.input_spec)

    def __call__(self, images: Any, lidar2img: Any) -> dict[str, np.ndarray]:
        images, lidar2img = _as_tensor("images", images), _as_tensor("lidar2img", lidar2img)
        check_runner_inputs(images, lidar2img, self.input_spec)
        images, lidar2img = images.detach().cpu(), lidar2img.detach().cpu().float()
        if images.dtype == torch.uint8:
            images = normalize_images(images, *self._pixel_statistics, torch.float32)
        arrays = [np.ascontiguousarray(tensor.numpy()) for tensor in (images, lidar2img)]
        outputs = self.session.run(list(OUTPUT_NAMES), dict(zip(INPUT_NAMES, arrays, strict=True)))
        return dict(zip(OUTPUT_NAMES, outputs, strict=True))


def graph_spec(
    cameras: object, height: object, width: object, dtype: torch.dtype, device: torch.device, subject: str
) -> InputSpec:
    """The inputs of an exported graph whose images are (B, ``cameras``, 3, ``height``, ``width``) of
    ``dtype`` on ``device`` (the runner copies its inputs there)."""
    sizes = (cameras, height, width)
    if not all(isinstance(size, int) for size in sizes):
        raise InputValueError(f"{subject} must have fixed N, H, W in its images input, got {sizes}")
    name = str(dtype).removeprefix("torch.")
    return InputSpec(
        height=height,
        width=width,
        cameras=cameras,
        dtype=dtype,
        device=device,
        copies=True,
        pixels=False,
        subject=subject,
        dtype_source="the exported graph's input dtype",
        fix_dtype=f"convert with images.to(torch.{name})",
        fix_cameras="export a model built for that many cameras",
    )


def _as_tensor(name: str, value: object) -> torch.Tensor:
    """``value`` (a torch tensor or a numpy array) as a tensor, without a copy; ``InputTypeError`` otherwise."""
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        try:
            return torch.from_numpy(value)
        except TypeError:
            raise InputTypeError(f"{name} must be a numeric array, got numpy dtype {value.dtype}") from None
    raise InputTypeError(f"{name} must be a numpy array or a torch.Tensor, got {type(value).__name__}")


class ProgramPolarBEV:
    """A ``torch.export`` program of PolarBEV (:func:`export_program`, or a ``.pt2`` file saved from
    one) behind the model's input check.

    ``runner(images, lidar2img)`` takes images (B, N, 3, H, W) ImageNet-normalised in the program's
    dtype and lidar2img (B, N, 4, 4) float32 or float64, on any device (copied to the program's), N, H, W
    as traced, and returns the dict ``segmentation`` (B, 2, X, Y), ``offset`` (B, 2, X, Y),
    ``centerness`` (B, 1, X, Y). The inputs are checked first
    (:func:`polarbev.model.validation.check_runner_inputs` with ``input_spec``), so a wrong input is an
    ``InputValueError`` / ``InputTypeError`` naming it rather than a guard failure inside the graph.
    """

    def __init__(self, program: torch.export.ExportedProgram | str | Path) -> None:
        self.program = torch.export.load(str(program)) if isinstance(program, str | Path) else program
        self.module = self.program.module()
        placeholders = {node.name: node for node in self.program.graph.nodes if node.op == "placeholder"}
        names = self.program.graph_signature.user_inputs
        if len(names) != len(INPUT_NAMES):
            raise InputValueError(f"the exported program has inputs {list(names)}, expected {list(INPUT_NAMES)}")
        images, lidar2img = (placeholders[name].meta["val"] for name in names)
        _, cameras, _, height, width = (int(size) if isinstance(size, int) else size for size in images.shape)
        self.input_spec = graph_spec(cameras, height, width, images.dtype, images.device, "this exported program")
        self._calibration_dtype = lidar2img.dtype

    def __call__(self, images: torch.Tensor, lidar2img: torch.Tensor) -> dict[str, torch.Tensor]:
        check_runner_inputs(images, lidar2img, self.input_spec)
        device = self.input_spec.device
        outputs = self.module(images.to(device), lidar2img.to(device, self._calibration_dtype))
        return dict(zip(OUTPUT_NAMES, outputs, strict=True))


@torch.no_grad()
def compare_onnx(
    model: PolarBEV, runner: OnnxPolarBEV, images: torch.Tensor, lidar2img: torch.Tensor
) -> dict[str, float]:
    """Run PyTorch (reference backend) and onnxruntime on the same inputs.

    Returns ``max_abs_<output>`` for each output (same units as the outputs: logits, cells,
    centerness), ``mean_abs_segmentation``, and ``segmentation_iou`` between the two argmax maps over
    the ``vehicle_samples`` samples in which PyTorch finds vehicles (None when it finds none, see
    :func:`polarbev.inference.agreement.vehicle_iou`). The model runs in eval mode and gets its
    training flag back afterwards.
    """
    training = model.training
    with set_backend("reference"):
        expected = FlatOutputs(model).eval()(images, lidar2img)
    model.train(training)
    got = runner(images, lidar2img)
    report = {
        f"max_abs_{name}": float(np.abs(got[name] - value.float().cpu().numpy()).max())
        for name, value in zip(OUTPUT_NAMES, expected, strict=True)
    }
    logits = expected[0].float().cpu()
    report["mean_abs_segmentation"] = float(np.abs(got["segmentation"] - logits.numpy()).mean())
    report["segmentation_iou"], report["vehicle_samples"] = vehicle_iou(logits, torch.from_numpy(got["segmentation"]))
    return report


def export_program(
    model: PolarBEV, example: tuple[torch.Tensor, torch.Tensor] | None = None
) -> torch.export.ExportedProgram:
    """``torch.export.export`` of the flat-output model, batch dimension dynamic.

    The ops dispatch as they would when the model runs on its device: on CUDA the fused ops enter
    the graph as ``torch.ops.polarbev.*`` custom ops (see :func:`custom_ops_in`), on CPU the
    reference path as aten ops. ``example`` (batch >= 2) defaults to :func:`example_inputs` on the
    model's device. The model is put in eval mode (the program records inference behaviour).
    :class:`ProgramPolarBEV` runs the program behind the model's input check.
    """
    if not isinstance(model, PolarBEV):
        raise InputTypeError(f"model must be a polarbev.PolarBEV, got {type(model).__name__}")
    device = next(model.parameters()).device
    images, lidar2img = example if example is not None else example_inputs(model.config, device=device)
    _check_example(model, images, lidar2img)
    batch = torch.export.Dim("batch", min=1, max=1024)
    return torch.export.export(FlatOutputs(model).eval(), (images, lidar2img), dynamic_shapes=({0: batch}, {0: batch}))


def custom_ops_in(program: torch.export.ExportedProgram) -> set[str]:
    """Names of the ``polarbev::`` custom ops called in an exported program's graph."""
    return {
        node.target.name()
        for node in program.graph.nodes
        if node.op == "call_function" and getattr(node.target, "namespace", None) == "polarbev"
    }
