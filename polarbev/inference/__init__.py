"""Fast inference of a trained PolarBEV model: BatchNorm folding, merged heads, channels-last
weights, a chosen dtype and a CUDA graph per input shape, behind one call (:func:`optimize`)."""

from polarbev.inference.agreement import agreement
from polarbev.inference.engine import InferenceEngine, optimize
from polarbev.inference.folding import fold_batchnorms

__all__ = ["InferenceEngine", "agreement", "fold_batchnorms", "optimize"]
