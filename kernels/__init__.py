"""Triton kernels of the fused ops, imported as ``polarbev.kernels``.

Plain tensors in, tensors out: this package knows nothing about the model and imports nothing
from ``polarbev``. Importing it does not import triton; its op modules (``polar_sample``,
``polar_to_cartesian``) do. Every forward kernel launches through ``torch.library.wrap_triton``:
a plain launch in eager mode, a recorded Triton kernel call while ``torch.compile`` or AOTInductor
traces the op (the ops register their forwards with ``torch.library.triton_op``).
"""

import os


def interpreting() -> bool:
    """True when Triton runs kernels on the CPU (``TRITON_INTERPRET=1``, read when a kernel module is imported)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"
