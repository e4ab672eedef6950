"""Mapping a sender's clock onto ours: a one-way-delay-robust offset and rate (pure).

A sender stamps each message with its own clock ``t_send_ns`` (an autopilot's
``time_boot_ms``, another process's ``t_ns``); we see it arrive at ``t_recv_ns`` on ours.
The model is

    t_recv = a + t_send / rate + delay,   delay >= 0,

with ``rate`` how fast the sender's clock runs against ours (sender seconds per our
second): 1 for two healthy clocks (plus a crystal's drift, ~1e-5), 0.5 for the simulated
vehicles' sample clock at ``swarm up --speed 0.5``, 4 at ``--speed 4``, a SITL's
``time_boot_ms`` at its speed-up. Every sample lies on or above the line ``t_recv = a +
t_send / rate`` (in the plane of send and receive times): the line is the samples'
lower envelope, and the samples on it are the ones that travelled fastest.

How it is estimated (O(1) per sample; at a new bucket, every 50 ms to 1 s, a scan of the
window's ~10 points, and now and then a fit over the rate window's ~60):

- **Points.** Samples are grouped into buckets of our time; each bucket keeps its lowest
  sample against the current line. Buckets start ``bucket_ns / 20`` wide (50 ms) and widen
  with the stream's age (a quarter of it) to ``bucket_ns = window_ns / buckets`` (1 s),
  so that a new sender's rate is known after about ``bucket_ns``.
- **Rate.** At a new bucket (every one until a rate is fitted, then as the stream's span
  grows by a quarter, at least every 5 buckets): the lower convex hull of the closed
  buckets' points of the last ``rate_window_ns`` (60 s), and the slope of its chord
  between the vertices nearest to the first and the last quarter of the span
  (:func:`envelope_line`). The hull's vertices are the fastest samples: one-way delay
  spikes lie above it and do not move it, and a backlog that just began (or just
  drained) at an end of the span is not where the slope is read. That is also why the
  rate's window is longer than the offset's: a backlog that keeps growing for longer
  than a quarter of it is taken for a slower clock (one-way stamps cannot tell the two
  apart). A fit counts only when its line is the envelope of the whole span
  (:func:`straight`: points near it all along), so a delay that stepped up early in a
  stream (two parallel lines) is not taken for a rate either. Until a fit counts (>= 4
  closed points spanning ``bucket_ns / 2``, straight: about 0.6-0.8 s into a stream)
  the rate is the prior, the last fitted one, 1.0 at first; so with a sender's first
  rate unknown, ages in that first ~0.8 s are over-estimated by up to ~0.8 s x (1 −
  rate) for a slower clock (a hold, on the safe side), and never under the arrival age
  for a faster one.
- **Offset.** The line with that slope through the lowest point of the last
  ``window_ns`` (10 s): a windowed minimum of ``t_recv − t_send / rate``, forgetting, so
  a path whose fastest delay grows, or a clock whose rate wanders, is followed. A new
  sample below the line becomes its anchor at once; the window is rescanned at each
  new bucket.

``to_local(t_send_ns)`` is the line at ``t_send_ns``: the moment the stamp stands for, on
our clock, short by the smallest delay seen. So an age counted from it is a sample's
delay beyond the fastest one of the window, at any rate; it is never negative for the
sample just added (the caller clamps other stamps to their arrival).

Known rate. A sender whose clock rate is known (another agent's epoch clock: 1) is not
fitted: under a load, backlogs that grew and drained made fits of an agents' poses read
0.78-2.1 (the overload test, 16 UAVs, one core), and ages seconds wrong either way.

Sanity. A sender's clock that goes back by more than ``jump_ns`` (1 s: a reboot, a
stepped clock), our clock going back as much, or, once a rate is fitted, a sample more
than ``jump_ns`` below the line (a clock stepped forward), starts the estimate afresh
(the rate stays as the prior). A fitted rate outside ``rate_min..rate_max`` (0.01..100:
stamps in the wrong unit, a frozen clock) is refused with a warning naming the sender
and counted in ``refused``; the rate stays the prior. A sender whose stamps make no
sense thus gets ages of the prior rate, which grow (so its data goes stale: a hold
that says why), never below the arrival age, not nonsense.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections import deque
from dataclasses import dataclass, field

from swarm.errors import SwarmError

__all__ = ["RATE_MAX", "RATE_MIN", "ClockError", "OffsetEstimator", "SenderClocks",
           "check_known_rate", "envelope_line", "straight"]

log = logging.getLogger(__name__)

#: closed bucket points needed for a rate fit
MIN_FIT_POINTS = 4
#: the span a fit needs, as a fraction of ``bucket_ns``
FIT_SPAN_FRACTION = 2
#: parts of a fit's span that must each hold a point near the fitted line
STRAIGHT_PARTS = 4
#: once a rate is fitted, refit it at least every this many buckets
REFIT_BUCKETS = 5
#: the first buckets' width as a fraction of ``bucket_ns``
FIRST_BUCKET_FRACTION = 20


#: the default bounds of a sender's clock rate (its s per our s), fitted or known
RATE_MIN, RATE_MAX = 0.01, 100.0


class ClockError(SwarmError, ValueError):
    """Bad estimator parameters or a sample with a non-integer time."""


def check_known_rate(name: str, rate: float | None) -> None:
    """ClockError (a ValueError) naming ``name`` unless ``rate`` is None (to be fitted) or
    a known clock rate within the default bounds (:data:`RATE_MIN`..:data:`RATE_MAX`)."""
    if rate is not None and not (math.isfinite(rate) and RATE_MIN <= rate <= RATE_MAX):
        raise ClockError(f"{name} must be a clock rate within {RATE_MIN:g}..{RATE_MAX:g} "
                         f"(s of the sender's clock per s), got {rate!r}")


def _lower_hull(pts: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """Lower convex hull (Andrew's monotone chain) of points sorted by x, then y; ints, so
    the turn test is exact."""
    hull: list[tuple[int, int]] = []
    for p in pts:
        while len(hull) >= 2:
            (ox, oy), (ax, ay) = hull[-2], hull[-1]
            if (ax - ox) * (p[1] - oy) - (ay - oy) * (p[0] - ox) > 0:
                break
            hull.pop()
        hull.append(p)
    return hull


def envelope_line(points: list[tuple[int, int]]) -> tuple[float, int, int] | None:
    """The slope of the lower envelope of ``points`` ((x, y) ints, any order), as (slope
    dy/dx, x, y of a point on it); None when all x are equal (no slope to read).

    The chord between the lower convex hull's vertices nearest to the first and the
    last quarter of the x range: the hull's vertices are the fastest samples, and a
    chord over half the span reads the slope from delays that differ by a fraction of a
    ms over seconds (a single hull edge may be 50 ms short: 2 % off), while the ends,
    where a backlog that just began or one that just drained sits, do not count. When
    one vertex is nearest to both, the hull edge above the mean x (the linear-programming
    clock-skew estimate: the line under every point nearest to all of them on average).
    """
    x0, y0 = points[0]
    pts = sorted((x - x0, y - y0) for x, y in points)
    lo_x, hi_x = pts[0][0], pts[-1][0]
    if hi_x <= lo_x:
        return None
    hull = _lower_hull(pts)
    quarter = (hi_x - lo_x) / 4
    ax, ay = min(hull, key=lambda p: abs(p[0] - (lo_x + quarter)))
    bx, by = min(hull, key=lambda p: abs(p[0] - (hi_x - quarter)))
    if bx > ax:
        return (by - ay) / (bx - ax), ax + x0, ay + y0
    mean_x = sum(x for x, _ in pts) / len(pts)
    for (x1, y1), (x2, y2) in itertools.pairwise(hull):
        if x2 > x1 and x2 >= mean_x:
            return (y2 - y1) / (x2 - x1), x1 + x0, y1 + y0
    return None  # unreachable for a hull that spans x; kept for the type checker


def straight(points: list[tuple[int, int]], line: tuple[float, int, int], tol: float) -> bool:
    """Whether ``line`` (see :func:`envelope_line`) is the envelope of the whole span: in each
    of :data:`STRAIGHT_PARTS` equal parts of the points' x range some point lies within
    ``tol`` above it.

    Delays only add, so the line of a clock of another rate touches points all along the
    span, while that of a step in the delay (a backlog that began: two lines, one above
    the other) leaves a whole stretch of points far above it.
    """
    slope, lx, ly = line
    xs = [x for x, _ in points]
    lo_x, hi_x = min(xs), max(xs)
    part_x = (hi_x - lo_x) / STRAIGHT_PARTS
    near = [False] * STRAIGHT_PARTS
    for x, y in points:
        if (y - ly) - (x - lx) * slope <= tol:
            near[min(STRAIGHT_PARTS - 1, int((x - lo_x) / part_x))] = True
    return all(near)


@dataclass
class OffsetEstimator:
    """A sender's clock mapped onto ours: offset and rate (see the module docstring).

    window_ns: how far back a fast sample still counts for the offset (10 s); buckets:
    that window's resolution (``bucket_ns = window_ns // buckets``); rate_window_ns: the
    span of the rate fit (60 s, >= window_ns); rate_min, rate_max: the rates believed
    (sender s per our s); jump_ns: a clock step that starts the estimate afresh (1 s);
    straight_ns: how far above a fitted line the lowest point of each part of the span
    may lie for the fit to count (30 ms, :func:`straight`); name: the sender, for logs.

    Public state: ``rate`` (the current rate, sender s per our s), ``fitted`` (whether it
    comes from this sender's samples), ``restarts`` (fresh starts after clock steps) and
    ``refused`` (rate fits outside the bounds).
    """

    window_ns: int = 10_000_000_000
    buckets: int = 10
    rate_window_ns: int = 60_000_000_000
    rate_min: float = RATE_MIN
    rate_max: float = RATE_MAX
    jump_ns: int = 1_000_000_000
    straight_ns: int = 30_000_000
    name: str = "sender"
    #: the sender's rate when it is known (an agent's epoch clock: 1.0): never fitted
    known_rate: float | None = None
    rate: float = field(default=1.0, init=False)
    fitted: bool = field(default=False, init=False)
    restarts: int = field(default=0, init=False)
    refused: int = field(default=0, init=False)
    #: per bucket [start (our ns), t_send_ns, t_recv_ns] of its lowest sample; last = open
    _buckets: deque[list[int]] = field(default_factory=deque, init=False, repr=False)
    _slope: float = field(default=1.0, init=False, repr=False)  # our ns per sender ns
    _anchor_send_ns: int = field(default=0, init=False, repr=False)
    _anchor_recv_ns: int = field(default=0, init=False, repr=False)
    _open_end_ns: int = field(default=0, init=False, repr=False)
    _first_recv_ns: int = field(default=0, init=False, repr=False)
    _max_send_ns: int = field(default=0, init=False, repr=False)
    _last_send_ns: int = field(default=0, init=False, repr=False)
    _last_recv_ns: int = field(default=0, init=False, repr=False)
    _warned_ns: int | None = field(default=None, init=False, repr=False)
    _next_fit_ns: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        for name in ("window_ns", "rate_window_ns", "jump_ns", "straight_ns"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v > 0):
                raise ClockError(f"{name} must be an int > 0, got {v!r}")
        if not (isinstance(self.buckets, int) and self.buckets >= 1):
            raise ClockError(f"buckets must be an int >= 1, got {self.buckets!r}")
        if self.rate_window_ns < self.window_ns:
            raise ClockError(f"rate_window_ns ({self.rate_window_ns}) must be >= window_ns "
                             f"({self.window_ns})")
        if not (0 < self.rate_min < 1 < self.rate_max):
            raise ClockError(f"need 0 < rate_min < 1 < rate_max, got {self.rate_min!r}, "
                             f"{self.rate_max!r}")
        self.bucket_ns = max(1, self.window_ns // self.buckets)
        self._fit_span_ns = self.bucket_ns // FIT_SPAN_FRACTION
        if self.known_rate is not None:
            if not (self.rate_min <= self.known_rate <= self.rate_max):
                raise ClockError(f"known_rate must be within {self.rate_min}..{self.rate_max}, "
                                 f"got {self.known_rate!r}")
            self.rate, self._slope, self.fitted = self.known_rate, 1.0 / self.known_rate, True

    # ------------------------------------------------------------------ samples

    def add(self, t_send_ns: int, t_recv_ns: int) -> int:
        """One message stamped ``t_send_ns`` (sender clock) that arrived at ``t_recv_ns``;
        returns ``to_local(t_send_ns)`` after it (never later than ``t_recv_ns``)."""
        if not (isinstance(t_send_ns, int) and isinstance(t_recv_ns, int)):
            raise ClockError(f"times must be int ns, got {t_send_ns!r}, {t_recv_ns!r}")
        b = self._buckets
        if not b:
            self._begin(t_send_ns, t_recv_ns)
            return t_recv_ns
        # the hot path (every message): one residual against the line, O(1)
        resid = ((t_recv_ns - self._anchor_recv_ns)
                 - (t_send_ns - self._anchor_send_ns) * self._slope)
        jump_ns = self.jump_ns
        if (t_send_ns < self._max_send_ns - jump_ns or t_recv_ns < self._last_recv_ns - jump_ns
                or (self.fitted and resid < -jump_ns)):
            self._restart(t_send_ns, t_recv_ns, resid)
            return t_recv_ns
        self._last_send_ns = t_send_ns
        self._last_recv_ns = t_recv_ns
        self._max_send_ns = max(self._max_send_ns, t_send_ns)
        if t_recv_ns >= self._open_end_ns:
            self._new_bucket(t_send_ns, t_recv_ns)
            return min(t_recv_ns, self._line_ns(t_send_ns))
        last = b[-1]
        last_resid = ((last[2] - self._anchor_recv_ns)
                      - (last[1] - self._anchor_send_ns) * self._slope)
        if resid < last_resid:
            last[1] = t_send_ns
            last[2] = t_recv_ns
        if resid <= 0:
            self._anchor_send_ns = t_send_ns
            self._anchor_recv_ns = t_recv_ns
            return t_recv_ns
        return t_recv_ns - int(resid)

    def _restart(self, t_send_ns: int, t_recv_ns: int, resid: float) -> None:
        """A clock stepped (see the module docstring): start afresh from this sample."""
        if t_send_ns < self._max_send_ns - self.jump_ns:
            why = f"went back {(self._max_send_ns - t_send_ns) / 1e9:.3f} s (a reboot?)"
        elif t_recv_ns < self._last_recv_ns - self.jump_ns:
            why = f"seen on ours, which went back {(self._last_recv_ns - t_recv_ns) / 1e9:.3f} s"
        else:
            why = f"jumped forward by {-resid / 1e9:.3f} s (our s)"
        log.info("clock of %s %s: estimating afresh", self.name, why)
        self.restarts += 1
        self._clear()
        self._begin(t_send_ns, t_recv_ns)

    def _new_bucket(self, t_send_ns: int, t_recv_ns: int) -> None:
        """Open a bucket with this sample, forget the ones past the rate window, refit."""
        b = self._buckets
        b.append([t_recv_ns, t_send_ns, t_recv_ns])
        self._open_end_ns = t_recv_ns + self._width_ns(t_recv_ns - self._first_recv_ns)
        horizon_ns = t_recv_ns - self.rate_window_ns
        while b[0][0] < horizon_ns:
            b.popleft()
        self._refit(t_recv_ns)

    def _begin(self, t_send_ns: int, t_recv_ns: int) -> None:
        self._first_recv_ns = t_recv_ns
        self._max_send_ns = self._last_send_ns = self._anchor_send_ns = t_send_ns
        self._last_recv_ns = self._anchor_recv_ns = t_recv_ns
        self._buckets.append([t_recv_ns, t_send_ns, t_recv_ns])
        self._open_end_ns = t_recv_ns + self._width_ns(0)

    def _clear(self) -> None:
        self._buckets.clear()
        self._next_fit_ns = 0
        # the rate stays, as the prior for the fresh start (a known one stays known)
        self.fitted = self.known_rate is not None

    def _width_ns(self, age_ns: int) -> int:
        return min(self.bucket_ns, max(self.bucket_ns // FIRST_BUCKET_FRACTION, age_ns // 4, 1))

    def _refit(self, now_ns: int) -> None:
        """At a new bucket: the rate when due, then the offset's anchor over the window."""
        if now_ns >= self._next_fit_ns:
            self._fit_rate(now_ns)
        # the lowest point of the window against the (new) slope anchors the line
        b = self._buckets
        oldest_ns = now_ns - self.window_ns - self.bucket_ns
        s0, r0 = b[-1][1], b[-1][2]
        best, best_resid = b[-1], 0.0
        for p in reversed(b):
            if p[0] <= oldest_ns:
                break
            resid = (p[2] - r0) - (p[1] - s0) * self._slope
            if resid < best_resid:
                best, best_resid = p, resid
        self._anchor_send_ns, self._anchor_recv_ns = best[1], best[2]

    def _fit_rate(self, now_ns: int) -> None:
        """The rate from the closed buckets' points when they allow one (enough of them,
        spanning enough, straight); refused with a warning when out of bounds."""
        if self.known_rate is not None:
            return
        closed = [(p[1], p[2]) for p in list(self._buckets)[:-1]]
        if len(closed) < MIN_FIT_POINTS or closed[-1][1] - closed[0][1] < self._fit_span_ns:
            return
        line = envelope_line(closed)
        slope = line[0] if line else 0.0
        rate = 1.0 / slope if slope else 0.0
        if line and not straight(closed, line, self.straight_ns):
            return  # a delay that stepped, not a rate: keep the prior
        if not (self.rate_min <= rate <= self.rate_max):
            self.refused += 1
            if self._warned_ns is None or now_ns - self._warned_ns >= self.window_ns:
                self._warned_ns = now_ns
                log.warning(
                    "clock of %s: fitted rate %.3g s per our s is outside %g..%g (stamps "
                    "in the wrong unit? a frozen clock?): keeping rate %.3g",
                    self.name, rate, self.rate_min, self.rate_max, self.rate)
            return
        self._slope, self.rate, self.fitted = slope, rate, True
        # a fitted rate changes slowly: refit as the span grows by a quarter, and at
        # least every REFIT_BUCKETS buckets (the fit is the costly part)
        self._next_fit_ns = now_ns + min(REFIT_BUCKETS * self.bucket_ns,
                                         (now_ns - self._first_recv_ns) // 4)

    # ------------------------------------------------------------------ mapping

    def to_local(self, t_send_ns: int) -> int | None:
        """``t_send_ns`` on our clock (None before the first sample)."""
        return self._line_ns(t_send_ns) if self._buckets else None

    def _line_ns(self, t_send_ns: int) -> int:
        return self._anchor_recv_ns + round((t_send_ns - self._anchor_send_ns) * self._slope)

    @property
    def offset_ns(self) -> int | None:
        """Ours − sender's at the latest stamp (the offset of a rate-1 clock), or None
        before the first sample."""
        local = self.to_local(self._last_send_ns)
        return None if local is None else local - self._last_send_ns


@dataclass
class SenderClocks:
    """One :class:`OffsetEstimator` per sender: when, on our clock, a message was sent.

    An input's age must include the time it waited before it was handled (in a socket
    buffer, in zenoh's queue, behind a starved callback thread), else a starved receiver
    steers from old data that looks fresh. ``observe`` returns the send moment of a
    message on our clock: ``t_send_ns`` mapped by the sender's offset and rate. It is
    never later than the message's own handling time ``t_recv_ns``, so an age counted
    from it is never smaller than the age counted from handling; it is larger by the
    time the message waited beyond the fastest one of the window, whatever the rate of
    the sender's clock.
    """

    window_ns: int = 10_000_000_000
    buckets: int = 10
    rate_window_ns: int = 60_000_000_000
    _est: dict[str, OffsetEstimator] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self._new("check")  # the same checks, early

    def _new(self, sender: str, known_rate: float | None = None) -> OffsetEstimator:
        return OffsetEstimator(self.window_ns, self.buckets, self.rate_window_ns, name=sender,
                               known_rate=known_rate)

    def observe(self, sender: str, t_send_ns: int, t_recv_ns: int, *,
                known_rate: float | None = None) -> int:
        """Add one message of ``sender``; return its send time on our clock (ns).
        ``known_rate``: the sender's clock rate when it is known, taken at its first
        message (an agent's epoch clock: 1.0); None: fitted."""
        est = self._est.get(sender)
        if est is None:
            est = self._est[sender] = self._new(sender, known_rate)
        return est.add(t_send_ns, t_recv_ns)

    def offset_ns(self, sender: str) -> int | None:
        """The sender's current offset (ours − its, at its latest stamp), None before its
        first message."""
        est = self._est.get(sender)
        return None if est is None else est.offset_ns

    def rate(self, sender: str) -> float | None:
        """The sender's clock rate (its s per our s), None before its first message."""
        est = self._est.get(sender)
        return None if est is None else est.rate

    def describe(self, sender: str) -> str:
        """The sender's mapping in words, for a log line: rate (known, fitted or prior), offset,
        restarts and refused fits."""
        est = self._est.get(sender)
        if est is None:
            return "no message yet"
        offset = est.offset_ns
        how = ("known" if est.known_rate is not None else "fitted" if est.fitted
               else "prior")
        return (f"clock rate {est.rate:.4g} {how}, offset "
                f"{0.0 if offset is None else offset / 1e9:.3f} s, {est.restarts} restarts, "
                f"{est.refused} refused fits")
