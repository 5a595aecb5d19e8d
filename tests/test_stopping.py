"""A stop signal stops a command whatever its main thread is doing, however often it waits."""

import random
import signal
import subprocess
import sys

# The main thread polls the stop event, holding the event's lock most of the time, so that signals
# land in Event.wait()'s locked moments: a handler that set the event itself deadlocked there for
# two signals in three (and for one in fifty with waits of 10 µs).
WAITER = """
import sys, threading
from imubus_contract import stopping
stopping.hold()
stop = stopping.set_on_stop(threading.Event())
print("ready", flush=True)
while not stop.wait(0):
    pass
print("stopped", flush=True)
"""


def _start(script: str) -> subprocess.Popen:
    """Start script and read its "ready" (nothing else may follow unasked: readline buffers ahead)."""
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "ready\n"
    return proc


def test_a_signal_during_the_waits_of_the_main_thread_stops_it():
    rng = random.Random(7)
    for _ in range(2):
        procs = [_start(WAITER) for _ in range(6)]
        for proc in rng.sample(procs, len(procs)):
            proc.send_signal(rng.choice([signal.SIGINT, signal.SIGTERM]))
        for proc in procs:
            try:
                out, _ = proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                for p in procs:
                    p.kill()
                raise AssertionError("a waiter did not stop within 10 s of its signal") from None
            assert (proc.returncode, out) == (0, "stopped\n")


def test_a_signal_before_the_event_is_named_sets_it_at_once():
    script = """
import os, signal, threading
from imubus_contract import stopping
stopping.hold()
os.kill(os.getpid(), signal.SIGTERM)
print(stopping.set_on_stop(threading.Event()).is_set(), flush=True)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=10)
    assert (proc.returncode, proc.stdout) == (0, "True\n"), proc.stderr
