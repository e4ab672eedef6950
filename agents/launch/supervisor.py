"""``swarm up``'s processes: start them, wait until they are up, watch them, stop them all.

Each child runs in its own session (so its own process group): a Ctrl-C on the
launcher's terminal does not reach it, and the launcher decides the order in which the
swarm goes down (agents and bridges first, the recorder last so it keeps everything).
stdout and stderr go to one log file per child; "ready" lines are read from that file.
:class:`Child` and :func:`stop_all` also serve the tests that start processes.

The launcher's own SIGINT/SIGTERM handling is :class:`StopSignals`: the first signal
breaks the wait in progress (the launcher then lands and stops everything), a second one
also cuts the landing wait short.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Container, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

from swarm.errors import SwarmError
from swarm.process import STACKS_SIGNAL, catch_stop_signals, set_from_signal

__all__ = ["Child", "ChildError", "Proc", "StopSignals", "Supervisor", "on_cpus", "ready_word",
           "stop_all", "swarm_argv"]

#: Poll period of the bounded waits below, s (a wait on a condition, never a fixed delay).
_POLL_S = 0.05
#: How long a child gets to write its stacks before SIGKILL, s.
_STACKS_WAIT_S = 0.3
#: How long children get to exit after SIGINT before SIGKILL, s.
STOP_TIMEOUT_S: Final[float] = 8.0
RECORDER_STOP_TIMEOUT_S: Final[float] = 30.0
#: Bound for SITL until an instance is up (ArduCopter listens on SERIAL0, PX4 starts its
#: MAVLink links: well under a second; allow for a loaded machine), s.
SITL_LISTEN_TIMEOUT_S: Final[float] = 30.0
#: Bound for the router's 'ready' line, s.
ROUTER_READY_TIMEOUT_S: Final[float] = 20.0
#: A SITL log line worth quoting when its vehicle's bridge fails (PX4's WARN/ERROR lines,
#: its pre-flight and failsafe messages): a take-off that fails is often the autopilot's
#: own doing, and its log says why.
_AUTOPILOT_WARNING = re.compile(r"\b(WARN|ERROR|Fail|failsafe|terminat)", re.IGNORECASE)
#: How many of those lines (the last, each once) a failure quotes.
AUTOPILOT_WARNINGS_QUOTED: Final[int] = 6


class ChildError(SwarmError, RuntimeError):
    """A child did not start, exited early, or failed; the message names it and quotes the
    last lines of its log."""


def swarm_argv(*words: str) -> list[str]:
    """argv that runs ``swarm <words>`` with this interpreter (no PATH lookup needed)."""
    return [sys.executable, "-m", "swarm.cli", *words]


#: ``python -c _PINNED CPUS PROGRAM ARGS...``: PROGRAM on the CPUs in CPUS ("0" or
#: "0,1"), set before the exec so that every thread it starts inherits them (set on a
#: running process, the affinity reaches only its main thread). A CPU set the kernel
#: refuses leaves the program unpinned.
_PINNED = """import os, sys
try:
    os.sched_setaffinity(0, {int(c) for c in sys.argv[1].split(",")})
except OSError as err:
    print(f"not pinned to CPU {sys.argv[1]}: {err}", file=sys.stderr, flush=True)
os.execvp(sys.argv[2], sys.argv[2:])
"""


def on_cpus(argv: Sequence[str], cpus: Iterable[int]) -> list[str]:
    """The argv that runs ``argv`` with all its threads on ``cpus`` (see ``_PINNED``)."""
    return [sys.executable, "-c", _PINNED, ",".join(str(c) for c in sorted(set(cpus))),
            *argv]


class Child:
    """One supervised process: ``name`` for messages, its argv and its log file.

    ``cpus``: the CPUs it runs on (all of its threads), None: wherever the kernel likes."""

    def __init__(self, name: str, argv: Sequence[str], log_path: Path, *,
                 env: Mapping[str, str] | None = None, cwd: Path | None = None,
                 cpus: Iterable[int] | None = None) -> None:
        self.name = name
        self.cpus = None if cpus is None else tuple(sorted(set(cpus)))
        self.cwd = None if cwd is None else Path(cwd)
        self.argv = list(argv)
        self.log_path = Path(log_path)
        self.env = dict(os.environ if env is None else env)
        # Unbuffered children: 'ready' lines and tracebacks reach the log file at once.
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.proc: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None
        self.started_mono_s = 0.0
        #: why :func:`stop_all` killed it ("did not stop within 8 s of SIGINT, killed"), or None
        self.stuck_at_stop: str | None = None

    def start(self) -> Child:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")  # noqa: SIM115 - closed in stop()/close()
        self._log.write(("$ " + " ".join(self.argv) + "\n").encode())
        argv = self.argv
        if self.cpus:
            self._log.write(f"# on CPU {','.join(map(str, self.cpus))}\n".encode())
            argv = on_cpus(argv, self.cpus)
        self._log.flush()
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=self._log, stderr=subprocess.STDOUT,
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

    def dump_stacks(self, why: str) -> None:
        """Have a fovswarm Python child write its threads' stacks into its log
        (:data:`swarm.process.STACKS_SIGNAL`), under a line that says ``why``; the caller
        kills it next. Other programs (PX4, ArduCopter SITL) are left alone."""
        if not self.running():
            return
        if not self.argv or self.argv[0] != sys.executable:
            self.stuck_at_stop = f"{why}, killed"
            return
        assert self.proc is not None
        self.stuck_at_stop = f"{why}, killed (its threads' stacks are in its log)"
        if self._log is not None:
            self._log.write(f"# {why}: its threads' stacks follow, then SIGKILL\n".encode())
            self._log.flush()
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.kill(self.proc.pid, STACKS_SIGNAL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=_STACKS_WAIT_S)  # the dump is written from C at once

    def close(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_all(children: Iterable[Child], *, timeout_s: float = 5.0,
             sig: int = signal.SIGINT) -> dict[str, int | None]:
    """Send ``sig`` to every running child's process group, wait up to ``timeout_s`` for
    all of them, then SIGKILL the groups of those still running (and reap them), each
    after its threads' stacks went into its log (:meth:`Child.dump_stacks`).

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
            child.dump_stacks(f"did not stop within {timeout_s:g} s of {signal.Signals(sig).name}")
            child.signal_group(signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.proc.wait(timeout=5.0)
        # A child may have left grandchildren in its group: make sure none survives.
        child.signal_group(signal.SIGKILL)
        child.close()
    return {c.name: c.returncode for c in children}


def ready_word(line: str) -> bool:
    """Whether a log line is a process's 'ready' line."""
    # "ready agent uav1 ..." (agent), "ready: recording ..." (recorder), "ready listen=..."
    word = line.split(" ", 1)[0].strip().lower()
    return word in ("ready", "ready:")


@dataclass
class Proc:
    """A child plus how to tell that it is up."""

    child: Child
    group: str  # "router" | "recorder" | "foxglove" | "vehicles" | "sitl" | "agent" | "bridge"
    token: str | None = None  # liveliness key it declares, if any
    ready: Callable[[str], bool] | None = None  # 'ready' log-line predicate, if any
    tokens: tuple[str, ...] = ()  # a host's further liveliness keys (its other agents)
    #: a host process's members, as standalone processes would be named (``agent-uav1``):
    #: when the host dies they are what died
    members: tuple[str, ...] = ()

    def all_tokens(self) -> list[str]:
        """Every liveliness key it declares once up."""
        return [t for t in (self.token, *self.tokens) if t is not None]


class StopSignals:
    """SIGINT/SIGTERM while a run is under way (installed by :meth:`install`).

    ``count`` signals so far; ``event`` is set by the first. While ``armed`` (and in the
    main thread) a signal raises KeyboardInterrupt once, to break out of whichever wait
    is running; the launcher's finally blocks then land and stop.
    """

    def __init__(self) -> None:
        self.count = 0
        self.event = threading.Event()
        self.armed = False
        self._restore: Callable[[], None] | None = None

    def install(self) -> None:
        self._restore = catch_stop_signals(self.event, self._on_signal)

    def restore(self) -> None:
        if self._restore is not None:
            self._restore()
            self._restore = None

    def is_set(self) -> bool:
        # count first: the event is set a moment after the signal (set_from_signal)
        return self.count > 0 or self.event.is_set()

    def check(self) -> None:
        """KeyboardInterrupt if a signal came (a wait's way out)."""
        if self.is_set():
            raise KeyboardInterrupt

    def _on_signal(self, _signum: int, _frame: Any) -> None:
        self.count += 1
        set_from_signal(self.event)
        if self.armed and threading.current_thread() is threading.main_thread():
            self.armed = False
            # Break out of whichever wait we are in; the finally blocks land and stop.
            raise KeyboardInterrupt


class Supervisor:
    """The run's processes (:class:`Proc`, in start order), which of them died in flight."""

    def __init__(self, logs_dir: Path) -> None:
        self.logs_dir = logs_dir
        self.procs: list[Proc] = []
        self.dead_in_flight: set[str] = set()  # bridges and agents that exited in flight

    def add(self, procs: Iterable[Proc]) -> None:
        self.procs.extend(procs)

    def named(self, name: str) -> Proc:
        """The process called ``name``, or the host process with a member of that name
        (``bridge-uav3`` in ``bridges-uav3`` with ``--pack``)."""
        return next(p for p in self.procs if p.child.name == name or name in p.members)

    def failure(self, p: Proc, what: str) -> ChildError:
        """``p``'s ChildError (see :meth:`Child.failure`); for a bridge whose autopilot is a
        SITL instance of this run, also that instance's last warnings."""
        err = p.child.failure(what)
        if p.group != "bridge":
            return err
        quoted = []
        for bridge in p.members or (p.child.name,):
            sitl = next((q for q in self.procs if q.group == "sitl"
                         and q.child.name == "sitl-" + bridge.removeprefix("bridge-")), None)
            if sitl is None:
                continue
            lines = [ln.strip() for ln in sitl.child.log_text().splitlines()
                     if _AUTOPILOT_WARNING.search(ln)]
            last = list(dict.fromkeys(reversed(lines)))[:AUTOPILOT_WARNINGS_QUOTED][::-1]
            if last:
                quoted.append(f"last warnings of {sitl.child.log_path}:\n"
                              + "\n".join("    " + ln for ln in last))
        return ChildError("\n".join([str(err), *quoted])) if quoted else err

    def started(self, group: str) -> bool:
        """Whether any process of ``group`` was started (a start-up can fail before)."""
        return any(p.group == group and p.child.proc is not None for p in self.procs)

    def start_router(self, router: Proc) -> None:
        """Start the zenoh router first and wait for its 'ready' line (bounded)."""
        self.procs.append(router)
        router.child.start()
        router.child.wait_line(ready_word, ROUTER_READY_TIMEOUT_S)

    def start_all(self, signals: StopSignals, *, sitl_what: str) -> None:
        """Start every process but the router (already up); ``sitl_what`` says what a SITL
        instance that never came up failed to do (its back-end's words)."""
        # SITL first: each blocks on SERIAL0 until its bridge connects, so it must
        # listen before the bridges start (bounded; Ctrl-C breaks the wait)
        sitls = [p for p in self.procs if p.group == "sitl"]
        for proc in sitls:
            proc.child.start()
        deadline = time.monotonic() + SITL_LISTEN_TIMEOUT_S
        for proc in sitls:
            assert proc.ready is not None
            proc.child.wait_line(proc.ready, max(0.1, deadline - time.monotonic()),
                                 what=sitl_what)
            signals.check()
        for proc in self.procs:
            if proc.group in ("router", "sitl"):
                continue
            proc.child.start()

    def wait_up(self, timeout_s: float, *, pump: Callable[[float], None],
                alive: Container[str], signals: StopSignals) -> None:
        """Wait until every process is alive (token in ``alive`` and/or 'ready' line),
        bounded; ``pump(timeout_s)`` applies the bus's liveliness news to ``alive``."""
        deadline = time.monotonic() + timeout_s
        pending = [p for p in self.procs if p.group != "router"]
        while pending:
            pump(0.05)
            signals.check()
            still = []
            for p in pending:
                if not p.child.running():
                    raise p.child.failure("exited during start-up")
                ok = all(t in alive for t in p.all_tokens()) and (
                    p.ready is None or p.child.has_line(p.ready))
                if not ok:
                    still.append(p)
            pending = still
            if pending and time.monotonic() > deadline:
                p = pending[0]
                absent = [t for t in p.all_tokens() if t not in alive]
                what = (f"declared no liveliness token {', '.join(absent)}" if absent
                        else "printed no 'ready' line")
                others = ", ".join(q.child.name for q in pending[1:])
                extra = f" (also not up: {others})" if others else ""
                raise p.child.failure(f"{what} within {timeout_s:.0f} s{extra}")

    def check_children(self, *, flying: bool) -> list[tuple[str, str]]:
        """Raise ChildError for a child that exited, except a bridge or an agent in flight:
        those come back as (name, failure text), once each."""
        news: list[tuple[str, str]] = []
        for p in self.procs:
            if p.child.proc is None or p.child.running():
                continue
            if p.group in ("bridge", "agent") and flying:
                # The swarm stays safe in the air without it, so the flight is not cut
                # short: a dead bridge's autopilot stops by itself (GUID_TIMEOUT, PX4's
                # offboard loss) and its agent holds ("own bridge gone"); a dead agent's
                # bridge zeroes the velocity, then takes its failsafe action; either way
                # the agents sensing that UAV hold with it (an operator may restart it).
                name = p.child.name
                if name not in self.dead_in_flight:
                    self.dead_in_flight.add(name)
                    # a host's members died with it: each counts as dead (as alone)
                    self.dead_in_flight.update(p.members)
                    what = ("its agent holds, its autopilot holds position on its own timeout"
                            if p.group == "bridge" else
                            "its bridge holds, then lands it; the agents sensing it hold")
                    if p.members:
                        what = (f"{len(p.members)} died with it: {', '.join(p.members)}; " +
                                ("their agents hold, their autopilots hold position on "
                                 "their own timeout" if p.group == "bridge" else
                                 "their bridges hold, then land them; the agents sensing "
                                 "them hold"))
                    news.append((name, f"{name} exited in flight (code "
                                       f"{p.child.proc.returncode}); {what}"))
                continue
            raise self.failure(p, "exited unexpectedly")
        return news

    def stop_everything(self, failures: list[str]) -> None:
        """Stop every process in order; a bad exit code is appended to ``failures``
        (unless that process is named there already)."""
        # Agents, bridges and vehicles first (together), then the recorder so it keeps
        # every last message, then the router.
        # The SITL instances go after their bridges (ArduCopter stops on SIGTERM).
        order = (("agent", "bridge", "vehicles", "foxglove"), ("sitl",), ("recorder",), ("router",))
        for groups in order:
            children = [p.child for p in self.procs if p.group in groups]
            # the recorder only drains and writes its summary, but on a loaded machine
            # that can take a while: give it longer before SIGKILL
            timeout_s = RECORDER_STOP_TIMEOUT_S if groups == ("recorder",) else STOP_TIMEOUT_S
            sig = signal.SIGTERM if groups == ("sitl",) else signal.SIGINT
            codes = stop_all(children, timeout_s=timeout_s, sig=sig)
            for child in children:
                name, rc = child.name, codes[child.name]
                if any(f.startswith(f"{name} ") for f in failures):
                    continue  # already reported (e.g. it died during start-up)
                if rc not in (0, None, -signal.SIGINT, 130, -sig):
                    what = child.stuck_at_stop or f"exited with code {rc}"
                    failures.append(f"{name} {what} (log {self.logs_dir / (name + '.log')})")
