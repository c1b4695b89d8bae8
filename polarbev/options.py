"""Types of command-line options: numbers within ranges, devices, paths.

Each type is an ``argparse`` ``type=`` callable: it turns the option's text into its value or
raises ``argparse.ArgumentTypeError``, which the parser prints as one line,
``argument --grad-clip: expected a finite number > 0, got '0'``. The types keep what they accept
as attributes (a :class:`Number`'s ``kind``, ``low`` and ``high``; a :class:`PathOption`'s
``must_exist``), so code and tests can read an option's range from its parser. :class:`Number`
also checks the fields of the configuration dataclasses (:meth:`Number.check`), so the Python
API refuses what the command line refuses, in the same words.
"""

from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass
from typing import Any

from polarbev.errors import OptionError


@dataclass(frozen=True)
class Number:
    """An integer (``kind=int``) or a finite float (``kind=float``) within ``[low, high]``.

    Either bound may be None (no bound); ``low_inclusive=False`` excludes ``low`` itself (``> 0``).
    Floats are always finite: ``nan`` and ``inf`` are refused.
    """

    kind: type = int
    low: float | None = None
    high: float | None = None
    low_inclusive: bool = True

    @property
    def expected(self) -> str:
        """What the type accepts, in words: ``an integer >= 1``, ``a finite number in [16, 23]``."""
        noun = "an integer" if self.kind is int else "a finite number"
        if self.low is not None and self.high is not None:
            return f"{noun} in {'[' if self.low_inclusive else '('}{self.low}, {self.high}]"
        if self.low is not None:
            return f"{noun} {'>=' if self.low_inclusive else '>'} {self.low}"
        if self.high is not None:
            return f"{noun} <= {self.high}"
        return noun

    def contains(self, value: float) -> bool:
        """Whether ``value`` (already of the right kind) lies within the range."""
        if self.low is not None and (value < self.low or (value == self.low and not self.low_inclusive)):
            return False
        return self.high is None or value <= self.high

    def parse(self, text: str) -> int | float:
        """The number ``text`` spells, within the range; ``ValueError`` saying what was expected otherwise."""
        try:
            value = self.kind(text)
        except ValueError:
            raise ValueError(f"expected {self.expected}, got {text!r}") from None
        if not (math.isfinite(value) and self.contains(value)):
            raise ValueError(f"expected {self.expected}, got {text!r}")
        return value

    def __call__(self, text: str) -> int | float:
        try:
            return self.parse(text)
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None

    def check(self, name: str, value: Any) -> None:
        """Raise :class:`OptionError` naming ``name`` (a field, e.g. ``TrainConfig.grad_clip``) unless
        ``value`` is a number of this kind (an int is a float too; a bool is neither) within the range."""
        kinds = (int,) if self.kind is int else (int, float)
        if isinstance(value, bool) or not isinstance(value, kinds):
            raise OptionError(f"{name}: expected {self.expected}, got {value!r}")
        if not (math.isfinite(value) and self.contains(value)):
            raise OptionError(f"{name}: expected {self.expected}, got {value!r}")


POSITIVE_INT = Number(int, low=1)
NON_NEGATIVE_INT = Number(int, low=0)
POSITIVE_FLOAT = Number(float, low=0, low_inclusive=False)
NON_NEGATIVE_FLOAT = Number(float, low=0)
SEED = Number(int, low=0, high=2**31 - 1)
"""Seeds of the weights, the data order and the synthetic data: what every generator seeded from them accepts,
with room for the rank and epoch offsets added to them."""


DEVICE_FORMS = "auto, cpu, cuda or cuda:N"
_DEVICE = re.compile(r"^(auto|cpu|cuda(:(\d+))?)$")


def check_device_name(text: str, *, allow_auto: bool = True) -> str:
    """``text`` if it names a device the package runs on: ``auto`` (this process's GPU when there is one,
    else the CPU; refused with ``allow_auto=False``), ``cpu``, ``cuda``, ``cuda:N``. It does not ask
    whether the device is there (see :func:`check_device_available`).

    Raises:
        ValueError: another text; the message lists the forms.
    """
    match = _DEVICE.match(text)
    if match is None or (text == "auto" and not allow_auto):
        forms = DEVICE_FORMS if allow_auto else DEVICE_FORMS.replace("auto, ", "")
        raise ValueError(f"expected {forms}, got {text!r}")
    return text


def check_device_available(text: str) -> None:
    """Raise ``ValueError`` unless the CUDA device ``text`` names (``cuda``, ``cuda:N``) is on this machine;
    ``auto`` and ``cpu`` always are."""
    if not text.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        raise ValueError(f"got {text!r}, but no CUDA device is available")
    index = int(text.partition(":")[2] or 0)
    count = torch.cuda.device_count()
    if index >= count:
        raise ValueError(f"got {text!r}, but this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")


@dataclass(frozen=True)
class DeviceOption:
    """``--device``: a device name (see :func:`check_device_name`) that is available, checked once as the
    command line is parsed; the value stays the text (``auto`` is resolved by the command, per process)."""

    allow_auto: bool = True

    def __call__(self, text: str) -> str:
        try:
            check_device_available(check_device_name(text, allow_auto=self.allow_auto))
        except ValueError as error:
            raise argparse.ArgumentTypeError(str(error)) from None
        return text


@dataclass(frozen=True)
class PathOption:
    """A file or folder option: refuses an empty path (which would mean the current folder).

    ``must_exist``: the command reads it (a dataset, a checkpoint), and reports it missing with its own
    context (``checkpoint not found: ...``, ``nuScenes dataroot ... does not exist``); otherwise the
    command writes it and creates what is missing.
    """

    must_exist: bool

    def __call__(self, text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"expected a path, got {text!r}")
        return text


INPUT_PATH = PathOption(must_exist=True)
OUTPUT_PATH = PathOption(must_exist=False)
