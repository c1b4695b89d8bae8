"""The pytest-benchmark suite: ``pytest bench/ --benchmark-json out.json``.

Tests marked ``gpu`` are skipped without a CUDA device; the CPU case always runs.
"""

import pytest
import torch


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA device")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)
