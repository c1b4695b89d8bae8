"""Helpers shared by the kernel launchers: interpreter detection, output allocation, configs."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, NamedTuple

import torch
import triton
from triton.runtime import driver
from triton.runtime.autotuner import Autotuner

KERNEL_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
"""Input dtypes the kernels take; they always accumulate in float32."""


def interpreting() -> bool:
    """True when Triton runs kernels on the CPU (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def poisoning() -> bool:
    """True when ``POLARBEV_POISON_OUTPUTS=1``: outputs start as NaN so an unwritten element shows."""
    return os.environ.get("POLARBEV_POISON_OUTPUTS", "0") == "1"


def new_output(shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """An output buffer every element of which the kernel must write (NaN-filled when poisoning)."""
    if poisoning():
        return torch.full(shape, float("nan"), dtype=dtype, device=device)
    return torch.empty(shape, dtype=dtype, device=device)


def tuning_configs(configs: list[triton.Config]) -> list[triton.Config]:
    """The autotuning candidates, or only the first of them in the interpreter (where timing means nothing)."""
    return configs[:1] if interpreting() else configs


def check_inputs(*tensors: torch.Tensor) -> None:
    """Raise if a tensor is on a device the kernels cannot run on here."""
    for tensor in tensors:
        if not (tensor.is_cuda or (interpreting() and tensor.device.type == "cpu")):
            raise RuntimeError(
                f"the Triton kernels need CUDA tensors (or CPU tensors with TRITON_INTERPRET=1), got {tensor.device}"
            )


def direct_launch_enabled() -> bool:
    """False when ``POLARBEV_DIRECT_LAUNCH=0``: tuned kernels then always launch through Triton's JIT."""
    return os.environ.get("POLARBEV_DIRECT_LAUNCH", "1") != "0"


def _fingerprint(args: tuple) -> tuple:
    """What of a call's positional (runtime) arguments Triton compiles into a kernel.

    Tensors by dtype and 16-byte alignment; integers by whether they equal 1, are divisible by 16
    and fit in 32 or 64 signed bits; anything else by type. Triton specialises on no more than
    this, so two calls with equal fingerprints (and equal constexprs) run the same compiled kernel.
    """
    return tuple(
        (arg.dtype, arg.data_ptr() % 16 == 0)
        if isinstance(arg, torch.Tensor)
        else (type(arg), arg == 1, arg % 16 == 0, -(2**31) <= arg < 2**31, arg < 2**63)
        if isinstance(arg, int)
        else type(arg)
        for arg in args
    )


class _Kept(NamedTuple):
    """A compiled kernel the JIT returned, with what its direct launches need."""

    compiled: Any
    constexprs: dict[str, Any]  # the keyword constexprs of the call that compiled it
    meta: dict[str, Any]  # those and the chosen config: what the grid function reads
    tail: tuple  # the constexpr parameters' values, in order (the launcher skips them)


def _hook_installed(hook: Any) -> bool:
    """True for a launch hook that would run: a callable, or a Triton ``HookChain`` with calls in it."""
    return hook is not None and bool(getattr(hook, "calls", True))


def _launch_hooks_set() -> bool:
    """True when a Triton launch hook (a profiler's) is installed: those see only JIT launches."""
    runtime = triton.knobs.runtime
    return _hook_installed(runtime.launch_enter_hook) or _hook_installed(runtime.launch_exit_hook)


def _exposes_launcher(compiled: Any) -> bool:
    """True when a compiled kernel has the launcher and handles the direct launch calls."""
    return all(hasattr(compiled, name) for name in ("run", "function", "packed_metadata"))


class TunedLauncher:
    """Launches an autotuned kernel, skipping the autotuner and Triton's JIT once a key is tuned.

    ``triton.autotune`` rebuilds argument dicts and its cache key on every call, and Triton's JIT
    then binds and specialises every argument, hashes a cache key and looks the kernel up: tens of
    µs of Python per launch, which is most of an eager step at small batch (and more on the
    autograd engine's device thread, where the backward runs).

    - The first call with a given ``key`` runs the autotuner.
    - Later calls with that key go through the JIT once per argument fingerprint
      (:func:`_fingerprint`) and device, with the config the autotuner chose, and keep the
      compiled kernel the JIT returns.
    - Calls that match a kept kernel (same key, device, fingerprint and constexprs) call its
      launcher (``CompiledKernel.run``) directly.

    Calls pass the kernel's runtime arguments positionally, in order, and its constexprs by
    keyword; the grid function reads the constexprs and the chosen config (``meta["BLOCK_P"]``).
    ``key`` must determine the autotuner's own key (its key arguments and the dtypes of the tensor
    arguments); any config gives the same result, so a coarser key would only cost speed.

    The direct launch needs Triton's ``knobs`` and a ``CompiledKernel.run`` launcher (Triton 3.4
    and later). Without them, in the interpreter, while a launch hook is installed, or with
    ``POLARBEV_DIRECT_LAUNCH=0``, every later call launches through the JIT with the chosen config.
    """

    def __init__(self, kernel: Autotuner) -> None:
        self.kernel = kernel
        self.direct = hasattr(triton, "knobs") and not interpreting() and direct_launch_enabled()
        self._chosen: dict[tuple, dict[str, Any]] = {}
        self._kept: dict[tuple, _Kept] = {}

    @property
    def chosen(self) -> dict[tuple, dict[str, Any]]:
        """The autotuner's choice (the config's keyword arguments) for each key tuned so far."""
        return dict(self._chosen)

    def __call__(self, grid: Callable[[dict], tuple[int, ...]], key: tuple, *args: Any, **constexprs: Any) -> None:
        chosen = self._chosen.get(key)
        if chosen is None:
            self.kernel[grid](*args, **constexprs)
            self._chosen[key] = self.kernel.best_config.all_kwargs()
            return
        if not self.direct or _launch_hooks_set():
            self.kernel.fn[grid](*args, **constexprs, **chosen)
            return
        device = driver.active.get_current_device()
        kept_key = (key, device, _fingerprint(args))
        kept = self._kept.get(kept_key)
        if kept is None or kept.constexprs != constexprs:
            compiled = self.kernel.fn[grid](*args, **constexprs, **chosen)
            self._keep(kept_key, compiled, len(args), constexprs, chosen)
            return
        compiled = kept.compiled
        grid_x, grid_y, grid_z = (*grid(kept.meta), 1, 1)[:3]
        stream = driver.active.get_current_stream(device)
        compiled.run(
            grid_x, grid_y, grid_z, stream, compiled.function, compiled.packed_metadata, None, None, None,
            *args, *kept.tail,
        )  # fmt: skip

    def _keep(self, kept_key: tuple, compiled: Any, num_args: int, constexprs: dict, chosen: dict) -> None:
        """Keep the kernel the JIT just launched, if a direct launch can reproduce that call."""
        if not _exposes_launcher(compiled):
            self.direct = False  # a Triton whose compiled kernels do not expose their launcher
            return
        fn = self.kernel.fn
        meta = {**constexprs, **chosen}
        runtime, rest = fn.params[:num_args], fn.params[num_args:]
        if any(param.is_constexpr for param in runtime) or not all(param.is_constexpr for param in rest):
            return  # not called as the contract says: such calls keep going through the JIT
        names = fn.arg_names[num_args:]
        if not all(name in meta for name in names):
            return
        self._kept[kept_key] = _Kept(compiled, dict(constexprs), meta, tuple(meta[name] for name in names))
