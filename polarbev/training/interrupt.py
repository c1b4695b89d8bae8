"""Ctrl-C and SIGTERM as a request to stop at the next step boundary, not as an end mid-step.

A ``KeyboardInterrupt`` raised inside an optimiser step leaves the model half updated (some
weights or BatchNorm statistics stepped, the optimiser's step count and the data position not),
so a checkpoint saved then does not resume exactly; SIGTERM, which Slurm, Kubernetes and spot
pre-emption send before killing a job, ends the process at once by default and loses the steps
since the last checkpoint. :class:`StopRequest` turns both signals into a flag that the training
loop reads between steps; the step in flight finishes, the checkpoint is saved, and further
signals while saving only print a note, so the save is never cut short. The process then exits
with :func:`exit_status`, 128 + the signal's number, as a shell reports a process the signal ended
(130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType, TracebackType
from typing import Any

from polarbev.signals import STOP_SIGNALS, exit_status

__all__ = ["STOP_SIGNALS", "StopRequest", "StoppedBySignal", "exit_status", "ignore_interrupts"]


def _sender(signum: int) -> str:
    return "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name


class StopRequest:
    """Within the ``with`` block, SIGINT and SIGTERM set :attr:`signal` instead of raising
    ``KeyboardInterrupt`` or ending the process.

    Outside the main thread (where Python cannot install signal handlers) it is inert:
    :attr:`requested` stays False and the signals act as usual.
    """

    def __init__(self) -> None:
        self.count = 0
        self.signal: str | None = None
        """The name of the first signal that arrived inside the block (``"SIGINT"``, ``"SIGTERM"``), or None."""
        self._previous: dict[signal.Signals, Any] = {}

    @property
    def requested(self) -> bool:
        """True once SIGINT or SIGTERM arrived inside the block."""
        return self.signal is not None

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.signal is None:
            self.signal = signal.Signals(signum).name
            note = "stopping after the current step: the checkpoint is saved, then the run exits"
        else:
            note = "still finishing the step and saving; the checkpoint is not cut short (kill -9 stops at once)"
        print(f"\n{_sender(signum)}: {note}", file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = {number: signal.signal(number, self._on_signal) for number in STOP_SIGNALS}
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        for number, previous in self._previous.items():
            signal.signal(number, previous)
        self._previous = {}


class StoppedBySignal(KeyboardInterrupt):
    """A training run that SIGINT or SIGTERM stopped after saving its checkpoint, raised by callers
    that go on after training (the demo, the ablation) so that they stop too.

    A ``KeyboardInterrupt``, as Ctrl-C gives a Python caller; :attr:`exit_status` is the process's.
    """

    def __init__(self, stop_signal: str, message: str) -> None:
        super().__init__(message)
        self.signal = stop_signal

    @property
    def exit_status(self) -> int:
        return exit_status(self.signal)


def ignore_interrupts(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: workers ignore SIGINT and SIGTERM.

    Ctrl-C in a terminal reaches every process of the foreground group, and a scheduler's SIGTERM
    every process of the job, the loader's workers too; a worker that died of it would fail the
    main process's next batch. The main process alone decides when to stop, and shuts its workers
    down itself (a worker whose main process is gone exits by PyTorch's own watchdog).
    """
    for number in STOP_SIGNALS:
        signal.signal(number, signal.SIG_IGN)
