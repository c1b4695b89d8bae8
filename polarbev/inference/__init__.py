"""Fast inference of a trained PolarBEV model.

:func:`optimize` builds an :class:`InferenceEngine` (BatchNorm folding, merged heads, channels-last
weights, a chosen dtype, a CUDA graph per input shape, optionally ``torch.compile`` with a warm-start
cache); :func:`package_engine` compiles it ahead of time into an AOTInductor package, which
:func:`load_package` runs without the model code. Names are imported on first use, so that
``from polarbev.inference import load_package`` imports neither the model nor a compiler.
"""

import importlib
from typing import Any

# the function shadows its module's name here, so it is bound at import (the module needs only torch)
from polarbev.inference.agreement import agreement as agreement

_HOMES = {
    "InferenceEngine": "polarbev.inference.engine",
    "optimize": "polarbev.inference.engine",
    "fold_batchnorms": "polarbev.inference.folding",
    "package_engine": "polarbev.inference.aoti_package",
    "PackagedEngine": "polarbev.inference.aoti_runner",
    "PackageSpec": "polarbev.inference.aoti_runner",
    "load_package": "polarbev.inference.aoti_runner",
}
"""Public name -> the module defining it."""

__all__ = sorted([*_HOMES, "agreement"])


def __getattr__(name: str) -> Any:
    if name not in _HOMES:
        raise AttributeError(f"module 'polarbev.inference' has no attribute {name!r}")
    return getattr(importlib.import_module(_HOMES[name]), name)
