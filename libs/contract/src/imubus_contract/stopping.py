"""A stop asked for at any moment, even while a command still imports or starts, is a clean stop.

A command's entry module calls hold() before its other imports: from then on SIGINT and SIGTERM
only record the request, which the Service takes over when it starts (and stops at once). A
supervisor blocks both signals in the child before exec, so a signal sent while the interpreter
itself starts stays pending until hold() is ready for it. Offline commands call release(), so
that Ctrl-C interrupts them again.

The handler never sets an Event itself: handlers run in the main thread, and Event.set() takes the
event's lock, which the main thread holds for a moment of every event.wait(); a signal landing in
that moment would wait for itself forever. The handler writes to a pipe instead, and a thread sets
the events.
"""

import os
import signal
import sys
import threading

SIGNALS = (signal.SIGINT, signal.SIGTERM)
_signalled = False  # a plain flag: the handler takes no lock
_stop = threading.Event()  # the event named last to set_on_stop()
_wake_w: int | None = None


def _relay(wake_r: int) -> None:
    """The thread that turns the handler's byte into the event being set."""
    while os.read(wake_r, 1):
        _stop.set()


def _on_signal(signum, frame) -> None:
    global _signalled
    _signalled = True
    try:
        os.write(_wake_w, b"s")
    except BlockingIOError:
        pass  # the pipe is full of earlier stops: the event is being set anyway


def _install() -> None:
    global _wake_w
    if _wake_w is None:
        wake_r, _wake_w = os.pipe()
        os.set_blocking(_wake_w, False)
        threading.Thread(target=_relay, args=(wake_r,), name="stop-signals", daemon=True).start()
    for sig in SIGNALS:
        signal.signal(sig, _on_signal)


def hold() -> None:
    """Record SIGINT and SIGTERM instead of acting on them; deliver any that a supervisor held back."""
    _install()
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)


def set_on_stop(event: threading.Event) -> threading.Event:
    """Have SIGINT and SIGTERM set event from now on (at once if one arrived while held); event."""
    global _stop
    _stop = event
    _install()
    if _signalled:
        event.set()
    return event


def release() -> None:
    """Act on SIGINT and SIGTERM again (offline work); exit now if a stop was already asked for."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if _signalled:
        sys.exit(f"{sys.argv[0].rsplit('/', 1)[-1]}: stopped before it began")


def block_in_child() -> None:
    """For a supervisor's preexec_fn: the child starts with SIGINT and SIGTERM pending, not lost."""
    signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
