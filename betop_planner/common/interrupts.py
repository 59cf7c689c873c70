"""Stopping a run on Ctrl-C or SIGTERM: the first signal stops it cleanly, a second one at once.

Inside :func:`stop_on_signals` the first SIGINT or SIGTERM raises :class:`RunInterrupted` in the
main thread (a ``KeyboardInterrupt``, so ``except Exception`` never swallows it), and the code that
runs the work stops its workers and keeps what finished. Work that must not be cut in half (storing
a finished row) runs inside :func:`deferred`: a first signal arriving there is raised when it ends.
A second signal while the first is being handled kills this process's multiprocessing children and
exits at once with ``128 + signal``: whatever was stored stays stored, the summary is not written.

Pool workers ignore SIGINT themselves (:func:`ignore_sigint`): a terminal's Ctrl-C reaches the whole
process group, and only the parent may decide what an interrupt means (a worker that raised it
would turn one scenario into an error row and take the next one).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence

#: a process ended by signal N exits with 128 + N, as a shell reports it (SIGINT 130, SIGTERM 143)
EXIT_STATUS_BASE = 128
#: the signals that stop a run
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class RunInterrupted(KeyboardInterrupt):
    """A run was stopped by a signal.

    :param signum: the signal (``signal.SIGINT`` or ``signal.SIGTERM``).
    :param rows: the rows finished before the stop, in the run's order (set by the runner).
    :param planned: how many scenarios the run had (0 when the stop came before the runner).
    """

    def __init__(self, signum: int, rows: Sequence[Mapping[str, object]] = (), planned: int = 0) -> None:
        super().__init__(signal_name(signum))
        self.signum = int(signum)
        self.rows: List[Mapping[str, object]] = list(rows)
        self.planned = int(planned)
        #: what the code that caught it made of the rows (e.g. where the partial summary is), for the message
        self.note = ""

    @property
    def exit_status(self) -> int:
        """:return: ``128 + signum`` (130 for SIGINT, 143 for SIGTERM)."""
        return EXIT_STATUS_BASE + self.signum

    @property
    def signal_name(self) -> str:
        """:return: e.g. ``"SIGINT"``."""
        return signal_name(self.signum)


def signal_name(signum: int) -> str:
    """:param signum: a signal number. :return: its name, e.g. ``"SIGTERM"``."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


@dataclass
class _State:
    """This process's interrupt handling (signals are per process and handled in the main thread)."""

    depth: int = 0  # nested stop_on_signals contexts
    deferring: int = 0  # nested deferred contexts
    received: Optional[int] = None  # the first signal inside the outermost context
    pending: bool = False  # received inside deferred(), not raised yet
    previous: Dict[int, Any] = field(default_factory=dict)  # handlers to restore (signal.signal's return: a handler, an int or None)


_STATE = _State()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


def _exit_now(signum: int) -> None:
    """The second signal: no more cleanup, the user asked twice."""
    os.write(2, f"\n{signal_name(signum)} again: stopping now; the rows already stored are kept\n".encode())
    for child in multiprocessing.active_children():
        child.kill()
    os._exit(EXIT_STATUS_BASE + signum)


def _handle(signum: int, frame: object) -> None:
    if _STATE.received is not None:
        _exit_now(signum)
    _STATE.received = signum
    if _STATE.deferring:
        _STATE.pending = True
        return
    raise RunInterrupted(signum)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGINT / SIGTERM raise :class:`RunInterrupted` inside; a second one exits at once.

    Re-entrant: a nested context shares the outer one's state, so a signal handled by an inner
    one still makes the next signal the second. Outside the main thread (where Python cannot
    install handlers) it does nothing.
    """
    if not _in_main_thread():
        yield
        return
    if _STATE.depth == 0:
        _STATE.received, _STATE.pending = None, False
        _STATE.previous = {s: signal.signal(s, _handle) for s in STOP_SIGNALS}
    _STATE.depth += 1
    try:
        yield
    finally:
        _STATE.depth -= 1
        if _STATE.depth == 0:
            for signum, handler in _STATE.previous.items():
                # None: a handler installed from C, which Python cannot restore; the default is closest
                signal.signal(signum, handler if handler is not None else signal.SIG_DFL)
            _STATE.previous, _STATE.received, _STATE.pending = {}, None, False


def stop_pending() -> bool:
    """:return: whether a stop signal came inside :func:`deferred` and waits to be raised when it ends
    (code that waits in a loop there looks at this to end the wait)."""
    return _STATE.pending


@contextmanager
def deferred() -> Iterator[None]:
    """Hold a first stop signal until the block ends (a second signal still exits at once)."""
    _STATE.deferring += 1
    try:
        yield
    finally:
        _STATE.deferring -= 1
        if not _STATE.deferring and _STATE.pending:
            _STATE.pending = False
            raise RunInterrupted(_STATE.received if _STATE.received is not None else signal.SIGINT)


@contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes started inside begin with SIGINT ignored (an ignored signal survives ``exec``).

    A spawned worker otherwise takes a Ctrl-C as a ``KeyboardInterrupt`` while it imports, before
    its initializer can call :func:`ignore_sigint`. Meanwhile this process ignores SIGINT too:
    keep the block short (starting the processes, milliseconds).
    """
    if not _in_main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.SIG_DFL)


def ignore_sigint() -> None:
    """Ignore SIGINT in this process (call it first in a pool worker's initializer)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
