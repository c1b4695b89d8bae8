"""The nuScenes version folders of a dataroot (``v1.0-mini``, ``v1.0-trainval``, ...), and the one to use."""

from __future__ import annotations

from pathlib import Path

from polarbev.errors import MissingInputError, OptionError


def version_folders(dataroot: str | Path) -> list[str]:
    """Names of the folders of ``dataroot`` that look like nuScenes version folders (they hold
    ``sample.json``), sorted.

    Raises:
        MissingInputError: ``dataroot`` does not exist.
        NotADirectoryError: ``dataroot`` is not a folder.
    """
    root = Path(dataroot)
    if not root.exists():
        raise MissingInputError(f"nuScenes dataroot {root} does not exist")
    if not root.is_dir():
        raise NotADirectoryError(f"nuScenes dataroot {root} is not a folder")
    return sorted(path.name for path in root.iterdir() if (path / "sample.json").is_file())


def resolve_version(dataroot: str | Path, version: str | None = None) -> str:
    """The version folder to read: ``version`` once checked to be there, or, for None, the only one
    ``dataroot`` holds.

    Raises:
        MissingInputError: ``dataroot`` is missing, holds no version folder, or lacks ``version``.
        NotADirectoryError: ``dataroot`` is not a folder.
        OptionError: ``version`` is None and ``dataroot`` holds several version folders.
    """
    root = Path(dataroot)
    present = version_folders(root)
    if version is not None:
        if not (root / version).is_dir():
            held = ", ".join(present) if present else "none"
            raise MissingInputError(f"{root} has no version folder {version} (version folders there: {held})")
        return version
    if not present:
        raise MissingInputError(f"{root} holds no nuScenes version folder (a folder with sample.json, e.g. v1.0-mini)")
    if len(present) > 1:
        raise OptionError(f"{root} holds several versions ({', '.join(present)}); choose one with --version")
    return present[0]
