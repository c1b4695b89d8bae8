"""The fused ops as the model calls them.

Each function here picks an implementation: the Triton kernel on CUDA tensors (when the
kernels are available), the pure-torch reference otherwise or when the environment variable
``POLARBEV_BACKEND=reference`` is set. Signatures and shapes are those of
:mod:`polarbev.reference`.
"""

from polarbev.ops.dispatch import backend, polar_sample, polar_to_cartesian, ring_conv2d

__all__ = ["backend", "polar_sample", "polar_to_cartesian", "ring_conv2d"]
