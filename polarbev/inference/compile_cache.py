"""Warm start of ``optimize(compile=True)``: PyTorch's compile artefacts kept under the cache root.

The first process that compiles an engine saves what ``torch.compile`` built (inductor's code, the
Triton binaries, the autotuning results: ``torch.compiler.save_cache_artifacts``) together with the
engine's ring-conv choices to ``<cache root>/compile/<key>.bin`` and ``<key>.json``; a later process
building the same engine loads them first (``torch.compiler.load_cache_artifacts``), so its compile
finds every artefact cached and the ring convs are not timed again (a different choice would be a
different graph, and a cold compile).

The key digests everything the compiled code depends on: polarbev's sources
(:func:`polarbev.sources.source_hash`), the torch and Triton versions, the GPU, the model's
configuration, the input shape, the dtype and the memory format. The same source hash tags every
compile of polarbev's (the engine's and the training step's, ``torch.compiler.config.cache_key_tag``):
the fused forwards are ``triton_op`` registrations whose kernels PyTorch's own on-disk cache keys
cannot see (the kernels are imported on first use), so without the tag those caches could serve a
compile of older kernels. A missing, partial or unreadable cache is logged and
the engine compiles from scratch; the cache never changes what the engine computes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch

from polarbev import runtime
from polarbev.atomic import atomic_write, atomic_write_text
from polarbev.sources import source_hash

LOGGER = logging.getLogger(__name__)

FOLDER = "compile"
"""The compile cache's folder under :func:`polarbev.runtime.cache_dir`."""


def _triton_version() -> str | None:
    try:
        import triton
    except ImportError:
        return None
    return triton.__version__


def compile_tag() -> str:
    """The ``cache_key_tag`` of polarbev's compiles: the package's source hash."""
    return f"polarbev-{source_hash()}"


@dataclass(frozen=True)
class CachedCompile:
    """What an earlier process left: ``use_kernel`` of every ring conv in module order, and the
    timing rows it chose them by (:func:`polarbev.inference.ring_conv_choice.choose_ring_conv_kernels`)."""

    ring_conv_kernels: list[bool]
    ring_conv_choices: list[dict]


class CompileCache:
    """The compile artefacts of one engine build, at ``folder / <key>.{bin,json}``.

    ``fields`` (JSON-serialisable) describe the build; the key digests them with the versions, the
    device and the package's source hash.
    """

    def __init__(self, fields: dict[str, object], device: torch.device, folder: Path | None = None) -> None:
        gpu = torch.cuda.get_device_name(device) if device.type == "cuda" else device.type
        described = {
            **fields,
            "device": gpu,
            "torch": torch.__version__,
            "triton": _triton_version(),
            "sources": source_hash(),
        }
        text = json.dumps(described, sort_keys=True, default=str)
        key = hashlib.sha256(text.encode()).hexdigest()[:16]
        root = folder or runtime.cache_dir() / FOLDER
        self.described = json.loads(text)  # as the manifest will hold it
        self.artefacts = root / f"{key}.bin"
        self.manifest = root / f"{key}.json"

    def load(self) -> CachedCompile | None:
        """Load the saved artefacts into PyTorch's caches and return the ring-conv choices; None
        (logged) when there are none or they cannot be read."""
        if not self.manifest.is_file():
            LOGGER.info("compile cache: nothing at %s; compiling from scratch (about a minute on a GPU)", self.manifest)
            return None
        try:
            manifest = json.loads(self.manifest.read_text())
            cached = CachedCompile(
                [bool(choice) for choice in manifest["ring_conv_kernels"]], list(manifest["ring_conv_choices"])
            )
            if torch.compiler.load_cache_artifacts(self.artefacts.read_bytes()) is None:
                raise ValueError(f"torch could not read {self.artefacts.name}")
        except Exception as error:  # an optional cache: any unreadable one means a cold compile, not a failure
            LOGGER.warning("compile cache: ignoring unreadable %s (%s); compiling from scratch", self.manifest, error)
            return None
        LOGGER.info("compile cache: reusing the artefacts of %s (saved by an earlier process)", self.manifest)
        return cached

    def save(self, cached: CachedCompile) -> bool:
        """Save this process's compile artefacts and the ring-conv choices; False (logged) when
        PyTorch recorded none."""
        saved = torch.compiler.save_cache_artifacts()
        if saved is None:
            LOGGER.warning("compile cache: torch recorded no compile artefacts; nothing saved")
            return False
        payload, _ = saved
        self.artefacts.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(self.artefacts, lambda stream: stream.write(payload))
        manifest = {**self.described, **dataclasses.asdict(cached)}
        atomic_write_text(self.manifest, json.dumps(manifest, indent=1) + "\n")  # last: marks the pair complete
        LOGGER.info("compile cache: saved %.1f MB of compile artefacts to %s", len(payload) / 1e6, self.artefacts)
        return True


def tagged(function: Callable) -> Callable:
    """``function`` with every compile it makes, first and later, keyed by :func:`compile_tag`
    (taken once, here: hashing the sources on every call would read them all from disk)."""
    tag = compile_tag()

    def run(*args: object) -> object:
        with torch.compiler.config.patch(cache_key_tag=tag):
            return function(*args)

    return run
