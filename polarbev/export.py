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
import importlib.util
import json
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn

from polarbev.config import PolarBEVConfig
from polarbev.geometry import ring_rig_lidar2img
from polarbev.inference.agreement import vehicle_iou
from polarbev.model import PolarBEV
from polarbev.model.normalization import normalize_images, pixel_statistics
from polarbev.model.validation import check_inputs
from polarbev.runtime import set_backend

Exporter = Literal["dynamo", "torchscript"]

DEFAULT_OPSET = 18
"""ONNX opset of the export: >= 16 for GridSample; 18 is what torch's dynamo exporter emits natively."""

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


def _check_example(model: PolarBEV, images: torch.Tensor, lidar2img: torch.Tensor) -> None:
    """Reject example inputs the model cannot take, naming the expected shapes."""
    try:
        check_inputs(images, lidar2img, model.config)
    except ValueError as error:
        expected = input_shapes(model.config)
        raise ValueError(f"cannot export with these inputs: {error} (the model expects {expected})") from error
    if images.shape[0] < 2:
        raise ValueError("export with a batch of at least 2 examples, so the batch dimension stays dynamic")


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
        opset: ONNX opset, >= 16 (GridSample).
        exporter: ``"dynamo"`` (needs ``onnxscript``) or ``"torchscript"``.

    Returns:
        ``path``. The file records the model's configuration under the metadata key
        :data:`CONFIG_METADATA_KEY`, which :class:`OnnxPolarBEV` reads.
    """
    if model.config.model.view_transform == "depth":
        raise ValueError(
            "ONNX export covers the height-based view transform only: the depth-based model's splat index "
            "(a sort and a searchsorted of the frustum points) has no ONNX conversion; export it with "
            "torch.export instead (polarbev.export.export_program)"
        )
    if opset < 16:
        raise ValueError(f"the model needs ONNX opset >= 16 (GridSample), got {opset}")
    if exporter not in ("dynamo", "torchscript"):
        raise ValueError(f"exporter must be 'dynamo' or 'torchscript', got {exporter!r}")
    if exporter == "dynamo" and importlib.util.find_spec("onnxscript") is None:
        raise ImportError("the dynamo ONNX exporter needs onnxscript: pip install 'polarbev[export]'")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cpu_model = model if next(model.parameters()).device.type == "cpu" else copy.deepcopy(model).cpu()
    images, lidar2img = example if example is not None else example_inputs(model.config)
    images, lidar2img = cpu_model.normalize(images.cpu(), torch.float32).float(), lidar2img.cpu().float()
    _check_example(cpu_model, images, lidar2img)
    # The exporters restore the wrapper's training flag recursively afterwards: build it in eval mode.
    wrapper = FlatOutputs(cpu_model).eval()
    with set_backend("reference"), torch.no_grad(), warnings.catch_warnings():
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
            program.save(str(path))
        else:
            torch.onnx.export(
                wrapper,
                (images, lidar2img),
                str(path),
                dynamo=False,
                opset_version=opset,
                input_names=list(INPUT_NAMES),
                output_names=list(OUTPUT_NAMES),
                dynamic_axes={name: {0: "batch"} for name in INPUT_NAMES + OUTPUT_NAMES},
            )
    _write_config_metadata(path, model.config)
    return path


def _write_config_metadata(path: Path, config: PolarBEVConfig) -> None:
    import onnx

    proto = onnx.load(str(path))
    entry = next((item for item in proto.metadata_props if item.key == CONFIG_METADATA_KEY), None)
    entry = entry or proto.metadata_props.add()
    entry.key, entry.value = CONFIG_METADATA_KEY, json.dumps(config.to_dict())
    onnx.save(proto, str(path))


class OnnxPolarBEV:
    """An onnxruntime session of an exported PolarBEV, with shape checks before every run.

    ``runner(images, lidar2img)`` takes numpy arrays or torch tensors, images (B, N, 3, H, W)
    (ImageNet-normalised float32, or uint8 pixels normalised here with the stored config's mean and
    std) and lidar2img (B, N, 4, 4) with the N, H, W fixed at export (any B), and returns a dict of numpy
    arrays: segmentation (B, 2, X, Y), offset (B, 2, X, Y), centerness (B, 1, X, Y).
    ``input_shapes`` holds the graph's input shapes (the batch as a name), ``config`` the exported
    model's :class:`PolarBEVConfig` (None for a file without the polarbev metadata).
    """

    def __init__(self, path: str | Path, providers: list[str] | None = None) -> None:
        import onnxruntime

        self.path = Path(path)
        self.session = onnxruntime.InferenceSession(str(self.path), providers=providers or ["CPUExecutionProvider"])
        inputs = {item.name: item for item in self.session.get_inputs()}
        if set(inputs) != set(INPUT_NAMES):
            raise ValueError(f"{self.path} has inputs {sorted(inputs)}, expected {list(INPUT_NAMES)}")
        self.input_shapes = {name: tuple(inputs[name].shape) for name in INPUT_NAMES}
        stored = self.session.get_modelmeta().custom_metadata_map.get(CONFIG_METADATA_KEY)
        self.config = PolarBEVConfig.from_dict(json.loads(stored)) if stored else None
        self._pixel_statistics = pixel_statistics(self.config.image) if self.config is not None else None

    def expected_shape(self, name: str) -> str:
        """The shape of input ``name`` as text, the dynamic batch shown as ``B``."""
        dims = [dim if isinstance(dim, int) else "B" for dim in self.input_shapes[name]]
        return "(" + ", ".join(str(dim) for dim in dims) + ")"

    def check(self, images: np.ndarray, lidar2img: np.ndarray) -> None:
        """Raise ``ValueError`` naming the expected shape when an input does not fit the exported graph."""
        batch = None
        for name, array in zip(INPUT_NAMES, (images, lidar2img), strict=True):
            expected = self.input_shapes[name]
            fits = array.ndim == len(expected) and all(
                not isinstance(dim, int) or dim == size for dim, size in zip(expected, array.shape, strict=True)
            )
            if not fits:
                raise ValueError(
                    f"{name} must be {self.expected_shape(name)} for this exported model, got {tuple(array.shape)}"
                )
            if array.dtype != np.float32:
                raise ValueError(f"{name} must be float32, got {array.dtype}")
            if batch is not None and array.shape[0] != batch:
                raise ValueError(f"batch mismatch: images have B = {batch}, lidar2img has B = {array.shape[0]}")
            batch = array.shape[0]

    def __call__(self, images: Any, lidar2img: Any) -> dict[str, np.ndarray]:
        arrays = [_as_array(item) for item in (images, lidar2img)]
        if arrays[0].dtype == np.uint8 and self._pixel_statistics is not None:
            arrays[0] = normalize_images(torch.from_numpy(arrays[0]), *self._pixel_statistics, torch.float32).numpy()
        self.check(*arrays)
        outputs = self.session.run(list(OUTPUT_NAMES), dict(zip(INPUT_NAMES, arrays, strict=True)))
        return dict(zip(OUTPUT_NAMES, outputs, strict=True))


def _as_array(value: Any) -> np.ndarray:
    return value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)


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
    """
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
