"""Backend selection for the fused ops."""

from __future__ import annotations

import os

from polarbev import reference

BACKENDS = ("auto", "reference")


def backend() -> str:
    """The backend named by ``POLARBEV_BACKEND`` (default ``auto``)."""
    name = os.environ.get("POLARBEV_BACKEND", "auto")
    if name not in BACKENDS:
        raise ValueError(f"POLARBEV_BACKEND must be one of {BACKENDS}, got {name!r}")
    return name


polar_sample = reference.polar_sample
polar_to_cartesian = reference.polar_to_cartesian
ring_conv2d = reference.ring_conv2d
