"""The signals that ask a polarbev process to stop cleanly, and the exit status they end it with."""

from __future__ import annotations

import signal

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""Ctrl-C, and what Slurm, Kubernetes and spot pre-emption send before killing a job: the training
loop stops after its current step, the synthetic writer at once, each after cleaning up."""


def exit_status(stop_signal: str) -> int:
    """The exit status of a process that the signal named ``stop_signal`` (``"SIGINT"``, ``"SIGTERM"``)
    stopped: 128 + its number, as a shell reports a process the signal ended (130, 143)."""
    return 128 + signal.Signals[stop_signal]
