"""Triton kernels of the fused ops, imported as ``polarbev.kernels``.

Plain tensors in, tensors out: this package knows nothing about the model.
"""
