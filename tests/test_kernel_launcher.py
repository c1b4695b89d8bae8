"""``TunedLauncher``: autotune once per key, then the JIT once per specialisation, then direct launches.

A stand-in autotuned kernel records every call, so the routing and the arguments handed to the
compiled kernel's launcher can be checked without a GPU. On the GPU, ``tests/test_kernels_gpu.py``
checks the direct launches of the real kernels against the reference.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import pytest
import torch

common = pytest.importorskip("polarbev.kernels._common")

# (name, is_constexpr) of the stand-in kernel's parameters, in order.
PARAMS = [("x_ptr", False), ("out_ptr", False), ("n", False), ("scale", False), ("HAS_X", True), ("BLOCK", True)]
CHOSEN = {"BLOCK": 32, "num_warps": 4, "num_stages": 3}
STREAM = 1234


class CompiledStandIn:
    """What the JIT returns: a compiled kernel whose launcher records its arguments."""

    function = "function-handle"
    packed_metadata = "packed-metadata"

    def __init__(self, launches: list) -> None:
        self.launches = launches

    def run(self, *args: Any) -> None:
        self.launches.append(args)


class JitStandIn:
    """The autotuner's ``fn``: ``fn[grid](...)`` records the call and returns a compiled kernel."""

    def __init__(self) -> None:
        self.arg_names = [name for name, _ in PARAMS]
        self.params = [SimpleNamespace(is_constexpr=flag) for _, flag in PARAMS]
        self.calls: list[dict] = []
        self.launches: list[tuple] = []

    def __getitem__(self, grid):
        def launch(*args: Any, **kwargs: Any) -> CompiledStandIn:
            self.calls.append(kwargs)
            return CompiledStandIn(self.launches)

        return launch


class AutotunerStandIn:
    """An autotuned kernel: ``kernel[grid](...)`` records a tuning run and sets ``best_config``."""

    def __init__(self) -> None:
        self.fn = JitStandIn()
        self.tuned = 0
        self.best_config = SimpleNamespace(all_kwargs=lambda: dict(CHOSEN))

    def __getitem__(self, grid):
        def tune(*args: Any, **kwargs: Any) -> None:
            self.tuned += 1

        return tune


@pytest.fixture
def device_driver(monkeypatch):
    active = SimpleNamespace(get_current_device=lambda: 0, get_current_stream=lambda device: STREAM + device)
    monkeypatch.setattr(common, "driver", SimpleNamespace(active=active))
    monkeypatch.setattr(common, "interpreting", lambda: False)
    monkeypatch.delenv("POLARBEV_DIRECT_LAUNCH", raising=False)


def call(launcher, x: torch.Tensor, out: torch.Tensor, n: int, key: tuple = ("key",), has_x: bool = True) -> None:
    def grid(meta: dict) -> tuple[int]:
        return (-(-n // meta["BLOCK"]),)

    launcher(grid, key, x, out, n, 0.5, HAS_X=has_x)


def aligned(numel: int) -> torch.Tensor:
    return torch.empty(numel + 8)[:numel]


def misaligned(numel: int) -> torch.Tensor:
    return torch.empty(numel + 8)[1 : numel + 1]


def test_first_call_tunes_the_next_compiles_then_launches_go_direct(device_driver):
    kernel = AutotunerStandIn()
    launcher = common.TunedLauncher(kernel)
    assert launcher.direct
    x, out = aligned(100), aligned(100)
    call(launcher, x, out, 96)
    assert (kernel.tuned, len(kernel.fn.calls), kernel.fn.launches) == (1, 0, [])
    call(launcher, x, out, 96)
    assert kernel.tuned == 1 and kernel.fn.calls == [{"HAS_X": True, **CHOSEN}]
    assert kernel.fn.launches == []

    x2, out2 = aligned(100), aligned(100)
    call(launcher, x2, out2, 112)  # 112 is divisible by 16 like 96: same specialisation
    assert len(kernel.fn.calls) == 1
    (launch,) = kernel.fn.launches
    grid_and_handles = (4, 1, 1, STREAM, "function-handle", "packed-metadata", None, None, None)
    assert launch == (*grid_and_handles, x2, out2, 112, 0.5, True, 32)  # every parameter, in order


@pytest.mark.parametrize(
    "change",
    [
        "misaligned tensor",
        "int not divisible by 16",
        "int equal to 1",
        "other dtype",
        "other constexpr",
        "other key",
        "other device",
    ],
)
def test_a_new_specialisation_goes_through_the_jit_once(device_driver, monkeypatch, change):
    kernel = AutotunerStandIn()
    launcher = common.TunedLauncher(kernel)
    x, out = aligned(64), aligned(64)
    call(launcher, x, out, 64)
    call(launcher, x, out, 64)
    n, key, has_x = 64, ("key",), True
    if change == "misaligned tensor":
        x = misaligned(64)
    elif change == "int not divisible by 16":
        n = 63
    elif change == "int equal to 1":
        n = 1
    elif change == "other dtype":
        x = x.double()
    elif change == "other constexpr":
        has_x = False
    elif change == "other key":
        key = ("other",)
    else:
        monkeypatch.setattr(common.driver.active, "get_current_device", lambda: 1)
    tuned = kernel.tuned
    calls_before = len(kernel.fn.calls)
    call(launcher, x, out, n, key, has_x)
    call(launcher, x, out, n, key, has_x)
    # A new key is tuned by its first call and compiled by its second; anything else is compiled
    # by its first call and launched directly by its second.
    new_key = change == "other key"
    assert kernel.tuned == tuned + new_key
    assert len(kernel.fn.calls) == calls_before + 1, change
    assert len(kernel.fn.launches) == (not new_key), change


def test_switched_off_hooked_or_without_a_launcher_every_call_goes_through_the_jit(device_driver, monkeypatch):
    monkeypatch.setenv("POLARBEV_DIRECT_LAUNCH", "0")
    kernel = AutotunerStandIn()
    launcher = common.TunedLauncher(kernel)
    assert not launcher.direct
    x, out = aligned(64), aligned(64)
    for _ in range(3):
        call(launcher, x, out, 64)
    assert (kernel.tuned, len(kernel.fn.calls), kernel.fn.launches) == (1, 2, [])

    monkeypatch.delenv("POLARBEV_DIRECT_LAUNCH")
    hooked = AutotunerStandIn()
    launcher = common.TunedLauncher(hooked)
    monkeypatch.setattr(common.triton.knobs.runtime, "launch_enter_hook", lambda metadata: None)
    for _ in range(3):
        call(launcher, x, out, 64)
    assert (len(hooked.fn.calls), hooked.fn.launches) == (2, [])
    monkeypatch.setattr(common.triton.knobs.runtime, "launch_enter_hook", None)

    bare = AutotunerStandIn()
    monkeypatch.delattr(CompiledStandIn, "run")
    launcher = common.TunedLauncher(bare)
    for _ in range(3):
        call(launcher, x, out, 64)
    assert not launcher.direct and len(bare.fn.calls) == 2


def test_runtime_arguments_passed_by_keyword_keep_going_through_the_jit(device_driver):
    """A call that does not pass the runtime arguments positionally cannot be reproduced by a
    direct launch, so it is never kept."""
    kernel = AutotunerStandIn()
    launcher = common.TunedLauncher(kernel)
    x, out = aligned(64), aligned(64)

    def grid(meta: dict) -> tuple[int]:
        return (2,)

    for _ in range(4):
        launcher(grid, ("key",), x, out, 64, scale=0.5, HAS_X=True)
    assert (kernel.tuned, len(kernel.fn.calls), kernel.fn.launches) == (1, 3, [])
