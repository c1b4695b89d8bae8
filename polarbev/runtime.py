"""Runtime switches and capabilities: the one place that reads polarbev's environment variables.

| variable | values (default first) | what it does |
|---|---|---|
| ``POLARBEV_BACKEND`` | ``auto``, ``reference``, ``triton`` | which implementation the fused ops run |
| ``POLARBEV_DETERMINISTIC`` | ``0``, ``1`` | atomic-free backward passes of the fused kernels |
| ``POLARBEV_DEBUG`` | ``0``, ``1`` | checks that read tensor values (and so sync the device) on every forward |
| ``POLARBEV_CACHE`` | ``~/.cache/polarbev`` | cache root: the demo's dataset, the C++ oracle, the compile cache |
| ``POLARBEV_POISON_OUTPUTS`` | ``0``, ``1`` | kernel outputs start as NaN, so an unwritten element shows (tests) |
| ``POLARBEV_TEST_SEED`` | unset | the seed of the tests' random inputs, to replay a failure |
| ``POLARBEV_COMMIT`` | unset | the commit benchmark rows are recorded under where git cannot say it |

``TRITON_INTERPRET=1`` (Triton's own) lets the kernels run on CPU tensors in Triton's interpreter.

Switches read the environment on every call, so a variable set after import still counts;
:func:`set_backend` and :func:`set_deterministic` override it from Python.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
from collections.abc import Iterator
from pathlib import Path

import torch

from polarbev.kernels import interpreting

BACKENDS = ("auto", "reference", "triton")
"""``auto``: the Triton kernels for CUDA tensors of a kernel dtype, the reference otherwise;
``reference``: always the pure-torch reference; ``triton``: always the kernels (an error for a
tensor they cannot take; ``meta`` tensors reach the ops' fake implementations)."""

KERNEL_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
"""Floating-point dtypes the Triton kernels take (they accumulate in float32); others run the reference."""

TRITON_AVAILABLE = importlib.util.find_spec("triton") is not None
"""Whether triton can be imported (found without importing it, so that ``TRITON_INTERPRET`` may
still be set after this module is imported)."""

_backend_choice: str | None = None
_deterministic_choice: bool | None = None


def _flag(name: str) -> bool:
    """Whether the environment variable ``name`` is ``1``."""
    return os.environ.get(name, "0") == "1"


def _check_backend(name: str, source: str) -> str:
    if name not in BACKENDS:
        raise ValueError(f"{source} must be one of {BACKENDS}, got {name!r}")
    return name


def backend() -> str:
    """The backend in effect: the innermost :func:`set_backend`, else ``POLARBEV_BACKEND``, else ``auto``."""
    if _backend_choice is not None:
        return _backend_choice
    return _check_backend(os.environ.get("POLARBEV_BACKEND", "auto"), "POLARBEV_BACKEND")


@contextlib.contextmanager
def set_backend(name: str) -> Iterator[None]:
    """Run the block with the fused ops on backend ``name`` (one of :data:`BACKENDS`), then restore."""
    global _backend_choice
    previous, _backend_choice = _backend_choice, _check_backend(name, "set_backend's name")
    try:
        yield
    finally:
        _backend_choice = previous


def set_deterministic(enabled: bool | None) -> None:
    """Force deterministic backward passes on (True) or off (False); None returns to the environment's choice."""
    global _deterministic_choice
    _deterministic_choice = enabled


def deterministic() -> bool:
    """Whether the fused kernels' backward passes must be deterministic now.

    Deterministic mode replaces the float32 atomic scatter of ``polar_sample``'s feature gradient
    and of ``polar_to_cartesian``'s polar-map gradient by a sort and a fixed-order gather, so that
    repeated backward passes are bit-identical. On after ``set_deterministic(True)``; while no
    explicit choice was made, when ``POLARBEV_DETERMINISTIC=1`` or
    ``torch.use_deterministic_algorithms(True)`` is in effect. Under ``torch.compile`` it is read
    when the backward graph is traced.
    """
    if _deterministic_choice is not None:
        return _deterministic_choice
    return _flag("POLARBEV_DETERMINISTIC") or torch.are_deterministic_algorithms_enabled()


def debug_checks() -> bool:
    """Whether checks that read tensor values (a device sync each) run on the hot path: ``POLARBEV_DEBUG=1``."""
    return _flag("POLARBEV_DEBUG")


def poison_outputs() -> bool:
    """Whether kernel outputs start as NaN (``POLARBEV_POISON_OUTPUTS=1``), so that an unwritten element shows."""
    return _flag("POLARBEV_POISON_OUTPUTS")


CACHE_VARIABLE = "POLARBEV_CACHE"
"""The environment variable naming the cache root (for a child process's environment)."""


def cache_dir() -> Path:
    """The cache root: ``$POLARBEV_CACHE``, else ``~/.cache/polarbev``."""
    return Path(os.environ.get(CACHE_VARIABLE, Path.home() / ".cache" / "polarbev")).expanduser()


def available_cpus() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. a container's or ``taskset``'s share)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def default_loader_workers() -> int:
    """DataLoader worker processes that suit this machine: one core is left to the main process,
    at most 8 (more rarely pays for one GPU); 0 (load in the main process) on a single core."""
    return min(8, available_cpus() - 1)


def commit_override() -> str | None:
    """``POLARBEV_COMMIT`` (the commit of a checkout git cannot read, e.g. a copied tree), or None."""
    return os.environ.get("POLARBEV_COMMIT") or None


def test_seed() -> int | None:
    """``POLARBEV_TEST_SEED`` as an integer (the tests then draw every random input from it), or None."""
    value = os.environ.get("POLARBEV_TEST_SEED")
    if value is None or value == "":
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"POLARBEV_TEST_SEED must be an integer, got {value!r}") from None


def kernels_run_on(tensor: torch.Tensor) -> bool:
    """Whether the Triton kernels can take ``tensor``: a kernel dtype on CUDA (or on the CPU in the interpreter)."""
    on_device = tensor.is_cuda or (tensor.device.type == "cpu" and interpreting())
    return on_device and tensor.dtype in KERNEL_DTYPES and TRITON_AVAILABLE


def use_kernels(tensor: torch.Tensor) -> bool:
    """Whether a fused op on ``tensor`` runs the Triton kernels under the backend in effect.

    Raises:
        RuntimeError: backend ``triton`` and a floating-point tensor the kernels cannot take (a tensor
        that is not floating point goes to the reference, whose argument check names it).
    """
    name = backend()
    if name == "reference" or not isinstance(tensor, torch.Tensor):
        return False  # the reference's argument check names a non-tensor argument
    if name == "auto":
        return tensor.is_cuda and kernels_run_on(tensor)
    if tensor.device.type == "meta" or kernels_run_on(tensor):
        return True
    if not tensor.is_floating_point():
        return False
    raise RuntimeError(
        "backend 'triton' needs triton and a CUDA tensor (or a CPU tensor with TRITON_INTERPRET=1) "
        f"of dtype {KERNEL_DTYPES}; got a {tensor.dtype} tensor on {tensor.device}"
    )
