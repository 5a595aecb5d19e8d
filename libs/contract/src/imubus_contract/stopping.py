"""A stop asked for at any moment, even while a command still imports or starts, is a clean stop.

A command's entry module calls hold() before its other imports: from then on SIGINT and SIGTERM
only record the request, which the Service takes over when it starts (and stops at once). A
supervisor blocks both signals in the child before exec, so a signal sent while the interpreter
itself starts stays pending until hold() is ready for it. Offline commands call release(), so
that Ctrl-C interrupts them again.
"""

import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_requested = threading.Event()


def _record(signum, frame) -> None:
    _requested.set()


def hold() -> None:
    """Record SIGINT and SIGTERM instead of acting on them; deliver any that a supervisor held back."""
    for sig in SIGNALS:
        signal.signal(sig, _record)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def release() -> None:
    """Act on SIGINT and SIGTERM again (offline work); exit now if a stop was already asked for."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if _requested.is_set():
        sys.exit(f"{sys.argv[0].rsplit('/', 1)[-1]}: stopped before it began")


def requested() -> bool:
    """Whether SIGINT or SIGTERM arrived while held."""
    return _requested.is_set()


def block_in_child() -> None:
    """For a supervisor's preexec_fn: the child starts with SIGINT and SIGTERM pending, not lost."""
    signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
