"""Elementwise error bounds for an op's output against a float64 reference, derived from rounding.

A norm-relative error ``‖out − ref‖ / ‖ref‖`` averages over the whole tensor: at float16 or bfloat16
a few wrong output rows among many right ones move it less than the rounding of the right ones
does, and pass. An elementwise bound checks every element against what rounding can explain there.

The model. An output element ``y = t_1 + ... + t_n`` is a sum of terms (products of inputs and of
weights the kernel computes) formed and summed in a compute precision of unit roundoff ``u_c``
(float32 in every kernel here) and stored in the output dtype of unit roundoff ``u_o``. Against a
reference computed in float64 from the same (already rounded) inputs, the standard error analysis
(Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., ch. 2-3) gives, to first order,

    |out − ref| <= u_o |ref|  +  u_c (n Σ_k |t_k| + G s)

- ``u_o |ref|``: the final rounding into the output dtype (``roundings`` such steps for an op that
  rounds to the output dtype more than once): the relative tolerance ``rtol``.
- ``n u_c Σ_k |t_k|``: forming the terms (a few roundings each) and summing ``n`` of them in any
  order, atomic adds included (``γ_{n-1} Σ|t_k|``, Higham (3.5)). It bounds an element by its own
  contributions: ``n`` and ``Σ|t_k|`` may differ per element (a tensor). ``Σ|t_k|`` is what the
  reference gives on the absolute values of the inputs where the op is linear in them with
  non-negative coefficients (bilinear taps, camera weights): the magnitude of the inputs that reach
  this element. Where terms cancel (values near zero) this is what keeps the bound honest.
- ``G u_c s``: errors not proportional to an element's own terms, stated by the caller as an
  amplification ``G`` of the compute precision on a scale ``s`` (e.g. a float32 projection moving a
  bilinear tap weight by ``~G u_c``, on features of size ``s``): the absolute floor.
- plus half the spacing of the output dtype's subnormals, the rounding of values below its normal range.

Unit roundoffs: 2^-11 (float16, 10 stored mantissa bits), 2^-8 (bfloat16, 7), 2^-24 (float32, 23),
2^-53 (float64); TF32 (cuDNN's default for float32 convolutions) keeps float16's 10 bits: 2^-11.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

UNIT_ROUNDOFF: dict[torch.dtype, float] = {
    torch.float16: 2.0**-11,
    torch.bfloat16: 2.0**-8,
    torch.float32: 2.0**-24,
    torch.float64: 2.0**-53,
}
"""Unit roundoff u = 2^-(p+1) of each floating dtype of p stored mantissa bits: round-to-nearest moves a
normal value x by at most u |x|."""

TF32_ROUNDOFF = 2.0**-11
"""Unit roundoff of TF32, the 10-bit-mantissa format tensor cores multiply float32 inputs in."""


def unit_roundoff(dtype: torch.dtype) -> float:
    """:data:`UNIT_ROUNDOFF` of ``dtype``.

    Raises:
        ValueError: ``dtype`` is not a floating dtype of the table.
    """
    if dtype not in UNIT_ROUNDOFF:
        raise ValueError(f"unit_roundoff: dtype must be one of {list(UNIT_ROUNDOFF)}, got {dtype}")
    return UNIT_ROUNDOFF[dtype]


@dataclass(frozen=True)
class Tolerance:
    """The elementwise bound ``|out − ref| <= atol + rtol |ref|``; ``atol`` a number or a tensor
    broadcastable to the compared tensors (float64)."""

    rtol: float
    atol: float | torch.Tensor

    def bound(self, ref: torch.Tensor) -> torch.Tensor:
        """``atol + rtol |ref|`` per element, float64 on the CPU."""
        atol = self.atol.double().cpu() if isinstance(self.atol, torch.Tensor) else self.atol
        return atol + self.rtol * ref.double().cpu().abs()


def rounding_tolerance(
    dtype: torch.dtype,
    *,
    terms: float | torch.Tensor = 0.0,
    magnitude: float | torch.Tensor = 0.0,
    amplification: float = 0.0,
    scale: float = 0.0,
    roundings: int = 1,
    compute_roundoff: float = UNIT_ROUNDOFF[torch.float32],
) -> Tolerance:
    """The bound of the module's model for an output of ``dtype``.

    Args:
        dtype: the output's dtype (its final rounding).
        terms: n, the terms summed into an element plus the roundings forming one (per element or one number).
        magnitude: Σ|t_k| of an element's terms (per element or one number).
        amplification: G, the floor's multiple of ``compute_roundoff`` on ``scale``.
        scale: s, the size of the inputs the floor applies to.
        roundings: how many times the op rounds into ``dtype``.
        compute_roundoff: u_c of the precision the op computes in (float32's unless given).

    Returns:
        ``rtol = roundings u_o``, ``atol = u_c (terms magnitude + G s) + u_o smallest_normal(dtype)``.
    """
    u_out = unit_roundoff(dtype)
    subnormal = u_out * torch.finfo(dtype).smallest_normal
    accumulated = terms * magnitude
    if isinstance(accumulated, torch.Tensor):
        accumulated = accumulated.double().cpu()
    return Tolerance(rtol=roundings * u_out, atol=compute_roundoff * (accumulated + amplification * scale) + subnormal)


@dataclass(frozen=True)
class Excess:
    """Where ``out`` leaves its bound: how many elements, and the worst one (largest ``|out − ref| / bound``)."""

    count: int
    total: int
    index: tuple[int, ...]
    out: float
    ref: float
    bound: float

    def message(self, label: str) -> str:
        """One line naming the worst element, its values and bound, and how many exceed."""
        return (
            f"{label}: {self.count} of {self.total} elements exceed |out - ref| <= atol + rtol |ref|; worst at "
            f"{self.index}: out={self.out:.6g} ref={self.ref:.6g} |out - ref|={abs(self.out - self.ref):.3g} "
            f"bound={self.bound:.3g}"
        )


def elementwise_excess(out: torch.Tensor, ref: torch.Tensor, tolerance: Tolerance) -> Excess | None:
    """The elements of ``out`` outside ``tolerance`` around ``ref`` (same shape), or None when none is.

    Compared in float64 on the CPU; a NaN or infinity in ``out`` where ``ref`` is finite exceeds any bound.

    Raises:
        ValueError: ``out`` and ``ref`` differ in shape.
    """
    if out.shape != ref.shape:
        raise ValueError(f"elementwise_excess: out and ref must have one shape, got {tuple(out.shape)} and "
                         f"{tuple(ref.shape)}")  # fmt: skip
    out64, ref64 = out.detach().double().cpu(), ref.detach().double().cpu()
    bound = torch.broadcast_to(tolerance.bound(ref64), ref64.shape)
    error = (out64 - ref64).abs()
    outside = ~(error <= bound)  # NaN compares false: outside
    count = int(outside.sum())
    if count == 0:
        return None
    ratio = torch.where(outside, (error / bound).nan_to_num(nan=float("inf"), posinf=float("inf")), -1.0)
    flat = int(ratio.flatten().argmax())
    index = tuple(int(i) for i in torch.unravel_index(torch.tensor(flat), ref64.shape))
    return Excess(count, ref64.numel(), index, float(out64[index]), float(ref64[index]), float(bound[index]))


def assert_elementwise_close(out: torch.Tensor, ref: torch.Tensor, tolerance: Tolerance, label: str) -> None:
    """Fail (AssertionError, :meth:`Excess.message`) when any element of ``out`` leaves ``tolerance`` of ``ref``."""
    excess = elementwise_excess(out, ref, tolerance)
    if excess is not None:
        raise AssertionError(excess.message(label))


def norm_of_bound(tolerance: Tolerance, ref: torch.Tensor) -> float:
    """``‖atol + rtol |ref|‖ / ‖ref‖``: the largest norm-relative error (:func:`polarbev.ops.testing.relative_error`)
    of an output inside ``tolerance`` everywhere, the norm bound the elementwise one implies."""
    bound = torch.broadcast_to(tolerance.bound(ref), ref.shape)
    return float(bound.norm() / ref.double().cpu().norm().clamp_min(1e-300))
