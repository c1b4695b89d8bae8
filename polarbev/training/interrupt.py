"""Ctrl-C as a request to stop at the next step boundary, not as an exception mid-step.

A ``KeyboardInterrupt`` raised inside an optimiser step leaves the model half updated (some
weights or BatchNorm statistics stepped, the optimiser's step count and the data position not),
so a checkpoint saved then does not resume exactly. :class:`StopRequest` turns SIGINT into a flag
that the training loop reads between steps; the step in flight finishes, the checkpoint is saved,
and further Ctrl-C while saving only prints a note, so the save is never cut short.
"""

from __future__ import annotations

import signal
import sys
import threading
from types import FrameType, TracebackType


class StopRequest:
    """Within the ``with`` block, SIGINT sets :attr:`requested` instead of raising ``KeyboardInterrupt``.

    Outside the main thread (where Python cannot install signal handlers) it is inert:
    :attr:`requested` stays False and Ctrl-C behaves as usual.
    """

    def __init__(self) -> None:
        self.count = 0
        self._previous: signal.Handlers | None = None
        self._installed = False

    @property
    def requested(self) -> bool:
        """True once SIGINT arrived inside the block."""
        return self.count > 0

    def _on_interrupt(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.count == 1:
            note = "stopping after the current step: the checkpoint is saved, then the run exits"
        else:
            note = "still finishing the step and saving; the checkpoint is not cut short (kill -9 stops at once)"
        print(f"\nCtrl-C: {note}", file=sys.stderr, flush=True)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._on_interrupt)
            self._installed = True
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, traceback: TracebackType | None
    ) -> None:
        if self._installed:
            signal.signal(signal.SIGINT, self._previous)
            self._installed = False


def ignore_interrupts(worker_id: int) -> None:
    """DataLoader ``worker_init_fn``: workers ignore SIGINT.

    Ctrl-C in a terminal reaches every process of the foreground group, the loader's workers too;
    a worker that died of it would fail the main process's next batch. The main process alone
    decides when to stop, and shuts its workers down itself.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
