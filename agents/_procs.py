"""Child-process supervision for ``swarm up`` (and the tests that start processes).

Each child runs in its own session (so its own process group): a Ctrl-C on the
launcher's terminal does not reach it, and the launcher decides the order in which the
swarm goes down (agents and bridges first, the recorder last so it keeps everything).
stdout and stderr go to one log file per child; "ready" lines are read from that file.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO

from swarm.errors import SwarmError

__all__ = ["Child", "ChildError", "stop_all", "swarm_argv"]

#: Poll period of the bounded waits below, s (a wait on a condition, never a fixed delay).
_POLL_S = 0.05


class ChildError(SwarmError, RuntimeError):
    """A child did not start, exited early, or failed; the message names it and quotes the
    last lines of its log."""


def swarm_argv(*words: str) -> list[str]:
    """argv that runs ``swarm <words>`` with this interpreter (no PATH lookup needed)."""
    return [sys.executable, "-m", "swarm.cli", *words]


class Child:
    """One supervised process: ``name`` for messages, its argv and its log file."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path, *,
                 env: Mapping[str, str] | None = None, cwd: Path | None = None) -> None:
        self.name = name
        self.cwd = None if cwd is None else Path(cwd)
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self.env = dict(os.environ if env is None else env)
        # Unbuffered children: 'ready' lines and tracebacks reach the log file at once.
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self.started_mono_s = 0.0

    def start(self) -> Child:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()/close()
        self._log.write(("$ " + " ".join(self.argv) + "\n").encode())
        self._log.flush()
        self.proc = subprocess.Popen(
            self.argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
            env=self.env, start_new_session=True, cwd=self.cwd,
        )
        self.started_mono_s = time.monotonic()
        return self

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.poll()

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log_text(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    def tail(self, n: int = 15) -> str:
        lines = self.log_text().rstrip("\n").split("\n")
        return "\n".join("    " + line for line in lines[-n:])

    def has_line(self, predicate: Callable[[str], bool]) -> bool:
        return any(predicate(line) for line in self.log_text().splitlines())

    def failure(self, what: str) -> ChildError:
        code = self.returncode
        state = "is still running" if code is None else f"exited with code {code}"
        return ChildError(f"{self.name} {what} ({state}); last lines of {self.log_path}:\n"
                          f"{self.tail()}")

    def wait_line(self, predicate: Callable[[str], bool], timeout_s: float,
                  what: str = "printed no 'ready' line") -> None:
        """Wait (bounded) until a log line satisfies ``predicate``.

        Raises ChildError naming the child if it exits first or the time runs out."""
        deadline = time.monotonic() + timeout_s
        while True:
            if self.has_line(predicate):
                return
            if not self.running():
                if self.has_line(predicate):
                    return
                raise self.failure(f"{what} before exiting")
            if time.monotonic() > deadline:
                raise self.failure(f"{what} within {timeout_s:.0f} s")
            time.sleep(_POLL_S)

    def signal_group(self, sig: int) -> None:
        if self.proc is None:
            return
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, sig)

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_all(children: Iterable[Child], *, timeout_s: float = 5.0,
             sig: int = signal.SIGINT) -> dict[str, int | None]:
    """Send ``sig`` to every running child's process group, wait up to ``timeout_s`` for
    all of them, then SIGKILL the groups of those still running (and reap them).

    Returns name -> exit code (negative: killed by that signal)."""
    children = list(children)
    for child in children:
        if child.running():
            child.signal_group(sig)
    deadline = time.monotonic() + timeout_s
    for child in children:
        if child.proc is None:
            continue
        remaining = max(0.0, deadline - time.monotonic())
        try:
            child.proc.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            child.signal_group(signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=5.0)
        # A child may have left grandchildren in its group: make sure none survives.
        child.signal_group(signal.SIGKILL)
        child.close()
    return {c.name: c.returncode for c in children}
