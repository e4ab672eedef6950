"""``swarm report FILE [--out DIR] [--json]``: figures and a verdict from a recording.

Every recording (live, replayed or :func:`logs.recorder.write_simulation`) is judged the
same way, from its ``pose`` messages on the recorder's clock (log_time), each at the
moment it describes (:func:`sample_times_ns`):

- **Margins** are recomputed with :func:`swarm.fov.margins_m` at every pose sample of
  the sensing agent i of each edge i→j, with the latest pose of j at that moment and the
  sector assigned at t₀ (``scenario.edge_sectors()``), turned by i's latest yaw: that
  of its ``state`` (the autopilot's heading, the one i's sectors turn with, ~50 Hz)
  when the recording has any with a yaw, else of its ``status`` (5 Hz: while a copter
  turns at 70 deg/s a status is up to 14 deg old, which once judged a held link
  broken by 0.27 m at its first tracked sample), else the scenario's. A link is *held*
  when all four margins stay ≥ 0 (the target stays in s̃, so in the true sector) at
  every sample of its *flight window*:
  from i's first ``track`` command (after ``start`` and its start gate: a copter still
  turning to its heading on the ground is not flying the law) to the first ``land`` or
  ``emergency_stop`` control; the whole recording when i never tracked or nothing
  landed it. The figures show every sample.
- **Distances**: every pair at every pose sample of either agent (the other's latest).
- **max speed**: the largest commanded speed ‖cmd.vel_mps[:2]‖.
- **Holds**: every stretch of ``hold`` commands per agent (``holds`` in the JSON: agent,
  from_s and to_s on the recording's clock from its start, to_s None when it still held
  at the end, the first reason): an overloaded agent that held and flew on shows here.
- **Events**: hold and stale (cmd mode/reason transitions and status), clamp (a
  recomputed barrier within the numerical guard ε = eps_frac·ρ² of its boundary,
  entries), collision radius entries (pair distance < R_c), plus the recording's own
  ``/foxglove/log`` warnings.
- **Loss** per key from gaps in the sender's ``seq`` (receive order, per key).
- **Latency**: ``cmd.t_ns − cmd.src_t_ns`` (the step on the agent, sender clock) and
  recorder receive time of the cmd − ``src_t_ns`` (uwb sample to command seen on the
  ground; includes clock offset between hosts), in ms: p50, p95, max.

The figures (PNG, matplotlib Agg) follow the paper's: commands per agent, x and y
positions, each link's four margins against the boundary (0), pair distances against
r_h and R_c, and a top-down plot of the trajectories with the sectors (true outline and
s̃) drawn at the start and at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from logs._mcapio import McapFormatError, Recording, open_recording
from swarm import keys as _keys
from swarm import messages as _msgs

if TYPE_CHECKING:
    from swarm.config import Scenario
    from swarm.fov import SectorGeom

__all__ = ["FlightData", "Verdict", "compute_verdict", "load_flight", "main", "make_figures"]


@dataclass
class Series:
    """One agent's time series (log_time ns, arrays in ENU m or m/s)."""

    t_ns: np.ndarray
    values: np.ndarray


@dataclass
class FlightData:
    """What the report needs, decoded from a recording.

    poses/cmds: agent -> Series of (N, 2) positions / commands; cmd_meta: agent -> list of
    (log_ns, mode, reason, t_ns, src_t_ns); yaw: agent -> (log_ns array, yaw array) from
    state (status when no state reports a yaw; module docstring); seqs: key -> seq array
    in receive order; status_modes: agent -> list of (log_ns, mode, reason);
    foxglove_logs: list of (log_ns, level, text).
    """

    path: str
    scenario: Scenario
    ids: tuple[str, ...]
    t0_ns: int
    poses: dict[str, Series]
    cmds: dict[str, Series]
    cmd_meta: dict[str, list[tuple[int, str, str, int, int]]]
    yaw: dict[str, tuple[np.ndarray, np.ndarray]]
    seqs: dict[str, np.ndarray]
    status_modes: dict[str, list[tuple[int, str, str]]]
    foxglove_logs: list[tuple[int, int, str]] = field(default_factory=list)
    invalid_samples: int = 0
    #: agent -> {uwb sample t_ns: recorder receive time}, to time the pipeline on one clock
    uwb_log: dict[str, dict[int, int]] = field(default_factory=dict)
    #: log time of the first ``land`` / ``emergency_stop`` control (None: none recorded)
    land_ns: int | None = None
    #: agent -> {own sample src_t_ns: its pose's t_ns}: when the agent reckons that sample
    #: was sent, on its own wall clock (its sender clock fit; swarm.clock)
    pose_sent: dict[str, dict[int, int]] = field(default_factory=dict)

    def flight_window_ns(self, agent: str) -> tuple[int, int]:
        """[from, to] log times in which ``agent``'s links are judged (module docstring)."""
        first = next((t for t, mode, *_ in self.cmd_meta.get(agent, ()) if mode == "track"),
                     None)
        lo = first if first is not None else -(2**63)
        hi = self.land_ns if self.land_ns is not None and self.land_ns >= lo else 2**63 - 1
        return lo, hi


def _typed_channels(rec: Recording) -> tuple[dict[int, tuple[str, str, str]], int | None, int]:
    """channel id -> (key, agent, kind) of what the report reads, the ``/foxglove/log``
    channel (None: none) and the count of messages on schemaless channels."""
    chans: dict[int, tuple[str, str, str]] = {}
    log_chan = None
    invalid = 0
    for cid, ch in rec.channels.items():
        if ch.topic == "/foxglove/log":
            log_chan = cid
            continue
        if ch.schema_id == 0:
            invalid += (rec.statistics.channel_message_counts.get(cid, 0)
                        if rec.statistics else 0)
            continue
        try:
            parts = _keys.parse_key(ch.topic)
        except _keys.KeyFormatError:
            continue
        if parts.agent is not None and parts.kind in ("pose", "cmd", "status", "uwb", "state"):
            chans[cid] = (ch.topic, parts.agent, parts.kind)
        elif parts.kind == "ctl":
            chans[cid] = (ch.topic, "", "ctl")
    return chans, log_chan, invalid


def load_flight(rec: Recording, scenario: Scenario | None = None) -> FlightData:
    """Decode the typed channels of ``rec`` (scenario from its attachment if not given).

    Raises ValueError (McapFormatError for a corrupt chunk) naming what is wrong.
    """
    from logs.replay import load_recorded_scenario

    if scenario is None:
        scenario = load_recorded_scenario(rec)
    chans, log_chan, invalid = _typed_channels(rec)
    pose_t: dict[str, list[int]] = {}
    pose_p: dict[str, list[tuple[float, float]]] = {}
    pose_valid: dict[str, list[int]] = {}
    cmd_t: dict[str, list[int]] = {}
    cmd_v: dict[str, list[tuple[float, float]]] = {}
    cmd_meta: dict[str, list[tuple[int, str, str, int, int]]] = {}
    yaw_t: dict[str, list[int]] = {}
    yaw_v: dict[str, list[float]] = {}
    state_yaw_t: dict[str, list[int]] = {}
    state_yaw_v: dict[str, list[float]] = {}
    seqs: dict[str, list[int]] = {}
    modes: dict[str, list[tuple[int, str, str]]] = {}
    fox: list[tuple[int, int, str]] = []
    uwb_log: dict[str, dict[int, int]] = {}
    pose_sent: dict[str, dict[int, int]] = {}
    land_ns: int | None = None
    want = set(chans) | ({log_chan} if log_chan is not None else set())
    for cid, _seq, log_ns, _pub, data in rec.messages(channel_ids=want):
        if cid == log_chan:
            try:
                body = json.loads(data)
                fox.append((log_ns, int(body.get("level", 0)), str(body.get("message", ""))))
            except (ValueError, TypeError):
                pass
            continue
        key, agent, kind = chans[cid]
        if kind == "ctl":
            try:
                ctl = _msgs.decode(_msgs.Control, data)
            except _msgs.MessageError:
                continue
            if ctl.action in ("land", "emergency_stop") and land_ns is None:
                land_ns = log_ns
            continue
        msg = _msgs.decode(_keys.KINDS[kind], data)
        seqs.setdefault(key, []).append(msg.seq)
        if kind == "uwb":
            uwb_log.setdefault(agent, {})[msg.t_ns] = log_ns
        elif kind == "pose":
            pose_t.setdefault(agent, []).append(log_ns)
            pose_valid.setdefault(agent, []).append(msg.t_ns)
            pose_p.setdefault(agent, []).append((msg.pos_m[0], msg.pos_m[1]))
            pose_sent.setdefault(agent, {})[msg.src_t_ns] = msg.t_ns
        elif kind == "cmd":
            cmd_t.setdefault(agent, []).append(log_ns)
            cmd_v.setdefault(agent, []).append((msg.vel_mps[0], msg.vel_mps[1]))
            cmd_meta.setdefault(agent, []).append((log_ns, msg.mode, msg.reason, msg.t_ns,
                                                   msg.src_t_ns))
        elif kind == "status":
            yaw_t.setdefault(agent, []).append(log_ns)
            yaw_v.setdefault(agent, []).append(msg.yaw_rad)
            modes.setdefault(agent, []).append((log_ns, msg.mode, msg.hold_reason))
        elif kind == "state" and msg.yaw_rad is not None:
            state_yaw_t.setdefault(agent, []).append(log_ns)
            state_yaw_v.setdefault(agent, []).append(msg.yaw_rad)
    ids = tuple(scenario.ids)
    t0 = rec.start_ns

    def series(t: dict[str, list[int]], v: dict[str, list[Any]], a: str) -> Series:
        return Series(np.asarray(t.get(a, []), dtype=np.int64),
                      np.asarray(v.get(a, []), dtype=np.float64).reshape(-1, 2))

    def poses(a: str) -> Series:
        arrived = series(pose_t, pose_p, a)
        t = sample_times_ns(arrived.t_ns, np.asarray(pose_valid.get(a, []), dtype=np.int64))
        order = np.argsort(t, kind="stable")
        return Series(t[order], arrived.values[order])

    return FlightData(
        path=rec.path, scenario=scenario, ids=ids, t0_ns=t0,
        poses={a: poses(a) for a in ids},
        cmds={a: series(cmd_t, cmd_v, a) for a in ids},
        cmd_meta=cmd_meta,
        yaw={a: _yaw_series(*((state_yaw_t, state_yaw_v) if a in state_yaw_t
                              else (yaw_t, yaw_v)), a) for a in ids},
        seqs={k: np.asarray(v, dtype=np.int64) for k, v in seqs.items()},
        uwb_log=uwb_log, pose_sent=pose_sent,
        status_modes=modes, foxglove_logs=fox, invalid_samples=invalid, land_ns=land_ns,
    )


#: the span that sets a pose's clock offset: its arrival's bucket of half of it and the
#: two beside it, so 2.5-7.5 s either side
OFFSET_WINDOW_NS = 5_000_000_000


def sample_times_ns(log_ns: np.ndarray, stamp_ns: np.ndarray,
                    window_ns: int = OFFSET_WINDOW_NS) -> np.ndarray:
    """When each of one agent's poses describes, on the recorder's clock: its stamp (the
    pose's ``t_ns``, when its position sample was sent, on the agent's epoch clock) plus
    the agent's clock offset, and never later than the pose arrived. The offset is the
    smallest ``log − stamp`` (the fastest arrival: robust to one-way delay) among the
    poses that arrived in the same ``window_ns / 2`` of the recorder's clock and the two
    beside it, so it follows a clock that drifts or is stepped. Stamps that do not run
    with the recorder's clock (the offset moving by more than
    :data:`CLOCK_RATE_TOLERANCE` from one such bucket to the next, in the median; in a
    recording of less than three buckets, their span off that of the arrivals by as
    much, or 50 ms: not an epoch clock) are not used: the arrivals are returned.

    Why not the arrival: a pose that waited in a backlog (the agent's, the network's, the
    recorder's) was paired with a neighbour's fresher pose, and the pair's geometry was
    one that never was. At ``--speed 4`` the recorder's 5-8 ms p99 wait is 20-32 ms of
    flight, and the smallest margin of 90,000 such pairings is biased low by that jitter
    (a soak recording: uav1>uav2 −0.0055 m by arrival, +0.0094 m by sample time).
    Arrays (N,) int64 ns in receive order; the result in the same order.
    """
    if len(log_ns) == 0:
        return log_ns.copy()
    lag = log_ns - stamp_ns
    width = max(1, window_ns // 2)
    b = (log_ns - log_ns.min()) // width
    n_b = int(b.max()) + 1
    lo = np.full(n_b, np.iinfo(np.int64).max, dtype=np.int64)
    np.minimum.at(lo, b, lag)
    seen = np.flatnonzero(lo != np.iinfo(np.int64).max)
    if len(seen) >= 3:
        # a clock's offset barely moves from one bucket to the next but for a step; that
        # of stamps that are no clock grows by about the buckets' width
        drift = np.abs(np.diff(lo[seen]).astype(np.float64)) / (np.diff(seen) * width)
        if float(np.median(drift)) > CLOCK_RATE_TOLERANCE:
            return log_ns.copy()
    else:
        log_span = int(log_ns.max() - log_ns.min())
        stamp_span = int(stamp_ns.max() - stamp_ns.min())
        if abs(stamp_span - log_span) > max(CLOCK_RATE_TOLERANCE * log_span, 50_000_000):
            return log_ns.copy()
    near = lo.copy()
    near[1:] = np.minimum(near[1:], lo[:-1])
    near[:-1] = np.minimum(near[:-1], lo[1:])
    return np.minimum(stamp_ns + near[b], log_ns)


def _yaw_series(t: dict[str, list[int]], v: dict[str, list[float]],
                agent: str) -> tuple[np.ndarray, np.ndarray]:
    return (np.asarray(t.get(agent, []), dtype=np.int64),
            np.asarray(v.get(agent, []), dtype=np.float64))


def _latest(t_src: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Index of the latest src sample at or before each query time (-1: none yet)."""
    return np.searchsorted(t_src, t_query, side="right") - 1


@dataclass
class EdgeMargins:
    """Recomputed margins of one edge: times (ns) and (N, 4) margins, m."""

    name: str
    t_ns: np.ndarray
    margins_m: np.ndarray
    radii_m: np.ndarray


def edge_margins(fd: FlightData) -> list[EdgeMargins]:
    """Margins of every edge at every pose sample of its sensing agent (see module doc)."""
    from swarm import fov

    sc = fd.scenario
    geoms = sc.sector_geoms()
    sectors = sc.edge_sectors()
    out = []
    for e, (i, j) in enumerate(sc.edges):
        a, b = fd.ids[i], fd.ids[j]
        pa, pb = fd.poses[a], fd.poses[b]
        g = geoms[i][int(sectors[e])]
        name = f"{a}>{b}"
        if len(pa.t_ns) == 0 or len(pb.t_ns) == 0:
            out.append(EdgeMargins(name, np.zeros(0, np.int64), np.zeros((0, 4)), g.vp.radii_m))
            continue
        idx = _latest(pb.t_ns, pa.t_ns)
        ok = idx >= 0
        t = pa.t_ns[ok]
        yt, yv = fd.yaw[a]
        if len(yt):
            yi = _latest(yt, t)
            yaw = np.where(yi >= 0, yv[np.maximum(yi, 0)], sc.agents[i].yaw_rad)
        else:
            yaw = np.full(len(t), sc.agents[i].yaw_rad)
        apex = pa.values[ok]
        target = pb.values[idx[ok]]
        m = fov.margins_m(target, apex, yaw + g.mount_rad, g.vp) if len(t) else np.zeros((0, 4))
        out.append(EdgeMargins(name, t, np.asarray(m).reshape(-1, 4), np.asarray(g.vp.radii_m)))
    return out


@dataclass
class PairDistance:
    """Distance of one pair (m) over time (ns)."""

    name: str
    t_ns: np.ndarray
    distance_m: np.ndarray


def pair_distances(fd: FlightData) -> list[PairDistance]:
    """Every pair's distance at every pose sample of either agent (the other's latest)."""
    out = []
    n = len(fd.ids)
    for i in range(n):
        for j in range(i + 1, n):
            a, b = fd.poses[fd.ids[i]], fd.poses[fd.ids[j]]
            if len(a.t_ns) == 0 or len(b.t_ns) == 0:
                continue
            ts, ds = [], []
            for p, q in ((a, b), (b, a)):
                idx = _latest(q.t_ns, p.t_ns)
                ok = idx >= 0
                ts.append(p.t_ns[ok])
                ds.append(np.linalg.norm(p.values[ok] - q.values[idx[ok]], axis=1))
            t = np.concatenate(ts)
            d = np.concatenate(ds)
            order = np.argsort(t, kind="stable")
            out.append(PairDistance(f"{fd.ids[i]}-{fd.ids[j]}", t[order], d[order]))
    return out


def _stats_ms(values_ns: Sequence[int]) -> dict[str, float] | None:
    if not values_ns:
        return None
    arr = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {"p50": float(np.percentile(arr, 50)), "p95": float(np.percentile(arr, 95)),
            "p99": float(np.percentile(arr, 99)), "max": float(arr.max()), "n": len(arr)}


#: a sample clock running this far from the recorder's is a simulated one (--speed != 1)
CLOCK_RATE_TOLERANCE = 0.05


def sample_clock_rate(meta: Sequence[tuple[int, str, str, int, int]]) -> float | None:
    """How fast an agent's sample stamps (``src_t_ns``) run against the recorder's clock.

    Fitted over the agent's cmds (``src`` against the recorder's ``log_ns``): 1 for real
    time, ``--speed`` for simulated vehicles at another speed (their stamps are simulated
    time). None with less than 2 s of stamped cmds.
    """
    pts = np.array([(log_ns, src) for log_ns, _m, _r, _t, src in meta if src], dtype=np.float64)
    if len(pts) < 2 or pts[-1, 0] - pts[0, 0] < 2e9:
        return None
    slope = np.polyfit(pts[:, 0] - pts[0, 0], pts[:, 1] - pts[0, 1], 1)[0]
    return float(slope)


def _latencies(fd: FlightData, log: list[str]) -> dict[str, dict[str, float] | None]:
    """The report's latency figures, ms (see the module docstring).

    "pipeline": uwb sample seen by the recorder -> its cmd seen by the recorder, both on
    the recorder's clock, so it is right whatever the senders' clocks (or --speed) are.
    "step" (the agent's cmd stamp minus its sample's stamp) and "uwb_to_recorder" compare
    a sample's stamp with other clocks, which holds only while the sample clock runs at
    real time. Where it does not (simulated vehicles at --speed != 1) the step is the
    cmd's stamp minus its pose's (both the agent's wall clock: the pose is stamped with
    when the agent reckons its sample was sent, from its fit of the sender's clock), and
    uwb_to_recorder is left out. Recordings without that pose fall back to the recorder's
    arrival of the sample (which the agent may see first: a bound, not a figure).
    """
    step, e2e, pipeline = [], [], []
    for agent, meta in fd.cmd_meta.items():
        uwb_seen = fd.uwb_log.get(agent, {})
        sent = fd.pose_sent.get(agent, {})
        rate = sample_clock_rate(meta)
        scaled = rate is not None and abs(rate - 1.0) > CLOCK_RATE_TOLERANCE
        if scaled:
            log.append(f"          {agent}'s sample stamps run at {rate:.2f}x the recorder's "
                       "clock (simulated time): its step latency is timed from when "
                       "the agent reckons each sample was sent (its pose's stamp)")
        for log_ns, _mode, _reason, t_ns, src in meta:
            if not src:
                continue
            seen_ns = uwb_seen.get(src)
            if seen_ns is not None:
                pipeline.append(log_ns - seen_ns)
            if not scaled:
                step.append(t_ns - src)
                e2e.append(log_ns - src)
            elif src in sent:
                step.append(t_ns - sent[src])
            elif seen_ns is not None:
                step.append(t_ns - seen_ns)
    return {"pipeline": _stats_ms(pipeline), "step": _stats_ms(step),
            "uwb_to_recorder": _stats_ms(e2e)}


@dataclass
class Verdict:
    """The report's verdict (see :meth:`as_dict` for the JSON keys)."""

    links_held: dict[str, bool]
    min_margin_per_edge_m: dict[str, float]
    min_margin_m: float
    min_distance_m: float
    max_speed_mps: float
    events: dict[str, int]
    event_log: list[str]
    loss: dict[str, dict[str, int]]
    latency_ms: dict[str, Any]
    samples: int
    invalid_samples: int
    holds: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return bool(self.links_held) and all(self.links_held.values())

    def as_dict(self) -> dict[str, Any]:
        def fin(x: float) -> float | None:
            return x if math.isfinite(x) else None

        return {
            "ok": self.ok,
            # one bool, as `swarm simulate` gives it; per edge under "links"
            "links_held": self.ok,
            "links": {
                name: {"held": held, "min_margin_m": fin(self.min_margin_per_edge_m[name])}
                for name, held in self.links_held.items()
            },
            "min_margin_per_edge_m": {k: fin(v) for k, v in self.min_margin_per_edge_m.items()},
            "min_margin_m": fin(self.min_margin_m),
            "min_distance_m": fin(self.min_distance_m),
            "max_speed_mps": self.max_speed_mps,
            "events": self.events,
            "loss": self.loss,
            "latency_ms": self.latency_ms,
            "samples": self.samples,
            "invalid_samples": self.invalid_samples,
            "holds": self.holds,
        }


def _hold_episodes(fd: FlightData) -> list[dict[str, Any]]:
    """Every stretch of ``hold`` commands of each agent (see the module docstring), in
    order of agent then time."""
    out: list[dict[str, Any]] = []
    for agent, meta in fd.cmd_meta.items():
        cur: dict[str, Any] | None = None
        for log_ns, mode, reason, _t, _src in meta:
            t_s = (log_ns - fd.t0_ns) / 1e9
            if mode == "hold" and cur is None:
                cur = {"agent": agent, "from_s": t_s, "to_s": None, "reason": reason}
                out.append(cur)
            elif mode != "hold" and cur is not None:
                cur["to_s"] = t_s
                cur = None
    return out


def _transitions(flags: np.ndarray) -> int:
    """Number of False→True entries (a leading True counts)."""
    if flags.size == 0:
        return 0
    f = flags.astype(np.int8)
    return int(f[0] + np.count_nonzero(np.diff(f) == 1))


def _in_window(m: EdgeMargins, lo_ns: int, hi_ns: int) -> EdgeMargins:
    keep = (m.t_ns >= lo_ns) & (m.t_ns <= hi_ns)
    return EdgeMargins(m.name, m.t_ns[keep], m.margins_m[keep], m.radii_m)


def compute_verdict(fd: FlightData, margins: list[EdgeMargins] | None = None,
                    distances: list[PairDistance] | None = None) -> Verdict:
    """The verdict of one flight (see the module docstring for each figure)."""
    sc = fd.scenario
    margins = edge_margins(fd) if margins is None else margins
    margins = [_in_window(m, *fd.flight_window_ns(m.name.split(">")[0])) for m in margins]
    distances = pair_distances(fd) if distances is None else distances
    held = {m.name: bool(len(m.t_ns) > 0 and np.all(m.margins_m >= 0.0)) for m in margins}
    per_edge = {m.name: float(m.margins_m.min()) if m.margins_m.size else math.inf
                for m in margins}
    min_margin = min(per_edge.values(), default=math.inf)
    min_dist = min((float(d.distance_m.min()) for d in distances if d.distance_m.size),
                   default=math.inf)
    speeds = [float(np.sqrt((c.values ** 2).sum(axis=1)).max()) for c in fd.cmds.values()
              if len(c.values)]
    max_speed = max(speeds, default=0.0)
    events = {"hold": 0, "stale": 0, "clamp": 0, "collision_radius": 0, "estop": 0}
    log: list[str] = []
    for agent, meta in fd.cmd_meta.items():
        prev = ""
        for log_ns, mode, reason, _t, _src in meta:
            state = f"{mode}:{reason}" if mode == "hold" else mode
            if state != prev and mode == "hold":
                events["hold"] += 1
                if "stale" in reason.lower():
                    events["stale"] += 1
                log.append(f"{(log_ns - fd.t0_ns) / 1e9:8.2f} s  {agent} hold: {reason}")
            prev = state
    for agent, rows in fd.status_modes.items():
        prev_mode = ""
        for log_ns, mode, _reason in rows:
            if mode == "estop" and prev_mode != "estop":
                events["estop"] += 1
                log.append(f"{(log_ns - fd.t0_ns) / 1e9:8.2f} s  {agent} emergency stop")
            prev_mode = mode
    eps = sc.fov.eps_frac
    for m in margins:
        if not m.margins_m.size:
            continue
        rho = m.radii_m
        d = np.empty_like(m.margins_m)
        d[:, 0] = rho[0] - m.margins_m[:, 0]
        d[:, 1:] = rho[1:] + m.margins_m[:, 1:]
        s = d * d - rho * rho  # s_q = d_q^2 - rho_q^2; guard engaged within eps rho^2 of 0
        guard = np.zeros(len(s), dtype=bool)
        guard |= s[:, 0] > -eps * rho[0] ** 2
        for q in range(1, 4):
            guard |= s[:, q] < eps * rho[q] ** 2
        k = _transitions(guard)
        events["clamp"] += k
        if k:
            first = m.t_ns[int(np.argmax(guard))]
            log.append(f"{(first - fd.t0_ns) / 1e9:8.2f} s  {m.name} barrier guard engaged "
                       f"({k}x)")
    r_c = sc.collision.r_c_m
    for d in distances:
        k = _transitions(d.distance_m < r_c)
        events["collision_radius"] += k
        if k:
            first = d.t_ns[int(np.argmax(d.distance_m < r_c))]
            log.append(f"{(first - fd.t0_ns) / 1e9:8.2f} s  {d.name} within R_c = {r_c:g} m "
                       f"({k}x)")
    loss = {}
    for key, seq in fd.seqs.items():
        if not len(seq):
            continue
        uniq = np.unique(seq)
        expected = int(uniq[-1] - uniq[0] + 1)
        loss[key] = {"received": len(seq), "lost": expected - len(uniq),
                     "duplicates": len(seq) - len(uniq)}
    latency = _latencies(fd, log)
    samples = sum(len(p.t_ns) for p in fd.poses.values())
    return Verdict(held, per_edge, min_margin, min_dist, max_speed, events, log, loss, latency,
                   samples, fd.invalid_samples, holds=_hold_episodes(fd))


# ----------------------------------------------------------------------------- figures
#: The figures :func:`make_figures` writes, in order.
FIGURES: tuple[str, ...] = ("commands.png", "positions.png", "margins.png", "distances.png",
                            "trajectories.png")


def make_figures(fd: FlightData, out_dir: str | Path, margins: list[EdgeMargins] | None = None,
                 distances: list[PairDistance] | None = None) -> list[Path]:
    """Write the five PNG figures into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    margins = edge_margins(fd) if margins is None else margins
    distances = pair_distances(fd) if distances is None else distances
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    draw = (lambda: _fig_series(plt, fd, colors, "cmds"),
            lambda: _fig_series(plt, fd, colors, "poses"),
            lambda: _fig_margins(plt, fd, margins),
            lambda: _fig_distances(plt, fd, colors, distances),
            lambda: _fig_trajectories(plt, fd, colors))
    paths = []
    for name, make in zip(FIGURES, draw, strict=True):
        fig = make()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def _seconds(fd: FlightData, t_ns: np.ndarray) -> np.ndarray:
    """Recording times (ns) as seconds since the flight's first sample."""
    return (t_ns - fd.t0_ns) / 1e9


def _fig_series(plt: Any, fd: FlightData, colors: list[str], which: str) -> Any:
    """The x and y of every agent's commands (``cmds``, ±v_max dotted) or positions
    (``poses``) over time, one panel each."""
    commands = which == "cmds"
    series = fd.cmds if commands else fd.poses
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True, constrained_layout=True)
    for k, a in enumerate(fd.ids):
        c = series[a]
        for ax_i, ax in enumerate(axes):
            ax.plot(_seconds(fd, c.t_ns), c.values[:, ax_i] if len(c.values) else [],
                    lw=1.2 if commands else 1.4, color=colors[k % len(colors)], label=a)
    labels = ("$u_x$ (m/s)", "$u_y$ (m/s)") if commands else ("x (m, east)", "y (m, north)")
    for ax, lab in zip(axes, labels, strict=True):
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
        if commands:
            v_max = fd.scenario.limits.v_max_mps
            ax.axhline(v_max, color="k", ls=":", lw=0.8)
            ax.axhline(-v_max, color="k", ls=":", lw=0.8)
    axes[0].legend(ncol=len(fd.ids), loc="upper right", fontsize=9)
    axes[0].set_title("Velocity commands (ENU), dotted: ±v_max" if commands else "Positions")
    axes[-1].set_xlabel("time (s)")
    return fig


def _fig_margins(plt: Any, fd: FlightData, margins: list[EdgeMargins]) -> Any:
    """The four FOV margins of every link over time, one panel per link."""
    n_e = max(len(margins), 1)
    fig, axes = plt.subplots(n_e, 1, figsize=(10, 2.4 * n_e + 0.8), sharex=True,
                             constrained_layout=True, squeeze=False)
    labels = ("$q_1$ (range)", "$q_2$ (left)", "$q_3$ (rear)", "$q_4$ (right)")
    for ax, m in zip(axes[:, 0], margins, strict=False):
        for q in range(4):
            ax.plot(_seconds(fd, m.t_ns), m.margins_m[:, q], lw=1.2, label=labels[q])
        ax.axhline(0.0, color="r", ls="--", lw=1.0, label="boundary")
        lo = float(m.margins_m.min()) if m.margins_m.size else 0.0
        ax.set_ylabel("margin (m)")
        ax.set_title(f"link {m.name}: min margin {lo:.3f} m", fontsize=10)
        ax.grid(alpha=0.3)
        ax.set_ylim(bottom=min(-0.5, lo - 0.2))
    axes[0, 0].legend(ncol=5, loc="upper right", fontsize=8)
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle("FOV margins (recomputed from poses; > 0: inside s̃)")
    return fig


def _fig_distances(plt: Any, fd: FlightData, colors: list[str],
                   distances: list[PairDistance]) -> Any:
    """Every pair's distance over time against R_c and r_h."""
    sc = fd.scenario
    fig, ax = plt.subplots(figsize=(10, 4.5), constrained_layout=True)
    for k, d in enumerate(distances):
        ax.plot(_seconds(fd, d.t_ns), d.distance_m, lw=1.2, color=colors[k % len(colors)],
                label=d.name)
    ax.axhline(sc.collision.r_c_m, color="orange", ls="--", lw=1.0,
               label=f"$R_c$ = {sc.collision.r_c_m:g} m")
    ax.axhline(sc.collision.r_h_m, color="r", ls="--", lw=1.0,
               label=f"$r_h$ = {sc.collision.r_h_m:g} m")
    ax.set_ylim(bottom=0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    ax.set_title("Inter-agent distances")
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize=8, loc="upper right")
    return fig


def _fig_trajectories(plt: Any, fd: FlightData, colors: list[str]) -> Any:
    """Top-down trajectories with the sectors at the start and at the end, the links as
    arrows (i senses j)."""
    sc = fd.scenario
    fig, ax = plt.subplots(figsize=(10, 8), constrained_layout=True)
    geoms = sc.sector_geoms()
    used = {(i, int(k)) for (i, _), k in zip(sc.edges, sc.edge_sectors(), strict=True)}
    for k, a in enumerate(fd.ids):
        p = fd.poses[a]
        if not len(p.values):
            continue
        col = colors[k % len(colors)]
        ax.plot(p.values[:, 0], p.values[:, 1], color=col, lw=1.5, label=a)
        for which, idx, alpha in (("start", 0, 0.35), ("end", -1, 0.9)):
            pos = p.values[idx]
            _, yv = fd.yaw[a]
            yaw = float(yv[0 if which == "start" else -1]) if len(yv) else sc.agents[k].yaw_rad
            ax.plot(*pos, "o", color=col, ms=7, alpha=alpha, mec="k")
            _draw_sectors(ax, sc, geoms[k], k, pos=pos, yaw=yaw, used=used, col=col,
                          alpha=alpha, end=which == "end")
        ax.annotate(a, p.values[-1], textcoords="offset points", xytext=(6, 6), fontsize=9)
    for i, j in sc.edges:
        pa, pb = fd.poses[fd.ids[i]], fd.poses[fd.ids[j]]
        if len(pa.values) and len(pb.values):
            for idx, alpha in ((0, 0.3), (-1, 0.8)):
                ax.annotate("", xy=pb.values[idx], xytext=pa.values[idx],
                            arrowprops={"arrowstyle": "->", "color": "k", "alpha": alpha, "lw": 1})
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_title("Trajectories. Sectors holding a link: outline at start (dotted) and end "
                 "(solid), s̃ dashed; faint: other sectors; arrows: i senses j", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return fig


def _draw_sectors(ax: Any, sc: Scenario, geoms: Sequence[SectorGeom], i: int, *,
                  pos: np.ndarray, yaw: float, used: set[tuple[int, int]], col: str,
                  alpha: float, end: bool) -> None:
    """Agent ``i``'s sectors at ``pos`` (world xy, m) and ``yaw`` (ENU rad): those holding
    a link outlined (solid at the ``end``, dotted at the start) with s̃ dashed, the others
    faint at the end only."""
    from logs.foxglove import sector_shape

    for s_idx, (cfg, g) in enumerate(zip(sc.agents[i].sectors, geoms, strict=True)):
        shape = sector_shape(cfg.mount_rad, cfg.beta_rad, cfg.radius_m,
                             np.asarray(g.vp.offsets_m), np.asarray(g.vp.radii_m))
        th = yaw + cfg.mount_rad
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        o = shape.outline_m @ rot.T + pos
        if (i, s_idx) not in used:  # sectors holding no link: a faint outline at the end only
            if end:
                ax.plot(*np.vstack([o, o[:1]]).T, color=col, lw=0.5, alpha=0.15)
            continue
        if end:
            ax.fill(o[:, 0], o[:, 1], color=col, alpha=0.07, lw=0)
        ax.plot(*np.vstack([o, o[:1]]).T, color=col, lw=0.9, alpha=alpha * 0.7,
                ls="-" if end else ":")
        for arc in shape.arcs_m:
            w = arc @ rot.T + pos
            ax.plot(w[:, 0], w[:, 1], color=col, lw=1.2, alpha=alpha, ls="--")


def _text(v: Verdict) -> str:
    lines = ["links held:"]
    for name, ok in v.links_held.items():
        lines.append(f"  {name:<14} {'held' if ok else 'LOST'}   min margin "
                     f"{v.min_margin_per_edge_m[name]:.3f} m")
    lines.append(f"min margin    {v.min_margin_m:.3f} m")
    lines.append(f"min distance  {v.min_distance_m:.3f} m")
    lines.append(f"max speed     {v.max_speed_mps:.3f} m/s (commanded)")
    lines.append("events        " + ", ".join(f"{k} {n}" for k, n in v.events.items()))
    lost = {k: x["lost"] for k, x in v.loss.items() if x["lost"]}
    total = sum(x["received"] for x in v.loss.values())
    detail = "" if not lost else ": " + ", ".join(f"{k} {n}" for k, n in lost.items())
    lines.append(f"loss          {sum(lost.values())} of {total + sum(lost.values())} "
                 f"(by seq gaps){detail}")
    for name, st in v.latency_ms.items():
        if st:
            lines.append(f"latency {name:<16} p50 {st['p50']:.2f} ms  p95 {st['p95']:.2f} ms  "
                         f"max {st['max']:.2f} ms")
    if v.invalid_samples:
        lines.append(f"invalid/unknown samples recorded raw: {v.invalid_samples}")
    lines.append(f"holds         {len(v.holds)}")
    for h in v.holds[:20]:
        to = "end" if h["to_s"] is None else f"{h['to_s']:.2f} s"
        lines.append(f"  {h['agent']} held {h['from_s']:.2f} s to {to}: {h['reason']}")
    for e in v.event_log[:20]:
        lines.append("  " + e)
    lines.append(f"verdict: {'OK - every link held' if v.ok else 'FAILED - a link was lost'}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm report FILE [--out DIR] [--json] [--scenario S] [--no-figures]``."""
    p = argparse.ArgumentParser(prog="swarm report", description=__doc__.split("\n")[0])
    p.add_argument("file", help="an MCAP recording")
    p.add_argument("--out", default=None, help="figure folder (default FILE_report/)")
    p.add_argument("--json", action="store_true", help="print the verdict as JSON")
    p.add_argument("--scenario", default=None, help="scenario (default: the attached one)")
    p.add_argument("--no-figures", action="store_true", help="verdict only")
    args = p.parse_args(argv)
    try:
        rec = open_recording(args.file)
    except (McapFormatError, OSError) as err:
        msg = err if isinstance(err, McapFormatError) else f"{args.file}: {err.strerror or err}"
        print(f"swarm report: {msg}", file=sys.stderr)
        return 1
    try:
        with rec:
            scenario = None
            if args.scenario:
                from swarm.config import load_scenario

                scenario = load_scenario(args.scenario)
            fd = load_flight(rec, scenario)
            margins = edge_margins(fd)
            distances = pair_distances(fd)
            verdict = compute_verdict(fd, margins, distances)
            figures: list[Path] = []
            if not args.no_figures:
                out = args.out or str(Path(args.file).with_suffix("")) + "_report"
                figures = make_figures(fd, out, margins, distances)
    except (McapFormatError, ValueError, KeyError) as err:
        print(f"swarm report: {err}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({**verdict.as_dict(), "figures": [str(f) for f in figures]}))
    else:
        print(_text(verdict))
        for f in figures:
            print(f"figure: {f}")
    return 0
