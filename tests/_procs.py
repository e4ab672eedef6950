"""The processes a test's run left, read from /proc: one walk for the integration and the
SITL tests' checks that nothing is left behind (tests/integration/_swarm.py,
tests/sitl/_sitl.py).

Import it as ``_procs``: pytest puts tests/ on ``sys.path`` (the directory of the
rootmost conftest.py, as for ``conftest.free_port`` and ``_vel_response``); a helper that
also runs as a script adds tests/ itself.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class Proc:
    """A live process: its pid, argv (() for a kernel thread) and working directory
    ('' when it cannot be read, as for another user's process)."""

    pid: int
    argv: tuple[str, ...]
    cwd: str

    @property
    def cmdline(self) -> str:
        """The argv joined by spaces."""
        return " ".join(self.argv)


def live_processes() -> list[Proc]:
    """Every process of the machine but the zombies (exited, not yet reaped: they run
    nothing); one that exits while it is read is left out."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            raw = (entry / "cmdline").read_bytes()
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # the state is the first field after the command name, which is in parentheses
        # and may hold ')' itself
        if stat.rsplit(")", 1)[-1].split()[0] == "Z":
            continue
        try:
            cwd = os.readlink(entry / "cwd")
        except OSError:
            cwd = ""
        argv = tuple(a.decode(errors="replace") for a in raw.split(b"\0") if a)
        out.append(Proc(int(entry.name), argv, cwd))
    return out


def pid_of(argv: Sequence[str]) -> int | None:
    """The pid of a live process running exactly ``argv`` (as a log's ``$ ...`` line gives
    it: compared joined by spaces), None when there is none."""
    want = " ".join(argv)
    return next((p.pid for p in live_processes() if p.cmdline == want), None)


def logged_argvs(run_dir: Path) -> list[str]:
    """The argv line ``$ ...`` each child's log (``run_dir``/logs/*.log) starts with."""
    out = []
    for path in sorted((run_dir / "logs").glob("*.log")):
        first = path.read_text(errors="replace").split("\n", 1)[0]
        if first.startswith("$ "):
            out.append(first)
    return out


def run_endpoints(run_dir: Path) -> set[str]:
    """The bus endpoints the run's children connected to (``--connect`` in the argv their
    logs start with): a bridge's argv names no run directory, but its endpoint is the
    run's own."""
    out = set()
    for line in logged_argvs(run_dir):
        words = line.split()
        if "--connect" in words[:-1]:
            out.add(words[words.index("--connect") + 1])
    return out


def wait_none_left(find: Callable[[], list[Any]], what: str, *, timeout_s: float,
                   poll_s: float = 0.1) -> None:
    """Poll ``find`` (the processes left, as anything printable) until it finds none;
    after ``timeout_s`` fail the test naming ``what`` and those left."""
    import pytest

    deadline = time.monotonic() + timeout_s
    while True:
        left = find()
        if not left:
            return
        if time.monotonic() > deadline:
            pytest.fail(f"{what} left behind: {left}")
        time.sleep(poll_s)
