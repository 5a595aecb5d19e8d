"""Supervision of `imubus up`'s children: a process that exits unexpectedly is started again.

Each child restarts with back-off: first_s after its exit, doubling up to max_s, back to first_s
once it has run healthy_s without exiting. After max_restarts restarts within window_s it is
given up on. The policy (Backoff) is pure; Child holds one process and its history.
"""

import os
import signal
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field

STOP_TIMEOUT_S = 10.0  # after SIGINT, a child gets this long before it is killed


@dataclass(frozen=True)
class Backoff:
    """When to restart a child that exited, and when to give up on it (s)."""

    first_s: float = 0.5
    max_s: float = 10.0
    healthy_s: float = 60.0  # this long without an exit resets the delay to first_s
    max_restarts: int = 5
    window_s: float = 60.0  # ... restarts within this long before giving up

    def __post_init__(self):
        if not (0 < self.first_s <= self.max_s and self.healthy_s > 0 and self.window_s > 0
                and self.max_restarts >= 0):
            raise ValueError(f"restart policy does not hold together: {self}")


@dataclass
class Child:
    """One supervised process: its command, the current process, and its restarts."""

    name: str
    command: list[str]
    env: dict
    preexec_fn: object = None
    proc: subprocess.Popen | None = None
    started_at: float = 0.0  # monotonic s of the current process's start
    restarts: deque = field(default_factory=deque)  # monotonic s of each restart
    restart_at: float | None = None  # when the next start is due, if it exited
    delay_s: float = 0.0
    state: str = "starting"  # running, restarting, gave_up, stopped
    last_exit: int | None = None
    total_restarts: int = 0

    def start(self, now: float) -> None:
        """Start (or start again) the process."""
        self.proc = subprocess.Popen(self.command, preexec_fn=self.preexec_fn, env=self.env)
        self.started_at, self.restart_at, self.state = now, None, "running"

    def exited(self) -> bool:
        """Whether the current process has ended and no restart is scheduled yet."""
        return self.state == "running" and self.proc is not None and self.proc.poll() is not None

    def schedule(self, now: float, policy: Backoff) -> bool:
        """After an exit: schedule the restart (True), or give up (False) when it restarted too often."""
        self.last_exit = self.proc.returncode
        while self.restarts and now - self.restarts[0] > policy.window_s:
            self.restarts.popleft()
        if len(self.restarts) >= policy.max_restarts:
            self.state = "gave_up"
            return False
        healthy = now - self.started_at >= policy.healthy_s
        self.delay_s = policy.first_s if healthy or not self.delay_s else min(2 * self.delay_s, policy.max_s)
        self.restart_at, self.state = now + self.delay_s, "restarting"
        return True

    def due(self, now: float) -> bool:
        """Whether a scheduled restart is due."""
        return self.state == "restarting" and self.restart_at is not None and now >= self.restart_at

    def restart(self, now: float) -> None:
        """Start it again, counting the restart."""
        self.restarts.append(now)
        self.total_restarts += 1
        self.start(now)

    def stop(self) -> int | None:
        """SIGINT, then SIGKILL after STOP_TIMEOUT_S; the exit code (None if it never ran)."""
        proc = self.proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                print(f"imubus up: {self.name} did not stop within {STOP_TIMEOUT_S:.0f} s; killing it", file=sys.stderr)
                proc.kill()
                proc.wait()
        if self.state != "gave_up":
            self.state = "stopped"
        return proc.returncode

    def report(self) -> dict:
        """Its part of up's status report."""
        return {"state": self.state, "pid": self.proc.pid if self.proc else None, "restarts": self.total_restarts,
                "last_exit": self.last_exit,
                "uptime_s": round(time.monotonic() - self.started_at, 3) if self.state == "running" else 0.0}


def exit_reason(code: int | None) -> str:
    """'exited with code 3' or 'killed by SIGKILL'."""
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


def environment_for(zenoh_argv: list[str], device: str, base=os.environ) -> dict:
    """The environment that gives a foreign command up's device and Zenoh settings (IMUBUS_*)."""
    env = {**base, "IMUBUS_DEVICE": device}
    flags = dict(zip(zenoh_argv[::2], zenoh_argv[1::2]))
    for flag, value in flags.items():
        if flag.startswith("--zenoh-"):
            env["IMUBUS_ZENOH_" + flag[len("--zenoh-"):].upper()] = value
    return env
