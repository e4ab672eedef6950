"""swarm.process.settle_heap: in a child interpreter, so the test process's heap stays as
it is."""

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
