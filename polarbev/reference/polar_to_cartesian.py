"""Pure-torch reference of ``polar_to_cartesian``: bilinear resampling of a polar map at
fractional (angular, radial) indices, wrapping on the angular axis."""

from __future__ import annotations

import torch

from polarbev.reference.checks import expect_same_device, expect_shape


def check_polar_to_cartesian_inputs(polar: torch.Tensor, sample_indices: torch.Tensor) -> None:
    """The one argument check of ``polar_to_cartesian`` (reference, kernels and fake implementation):
    polar (B, C, D_ang, D_rad), sample_indices (X, Y, 2), floating point, on one device; a
    ``ValueError`` naming the argument, the expected shape and the one received otherwise."""
    op = "polar_to_cartesian"
    expect_shape(op, "polar", polar, [("B", None), ("C", None), ("D_ang", None), ("D_rad", None)])
    expect_shape(op, "sample_indices", sample_indices, [("X", None), ("Y", None), ("2", 2)])
    expect_same_device(op, ("polar", polar), ("sample_indices", sample_indices))


def bilinear_taps(
    sample_indices: torch.Tensor, num_angular: int, num_radial: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integer taps and weights of the wrapped-angular, clamped-radial bilinear interpolation.

    Args:
        sample_indices: (..., 2) fractional (angular, radial) indices; integers are bin centres.

    Returns:
        a0, a1: (...) angular taps in [0, D_ang), a1 = a0 + 1 modulo D_ang.
        r0, r1: (...) radial taps in [0, D_rad).
        wa, wr: (...) weights of a1 and r1 (a0 and r0 get 1 - w).
        finite: (...) bool, whether both indices are finite; where not, the taps are (0, 0) and the
            caller must give the cell zero (:func:`polar_to_cartesian` does).

    The radial index is clamped to [0, D_rad - 1] (border replication): the ego cell and the
    rim of the grid read the nearest ring instead of fading towards zero.
    """
    finite = torch.isfinite(sample_indices).all(-1)
    sample_indices = torch.where(finite.unsqueeze(-1), sample_indices, 0.0)  # every tap in range
    angular = sample_indices[..., 0]
    radial = sample_indices[..., 1].clamp(0, num_radial - 1)
    a_floor = torch.floor(angular)
    r_floor = torch.floor(radial).clamp(max=max(num_radial - 2, 0))
    wa = angular - a_floor
    wr = (radial - r_floor).clamp(0, 1)
    a0 = torch.remainder(a_floor.long(), num_angular)
    a1 = torch.remainder(a0 + 1, num_angular)
    r0 = r_floor.long()
    r1 = (r0 + 1).clamp(max=num_radial - 1)
    return a0, a1, r0, r1, wa, wr, finite


def polar_to_cartesian(polar: torch.Tensor, sample_indices: torch.Tensor) -> torch.Tensor:
    """Resample a polar map onto a Cartesian grid.

    Args:
        polar: (B, C, D_ang, D_rad) polar map.
        sample_indices: (X, Y, 2) fractional (angular, radial) index of every output cell,
            see :func:`polarbev.geometry.cartesian_to_polar_indices`.

    Returns:
        (B, C, X, Y) Cartesian map in the dtype of ``polar``; zero at a cell whose index is not finite
        (NaN or inf: no tap is read for it, on every path, and it passes no gradient back).

    Raises:
        ValueError: an argument of the wrong shape, dtype or device (:func:`check_polar_to_cartesian_inputs`).
    """
    check_polar_to_cartesian_inputs(polar, sample_indices)
    batch, channels, num_angular, num_radial = polar.shape
    out_x, out_y = sample_indices.shape[:2]
    compute_dtype = torch.promote_types(polar.dtype, torch.float32)
    a0, a1, r0, r1, wa, wr, finite = bilinear_taps(sample_indices.to(compute_dtype), num_angular, num_radial)
    flat = polar.to(compute_dtype).reshape(batch, channels, num_angular * num_radial)

    def tap(a: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return flat[:, :, (a * num_radial + r).reshape(-1)].reshape(batch, channels, out_x, out_y)

    near = (1 - wr) * tap(a0, r0) + wr * tap(a0, r1)
    far = (1 - wr) * tap(a1, r0) + wr * tap(a1, r1)
    return torch.where(finite, (1 - wa) * near + wa * far, 0.0).to(polar.dtype)
