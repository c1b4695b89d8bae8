"""The one registry of benchmark cases: every suite of ``polarbev bench`` (and of the
pytest-benchmark layer under ``bench/``) is a list of :class:`BenchCase` built by its module's
``cases(quick)``; :mod:`polarbev.benchmark.runner` times them. See ``docs/benchmarks.md``."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from polarbev.benchmark.timing import Timing, device_time, latency
from polarbev.ops.testing import relative_error

SUITES: dict[str, str] = {
    "end-to-end": "polarbev.benchmark.end_to_end",
    "ops": "polarbev.benchmark.ops",
    "ring-conv": "polarbev.benchmark.ring_conv",
    "splat": "polarbev.benchmark.depth_splat",
    "view-transforms": "polarbev.benchmark.view_transforms",
    "training": "polarbev.benchmark.training",
    "data": "polarbev.benchmark.data",
    "deployment": "polarbev.benchmark.deployment",
}
"""Suite name -> the module whose ``cases(quick: bool) -> list[BenchCase]`` builds it (imported
only when the suite runs)."""


@dataclass(frozen=True)
class Context:
    """What every case's setup gets: the device it runs on, whether the run is ``--quick``, where
    synthetic datasets are cached, and how many loader workers the machine has."""

    device: torch.device
    quick: bool
    cache_root: Path
    workers: int


@dataclass(frozen=True)
class Measured:
    """A variant ready and timed: its :class:`~polarbev.benchmark.timing.Timing` and the facts to
    keep beside it (JSON-ready: accuracy against the baseline, peak memory, the engine's choices)."""

    timing: Timing
    facts: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Variant:
    """One way to run a case. ``measure(context, shared)`` builds it (engine capture, compilation:
    untimed) and times it; ``shared`` is what the case's ``setup`` returned."""

    name: str
    measure: Callable[[Context, Any], Measured]


def latency_variant(name: str, make_call: Callable[[Context, Any], Callable[[int], object]]) -> Variant:
    """A variant timed by :func:`~polarbev.benchmark.timing.latency`: ``make_call(context, shared)``
    returns ``call(i)`` (one call on input set ``i``), built untimed."""

    def measure(context: Context, shared: Any) -> Measured:
        return Measured(latency(make_call(context, shared), context.device))

    return Variant(name, measure)


GraphFunction = Callable[..., tuple[torch.Tensor, ...]]
"""A function of CUDA tensors returning a tuple of tensors (what a CUDA graph captures)."""


def max_relative_difference(outputs: tuple[torch.Tensor, ...], expected: tuple[torch.Tensor, ...]) -> float:
    """The largest ‖out − expected‖ / ‖expected‖ over the pairs of ``outputs`` and ``expected``."""
    return max(relative_error(out, ref) for out, ref in zip(outputs, expected, strict=True))


def graph_variant(
    name: str,
    make: Callable[[Any], GraphFunction],
    inputs: Callable[[Any], tuple[torch.Tensor, ...]],
    expected: Callable[[Any], GraphFunction] | None = None,
    facts: Callable[[Any], dict[str, Any]] | None = None,
    autograd: bool = False,
) -> Variant:
    """A variant timed by :func:`~polarbev.benchmark.timing.device_time`: ``make(shared)`` builds the
    function, ``inputs(shared)`` its inputs; with ``expected`` (the reference's function of
    ``shared``), its facts give :func:`max_relative_difference` of the two on those inputs, and
    ``facts(shared)`` adds its own. It runs under inference mode unless ``autograd`` (a function
    that takes gradients)."""

    def measure(context: Context, shared: Any) -> Measured:
        function, arguments = make(shared), inputs(shared)
        found: dict[str, Any] = {} if facts is None else facts(shared)
        with torch.inference_mode(not autograd):
            if expected is not None:
                found["max_relative_difference"] = max_relative_difference(
                    function(*arguments), expected(shared)(*arguments)
                )
            return Measured(device_time(function, arguments), found)

    return Variant(name, measure)


def compiled(function: Callable) -> Callable:
    """``function`` through ``torch.compile`` (static shapes) from an empty compiler cache, so that
    one reference compiled at every case's shapes, dtypes and grad modes does not reach dynamo's
    recompilation limit (each compiled reference baseline is built this way)."""
    torch.compiler.reset()
    return torch.compile(function, dynamic=False)


@dataclass(frozen=True)
class BenchCase:
    """One benchmarked problem and the variants that solve it.

    Attributes:
        suite: the :data:`SUITES` name.
        name: the problem, e.g. ``"224x480 T=2 B=1"``.
        variants: the ways to run it, in table order.
        unit: what ``items`` counts per call, as a rate: ``"FPS"``, ``"samples/s"``, ``"calls/s"``.
        items: frames or samples one call handles (the rate is ``items / median seconds``).
        baselines: the variants every other's speed-up is taken against (the eager reference, then
            the compiled reference, where the case has them).
        headline: the variant the model actually runs (the README's row), or None.
        setup: builds what every variant shares (a model, inputs); ``None`` for nothing.
        needs_cuda: whether the case runs only on a CUDA device.
        quick: whether ``--quick`` runs it.
    """

    suite: str
    name: str
    variants: tuple[Variant, ...]
    unit: str
    items: int = 1
    baselines: tuple[str, ...] = ()
    headline: str | None = None
    setup: Callable[[Context], Any] | None = None
    needs_cuda: bool = True
    quick: bool = True

    def __post_init__(self) -> None:
        names = [variant.name for variant in self.variants]
        if len(set(names)) != len(names):
            raise ValueError(f"{self.suite} {self.name}: variant names repeat: {names}")
        for name in (*self.baselines, *([self.headline] if self.headline else [])):
            if name not in names:
                raise ValueError(f"{self.suite} {self.name}: {name!r} is not one of its variants {names}")


def suite_cases(suite: str, quick: bool) -> list[BenchCase]:
    """The cases of ``suite`` (``quick``: those :attr:`BenchCase.quick` marks, and the suite's
    smaller choice where it has one).

    Raises:
        ValueError: an unknown suite name (the message lists the known ones).
    """
    if suite not in SUITES:
        raise ValueError(f"unknown benchmark suite {suite!r}: expected one of {', '.join(SUITES)}")
    cases = importlib.import_module(SUITES[suite]).cases(quick)
    return [case for case in cases if case.quick or not quick]


def runnable(case: BenchCase, device: torch.device) -> bool:
    """Whether ``case`` runs on ``device`` (a CUDA-only case does not run on the CPU)."""
    return device.type == "cuda" or not case.needs_cuda
