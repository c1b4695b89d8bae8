"""Worker processes of the synthetic writer that stop on the first Ctrl-C and report a dead worker.

``multiprocessing.Pool`` waits for its running tasks when the main process is interrupted (it
took three Ctrl-C to stop) and waits forever for the result of a worker that was killed (by the
out-of-memory killer, say). :class:`WorkerPool` instead gives each worker a pipe of its own and
waits on the pipes and on the processes' sentinels together, so it knows which worker died and
what it was writing, and on any exception in the main process (``KeyboardInterrupt``, the
``SystemExit`` of :func:`sigterm_as_exit`, an error) it kills its workers at once.

Workers ignore SIGINT and SIGTERM: a terminal's Ctrl-C reaches the whole process group, and
the main process alone decides to stop, then kills them. A worker whose main process was
killed outright (``kill -9``) is killed with it on Linux (``PR_SET_PDEATHSIG``); elsewhere it
finishes its job in hand and exits when its pipe closes.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import traceback
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from types import FrameType, TracebackType
from typing import Any

from polarbev.errors import WorkerError
from polarbev.signals import STOP_SIGNALS, exit_status

TERMINATED_STATUS = exit_status("SIGTERM")
"""Exit status after SIGTERM (143, as shells report a process ended by it)."""
EXIT_TIMEOUT_S = 5.0
"""How long a worker told to stop may take to exit before it is killed."""


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _restore(signum: int, handler: Any) -> None:
    signal.signal(signum, signal.SIG_DFL if handler is None else handler)


@contextmanager
def sigterm_as_exit() -> Iterator[None]:
    """Within the block SIGTERM raises ``SystemExit(143)`` instead of ending the process at once, so
    that ``finally`` blocks and ``with`` exits (stopping workers, removing partial output, releasing
    locks) run first; ``polarbev`` then exits with status 143. Inert outside the main thread."""
    if not _in_main_thread():
        yield
        return

    def terminate(signum: int, frame: FrameType | None) -> None:
        raise SystemExit(TERMINATED_STATUS)

    previous = signal.signal(signal.SIGTERM, terminate)
    try:
        yield
    finally:
        _restore(signal.SIGTERM, previous)


@contextmanager
def stop_signals_deferred() -> Iterator[None]:
    """Within the block SIGINT and SIGTERM are only recorded; on leaving it the first one recorded is
    sent again to this process, for the handlers in effect then. For short steps that must not be
    cut in half (starting workers, publishing or removing files). Inert outside the main thread."""
    if not _in_main_thread():
        yield
        return
    received: list[int] = []

    def record(signum: int, frame: FrameType | None) -> None:
        received.append(signum)

    previous = {signum: signal.signal(signum, record) for signum in STOP_SIGNALS}
    try:
        yield
    finally:
        for signum, handler in previous.items():
            _restore(signum, handler)
        if received:
            os.kill(os.getpid(), received[0])


PR_SET_PDEATHSIG = 1
"""Linux ``prctl`` option: the signal a process gets when its parent ends."""


def _die_with_parent(parent: int) -> None:
    """On Linux, have the kernel kill this worker when its parent ``parent`` ends; exit if it has already."""
    if sys.platform != "linux":
        return
    ctypes.CDLL(None).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:
        os._exit(1)


def _serve(function: Callable[[Any], Any], connection: Connection, parent: int) -> None:
    """A worker's loop: receive a job, send back ``(True, function(job))`` or ``(False, (error,
    traceback))``; return on ``None`` or when the main process (pid ``parent``) has closed its end."""
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    _die_with_parent(parent)
    while True:
        try:
            job = connection.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            reply: tuple[bool, Any] = (True, function(job))
        except Exception as error:
            reply = (False, (error, traceback.format_exc()))
        try:
            connection.send(reply)
        except BrokenPipeError:
            return
        except Exception as unsendable:  # the result or the error cannot be pickled: send why
            what = "its result" if reply[0] else f"{type(reply[1][0]).__name__}: {reply[1][0]}"
            message = f"{what} (could not be sent to the main process: {unsendable})"
            connection.send((False, (WorkerError(message), reply[1][1] if not reply[0] else "")))


class WorkerTracebackError(Exception):
    """The cause of an error re-raised from a worker process: which worker, which job, and the
    traceback there (shown by ``polarbev --debug``)."""


@dataclass
class _Worker:
    process: BaseProcess
    connection: Connection
    job: Any = None
    """The job in hand; None while idle or stopping."""


def _start_method() -> str:
    """``fork`` where the platform has it (no re-import per worker), else ``spawn``."""
    return "fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn"


class WorkerPool:
    """``processes`` worker processes running ``function`` on jobs, in a ``with`` block.

    Args:
        function: a module-level function (picklable for ``spawn``) of one job; it and its
            result are sent through pipes.
        processes: worker processes to start (>= 1).
        describe: the job's description for error messages (``scene-0061 samples 0..4``).

    Leaving the block by an exception kills the workers at once; leaving it normally stops them.
    """

    def __init__(self, function: Callable[[Any], Any], processes: int, describe: Callable[[Any], str]) -> None:
        if processes < 1:
            raise ValueError(f"processes must be >= 1, got {processes}")
        self.function, self.processes, self.describe = function, processes, describe
        self.workers: list[_Worker] = []

    def __enter__(self) -> WorkerPool:
        context = multiprocessing.get_context(_start_method())
        with stop_signals_deferred():  # a forked worker inherits the recording handlers, never Python's default
            try:
                for _ in range(self.processes):
                    ours, theirs = context.Pipe()
                    process = context.Process(target=_serve, args=(self.function, theirs, os.getpid()), daemon=True)
                    self.workers.append(_Worker(process, ours))
                    process.start()
                    theirs.close()
            except BaseException as error:  # e.g. no more processes allowed: stop those started
                self.__exit__(type(error), error, error.__traceback__)
                raise
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        with stop_signals_deferred():
            for worker in self.workers:
                if kind is None:
                    self._send(worker, None)
                    worker.process.join(EXIT_TIMEOUT_S)
                if worker.process.pid is not None:  # started
                    if worker.process.is_alive():
                        worker.process.kill()
                    worker.process.join()
                worker.connection.close()
            self.workers.clear()

    def imap_unordered(self, jobs: Iterable[Any]) -> Iterator[Any]:
        """``function(job)`` for every job, in the order they finish.

        Raises:
            WorkerError: a worker died (its pid, how: the signal or exit status, and the job).
            Exception: the error ``function`` raised in a worker; its cause, a
                :class:`WorkerTracebackError`, names the worker and the job and holds the worker's traceback.
        """
        pending = deque(jobs)
        for worker in self.workers:
            self._hand_out(worker, pending)
        while busy := [worker for worker in self.workers if worker.job is not None]:
            ready = wait([worker.connection for worker in busy] + [worker.process.sentinel for worker in busy])
            for worker in busy:
                if worker.connection in ready or worker.connection.poll():
                    yield self._receive(worker)
                    self._hand_out(worker, pending)
                elif worker.process.sentinel in ready:
                    raise self._death(worker)

    def _hand_out(self, worker: _Worker, pending: deque[Any]) -> None:
        worker.job = pending.popleft() if pending else None
        self._send(worker, worker.job)

    def _send(self, worker: _Worker, job: Any) -> None:
        try:
            worker.connection.send(job)
        except (BrokenPipeError, ConnectionResetError):
            if job is not None:
                raise self._death(worker) from None

    def _receive(self, worker: _Worker) -> Any:
        try:
            ok, payload = worker.connection.recv()
        except (EOFError, ConnectionResetError):
            raise self._death(worker) from None
        if ok:
            return payload
        error, trace = payload
        where = f"raised in worker process {worker.process.pid} while writing {self.describe(worker.job)}"
        raise error from WorkerTracebackError(f"{where}:\n{trace}")

    def _death(self, worker: _Worker) -> WorkerError:
        """The error of a worker that died holding ``worker.job``."""
        worker.process.join(1.0)
        code = worker.process.exitcode
        if code is None:
            how = "closed its pipe"
        elif code < 0:
            name = signal.Signals(-code).name
            how = f"was killed by {name}" + (" (as the out-of-memory killer does)" if -code == signal.SIGKILL else "")
        else:
            how = f"exited with status {code}"
        return WorkerError(f"worker process {worker.process.pid} {how} while writing {self.describe(worker.job)}")
