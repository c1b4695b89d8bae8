"""Typed configuration of PolarBEV and the paper's presets.

Every number here comes from the method description (grids, image sizes, network widths).
Configurations are frozen dataclasses; derive variants with :func:`dataclasses.replace` or
the preset helpers at the bottom of this module.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

from polarbev.errors import OptionError
from polarbev.fields import check_fields, field_types, unknown_name
from polarbev.options import POSITIVE_FLOAT, POSITIVE_INT

GridKind = Literal["polar", "rectangular"]
VisibilityMode = Literal["mask", "keep", "ignore"]
ViewTransform = Literal["height", "depth"]
Rasterisation = Literal["paper", "exact"]
RASTERISATIONS: tuple[Rasterisation, ...] = ("paper", "exact")

CAMERA_NAMES: tuple[str, ...] = (
    "CAM_FRONT_LEFT",
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_LEFT",
    "CAM_BACK",
    "CAM_BACK_RIGHT",
)
"""The nuScenes camera order used everywhere in the package."""


@dataclass(frozen=True)
class BEVGridConfig:
    """Cartesian BEV grid of the labels, losses, metrics and model outputs.

    Cell (i, j) has its centre at ``(x_min + (i + 0.5) * resolution, y_min + (j + 0.5) *
    resolution)`` metres in the BEV frame (x forward, y left); tensors are indexed
    ``[..., x_index, y_index]``.

    ``rasterisation`` is how a box's footprint becomes label cells (:func:`polarbev.data.labels.rasterise`):
    ``"paper"`` (the default, the convention of the paper's, FIERY's and Lift-Splat's numbers: corners
    rounded to the nearest cell index, the polygon filled with its boundary, the instance centre the
    rounded mean cell) or ``"exact"`` (the cells whose centre lies inside the footprint, centre the
    exact mean cell). It changes the labels only, never the cells: :meth:`same_cells` compares grids
    without it.
    """

    x_range: tuple[float, float] = (-50.0, 50.0)
    y_range: tuple[float, float] = (-50.0, 50.0)
    resolution: float = 0.5
    rasterisation: Rasterisation = "paper"

    def __post_init__(self) -> None:
        check_fields(self)
        for name, (low, high) in (("x_range", self.x_range), ("y_range", self.y_range)):
            if not high > low:
                raise OptionError(f"BEVGridConfig.{name} must be (low, high) metres with high > low, got {(low, high)}")
        POSITIVE_FLOAT.check("BEVGridConfig.resolution", self.resolution)
        if min(self.shape) < 1:
            raise OptionError(
                f"BEVGridConfig.resolution {self.resolution} m leaves a grid of {self.shape[0]} x {self.shape[1]} "
                f"cells over x_range {self.x_range}, y_range {self.y_range}; expected at least one cell each way"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """Grid size (X, Y) in cells."""
        return (
            round((self.x_range[1] - self.x_range[0]) / self.resolution),
            round((self.y_range[1] - self.y_range[0]) / self.resolution),
        )

    def same_cells(self, other: BEVGridConfig) -> bool:
        """Whether ``other`` has the same cells (ranges and resolution), whatever its rasterisation."""
        return (self.x_range, self.y_range, self.resolution) == (other.x_range, other.y_range, other.resolution)

    @property
    def half_diagonal(self) -> float:
        """Largest distance (metres) from the ego origin to a corner of the grid."""
        far_x = max(abs(self.x_range[0]), abs(self.x_range[1]))
        far_y = max(abs(self.y_range[0]), abs(self.y_range[1]))
        return math.hypot(far_x, far_y)


@dataclass(frozen=True)
class PolarGridConfig:
    """The grid of the BEV queries.

    ``kind="polar"``: ``num_angular`` bins over 360 degrees (the wrapping axis) by
    ``num_radial`` bins over ``[0, max_radius]``; ``max_radius=None`` means the half-diagonal
    of the Cartesian grid. ``kind="rectangular"`` is the paper's control: the queries sit on
    the Cartesian grid itself (axis 0 = x, axis 1 = y, no wrap) and ``num_angular`` /
    ``num_radial`` / ``max_radius`` are ignored.
    """

    kind: GridKind = "polar"
    num_angular: int = 400
    num_radial: int = 100
    max_radius: float | None = None

    def __post_init__(self) -> None:
        check_fields(self)
        POSITIVE_INT.check("PolarGridConfig.num_angular", self.num_angular)
        POSITIVE_INT.check("PolarGridConfig.num_radial", self.num_radial)
        if self.max_radius is not None:
            POSITIVE_FLOAT.check("PolarGridConfig.max_radius", self.max_radius)


@dataclass(frozen=True)
class ImageConfig:
    """Network input images: resize of the raw camera image, then a crop of the top rows.

    ``1600x900`` scaled by 0.3 is ``480x270``; cropping the top 46 rows leaves ``224x480``.
    """

    height: int = 224
    width: int = 480
    original_height: int = 900
    original_width: int = 1600
    mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("height", "width"):
            value = getattr(self, name)
            if value % 8 or value < 8:
                raise OptionError(
                    f"ImageConfig.{name} must be a positive multiple of 8 (the encoder stride), got {value}"
                )
        POSITIVE_INT.check("ImageConfig.original_height", self.original_height)
        POSITIVE_INT.check("ImageConfig.original_width", self.original_width)
        for index, value in enumerate(self.std):
            POSITIVE_FLOAT.check(f"ImageConfig.std[{index}]", value)
        if self.resized_height < self.height:
            raise OptionError(
                f"ImageConfig: the resized image ({self.resized_width}x{self.resized_height}) is shorter than the "
                f"crop ({self.width}x{self.height})"
            )

    @property
    def scale(self) -> float:
        """Resize factor applied to the raw image (width-driven)."""
        return self.width / self.original_width

    @property
    def resized_height(self) -> int:
        return round(self.original_height * self.scale)

    @property
    def resized_width(self) -> int:
        return self.width

    @property
    def crop_top(self) -> int:
        """Rows removed at the top of the resized image."""
        return self.resized_height - self.height


@dataclass(frozen=True)
class ModelConfig:
    """Network widths, iterations and the ablation switches of the paper.

    Attributes:
        feature_channels: C, the channels of image features and BEV queries.
        num_iterations: T, the number of height-update / sampling iterations.
        num_cameras: cameras of the rig (the learned camera weights have one output each).
        z_range: (Z_inf, Z_sup) metres, the range of the estimated surface.
        z_hypothesis: the initial surface height (metres).
        ring_conv: circular padding on the angular axis (False: zero padding, the ablation).
        decomposed_embedding: PED, angle + radius queries (False: one embedding per cell).
        learned_camera_weights: sigmoid camera weights (False: plain masked sum).
        auxiliary_heads: deep supervision as the authors train: after every iteration but the last, heads of
            [Linear -> LayerNorm -> ReLU -> Linear] on the query features predict segmentation, centerness
            and offset (:class:`polarbev.model.auxiliary.AuxiliaryHeads`); training only (the paper's
            parameter counts include them; eval-mode forwards, the inference engine and export skip them).
        pretrained_encoder: ImageNet weights of the encoder: ``"imagenet"`` (efficientnet-pytorch's published
            weights, downloaded once into the torch hub cache), a path to a local EfficientNet state dict,
            or None (random init).
        encoder_name: the ``efficientnet-pytorch`` variant (B4 in the paper).
        view_transform: how image features reach the BEV grid. ``"height"`` (PolarBEV): sampling at
            an estimated surface over ``num_iterations`` iterations. ``"depth"`` (the paper's
            Lift-Splat control): a categorical depth per feature pixel and a splat of the lifted
            features into the grid cells (:mod:`polarbev.model.depth_transform`); it has no queries,
            surface or iterations, so ``num_iterations``, ``z_hypothesis``, ``decomposed_embedding``,
            ``learned_camera_weights`` and ``auxiliary_heads`` do not apply (it builds no auxiliary heads).
        depth_bins: (start, stop, step) metres of the depth model's bins, ``[start, stop)`` in steps
            of ``step`` (2..50 m at 1 m: 48 bins, as Lift-Splat and FIERY); each bin lifts to its centre.
    """

    feature_channels: int = 64
    num_iterations: int = 2
    num_cameras: int = 6
    z_range: tuple[float, float] = (-10.0, 10.0)
    z_hypothesis: float = 1.0
    ring_conv: bool = True
    decomposed_embedding: bool = True
    learned_camera_weights: bool = True
    auxiliary_heads: bool = True
    pretrained_encoder: str | None = None
    encoder_name: str = "efficientnet-b4"
    view_transform: ViewTransform = "height"
    depth_bins: tuple[float, float, float] = (2.0, 50.0, 1.0)

    def __post_init__(self) -> None:
        check_fields(self)
        for name in ("feature_channels", "num_iterations", "num_cameras"):
            POSITIVE_INT.check(f"ModelConfig.{name}", getattr(self, name))
        low, high = self.z_range
        if not (high > low and low < self.z_hypothesis < high):
            raise OptionError(
                f"ModelConfig needs z_range[0] < z_hypothesis < z_range[1], got z_range {self.z_range}, "
                f"z_hypothesis {self.z_hypothesis}"
            )
        start, stop, step = self.depth_bins
        if not (0 < start < stop and step > 0 and self.num_depth_bins >= 1):
            raise OptionError(
                f"ModelConfig.depth_bins must be (start, stop, step) metres with 0 < start < stop and step > 0, "
                f"got {self.depth_bins}"
            )

    @property
    def num_depth_bins(self) -> int:
        """D, the depth model's categorical bins: ``round((stop - start) / step)``."""
        start, stop, step = self.depth_bins
        return round((stop - start) / step)


@dataclass(frozen=True)
class PolarBEVConfig:
    """Everything that defines one PolarBEV model and its data."""

    bev: BEVGridConfig = field(default_factory=BEVGridConfig)
    grid: PolarGridConfig = field(default_factory=PolarGridConfig)
    image: ImageConfig = field(default_factory=ImageConfig)
    model: ModelConfig = field(default_factory=ModelConfig)

    @property
    def max_radius(self) -> float:
        """R_max in metres (the half-diagonal of the Cartesian grid unless set)."""
        return self.grid.max_radius if self.grid.max_radius is not None else self.bev.half_diagonal

    @property
    def query_shape(self) -> tuple[int, int]:
        """Shape of the query map: (D_ang, D_rad) for polar, (X, Y) for rectangular."""
        if self.grid.kind == "rectangular":
            return self.bev.shape
        return (self.grid.num_angular, self.grid.num_radial)

    @property
    def wraps(self) -> bool:
        """Whether axis 0 of the query map is circular (polar grid with ring convolutions)."""
        return self.grid.kind == "polar" and self.model.ring_conv

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def __post_init__(self) -> None:
        check_fields(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PolarBEVConfig:
        """Inverse of :meth:`to_dict` (lists become tuples).

        Raises:
            OptionError: an unknown section or field (the nearest names suggested), a field of the wrong
                type, or a value out of its range; the message names the section or ``Class.field``.
        """
        for section in data:
            section_class(section)
        built = {}
        for name, part in SECTIONS.items():
            values = data.get(name, {})
            if not isinstance(values, dict):
                raise OptionError(f"PolarBEVConfig.{name}: expected a dict of {part.__name__} fields, got {values!r}")
            for key in values:
                field_type(name, key)
            built[name] = part(**values)
        return cls(**built)


SECTIONS: dict[str, type] = {"bev": BEVGridConfig, "grid": PolarGridConfig, "image": ImageConfig, "model": ModelConfig}
"""The sections of :class:`PolarBEVConfig` (the ``SECTION`` of ``--set SECTION.FIELD=VALUE``) and their dataclasses."""


def section_class(section: str) -> type:
    """The dataclass of ``section``; :class:`OptionError` naming the nearest sections for an unknown one."""
    if section not in SECTIONS:
        raise OptionError(unknown_name("config section", section, SECTIONS))
    return SECTIONS[section]


def field_type(section: str, name: str) -> Any:
    """The declared type of field ``name`` of ``section``; :class:`OptionError` naming the nearest fields
    for an unknown one."""
    part = section_class(section)
    types = field_types(part)
    if name not in types:
        raise OptionError(unknown_name(f"{part.__name__} field", name, types))
    return types[name]


def apply_overrides(config: PolarBEVConfig, overrides: dict[str, dict[str, Any]]) -> PolarBEVConfig:
    """``config`` with ``overrides`` (``{"model": {"num_iterations": 3}}``) replacing fields section by section.

    Raises:
        OptionError: an unknown section or field, a value of the wrong type or out of its range (each
            section's own checks), named.
    """
    data = config.to_dict()
    for section, values in overrides.items():
        section_class(section)
        if not isinstance(values, dict):
            raise OptionError(f"overrides of section {section!r}: expected a dict of fields, got {values!r}")
        data[section].update(values)
    return PolarBEVConfig.from_dict(data)


# ---------------------------------------------------------------------------------------
# Presets
# ---------------------------------------------------------------------------------------

SETTING1 = BEVGridConfig(x_range=(-50.0, 50.0), y_range=(-25.0, 25.0), resolution=0.25)
"""Cartesian setting 1 ("PON"): 100 m x 50 m at 0.25 m, 400 x 200 cells."""

SETTING2 = BEVGridConfig(x_range=(-50.0, 50.0), y_range=(-50.0, 50.0), resolution=0.5)
"""Cartesian setting 2 ("LSS"): 100 m x 100 m at 0.5 m, 200 x 200 cells (the default)."""

IMAGE_224x480 = ImageConfig(height=224, width=480)
IMAGE_448x960 = ImageConfig(height=448, width=960)


def setting1(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """``config`` (default: the default model) on Cartesian setting 1."""
    return replace(config or PolarBEVConfig(), bev=SETTING1)


def setting2(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """``config`` (default: the default model) on Cartesian setting 2."""
    return replace(config or PolarBEVConfig(), bev=SETTING2)


def fast_224x480(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """The fast input size, 224 x 480 (the paper's speed tables)."""
    return replace(config or PolarBEVConfig(), image=IMAGE_224x480)


def large_448x960(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """The large input size, 448 x 960."""
    return replace(config or PolarBEVConfig(), image=IMAGE_448x960)


def with_polar_grid(
    config: PolarBEVConfig | None = None,
    num_angular: int = 400,
    num_radial: int = 100,
    max_radius: float | None = None,
) -> PolarBEVConfig:
    """The polar grid (D_ang, D_rad, R_max) ablation."""
    config = config or PolarBEVConfig()
    return replace(config, grid=PolarGridConfig("polar", num_angular, num_radial, max_radius))


def with_iterations(config: PolarBEVConfig | None = None, num_iterations: int = 2) -> PolarBEVConfig:
    """The number of height iterations T (the paper uses 1, 2, 3, 6)."""
    config = config or PolarBEVConfig()
    return replace(config, model=replace(config.model, num_iterations=num_iterations))


def with_model(config: PolarBEVConfig | None = None, **switches: Any) -> PolarBEVConfig:
    """Any :class:`ModelConfig` field, e.g. ``with_model(ring_conv=False)``."""
    config = config or PolarBEVConfig()
    return replace(config, model=replace(config.model, **switches))


def rectangular_grid(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """Control ablation: queries on the Cartesian grid instead of the polar one."""
    config = config or PolarBEVConfig()
    return replace(config, grid=replace(config.grid, kind="rectangular"))


def zero_padding(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """Ablation: zero padding along the angular axis instead of ring convolutions."""
    return with_model(config, ring_conv=False)


def per_cell_embedding(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """Ablation: one learned embedding per cell instead of PED."""
    return with_model(config, decomposed_embedding=False)


def masked_sum(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """Ablation: plain masked sum over cameras instead of learned camera weights."""
    return with_model(config, learned_camera_weights=False)


def auxiliary_heads(config: PolarBEVConfig | None = None, enabled: bool = True) -> PolarBEVConfig:
    """Deep supervision after every iteration but the last (on by default; ``enabled=False`` turns it off)."""
    return with_model(config, auxiliary_heads=enabled)


def tiny(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """A small model for CPU checks and the demo: 64x128 inputs, an EfficientNet-B0 encoder
    (cut at stride 16 like B4), 32-channel features, a 64 x 24 polar grid on a 40 m x 40 m area
    at 0.5 m (80 x 80 cells), T = 2.

    It keeps every part of the architecture; only sizes shrink.
    """
    config = config or PolarBEVConfig()
    return replace(
        config,
        bev=BEVGridConfig(x_range=(-20.0, 20.0), y_range=(-20.0, 20.0), resolution=0.5),
        grid=PolarGridConfig("polar", num_angular=64, num_radial=24),
        image=ImageConfig(height=64, width=128),
        model=replace(config.model, feature_channels=32, encoder_name="efficientnet-b0"),
    )


def ablation_base(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """The paper's ablation base: Cartesian setting 2, 224 x 480 input, T = 3, the 400 x 100 polar grid
    (training masks visibility-1 vehicles, :class:`polarbev.training.TrainConfig`'s default)."""
    return with_iterations(fast_224x480(setting2(config)), 3)


def depth_transform(config: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """The depth-based (Lift-Splat) view transform instead of the height-based one."""
    return with_model(config, view_transform="depth")


def _ablation_variants() -> dict[str, Callable[[PolarBEVConfig], PolarBEVConfig]]:
    """The change each ablation row makes to a base configuration, by row name."""
    variants: dict[str, Callable[[PolarBEVConfig], PolarBEVConfig]] = {
        "polar": lambda base: base,
        "rectangular": rectangular_grid,
        "depth": depth_transform,
        "no_ring_conv": zero_padding,
        "no_ped": per_cell_embedding,
        "no_ring_conv_no_ped": lambda base: per_cell_embedding(zero_padding(base)),
    }
    for angular in (50, 100, 200, 400, 600):
        variants[f"ang{angular}"] = functools.partial(with_polar_grid, num_angular=angular, num_radial=100)
    for radial in (50, 100, 142):
        variants[f"rad{radial}"] = functools.partial(with_polar_grid, num_angular=400, num_radial=radial)
    for iterations in (1, 2, 3, 6):
        variants[f"T{iterations}"] = functools.partial(with_iterations, num_iterations=iterations)
    return variants


ABLATION_VARIANTS = _ablation_variants()
"""Row name -> the change that row of the paper's ablation tables makes to the base: ``polar`` (the
base itself), ``rectangular``, ``depth``, ``no_ring_conv``, ``no_ped``, ``no_ring_conv_no_ped``,
``ang50`` .. ``ang600`` (angular bins at 100 radial), ``rad50`` / ``rad100`` / ``rad142`` (radial bins
at 400 angular), ``T1`` .. ``T6``. ``ang400``, ``rad100`` and ``T3`` equal ``polar`` on
:func:`ablation_base`, under the names their tables use."""


def ablation_config(row: str, base: PolarBEVConfig | None = None) -> PolarBEVConfig:
    """Ablation row ``row`` (a key of :data:`ABLATION_VARIANTS`) applied to ``base`` (default:
    :func:`ablation_base`); ``KeyError`` lists the rows."""
    if row not in ABLATION_VARIANTS:
        raise KeyError(f"unknown ablation row {row!r}; choose one of {sorted(ABLATION_VARIANTS)}")
    return ABLATION_VARIANTS[row](base or ablation_base())


PRESETS = {
    "default": PolarBEVConfig,
    "setting1": setting1,
    "setting2": setting2,
    "fast_224x480": fast_224x480,
    "large_448x960": large_448x960,
    "rectangular": rectangular_grid,
    "zero_padding": zero_padding,
    "per_cell_embedding": per_cell_embedding,
    "masked_sum": masked_sum,
    "no_auxiliary_heads": functools.partial(auxiliary_heads, enabled=False),
    "tiny": tiny,
    "depth": depth_transform,
    **{f"ablation/{row}": functools.partial(ablation_config, row) for row in ABLATION_VARIANTS},
}
"""Named presets; each builds a :class:`PolarBEVConfig` when called with no arguments."""


def preset(name: str) -> PolarBEVConfig:
    """The named preset; ``KeyError`` lists the valid names."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]()
