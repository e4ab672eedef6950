"""What every fovswarm process shares: its log options and its stop on SIGINT/SIGTERM.

Kept apart from :mod:`swarm.cli` so that a library module (an agent, a bridge) can use
it without importing the command dispatcher.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import gc
import logging
import math
import os
import queue
import signal
import sys
import threading
from collections.abc import Callable, Iterator
from typing import Any

__all__ = [
    "STACKS_SIGNAL", "add_log_options", "catch_stop_signals", "cpu_seconds",
    "set_from_signal", "settle_heap", "setup_logging", "stop_event_on_signals",
    "stop_on_signals",
]

_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def add_log_options(parser: argparse.ArgumentParser) -> None:
    """Add ``-v/--verbose`` (INFO) and ``--log-level LEVEL`` (wins over ``-v``)."""
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    parser.add_argument("--log-level", type=str.upper, choices=_LEVELS, default=None,
                        metavar="LEVEL",
                        help="log level, one of " + ", ".join(_LEVELS)
                        + " (default WARNING, INFO with -v)")


def setup_logging(ns: argparse.Namespace | bool, *, tag: str = "") -> None:
    """The processes' one log format on stderr.

    ``ns`` is the parsed namespace of :func:`add_log_options` (or a bare ``verbose``
    flag); ``tag`` (an agent's id, say) is printed after the logger's name.
    """
    if isinstance(ns, bool):
        verbose, level_name = ns, None
    else:
        verbose, level_name = bool(getattr(ns, "verbose", False)), getattr(ns, "log_level", None)
    level = getattr(logging, level_name) if level_name else (logging.INFO if verbose
                                                              else logging.WARNING)
    name = "%(name)s" + (f"[{tag}]" if tag else "")
    logging.basicConfig(level=level, format=f"%(asctime)s {name} %(levelname)s %(message)s",
                        stream=sys.stderr)


#: The signal on which a fovswarm process writes every thread's Python stack to stderr (its
#: log): what a supervisor sends one that does not stop in time, before SIGKILL.
STACKS_SIGNAL = signal.SIGUSR1

# Events that a signal handler asked to set, and the one thread that sets them.
_to_set: queue.SimpleQueue[threading.Event] = queue.SimpleQueue()
_setter_lock = threading.Lock()
_setter: threading.Thread | None = None


def _run_setter() -> None:
    while True:
        _to_set.get().set()


def _start_setter() -> None:
    """Start the thread of :func:`set_from_signal` (from ordinary code, once)."""
    global _setter
    with _setter_lock:
        if _setter is None or not _setter.is_alive():
            _setter = threading.Thread(target=_run_setter, name="set-from-signal", daemon=True)
            _setter.start()


def set_from_signal(event: threading.Event) -> None:
    """Set ``event`` from a signal handler; it is set a moment later, by another thread.

    A Python signal handler runs in the main thread between two bytecodes, which may be
    inside ``event.wait()`` with the event's lock taken; that lock is not reentrant, so
    ``event.set()`` in the handler would wait for itself for ever (the daemon then hangs
    at SIGINT until it is killed). ``SimpleQueue.put`` is reentrant (Python documents it
    safe in a signal handler), and the setter thread takes the lock as ordinary code.
    The thread is started by :func:`catch_stop_signals`, which every handler that calls
    this is installed with.
    """
    _to_set.put(event)


def catch_stop_signals(stop: threading.Event,
                       on_signal: Callable[[int, Any], None] | None = None) -> Callable[[], None]:
    """Set ``stop`` (or call ``on_signal(signum, frame)``) on SIGINT or SIGTERM; return
    the function that puts the previous handlers back.

    ``stop`` is set through :func:`set_from_signal`; an ``on_signal`` of the caller's
    must not take locks either (use :func:`set_from_signal` there too). From then on
    :data:`STACKS_SIGNAL` dumps the threads' stacks to stderr (that stays after
    ``restore``: it is a diagnosis, and faulthandler writes it from C, whatever the
    main thread is stuck in).
    """
    _start_setter()
    with contextlib.suppress(ValueError, OSError, AttributeError):  # no usable stderr
        faulthandler.register(STACKS_SIGNAL, all_threads=True)
    handler = on_signal if on_signal is not None else (lambda *_: set_from_signal(stop))
    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}

    def restore() -> None:
        for s, old in previous.items():
            signal.signal(s, old)

    return restore


@contextlib.contextmanager
def stop_on_signals(stop: threading.Event | None = None) -> Iterator[threading.Event]:
    """Set ``stop`` (a new Event if None) on SIGINT or SIGTERM while the block runs.

    The previous handlers come back when the block ends, so a test that runs a
    ``main()`` in its own process keeps its own Ctrl-C. Main thread only (Python's rule
    for ``signal.signal``).
    """
    event = stop if stop is not None else threading.Event()
    restore = catch_stop_signals(event)
    try:
        yield event
    finally:
        restore()


def stop_event_on_signals() -> threading.Event:
    """A process entry point's stop: an Event set on SIGINT or SIGTERM, for the rest of
    the process's life (use :func:`stop_on_signals` where the handlers must come back)."""
    event = threading.Event()
    catch_stop_signals(event)
    return event


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds used so far by process ``pid`` (Linux ``/proc/<pid>/stat``,
    utime + stime; children not included); NaN if it is gone or unreadable. For the
    benchmarks' CPU figures."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return math.nan


def settle_heap() -> None:
    """Once a daemon has started (imports done, its session open): collect, then move
    every object alive into the permanent generation (:func:`gc.freeze`).

    Its ~40k start-up objects (zenoh, numpy, msgspec, pymavlink's dialect) then take part
    in no later collection: a full one took 11.5 ms of them on an idle machine (0.0 ms
    frozen), and a speed-4 run (2026-12-24, its start-up included) showed collections of
    5-13 ms in every role and one of 50 ms in the recorder, where 37.5 ms of delay on an
    own sample is a hold. Objects made later are collected as before; freezing only stops
    re-scanning what lives for the run."""
    gc.collect()
    gc.freeze()
