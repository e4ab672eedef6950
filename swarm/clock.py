"""Mapping a sender's clock onto ours: a one-way-delay-robust offset estimate (pure).

A sender stamps each message with its own clock ``t_send_ns`` (an autopilot's
``time_boot_ms``, another process's ``t_ns``); we see it arrive at ``t_recv_ns`` on ours.
Then ``t_recv − t_send = offset + delay`` with ``delay ≥ 0``: every sample bounds the
offset from above, and the smallest difference seen is the best estimate (the sample
that travelled fastest). A plain running minimum never forgets, so a clock that drifts
(an autopilot's crystal, a simulator that fell behind real time) would be mapped with an
offset that grows wrong; the minimum is therefore taken over a sliding window of
``window_ns``, kept as the minima of ``buckets`` sub-windows (O(1) memory and time).

``to_local(t_send_ns)`` = ``t_send_ns + offset``: the moment the sender's stamp stands
for, on our clock, short by the smallest delay seen (so ages computed from it are never
larger than the truth by more than the delay jitter, and never smaller than zero once
clamped by the caller to the arrival time).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from swarm.errors import SwarmError

__all__ = ["ClockError", "OffsetEstimator", "SenderClocks"]


class ClockError(SwarmError, ValueError):
    """Bad estimator parameters or a sample with a non-integer time."""


@dataclass
class OffsetEstimator:
    """Windowed minimum of ``t_recv_ns − t_send_ns`` (see the module docstring).

    window_ns: how far back a fast sample still counts (default 10 s); buckets: the
    window's resolution (the minimum is over the last ``window_ns`` to
    ``window_ns·(1 + 1/buckets)``).
    """

    window_ns: int = 10_000_000_000
    buckets: int = 10
    _mins: deque[tuple[int, int]] = field(default_factory=deque, repr=False)
    _last_send_ns: int | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not (isinstance(self.window_ns, int) and self.window_ns > 0):
            raise ClockError(f"window_ns must be an int > 0, got {self.window_ns!r}")
        if not (isinstance(self.buckets, int) and self.buckets >= 1):
            raise ClockError(f"buckets must be an int >= 1, got {self.buckets!r}")

    @property
    def bucket_ns(self) -> int:
        return max(1, self.window_ns // self.buckets)

    def add(self, t_send_ns: int, t_recv_ns: int) -> None:
        """One message stamped ``t_send_ns`` (sender clock) that arrived at ``t_recv_ns``."""
        if not (isinstance(t_send_ns, int) and isinstance(t_recv_ns, int)):
            raise ClockError(f"times must be int ns, got {t_send_ns!r}, {t_recv_ns!r}")
        if self._last_send_ns is not None and t_send_ns < self._last_send_ns - self.window_ns:
            # the sender's clock went back by more than a window: it rebooted
            self._mins.clear()
        self._last_send_ns = t_send_ns
        diff = t_recv_ns - t_send_ns
        start = t_recv_ns - t_recv_ns % self.bucket_ns
        if self._mins and self._mins[-1][0] == start:
            if diff < self._mins[-1][1]:
                self._mins[-1] = (start, diff)
        else:
            self._mins.append((start, diff))
        while self._mins and self._mins[0][0] + self.window_ns + self.bucket_ns <= t_recv_ns:
            self._mins.popleft()

    @property
    def offset_ns(self) -> int | None:
        """Best offset (ours − sender's) in the window, or None before the first sample."""
        return min(m for _, m in self._mins) if self._mins else None

    def to_local(self, t_send_ns: int) -> int | None:
        """``t_send_ns`` on our clock (None before the first sample)."""
        off = self.offset_ns
        return None if off is None else t_send_ns + off


@dataclass
class SenderClocks:
    """One :class:`OffsetEstimator` per sender: when, on our clock, a message was sent.

    An input's age must include the time it waited before it was handled (in a socket
    buffer, in zenoh's queue, behind a starved callback thread), else a starved receiver
    steers from old data that looks fresh. ``observe`` returns the send moment of a
    message on our clock: ``t_send_ns`` + the sender's windowed-minimum offset. It is
    never later than the message's own handling time ``t_recv_ns`` (the sample itself
    is in the window), so an age counted from it is never smaller than the age counted
    from handling; it is larger by the time the message waited beyond the fastest one
    of the window.
    """

    window_ns: int = 10_000_000_000
    buckets: int = 10
    _est: dict[str, OffsetEstimator] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        OffsetEstimator(self.window_ns, self.buckets)  # the same checks, early

    def observe(self, sender: str, t_send_ns: int, t_recv_ns: int) -> int:
        """Add one message of ``sender``; return its send time on our clock (ns)."""
        est = self._est.get(sender)
        if est is None:
            est = self._est[sender] = OffsetEstimator(self.window_ns, self.buckets)
        est.add(t_send_ns, t_recv_ns)
        local = est.to_local(t_send_ns)
        assert local is not None  # a sample was just added
        return min(local, t_recv_ns)

    def offset_ns(self, sender: str) -> int | None:
        """The sender's current offset (ours − its), None before its first message."""
        est = self._est.get(sender)
        return None if est is None else est.offset_ns
