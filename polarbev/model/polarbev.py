"""The PolarBEV network: images + calibration in, Cartesian BEV maps out."""

from __future__ import annotations

import torch
from torch import nn

from polarbev import ops
from polarbev.config import BEVGridConfig, PolarBEVConfig
from polarbev.geometry import cartesian_to_polar_indices, query_cell_centres
from polarbev.model.auxiliary import AuxiliaryHeads
from polarbev.model.bev_encoder import BEVEncoderDecoder, Heads
from polarbev.model.depth_transform import DepthViewTransform
from polarbev.model.image_encoder import ImageEncoder
from polarbev.model.normalization import normalize_images, pixel_statistics
from polarbev.model.queries import GridQueries
from polarbev.model.surface import SamplingIteration, SurfaceInit
from polarbev.model.validation import check_inputs


class PolarBEV(nn.Module):
    """PolarBEV as a drop-in ``nn.Module``.

    ``PolarBEV()`` is the paper's speed-table model: Cartesian setting 2, 224x480 input, T = 2,
    a 400 x 100 polar grid, about 7.4 M parameters.

    Forward: ``images`` (B, N, 3, H, W), either uint8 RGB pixels 0..255 (what the dataset gives;
    normalised here, on their device, as ``(pixel / 255 - config.image.mean) / config.image.std`` in
    float32 and then cast to the parameters' dtype) or already ImageNet-normalised floats in the
    parameters' dtype; ``lidar2img`` (B, N, 4, 4) mapping a
    BEV-frame point (metres, x forward, y left, z up) to (u*d, v*d, d, 1) in input pixels.
    Returns a dict:

    - ``segmentation`` (B, 2, X, Y) logits (background, vehicle) on the Cartesian grid;
    - ``offset`` (B, 2, X, Y) instance-centre offsets in Cartesian cells;
    - ``centerness`` (B, 1, X, Y) in [0, 1];
    - ``auxiliary`` list of T - 1 dicts, the deep-supervision predictions after iterations 1..T-1
      (``segmentation`` (B, 2, X, Y), ``offset`` (B, 2, X, Y), ``centerness`` (B, 1, X, Y) on the
      Cartesian grid); computed in training mode only (``model.train()``) and only with
      ``config.model.auxiliary_heads`` (the default), otherwise an empty list;
    - ``polar`` dict of the same three maps on the query grid, (B, *, A, R);
    - ``heights`` (B, T, A, R) metres: the surface each iteration sampled at ((B, 0, A, R) for the
      depth-based transform, ``config.model.view_transform = "depth"``, which estimates none).

    Inputs are checked first (:func:`polarbev.model.validation.check_inputs`): ``images`` must be
    uint8 or have the parameters' dtype, and both tensors must be on the parameters' device.

    ``weights_from_checkpoint=True`` builds the architecture for weights loaded next (what
    :func:`polarbev.training.load_model` does): ``config.model.pretrained_encoder`` is not read and
    the random-init warning of the encoder is not logged.
    """

    def __init__(self, config: PolarBEVConfig | None = None, *, weights_from_checkpoint: bool = False) -> None:
        super().__init__()
        self.config = config = config or PolarBEVConfig()
        model = config.model
        channels = model.feature_channels
        self.grid_shape = config.query_shape
        circular = config.wraps
        depth_based = model.view_transform == "depth"
        encoder_channels = channels + (model.num_depth_bins if depth_based else 0)
        self.image_encoder = ImageEncoder(
            encoder_channels,
            model.pretrained_encoder,
            model.encoder_name,
            weights_from_checkpoint=weights_from_checkpoint,
        )
        # the height-based transform's parts (None / empty for the depth-based one), in the order that
        # fixes the parameter order of checkpoints and optimiser states
        self.queries = None if depth_based else GridQueries(self.grid_shape, channels, model.decomposed_embedding)
        self.surface = None if depth_based else SurfaceInit(channels, model.z_range, model.z_hypothesis)
        self.iterations = nn.ModuleList(
            SamplingIteration(
                channels,
                model.num_cameras,
                self.grid_shape,
                circular,
                model.learned_camera_weights,
                update_height=index < model.num_iterations - 1,
            )
            for index in range(0 if depth_based else model.num_iterations)
        )
        self.auxiliary_heads = nn.ModuleList(
            AuxiliaryHeads(channels)
            for _ in range(model.num_iterations - 1 if model.auxiliary_heads and not depth_based else 0)
        )
        self.depth_transform = DepthViewTransform(config, circular) if depth_based else None
        self.bev_encoder = BEVEncoderDecoder(channels, circular)
        self.heads = Heads(channels, circular)
        cells, indices = self._geometry()
        self.register_buffer("cells", cells, persistent=False)
        self.register_buffer("cartesian_indices", indices, persistent=False)
        mean, std = pixel_statistics(config.image)
        self.register_buffer("pixel_mean", mean, persistent=False)
        self.register_buffer("pixel_std", std, persistent=False)

    def _geometry(self, device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Float32 cell centres (P, 2) metres and, on the polar grid, the fractional (angle, radius)
        index of every Cartesian cell (X, Y, 2) (None on the rectangular grid), on ``device``
        (None: the default device, e.g. ``meta`` while building under ``torch.device("meta")``)."""
        config = self.config
        indices = None
        if config.grid.kind == "polar":
            indices = cartesian_to_polar_indices(
                config.bev, config.grid.num_angular, config.grid.num_radial, config.max_radius
            ).to(device)
        return query_cell_centres(config).to(device), indices

    def keep_geometry_float32(self) -> None:
        """Rebuild the geometry buffers in float32 if a cast of the whole model (``model.half()``,
        ``model.to(torch.bfloat16)``) rounded them: 400 angular bins and 50 m need more than a
        half-precision mantissa (bfloat16 moves a Cartesian cell's source by up to a bin). The pixel
        mean and std (3, 1, 1) are rebuilt in float32 too, so that uint8 images are normalised as the
        float32 data pipeline did. ``forward`` calls it; it costs nothing while the buffers are float32."""
        if self.cells.dtype != torch.float32:
            self.cells, self.cartesian_indices = self._geometry(self.cells.device)
        if self.pixel_mean.dtype != torch.float32:
            self.pixel_mean, self.pixel_std = pixel_statistics(self.config.image, self.pixel_mean.device)

    def normalize(self, images: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        """uint8 RGB images (B, N, 3, H, W) -> ImageNet-normalised (B, N, 3, H, W) in ``dtype``
        (:func:`polarbev.model.normalization.normalize_images` with ``config.image``'s mean and std);
        floating images are returned as they are."""
        if images.dtype != torch.uint8:
            return images
        self.keep_geometry_float32()
        return normalize_images(images, self.pixel_mean, self.pixel_std, dtype)

    def to_cartesian(self, grid_map: torch.Tensor) -> torch.Tensor:
        """(B, C, A, R) query-grid map -> (B, C, X, Y) Cartesian map (identity on the rectangular grid)."""
        if self.cartesian_indices is None:
            return grid_map
        return ops.polar_to_cartesian(grid_map, self.cartesian_indices)

    def resample(self, polar: dict[str, torch.Tensor], bev: BEVGridConfig) -> dict[str, torch.Tensor]:
        """The head maps of ``polar`` (B, *, A, R) on another Cartesian grid ``bev``, (B, *, X', Y').

        The polar map is resolution-free, so one model can be scored on settings 1 and 2; offsets
        are rescaled from this model's cells to ``bev``'s cells. ``bev`` must lie within R_max.
        """
        if bev.same_cells(self.config.bev):
            return {name: self.to_cartesian(value) for name, value in polar.items()}
        if self.cartesian_indices is None or bev.half_diagonal > self.config.max_radius + 1e-6:
            raise ValueError(
                f"cannot resample this model's {self.config.grid.kind} grid (R_max {self.config.max_radius:.1f} m) "
                f"onto {bev}: only a polar model whose R_max covers the grid can"
            )
        grid = self.config.grid
        indices = cartesian_to_polar_indices(bev, grid.num_angular, grid.num_radial, self.config.max_radius)
        indices = indices.to(self.cartesian_indices.device)
        maps = {name: ops.polar_to_cartesian(value, indices) for name, value in polar.items()}
        maps["offset"] = maps["offset"] * (self.config.bev.resolution / bev.resolution)
        return maps

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """(B, N, 3, H, W) ImageNet-normalised images (see :meth:`normalize`) -> (B, N, H/8, W/8, C)
        channels-last features (C + D channels for the depth-based transform: features, then depth logits)."""
        batch, cameras = images.shape[:2]
        features = self.image_encoder(images.flatten(0, 1))
        return features.permute(0, 2, 3, 1).reshape(batch, cameras, *features.shape[-2:], features.shape[1])

    def initial_queries(self, batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The input-independent start of the sampling iterations for ``batch`` samples.

        Returns positional queries (P, C), content (B, C, A, R) (a broadcast view) and the initial
        height logits (B, P) float32. Height-based transform only.
        """
        if self.queries is None or self.surface is None:
            raise RuntimeError("the depth-based view transform has no queries; call view_transform instead")
        positional, content_cells = self.queries()
        content = content_cells.t().reshape(1, -1, *self.grid_shape).expand(batch, -1, -1, -1)
        height_logit = self.surface(positional).float().unsqueeze(0).expand(batch, -1)
        return positional, content, height_logit

    def iterate(
        self,
        features: torch.Tensor,
        lidar2img: torch.Tensor,
        start: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        auxiliary: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
        """The T sampling iterations from ``start`` (:meth:`initial_queries`).

        ``features`` (B, N, Hf, Wf, C) channels-last, ``lidar2img`` (B, N, 4, 4). Returns the content
        (B, C, A, R) after the last iteration, the heights (B, T, A, R) metres each iteration sampled
        at, and the auxiliary heads' Cartesian maps after iterations 1..T-1 (``segmentation``,
        ``offset``, ``centerness``; an empty list unless the model has auxiliary heads and ``auxiliary``).
        """
        positional, content, height_logit = start
        batch = features.shape[0]
        image_size = (self.config.image.height, self.config.image.width)
        heights = []
        maps = []
        for index, iteration in enumerate(self.iterations):
            content, height_logit, sampled_at = iteration(
                features,
                lidar2img,
                self.cells,
                positional,
                content,
                height_logit,
                self.config.model.z_range,
                image_size,
            )
            heights.append(sampled_at.reshape(batch, *self.grid_shape))
            if auxiliary and index < len(self.auxiliary_heads):
                predictions = self.auxiliary_heads[index](content)
                maps.append({name: self.to_cartesian(value) for name, value in predictions.items()})
        return content, torch.stack(heights, dim=1), maps

    def view_transform(
        self,
        features: torch.Tensor,
        lidar2img: torch.Tensor,
        start: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
        auxiliary: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, list[dict[str, torch.Tensor]]]:
        """Image features (B, N, Hf, Wf, C or C + D) -> (content (B, C, A, R), heights (B, T, A, R)
        metres, auxiliary Cartesian maps), by the configured transform: :meth:`iterate` from
        ``start`` (default :meth:`initial_queries`) for ``"height"``; the depth splat for ``"depth"``,
        whose heights are (B, 0, A, R) (it estimates no surface) and which has no auxiliary heads."""
        if self.depth_transform is not None:
            image_size = (self.config.image.height, self.config.image.width)
            content = self.depth_transform(features, lidar2img, image_size)
            heights = content.new_zeros((content.shape[0], 0, *self.grid_shape), dtype=torch.float32)
            return content, heights, []
        return self.iterate(features, lidar2img, start or self.initial_queries(features.shape[0]), auxiliary)

    def forward(self, images: torch.Tensor, lidar2img: torch.Tensor) -> dict[str, object]:
        stem = self.image_encoder.stem[0].weight  # the first layer the images meet
        check_inputs(images, lidar2img, self.config, stem.dtype, stem.device)
        self.keep_geometry_float32()
        features = self.encode_images(self.normalize(images, stem.dtype)).contiguous()
        content, heights, auxiliary = self.view_transform(features, lidar2img, auxiliary=self.training)
        polar = self.heads(self.bev_encoder(content))
        outputs: dict[str, object] = {name: self.to_cartesian(value) for name, value in polar.items()}
        outputs["auxiliary"] = auxiliary
        outputs["polar"] = polar
        outputs["heights"] = heights
        return outputs
