"""The package's own source files and a content hash of them: what identifies the code that ran
(benchmark provenance) or that a cached compile was built from (:mod:`polarbev.inference.compile_cache`)."""

from __future__ import annotations

import hashlib
from pathlib import Path

SOURCE_SUFFIXES = (".py",)
"""The files whose contents :func:`source_hash` digests."""


def package_folders() -> list[Path]:
    """The package's folder and that of its kernels (they install as ``polarbev.kernels``)."""
    from polarbev import kernels

    return sorted({Path(__file__).resolve().parent, Path(kernels.__file__).resolve().parent})


def package_sources() -> list[Path]:
    """The package's source files, the kernels included, sorted."""
    return sorted(path for root in package_folders() for path in root.rglob("*") if path.suffix in SOURCE_SUFFIXES)


def source_hash() -> str:
    """The first 12 hex digits of the SHA-256 of every source file's path (relative to its package)
    and contents: equal hashes mean the same code ran, whatever git said."""
    digest = hashlib.sha256()
    for path in package_sources():
        digest.update(f"{path.parent.name}/{path.name}\0".encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]
