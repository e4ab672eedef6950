"""swarm.process: settle_heap and the stop on SIGINT/SIGTERM, each in a child interpreter
(so the test process's heap and signal handlers stay as they are)."""

from __future__ import annotations

import subprocess
import sys

_CHILD = r"""
import gc, weakref
from swarm.process import settle_heap

class Node:
    pass

def cycle():
    a, b = Node(), Node()
    a.other, b.other = b, a
    return a

gc.disable()  # only the calls below collect
dead_before = weakref.ref(cycle())  # garbage made during start-up
settle_heap()
assert dead_before() is None, "start-up garbage left in the frozen heap"
assert gc.get_freeze_count() > 1000, gc.get_freeze_count()
frozen = gc.get_freeze_count()
dead_after = weakref.ref(cycle())  # garbage made in flight: still collected
gc.collect()
assert dead_after() is None, "a cycle made after settle_heap was not collected"
assert gc.get_freeze_count() == frozen
print("ok", frozen)
"""


def test_settle_heap_collects_start_up_garbage_freezes_the_rest_and_later_cycles_still_go():
    out = subprocess.run([sys.executable, "-c", _CHILD], check=False, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok ")


# The signal comes while the main thread holds the stop Event's lock, as it does for a few
# bytecodes of every ``stop.wait(t)`` (``_cond`` is CPython's Event internals, used only
# to put the signal in that window for sure): ``stop.set()`` in the handler waited for
# itself for ever there (the daemon hung at SIGINT until it was killed).
_STOP_CHILD = r"""
import signal, sys
import swarm.process as sp
made = sp.{make}
stop = made.__enter__() if hasattr(made, "__enter__") else made  # `made` kept: handlers stay
with stop._cond:
    signal.raise_signal(signal.SIGINT)  # the handler runs before the next line
    print("handled", flush=True)
print("stopped" if stop.wait(5) else "not set", flush=True)
"""


def _run_stop_child(make: str) -> subprocess.CompletedProcess[str]:
    try:
        return subprocess.run([sys.executable, "-c", _STOP_CHILD.format(make=make)],
                              check=False, capture_output=True, text=True, timeout=20)
    except subprocess.TimeoutExpired as err:  # run() killed the child
        raise AssertionError(f"{make}: the child hung at SIGINT (stdout {err.stdout!r})") \
            from None


def test_a_signal_that_comes_inside_the_stop_events_lock_still_stops_the_process():
    for make in ("stop_event_on_signals()", "stop_on_signals()"):
        out = _run_stop_child(make)
        assert out.returncode == 0, out.stderr
        assert out.stdout.split() == ["handled", "stopped"], (make, out.stdout, out.stderr)


_LAUNCHER_CHILD = r"""
import signal
from agents.launch.supervisor import StopSignals
signals = StopSignals()
signals.install()
with signals.event._cond:
    signal.raise_signal(signal.SIGTERM)
    seen = signals.is_set()  # the event itself is set a moment later, by another thread
    try:
        signals.check()
        broke = False
    except KeyboardInterrupt:
        broke = True
print(seen, broke, signals.count, signals.event.wait(5), flush=True)
signals.restore()
assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
"""


def test_the_launchers_stop_signals_count_at_once_and_set_their_event_from_any_point():
    out = subprocess.run([sys.executable, "-c", _LAUNCHER_CHILD], check=False,
                         capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True", "1", "True"]
