"""The fused ops as the model calls them.

Each function here picks an implementation: the Triton kernel on CUDA tensors (when the
kernels are available), the pure-torch reference otherwise or when the environment variable
``POLARBEV_BACKEND=reference`` is set. Signatures and shapes are those of
:mod:`polarbev.reference`. ``set_deterministic(True)`` (or ``POLARBEV_DETERMINISTIC=1``, or
``torch.use_deterministic_algorithms(True)``) makes the kernels' backward passes atomic-free.
"""

from polarbev.ops.determinism import deterministic, set_deterministic
from polarbev.ops.dispatch import backend, polar_sample, polar_to_cartesian, ring_conv2d

__all__ = ["backend", "deterministic", "polar_sample", "polar_to_cartesian", "ring_conv2d", "set_deterministic"]
