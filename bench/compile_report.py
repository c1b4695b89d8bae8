"""Compile every kernel configuration for a Hopper GPU ahead of time, without a GPU, and report its resources.

For each kernel and autotuning candidate: registers per thread, stack frame (spills land there), shared memory,
and whether the feature/polar gathers were vectorised (``ld.global.v4`` / ``v2`` in the PTX). A
configuration that fails to compile for sm_90 shows up here before any device time is spent.

    python bench/compile_report.py [--arch 90] [--markdown compile_report.md]
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import tempfile

import triton
import triton.backends.nvidia
from polarbev.kernels import polar_sample, polar_to_cartesian, segment_gather
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource
from triton.runtime.jit import JITFunction

SAMPLE_SIGNATURE = {
    "feat_ptr": "*{t}", "l2i_ptr": "*fp32", "cells_ptr": "*fp32", "z_ptr": "*fp32", "cw_ptr": "*fp32",
    "out_ptr": "*{t}", "grad_ptr": "*{t}", "gfeat_ptr": "*fp32", "gz_ptr": "*fp32", "gcw_ptr": "*fp32",
    "keys_ptr": "*i32", "tapw_ptr": "*fp32",
    "P": "i32", "N": "i32", "Hf": "i32", "Wf": "i32", "C": "i32", "num_pixels": "i32",
    "img_h": "fp32", "img_w": "fp32", "sx": "fp32", "sy": "fp32",
}  # fmt: skip
RESAMPLE_SIGNATURE = {
    "polar_ptr": "*{t}", "idx_ptr": "*fp32", "out_ptr": "*{t}", "grad_ptr": "*{t}", "grad_polar_ptr": "*fp32",
    "M": "i32", "S": "i32", "A": "i32", "R": "i32", "AR": "i32", "r_top": "fp32",
}  # fmt: skip
GATHER_SIGNATURE = {
    "out_ptr": "*fp32",
    "g_ptr": "*{t}",
    "rows_ptr": "*i32",
    "w_ptr": "*fp32",
    "offsets_ptr": "*i32",
    "C": "i32",
}


def jit_function(kernel: object) -> JITFunction:
    """The ``triton.jit`` function under a kernel's ``autotune`` / ``heuristics`` wrappers."""
    while not isinstance(kernel, JITFunction):
        kernel = kernel.fn
    return kernel


def signature(kernel: object, types: dict[str, str], dtype: str) -> dict[str, str]:
    """The kernel's argument types in order: pointers and scalars from ``types``, the rest constexpr."""
    return {name: types.get(name, "constexpr").format(t=dtype) for name in jit_function(kernel).arg_names}


def kernels(dtype: str) -> list[tuple[str, object, dict, dict, int]]:
    """(name, kernel, signature, constexprs, warps) of every kernel and candidate at C = 64 with camera weights."""
    found = []
    sample = {"BLOCK_C": 64, "HAS_WEIGHTS": True, "MIN_DEPTH": 1e-5}
    sample_kernels = [("fwd", polar_sample._polar_sample_fwd_kernel, polar_sample._FORWARD_CONFIGS)]
    sample_kernels += [
        ("bwd atomic", polar_sample._polar_sample_bwd_kernel, polar_sample._BACKWARD_CONFIGS),
        ("bwd taps", polar_sample._polar_sample_bwd_taps_kernel, polar_sample._BACKWARD_CONFIGS),
    ]
    for name, kernel, configs in sample_kernels:
        for config in configs:
            tag = f"BLOCK_P={config.kwargs['BLOCK_P']} warps={config.num_warps}"
            constexprs = {**sample, **config.kwargs}
            found.append((f"polar_sample {name} {tag}", kernel, signature(kernel, SAMPLE_SIGNATURE, dtype),
                          constexprs, config.num_warps))  # fmt: skip
    for config in polar_to_cartesian._CONFIGS:
        tag = f"BLOCK_M={config.kwargs['BLOCK_M']} BLOCK_S={config.kwargs['BLOCK_S']} warps={config.num_warps}"
        for name, kernel in (("fwd", polar_to_cartesian._polar_to_cartesian_fwd_kernel),
                             ("bwd atomic", polar_to_cartesian._polar_to_cartesian_bwd_kernel)):  # fmt: skip
            found.append((f"polar_to_cartesian {name} {tag}", kernel, signature(kernel, RESAMPLE_SIGNATURE, dtype),
                          dict(config.kwargs), config.num_warps))  # fmt: skip
    gather = segment_gather._segment_gather_kernel
    found.append(("segment_gather", gather, signature(gather, GATHER_SIGNATURE, dtype),
                  {"BLOCK_E": 16, "BLOCK_C": 64}, 4))  # fmt: skip
    return found


CUOBJDUMP = os.path.join(os.path.dirname(triton.backends.nvidia.__file__), "bin", "cuobjdump")


def resource_usage(cubin: bytes) -> dict[str, int]:
    """Registers, spill stores and stack bytes of a cubin (``cuobjdump --dump-resource-usage``)."""
    with tempfile.NamedTemporaryFile(suffix=".cubin") as handle:
        handle.write(cubin)
        handle.flush()
        text = subprocess.run([CUOBJDUMP, "--dump-resource-usage", handle.name], capture_output=True, text=True).stdout
    found = {key: re.search(rf"{key}:(\d+)", text) for key in ("REG", "STACK", "SHARED")}
    return {key.lower(): int(match.group(1)) if match else -1 for key, match in found.items()}


DIVISIBLE_BY_16 = {"C", "P", "num_pixels", "S", "AR", "M"}
"""Integer arguments that are multiples of 16 at the model's shape (the launcher specialises on that)."""


def specialisation(fn, signature: dict) -> dict:
    """The ``tt.divisibility`` attributes a launch at the model's shape gets: aligned pointers, multiples of 16."""
    names = list(fn.arg_names)
    aligned = [k for k, v in signature.items() if v.startswith("*") or (k in DIVISIBLE_BY_16 and v == "i32")]
    return {(names.index(k),): [["tt.divisibility", 16]] for k in aligned}


def report(arch: int) -> list[dict]:
    target = GPUTarget("cuda", arch, 32)
    rows = []
    for dtype in ("fp32", "bf16"):
        for name, kernel, signature, constexprs, warps in kernels(dtype):
            fn = jit_function(kernel)
            source = ASTSource(fn, signature, constexprs, attrs=specialisation(fn, signature))
            compiled = triton.compile(source, target=target, options={"num_warps": warps})
            ptx = compiled.asm["ptx"]
            usage = resource_usage(compiled.asm["cubin"])
            rows.append(
                {
                    "kernel": name, "dtype": dtype, "registers": usage["reg"], "stack_bytes": usage["stack"],
                    "shared_bytes": compiled.metadata.shared,
                    "vector_loads": len(re.findall(r"ld\.global(?:\.\w+)*\.v[24]", ptx)),
                    "atomics": len(re.findall(r"\b(?:red|atom)\.global", ptx)),
                }
            )  # fmt: skip
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", type=int, default=90)
    parser.add_argument("--markdown", default="compile_report.md")
    args = parser.parse_args()
    rows = report(args.arch)
    lines = [
        "| kernel | dtype | regs/thread | stack B | shared B | vector loads | atomics |",
        "|---|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['kernel']} | {r['dtype']} | {r['registers']} | {r['stack_bytes']} | {r['shared_bytes']} | "
        f"{r['vector_loads']} | {r['atomics']} |"
        for r in rows
    ]
    with open(args.markdown, "w") as handle:
        handle.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
