"""Running an AOTInductor package of the inference engine in a process that neither imports the
model code nor compiles anything.

A package (built by :func:`polarbev.inference.aoti_package.package_engine` or ``polarbev export
--aoti``) is one ``.pt2`` file: the compiled engine for one input shape (B, N, 3, H, W), its weights,
and a :class:`PackageSpec` in its metadata. :func:`load_package` opens it with
``torch._inductor.aoti_load_package`` (PyTorch's documented loader) and returns a
:class:`PackagedEngine`, which checks every input against the spec before it reaches the compiled
code and, on a GPU, replays the package's forward as a CUDA graph. The same file loads from C++ with
``torch::inductor::AOTIModelPackageLoader`` (docs/engine.md).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import zipfile
from pathlib import Path

import torch

from polarbev.errors import InputTypeError, InputValueError, MissingInputError
from polarbev.inference.graphs import CapturedCall

LOGGER = logging.getLogger(__name__)

SPEC_KEY = "polarbev.spec"
"""The package metadata entry holding the :class:`PackageSpec` as JSON."""
FORMAT = 1
"""The version of :class:`PackageSpec` this module reads."""
CALIBRATION_DTYPES = (torch.float32, torch.float64)

Outputs = tuple[torch.Tensor, torch.Tensor, torch.Tensor]
"""The package's outputs: Cartesian (B, 5, X, Y) and polar (B, 5, A, R) stacked head maps in the
package's dtype, and heights (B, T, A, R) metres, float32."""


@dataclasses.dataclass(frozen=True)
class PackageSpec:
    """What a package was built for and returns.

    Attributes:
        images: (B, N, 3, H, W), the only images shape it takes (uint8 RGB pixels 0..255).
        dtype: the engine's dtype (``"float16"``, ``"bfloat16"``, ``"float32"``): its head maps'.
        device: the device type it runs on (``"cuda"`` or ``"cpu"``).
        head_channels: head name -> (first, end) channel of the stacked head maps.
        config: the model's configuration (``PolarBEVConfig.to_dict()``).
        torch: the PyTorch version that built it (AOTInductor code runs on that version).
        format: :data:`FORMAT` of the writer.
    """

    images: tuple[int, int, int, int, int]
    dtype: str
    device: str
    head_channels: dict[str, tuple[int, int]]
    config: dict
    torch: str
    format: int = FORMAT

    @property
    def lidar2img(self) -> tuple[int, int, int, int]:
        """(B, N, 4, 4)."""
        return (self.images[0], self.images[1], 4, 4)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str, source: Path) -> PackageSpec:
        """The spec in ``text`` (``source`` names the package in errors)."""
        try:
            fields = json.loads(text)
            if fields.get("format") != FORMAT:
                raise InputValueError(
                    f"{source}: package format {fields.get('format')!r}, this polarbev reads format {FORMAT}; "
                    "rebuild it with this version's polarbev export --aoti"
                )
            fields["images"] = tuple(fields["images"])
            fields["head_channels"] = {name: tuple(span) for name, span in fields["head_channels"].items()}
            return cls(**fields)
        except (ValueError, KeyError, TypeError, AttributeError) as error:
            if isinstance(error, InputValueError):
                raise
            raise InputValueError(f"{source}: unreadable {SPEC_KEY} metadata ({error})") from error


def _open(path: Path) -> tuple[object, PackageSpec]:
    """The loaded AOTInductor model of ``path`` and its spec; clear errors for anything else."""
    if not path.is_file():
        raise MissingInputError(f"no AOTInductor package at {path} (build one with polarbev export --aoti)")
    if not zipfile.is_zipfile(path):
        raise InputValueError(f"{path} is not an AOTInductor package (.pt2, a zip archive); it may be truncated")
    try:
        compiled = torch._inductor.aoti_load_package(str(path))
    except RuntimeError as error:
        raise InputValueError(
            f"{path}: PyTorch {torch.__version__} cannot load this package ({str(error).splitlines()[0]}); "
            "a package runs on the PyTorch version and device type that built it"
        ) from error
    metadata = compiled.get_metadata()
    if SPEC_KEY not in metadata:
        raise InputValueError(f"{path} is an AOTInductor package but not polarbev's (no {SPEC_KEY} metadata)")
    return compiled, PackageSpec.from_json(metadata[SPEC_KEY], path)


class PackagedEngine:
    """The inference engine of a package: ``engine(images, lidar2img)`` -> the model's output dict.

    Inputs: images (B, N, 3, H, W) uint8 RGB pixels of exactly the package's shape
    (``spec.images``), lidar2img (B, N, 4, 4) float32 or float64, each on the package's device or in
    host memory (copied in; pinned host memory copies fastest). Outputs: ``segmentation``
    (B, 2, X, Y), ``offset`` (B, 2, X, Y), ``centerness`` (B, 1, X, Y), ``polar`` (the same maps on
    the (A, R) grid), in the package's dtype, and ``heights`` (B, T, A, R) metres float32, all on
    the package's device; the head maps are views of one stacked tensor per grid.

    With ``cuda_graph`` (default on a GPU) the package's forward is captured once, at load, and
    replayed: the host launches one graph instead of every kernel. Outputs are fresh tensors when
    ``copy_outputs`` (default), otherwise the graph's static outputs, overwritten by the next call.
    """

    def __init__(self, path: str | Path, *, cuda_graph: bool | None = None, copy_outputs: bool = True) -> None:
        self.path = Path(path)
        self.compiled, self.spec = _open(self.path)
        if self.spec.torch != torch.__version__:
            LOGGER.warning("%s was built with PyTorch %s, this is %s", self.path, self.spec.torch, torch.__version__)
        on_cuda = self.spec.device == "cuda"
        if on_cuda and not torch.cuda.is_available():
            raise InputValueError(f"{self.path} runs on a CUDA GPU and this process has none")
        self.device = torch.device("cuda", torch.cuda.current_device()) if on_cuda else torch.device(self.spec.device)
        self.cuda_graph = self.device.type == "cuda" if cuda_graph is None else cuda_graph
        if self.cuda_graph and self.device.type != "cuda":
            raise InputValueError(f"cuda_graph=True needs a CUDA package, {self.path} runs on {self.device}")
        self.copy_outputs = copy_outputs
        self._graph: CapturedCall | None = None
        if self.cuda_graph:
            example = (
                torch.zeros(self.spec.images, dtype=torch.uint8, device=self.device),
                torch.eye(4, device=self.device).expand(self.spec.lidar2img).contiguous(),
            )
            try:
                with torch.inference_mode():
                    self._graph = CapturedCall(self.run_tensors, example, capture_error_mode="relaxed")
            except RuntimeError as error:  # this PyTorch's AOTInductor runtime may not be capturable
                LOGGER.warning("%s: no CUDA graph, the package runs launch by launch (%s)", self.path, error)
                self.cuda_graph = False

    def run_tensors(self, images: torch.Tensor, lidar2img: torch.Tensor) -> Outputs:
        """The package's forward on checked tensors already on its device (what the graph holds)."""
        cartesian, polar, heights = self.compiled(images, lidar2img)
        return cartesian, polar, heights

    def check_inputs(self, images: object, lidar2img: object) -> None:
        """``InputTypeError`` / ``InputValueError`` naming the argument, what the package takes and what was found."""
        spec = self.spec
        for name, value, shape in (("images", images, spec.images), ("lidar2img", lidar2img, spec.lidar2img)):
            if not isinstance(value, torch.Tensor):
                raise InputTypeError(f"{name} must be a torch.Tensor of shape {shape}, got {type(value).__name__}")
            if tuple(value.shape) != shape:
                raise InputValueError(
                    f"{name} must have shape {shape} (the shape {self.path.name} was built for; build a package "
                    f"for another with polarbev export --aoti --batch), got {tuple(value.shape)}"
                )
            if value.device.type != "cpu" and value.device != self.device:
                raise InputTypeError(f"{name} must be on {self.device} or in host memory, got {value.device}")
        if images.dtype != torch.uint8:
            raise InputTypeError(
                f"images must be uint8 RGB pixels 0..255 (the package normalises them itself), got {images.dtype}"
            )
        if lidar2img.dtype not in CALIBRATION_DTYPES:
            raise InputTypeError(f"lidar2img must be float32 or float64, got {lidar2img.dtype}")
        if lidar2img.device.type == "cpu" and not bool(torch.isfinite(lidar2img).all()):
            raise InputValueError("lidar2img must be finite, got NaN or inf entries")

    @torch.inference_mode()
    def __call__(self, images: torch.Tensor, lidar2img: torch.Tensor) -> dict[str, object]:
        self.check_inputs(images, lidar2img)
        if self._graph is not None:
            cartesian, polar, heights = self._graph(images, lidar2img)
            if self.copy_outputs:
                cartesian, polar, heights = cartesian.clone(), polar.clone(), heights.clone()
        else:
            images = images.to(self.device)
            cartesian, polar, heights = self.run_tensors(images, lidar2img.to(self.device, torch.float32))
        outputs: dict[str, object] = self.split_heads(cartesian)
        outputs["auxiliary"] = []
        outputs["polar"] = self.split_heads(polar)
        outputs["heights"] = heights
        return outputs

    def split_heads(self, stacked: torch.Tensor) -> dict[str, torch.Tensor]:
        """(B, 5, *, *) stacked head maps -> the head name -> its channels (views)."""
        return {name: stacked[:, first:end] for name, (first, end) in self.spec.head_channels.items()}


def load_package(path: str | Path, *, cuda_graph: bool | None = None, copy_outputs: bool = True) -> PackagedEngine:
    """Load the AOTInductor package at ``path`` (see :class:`PackagedEngine` for the arguments).

    Raises:
        MissingInputError: no file at ``path``.
        InputValueError: not an AOTInductor package, not polarbev's, of another format, or not
            loadable by this PyTorch (a package runs on the version and device type that built it);
            a CUDA package in a process without a GPU.
    """
    return PackagedEngine(path, cuda_graph=cuda_graph, copy_outputs=copy_outputs)
