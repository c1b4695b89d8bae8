"""ImageNet weights of the EfficientNet encoder: efficientnet-pytorch's published files, fetched once
into the torch hub cache (``torch.hub.get_dir()/checkpoints/``) and read from there afterwards."""

from __future__ import annotations

import http.client
import logging
import os
import uuid
from pathlib import Path
from urllib.parse import urlparse

import torch
from efficientnet_pytorch.utils import url_map

from polarbev.errors import PolarBEVError
from polarbev.filelock import file_lock

LOGGER = logging.getLogger(__name__)

IMAGENET = "imagenet"
"""The ``ModelConfig.pretrained_encoder`` (and ``--pretrained-encoder``) value that names the published weights."""

RANDOM_INIT_WARNING = (
    "no pretrained encoder weights given: the EfficientNet backbone starts from random init, while the paper's "
    f"numbers start from ImageNet weights (--pretrained-encoder {IMAGENET}); from random init expect lower IoU "
    "and slower convergence"
)
"""What an encoder built without ImageNet weights (and not for a checkpoint's weights) logs once."""


class WeightsUnavailableError(PolarBEVError, OSError):
    """The published ImageNet weights are not in the cache and could not be downloaded."""


def imagenet_url(name: str) -> str:
    """The URL of efficientnet-pytorch's ImageNet weights of variant ``name``, e.g. ``"efficientnet-b4"``.

    Raises:
        ValueError: efficientnet-pytorch publishes no weights for ``name``.
    """
    if name not in url_map:
        raise ValueError(f"no published ImageNet weights for {name!r}; known variants: {', '.join(sorted(url_map))}")
    return url_map[name]


def cache_path(name: str) -> Path:
    """Where the weights of ``name`` are kept: ``torch.hub.get_dir()/checkpoints/<the URL's file name>``."""
    return Path(torch.hub.get_dir()) / "checkpoints" / Path(urlparse(imagenet_url(name)).path).name


def unavailable_message(name: str, reason: BaseException) -> str:
    """The error text of a failed download of ``name``'s weights: the URL, the cache path and the local-file way."""
    url, path = imagenet_url(name), cache_path(name)
    return (
        f"cannot download the ImageNet weights of {name} from {url} ({reason}); they would be saved to {path}. "
        f"Offline, fetch that file elsewhere and pass it: --pretrained-encoder /path/to/{path.name} "
        f"(or ModelConfig(pretrained_encoder='/path/to/{path.name}')), or put it at {path}"
    )


def download(url: str, path: Path) -> None:
    """Fetch ``url`` to ``path`` atomically: into a temporary file beside it, then renamed; the temporary
    file is removed whatever happens, so ``path`` is either absent or complete."""
    partial = path.with_name(f"{path.name}.{uuid.uuid4().hex}.partial")
    try:
        torch.hub.download_url_to_file(url, str(partial), progress=True)
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)


def imagenet_weights(name: str) -> Path:
    """The local file of efficientnet-pytorch's ImageNet weights of ``name`` (a state dict of the full
    EfficientNet), downloaded into the torch hub cache the first time; later calls read nothing from the
    network. Concurrent processes (DDP ranks) download it once: the others wait on a lock file beside it.

    Raises:
        ValueError: no published weights for ``name``.
        WeightsUnavailableError: the file is not cached and the download failed (offline, say); the
            message names the URL, the cache path and how to pass a local file instead.
    """
    url, path = imagenet_url(name), cache_path(name)
    if path.is_file():
        return path
    try:
        with file_lock(
            path.with_name(f"{path.name}.lock"), waiting_message=f"waiting for process {{pid}} to download {url}"
        ):
            if not path.is_file():
                LOGGER.info("downloading the ImageNet weights of %s from %s to %s", name, url, path)
                download(url, path)
    except (OSError, http.client.HTTPException) as error:
        raise WeightsUnavailableError(unavailable_message(name, error)) from error
    return path


def encoder_option(text: str) -> str:
    """``--pretrained-encoder``'s value as a config records it: ``imagenet``, or the path made absolute."""
    return text if text == IMAGENET else str(Path(text).expanduser().resolve())


def check_encoder_file(value: str) -> None:
    """Raise ``FileNotFoundError`` when ``value`` (``imagenet`` or a path) names a file that is not there."""
    if value != IMAGENET and not Path(value).is_file():
        raise FileNotFoundError(f"--pretrained-encoder: no such file {value} (expected an EfficientNet state dict)")


def prepare_encoder_start(pretrained: str | None, name: str) -> None:
    """Before a new training run whose encoder ``name`` starts from ``pretrained``: fetch the published
    weights now for ``imagenet`` (a failed download fails before the data loads) or check that a local
    file is there; nothing for random init (the encoder warns when it is built)."""
    if pretrained == IMAGENET:
        imagenet_weights(name)
    elif pretrained is not None:
        check_encoder_file(pretrained)
