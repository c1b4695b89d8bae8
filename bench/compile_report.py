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
from triton.runtime.autotuner import Autotuner

SAMPLE_SIGNATURE = {
    "feat_ptr": "*{t}", "l2i_ptr": "*fp32", "cells_ptr": "*fp32", "z_ptr": "*fp32", "cw_ptr": "*fp32",
    "P": "i32", "N": "i32", "Hf": "i32", "Wf": "i32", "C": "i32",
    "img_h": "fp32", "img_w": "fp32", "sx": "fp32", "sy": "fp32",
}  # fmt: skip
RESAMPLE_SIGNATURE = {"M": "i32", "S": "i32", "A": "i32", "R": "i32", "AR": "i32", "r_top": "fp32"}


def kernels(dtype: str) -> list[tuple[str, object, dict, dict]]:
    """(name, jit function, signature, constexprs) of every kernel at C = 64 with camera weights."""
    sample = {k: v.format(t=dtype) for k, v in SAMPLE_SIGNATURE.items()}
    forward = {
        **sample,
        "out_ptr": f"*{dtype}",
        "HAS_WEIGHTS": "constexpr",
        "BLOCK_P": "constexpr",
        "BLOCK_C": "constexpr",
    }
    backward = {
        "grad_ptr": f"*{dtype}", **sample, "gfeat_ptr": "*fp32", "gz_ptr": "*fp32", "gcw_ptr": "*fp32",
        "keys_ptr": "*i32", "tapw_ptr": "*fp32", "num_pixels": "i32",
        "HAS_WEIGHTS": "constexpr", "ATOMIC": "constexpr", "BLOCK_P": "constexpr", "BLOCK_C": "constexpr",
    }  # fmt: skip
    backward = {name: backward[name] for name in polar_sample._backward_kernel.fn.arg_names}
    forward = {name: forward[name] for name in polar_sample._forward_kernel.fn.arg_names}
    found = []
    for config in polar_sample._FORWARD_CONFIGS:
        block = {"BLOCK_P": config.kwargs["BLOCK_P"], "BLOCK_C": 64, "HAS_WEIGHTS": True}
        tag = f"BLOCK_P={block['BLOCK_P']} warps={config.num_warps}"
        found.append((f"polar_sample fwd {tag}", polar_sample._forward_kernel, forward, block, config.num_warps))
    for config in polar_sample._BACKWARD_CONFIGS:
        block = {"BLOCK_P": config.kwargs["BLOCK_P"], "BLOCK_C": 64, "HAS_WEIGHTS": True}
        tag = f"BLOCK_P={block['BLOCK_P']} warps={config.num_warps}"
        for atomic in (True, False):
            name = f"polar_sample bwd {'atomic' if atomic else 'taps'} {tag}"
            found.append((name, polar_sample._backward_kernel, backward, {**block, "ATOMIC": atomic}, config.num_warps))
    resample_fwd = {"polar_ptr": f"*{dtype}", "idx_ptr": "*fp32", "out_ptr": f"*{dtype}", **RESAMPLE_SIGNATURE}
    resample_bwd = {"grad_ptr": f"*{dtype}", "idx_ptr": "*fp32", "grad_polar_ptr": "*fp32", **RESAMPLE_SIGNATURE}
    for config in polar_to_cartesian._CONFIGS:
        block = dict(config.kwargs)
        tag = f"BLOCK_M={block['BLOCK_M']} BLOCK_S={block['BLOCK_S']} warps={config.num_warps}"
        for name, fn, sig in (("fwd", polar_to_cartesian._forward_kernel, resample_fwd),
                              ("bwd atomic", polar_to_cartesian._backward_kernel, resample_bwd)):  # fmt: skip
            sig = {**sig, "BLOCK_M": "constexpr", "BLOCK_S": "constexpr"}
            found.append((f"polar_to_cartesian {name} {tag}", fn, sig, block, config.num_warps))
    gather = {"out_ptr": "*fp32", "g_ptr": f"*{dtype}", "rows_ptr": "*i32", "w_ptr": "*fp32", "offsets_ptr": "*i32",
              "C": "i32", "BLOCK_E": "constexpr", "BLOCK_C": "constexpr"}  # fmt: skip
    found.append(("segment_gather", segment_gather._gather_kernel, gather, {"BLOCK_E": 16, "BLOCK_C": 64}, 4))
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
            fn = kernel.fn if isinstance(kernel, Autotuner) else kernel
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
