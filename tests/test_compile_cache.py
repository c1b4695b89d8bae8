"""The compile cache of ``optimize(compile=True)``: a second process reuses the first one's artefacts.

The processes compile a small function on the CPU (the engine's compile takes minutes there; the GPU
tests build the engine itself twice, ``tests/test_kernels_gpu.py``). Each gets its own empty
``TORCHINDUCTOR_CACHE_DIR``, so the second can only hit what :class:`CompileCache` carried over.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import torch

from polarbev.inference.compile_cache import CachedCompile, CompileCache, compile_tag

PROCESS = """
import json, sys, torch
from pathlib import Path
from torch._dynamo.utils import counters  # the one place a cache hit shows
from polarbev.inference.compile_cache import CachedCompile, CompileCache, tagged

cache = CompileCache({"case": "conv"}, torch.device("cpu"), Path(sys.argv[1]))
cached = cache.load()
weight = torch.linspace(-1, 1, 4 * 3 * 9).reshape(4, 3, 3, 3)
run = tagged(torch.compile(lambda x: torch.nn.functional.conv2d(x, weight).relu().sum(1)))
out = run(torch.ones(1, 3, 8, 8))
if cached is None:
    cache.save(CachedCompile([True, False], [{"label": "a row"}]))
print(json.dumps({"cached": None if cached is None else cached.ring_conv_kernels, "sum": float(out.sum()),
                  "hits": counters["inductor"]["fxgraph_cache_hit"]}))
"""


def run_process(folder, inductor_cache) -> dict:
    env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": str(inductor_cache)}
    result = subprocess.run(
        [sys.executable, "-c", PROCESS, str(folder)], env=env, capture_output=True, text=True, timeout=600
    )
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


def test_a_second_process_reuses_the_first_ones_compile(tmp_path):
    first = run_process(tmp_path / "polarbev", tmp_path / "inductor-1")
    second = run_process(tmp_path / "polarbev", tmp_path / "inductor-2")
    assert first["cached"] is None and first["hits"] == 0
    assert second["cached"] == [True, False] and second["hits"] >= 1
    assert second["sum"] == first["sum"]
    manifests = list((tmp_path / "polarbev").glob("*.json"))
    assert len(manifests) == 1 and json.loads(manifests[0].read_text())["ring_conv_choices"] == [{"label": "a row"}]


def test_the_key_changes_with_the_build_and_the_code(tmp_path, monkeypatch):
    cpu = torch.device("cpu")
    base = CompileCache({"dtype": torch.float16, "images": [1, 6, 3, 224, 480]}, cpu, tmp_path)
    same = CompileCache({"images": [1, 6, 3, 224, 480], "dtype": torch.float16}, cpu, tmp_path)
    other_shape = CompileCache({"dtype": torch.float16, "images": [8, 6, 3, 224, 480]}, cpu, tmp_path)
    assert base.manifest == same.manifest != other_shape.manifest
    tag = compile_tag()
    monkeypatch.setattr("polarbev.inference.compile_cache.source_hash", lambda: "0123456789ab")
    edited = CompileCache({"dtype": torch.float16, "images": [1, 6, 3, 224, 480]}, cpu, tmp_path)
    assert edited.manifest != base.manifest and compile_tag() != tag


def test_a_missing_or_unreadable_cache_means_a_cold_compile(tmp_path, caplog):
    cache = CompileCache({"case": "broken"}, torch.device("cpu"), tmp_path)
    with caplog.at_level(logging.INFO, logger="polarbev.inference.compile_cache"):
        assert cache.load() is None
        assert "compiling from scratch" in caplog.text
        cache.manifest.write_text(json.dumps({"ring_conv_kernels": [True], "ring_conv_choices": []}))
        cache.artefacts.write_bytes(b"not a cache")
        assert cache.load() is None
    assert "ignoring unreadable" in caplog.text


def test_a_cache_without_artefacts_is_not_written(tmp_path, monkeypatch):
    monkeypatch.setattr(torch.compiler, "save_cache_artifacts", lambda: None)
    cache = CompileCache({"case": "empty"}, torch.device("cpu"), tmp_path)
    assert cache.save(CachedCompile([], [])) is False
    assert not cache.manifest.exists() and not cache.artefacts.exists()
