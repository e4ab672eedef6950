"""Fly a velocity-setpoint sequence on a MAVLink copter and record its velocity response.

One implementation for both sides of the calibration: a real ArduCopter SITL (TCP) and
``swarm vehicles`` (UDP), so the two responses come from the same sequence, the same
50 Hz setpoint stream (SET_POSITION_TARGET_LOCAL_NED, type_mask 0x09C7: velocity + yaw
held) and the same timing rules.

Time base. Each LOCAL_POSITION_NED sample is placed on the autopilot's own clock
(``time_boot_ms``), mapped to this process's CLOCK_MONOTONIC through TIMESYNC (the
offset of the exchange with the smallest round trip), so the response is where the
vehicle was at that time, not when the packet happened to arrive; the arrival times are
kept too (their difference is the telemetry latency). Setpoint times are their send
times on the same monotonic clock. ``t_s`` in the record is from the sequence's start.

Run as a script to (re)measure the committed dataset::

    python tests/sitl/_vel_response.py record --sitl ../shared/sitl/arducopter/arducopter \
        --defaults ../shared/sitl/arducopter/copter.parm --instance 23 \
        --sequence identify --out tests/data/arducopter_vel_response.csv
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

TYPE_MASK_VEL_YAW = 0x09C7  # velocity + absolute yaw (ignore pos, accel, yaw rate)
SETPOINT_HZ = 50.0
TELEMETRY_HZ = 50.0
TAKEOFF_ALT_M = 5.0


# ------------------------------------------------------------------ sequences


@dataclass(frozen=True)
class Segment:
    """A stretch of setpoints: ``fn(t_local_s) -> (east, north, up)`` m/s for duration_s."""

    name: str
    duration_s: float
    fn: Callable[[float], tuple[float, float, float]]


def _hold(e: float = 0.0, n: float = 0.0, u: float = 0.0) -> Callable[[float], tuple]:
    return lambda t: (e, n, u)


def _ramp(a: float, b: float, ramp_s: float, axis: int) -> Callable[[float], tuple]:
    def f(t: float) -> tuple[float, float, float]:
        v = [0.0, 0.0, 0.0]
        v[axis] = a + (b - a) * min(1.0, max(0.0, t / ramp_s))
        return (v[0], v[1], v[2])

    return f


def _sine(amp: float, period_s: float, axis: int, cos: bool = False) -> Callable[[float], tuple]:
    w = 2.0 * math.pi / period_s

    def f(t: float) -> tuple[float, float, float]:
        v = [0.0, 0.0, 0.0]
        v[axis] = amp * (math.cos(w * t) if cos else math.sin(w * t))
        return (v[0], v[1], v[2])

    return f


def _steps(values: Sequence[float], hold_s: float, axis: int, tag: str) -> list[Segment]:
    out = []
    for v in values:
        vec = [0.0, 0.0, 0.0]
        vec[axis] = v
        out.append(Segment(f"{tag}{v:+g}", hold_s, _hold(*vec)))
    return out


E, N, U = 0, 1, 2


def sequence_identify() -> list[Segment]:
    """The identification flight (about 5 min): steps, ramps, cosine, sinusoids."""
    s: list[Segment] = [Segment("hover", 3.0, _hold())]
    s += _steps([1, 0, -1, 0, 1, -1, 0], 5.0, E, "E")
    s += _steps([3, 0, -3, 0], 6.0, E, "E")
    s += _steps([2, -2, 0, 0.5, 0], 5.0, E, "E")
    s += _steps([1, 0, 3, 0, -1, 1, 0], 5.0, N, "N")
    s += _steps([1, 0, -1, 0], 4.0, U, "U")
    s += [
        Segment("ramp E 0>2 @1", 5.0, _ramp(0, 2, 2.0, E)),
        Segment("ramp E 2>0 @1", 5.0, _ramp(2, 0, 2.0, E)),
        Segment("ramp N 0>2 @0.5", 7.0, _ramp(0, 2, 4.0, N)),
        Segment("ramp N 2>-2 @1", 8.0, _ramp(2, -2, 4.0, N)),
        Segment("ramp N -2>0 @2", 4.0, _ramp(-2, 0, 1.0, N)),
        Segment("cos N 1 m/s 30 s", 30.0, _sine(1.0, 30.0, N, cos=True)),
        Segment("hover", 3.0, _hold()),
    ]
    for period, cycles in ((6.0, 3), (4.0, 4), (3.0, 4), (2.0, 5)):
        s.append(Segment(f"sin E 1 m/s {period:g} s", period * cycles, _sine(1.0, period, E)))
        s.append(Segment("hover", 2.0, _hold()))
    for period, cycles in ((4.0, 3), (2.0, 5)):
        s.append(Segment(f"sin N 0.5 m/s {period:g} s", period * cycles,
                         _sine(0.5, period, N)))
        s.append(Segment("hover", 2.0, _hold()))
    return s


def sequence_check() -> list[Segment]:
    """The comparison flight of the SITL test (40 s): steps, a reversal, a sinusoid."""
    s: list[Segment] = [Segment("hover", 2.0, _hold())]
    s += _steps([1, 0, 3, 0], 4.0, E, "E")
    s += _steps([1, -1, 0], 4.0, N, "N")
    s += [Segment("sin E 1 m/s 4 s", 12.0, _sine(1.0, 4.0, E))]
    return s


SEQUENCES = {"identify": sequence_identify, "check": sequence_check}


def setpoint_at(seq: Sequence[Segment], t_s: float) -> tuple[tuple[float, float, float], int]:
    """(ENU velocity setpoint, segment index) at t_s from the sequence's start."""
    t0 = 0.0
    for k, seg in enumerate(seq):
        if t_s < t0 + seg.duration_s:
            return seg.fn(t_s - t0), k
        t0 += seg.duration_s
    return (0.0, 0.0, 0.0), len(seq) - 1


def duration_s(seq: Sequence[Segment]) -> float:
    return sum(seg.duration_s for seg in seq)


# ------------------------------------------------------------------ the flight


@dataclass
class Record:
    """What one flight recorded (times: s from the sequence start, this host's monotonic).

    sp: (t_send, e, n, u, segment); vel: (t_vehicle, t_arrival, e, n, u) with t_vehicle
    from time_boot_ms through :func:`clock_map`; timesync: (rtt_s, host midpoint s,
    vehicle s) per reply; vel_raw: (vehicle s, arrival host s) of every sample.
    """

    sp: list[tuple[float, float, float, float, int]] = field(default_factory=list)
    vel: list[tuple[float, float, float, float, float]] = field(default_factory=list)
    timesync: list[tuple[float, float, float]] = field(default_factory=list)
    vel_raw: list[tuple[float, float]] = field(default_factory=list)  # (vehicle s, arrival)
    system_time: list[tuple[float, float]] = field(default_factory=list)  # (arrival, boot)


def _wait(mav: mavutil.mavfile, pred: Callable[[], bool], timeout_s: float, what: str,
          on_msg: Callable[[object], None] | None = None) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = mav.recv_match(blocking=True, timeout=0.1)
        if msg is not None and on_msg is not None:
            on_msg(msg)
        if pred():
            return
    raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")


def _interval(mav: mavutil.mavfile, msg_id: int, hz: float) -> None:
    mav.mav.command_long_send(mav.target_system, mav.target_component,
                              mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                              msg_id, 1e6 / hz, 0, 0, 0, 0, 0)


def fly(url: str, seq: Sequence[Segment], *, boot_timeout_s: float = 120.0,
        log: Callable[[str], None] = print) -> Record:
    """Take off to 5 m in GUIDED at ``url`` (a pymavlink URL), fly ``seq``, land, return.

    Bounded: booting (heartbeat, EKF, arming) within ``boot_timeout_s``; the sequence
    itself takes its own duration; take-off within 30 s.
    """
    R = mavutil.mavlink
    mav = mavutil.mavlink_connection(url, source_system=245, source_component=190,
                                     autoreconnect=False)
    try:
        return _fly(mav, seq, boot_timeout_s, log)
    finally:
        with contextlib.suppress(Exception):
            mav.mav.command_long_send(mav.target_system, mav.target_component,
                                      R.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0)
        mav.close()


def _fly(mav: mavutil.mavfile, seq: Sequence[Segment], boot_timeout_s: float,
         log: Callable[[str], None]) -> Record:
    R = mavutil.mavlink
    rec = Record()
    state: dict[str, object] = {"alt": None, "armed": False, "mode": None, "ack": {}}
    t_start = [math.inf]
    ts_sent: dict[int, float] = {}

    def on_msg(msg: object) -> None:
        now = time.monotonic()
        kind = msg.get_type()  # type: ignore[attr-defined]
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:  # type: ignore[attr-defined]
            state["armed"] = bool(msg.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)  # type: ignore
            state["mode"] = msg.custom_mode  # type: ignore[attr-defined]
        elif kind == "COMMAND_ACK":
            state["ack"][msg.command] = msg.result  # type: ignore
        elif kind == "TIMESYNC" and msg.tc1 != 0:  # type: ignore[attr-defined]
            sent = ts_sent.pop(msg.ts1, None)  # type: ignore[attr-defined]
            if sent is not None:
                rtt = now - sent
                # the vehicle's clock (ns since boot) at the midpoint of the exchange
                rec.timesync.append((rtt, (sent + now) / 2.0, msg.tc1 * 1e-9))  # type: ignore
        elif kind == "SYSTEM_TIME":
            rec.system_time.append((now, msg.time_boot_ms * 1e-3))  # type: ignore
        elif kind == "LOCAL_POSITION_NED":
            state["alt"] = -msg.z  # type: ignore[attr-defined]
            rec.vel_raw.append((msg.time_boot_ms * 1e-3, now))  # type: ignore[attr-defined]
            if now >= t_start[0]:
                rec.vel.append((msg.time_boot_ms * 1e-3, now - t_start[0],  # type: ignore
                                msg.vy, msg.vx, -msg.vz))  # type: ignore[attr-defined]

    def send_timesync() -> None:
        stamp = time.monotonic_ns()
        ts_sent[stamp] = stamp * 1e-9
        mav.mav.timesync_send(0, stamp)

    end = time.monotonic() + boot_timeout_s
    # a GCS heartbeat first: `swarm vehicles` answers whoever spoke to it last (SITL's
    # TCP needs nothing, and a GCS heartbeat is harmless there)
    while mav.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5) is None:
        if time.monotonic() > end:
            raise TimeoutError(f"no heartbeat within {boot_timeout_s:g} s")
        mav.mav.heartbeat_send(R.MAV_TYPE_GCS, R.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    mav.target_component = 1
    log(f"heartbeat from system {mav.target_system}")
    _interval(mav, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, TELEMETRY_HZ)
    _interval(mav, R.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0)

    def command(cmd: int, *p: float, timeout_s: float = 3.0) -> int:
        state["ack"].pop(cmd, None)  # type: ignore[attr-defined]
        mav.mav.command_long_send(mav.target_system, 1, cmd, 0, *p, *([0.0] * (7 - len(p))))
        with contextlib.suppress(TimeoutError):
            _wait(mav, lambda: cmd in state["ack"], timeout_s, f"ack of {cmd}", on_msg)  # type: ignore
        return int(state["ack"].get(cmd, -1))  # type: ignore[attr-defined]

    end = time.monotonic() + boot_timeout_s
    while True:  # GUIDED and arming are refused until the EKF has a position
        ok = command(R.MAV_CMD_DO_SET_MODE, R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4) == 0 and \
            command(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        if ok:
            break
        if time.monotonic() > end:
            raise TimeoutError(f"not armable in GUIDED within {boot_timeout_s:g} s")
        drain_end = time.monotonic() + 1.0
        while time.monotonic() < drain_end:
            if (m := mav.recv_match(blocking=True, timeout=0.1)) is not None:
                on_msg(m)
        _interval(mav, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, TELEMETRY_HZ)
    log("armed in GUIDED")
    if command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, TAKEOFF_ALT_M) != 0:
        raise RuntimeError("take-off refused")
    _wait(mav, lambda: state["alt"] is not None and state["alt"] > TAKEOFF_ALT_M - 0.15,  # type: ignore
          30.0, "take-off to 5 m", on_msg)
    # settle the climb's tail and learn the clock mapping before the sequence starts
    settle_end = time.monotonic() + 3.0
    next_ts = 0.0
    while time.monotonic() < settle_end:
        if time.monotonic() >= next_ts:
            send_timesync()
            next_ts = time.monotonic() + 0.2
        mav.recv_match(blocking=True, timeout=0.02)
        while (m := mav.recv_match(blocking=False)) is not None:
            on_msg(m)
    log("at 5 m: flying the sequence")
    total = duration_s(seq)
    period = 1.0 / SETPOINT_HZ
    t0 = time.monotonic()
    t_start[0] = t0
    k = 0
    next_ts = t0
    while True:
        t_due = t0 + k * period
        now = time.monotonic()
        if now < t_due:
            # read until the next setpoint is due
            msg = mav.recv_match(blocking=True, timeout=t_due - now)
            if msg is not None:
                on_msg(msg)
            continue
        t_rel = now - t0
        if t_rel > total:
            break
        (e, n, u), seg = setpoint_at(seq, t_rel)
        mav.mav.set_position_target_local_ned_send(
            0, mav.target_system, 1, R.MAV_FRAME_LOCAL_NED, TYPE_MASK_VEL_YAW,
            0, 0, 0, n, e, -u, 0, 0, 0, 0.0, 0)
        rec.sp.append((time.monotonic() - t0, e, n, u, seg))
        if now >= next_ts:
            send_timesync()
            next_ts = now + 0.5
        k += 1
        if time.monotonic() > t0 + k * period + 0.2:  # fell behind: skip, do not burst
            k = int((time.monotonic() - t0) / period) + 1
        while (m := mav.recv_match(blocking=False)) is not None:
            on_msg(m)
    to_host = clock_map(rec)
    # vehicle time -> seconds from the sequence start on this host's clock
    rec.vel = [(to_host(tb) - t0, ta, e, n, u) for tb, ta, e, n, u in rec.vel]
    log(f"flown: {len(rec.sp)} setpoints, {len(rec.vel)} samples, "
        f"{len(rec.timesync)} TIMESYNC replies")
    return rec


def clock_map(rec: Record) -> Callable[[float], float]:
    """Vehicle time (s since boot) -> this host's monotonic time (s).

    With TIMESYNC replies: a straight line through the exchanges of the smallest round
    trips (SITL's simulated clock drifts against the host's by ~1e-4: a constant offset
    would be ~6 ms wrong after a minute). Without (``swarm vehicles`` does not answer
    TIMESYNC): the lower envelope of arrival − vehicle time, i.e. the fastest packet
    taken as instantaneous (loopback), again as a line.
    """
    if len(rec.timesync) >= 4:
        ts = np.array([(tc, r, host) for r, host, tc in rec.timesync])
        keep = ts[:, 1] <= np.percentile(ts[:, 1], 30)
        tc, host = ts[keep, 0], ts[keep, 2]
    else:
        if not rec.vel_raw:
            raise RuntimeError("no telemetry to place on the host clock")
        raw = np.array(rec.vel_raw)  # (vehicle s, arrival host s)
        # per 2 s window, the sample that arrived soonest after its stamp
        win = np.floor((raw[:, 0] - raw[0, 0]) / 2.0)
        tc_l, host_l = [], []
        for w in np.unique(win):
            m = win == w
            k = np.argmin(raw[m, 1] - raw[m, 0])
            tc_l.append(raw[m][k, 0])
            host_l.append(raw[m][k, 1])
        tc, host = np.array(tc_l), np.array(host_l)
    if len(tc) >= 2 and np.ptp(tc) > 1.0:
        b, a = np.polyfit(tc, host - tc, 1)
    else:
        b, a = 0.0, float(np.median(host - tc))
    return lambda t: float(t + a + b * t)


# ------------------------------------------------------------------ output


def latency_figures(rec: Record) -> dict[str, float]:
    """Telemetry latency (arrival − vehicle time) and TIMESYNC round trips, ms."""
    lat = sorted(ta - tv for tv, ta, *_ in rec.vel)
    rtt = sorted(r for r, *_ in rec.timesync)

    def q(xs: list[float], p: float) -> float:
        return xs[min(len(xs) - 1, int(p * len(xs)))] * 1e3 if xs else math.nan

    return {"latency_p50_ms": q(lat, 0.5), "latency_p95_ms": q(lat, 0.95),
            "latency_max_ms": q(lat, 1.0), "timesync_rtt_min_ms": q(rtt, 0.0),
            "timesync_rtt_p50_ms": q(rtt, 0.5)}


def _open(path: Path, mode: str) -> Any:
    """A text file, gzip-compressed when its name ends in .gz (the committed dataset)."""
    import gzip

    if path.suffix == ".gz":
        return gzip.open(path, mode + "t", encoding="utf-8", newline="")
    return path.open(mode, encoding="utf-8", newline="")


def write_csv(rec: Record, seq: Sequence[Segment], path: Path, *, source: str) -> None:
    """The dataset: one row per velocity sample, with the setpoint that was last sent.

    Columns: t_s (vehicle time from the sequence start), sp_t_s (when the setpoint in
    force was sent), sp_e/sp_n/sp_u (that setpoint, m/s ENU: the last one sent before
    t_s), v_e/v_n/v_u (measured, m/s ENU),
    lat_ms (arrival − vehicle time). Comment lines (#) say where it came from.
    """
    sp = rec.sp
    j = -1
    with _open(path, "w") as fh:
        fh.write(f"# {source}\n")
        fh.write(f"# segments: {json.dumps([(s.name, s.duration_s) for s in seq])}\n")
        fh.write(f"# latency: {json.dumps(latency_figures(rec))}\n")
        w = csv.writer(fh)
        w.writerow(["t_s", "sp_t_s", "sp_e", "sp_n", "sp_u", "v_e", "v_n", "v_u", "lat_ms"])
        for tv, ta, e, n, u in rec.vel:
            while j + 1 < len(sp) and sp[j + 1][0] <= tv:
                j += 1
            s = sp[j] if j >= 0 else (0.0, 0.0, 0.0, 0.0, 0)
            w.writerow([f"{tv:.4f}", f"{s[0]:.4f}", f"{s[1]:.3f}", f"{s[2]:.3f}", f"{s[3]:.3f}",
                        f"{e:.3f}", f"{n:.3f}", f"{u:.3f}", f"{(ta - tv) * 1e3:.1f}"])


@contextlib.contextmanager
def sitl(binary: str, *, instance: int, workdir: Path, defaults: str | None = None,
         home: str = "37.2296,-80.4139,600,0") -> Iterator[str]:
    """Run one ArduCopter SITL instance (its own cwd, --wipe); yield its TCP URL; stop it."""
    workdir.mkdir(parents=True, exist_ok=True)
    args = [binary, "--model", "+", "--speedup", "1", "-I", str(instance),
            "--sysid", "1", "--home", home, "--wipe"]
    if defaults:
        args += ["--defaults", defaults]
    log = (workdir / "sitl.log").open("wb")
    proc = subprocess.Popen(args, cwd=workdir, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        url = f"tcp:127.0.0.1:{5760 + 10 * instance}"
        end = time.monotonic() + 20.0
        import socket

        while True:  # the TCP port opens a moment after the start
            if proc.poll() is not None:
                raise RuntimeError(f"SITL exited with {proc.returncode}; see {workdir}/sitl.log")
            with socket.socket() as s:
                s.settimeout(0.5)
                if s.connect_ex(("127.0.0.1", 5760 + 10 * instance)) == 0:
                    break
            if time.monotonic() > end:
                raise TimeoutError("SITL's TCP port did not open within 20 s")
            time.sleep(0.2)
        yield url
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        log.close()


# ------------------------------------------------------------------ analysis


@dataclass(frozen=True)
class Response:
    """A recorded response: samples t_s (T,), the setpoint in force sp (T, 3) and when it
    was sent sp_t_s (T,), the velocity vel (T, 3) (ENU m/s), the segments (name, start_s,
    duration_s) and the telemetry latency per sample lat_ms (T,)."""

    t_s: np.ndarray
    sp_t_s: np.ndarray
    sp: np.ndarray
    vel: np.ndarray
    lat_ms: np.ndarray
    segments: tuple[tuple[str, float, float], ...]

    def setpoint_changes(self) -> tuple[np.ndarray, np.ndarray]:
        """(send times (K,), setpoints (K, 3)): every distinct setpoint, in order."""
        keep = np.r_[True, np.diff(self.sp_t_s) > 0]
        return self.sp_t_s[keep], self.sp[keep]


def _segments_with_starts(
    segs: Sequence[tuple[str, float]],
) -> tuple[tuple[str, float, float], ...]:
    out, t0 = [], 0.0
    for name, dur in segs:
        out.append((str(name), t0, float(dur)))
        t0 += float(dur)
    return tuple(out)


def load_csv(path: Path) -> Response:
    """Read a dataset written by :func:`write_csv`."""
    segs: list[tuple[str, float]] = []
    rows = []
    with _open(Path(path), "r") as fh:
        for line in fh:
            if line.startswith("# segments: "):
                segs = [tuple(x) for x in json.loads(line[len("# segments: "):])]
            elif not line.startswith("#") and line.strip() and not line.startswith("t_s"):
                rows.append(line)
    d = np.loadtxt(rows, delimiter=",", ndmin=2)
    return Response(d[:, 0], d[:, 1], d[:, 2:5], d[:, 5:8], d[:, 8],
                    _segments_with_starts(segs))


def record_response(rec: Record, seq: Sequence[Segment]) -> Response:
    """The :class:`Response` of a flight just flown (what :func:`write_csv` would write)."""
    sp = np.array([r[:4] for r in rec.sp])
    tv = np.array([r[0] for r in rec.vel])
    j = np.searchsorted(sp[:, 0], tv, side="right") - 1
    jj = np.maximum(j, 0)
    spv = np.where((j >= 0)[:, None], sp[jj, 1:4], 0.0)
    spt = np.where(j >= 0, sp[jj, 0], -math.inf)
    vel = np.array([r[2:5] for r in rec.vel])
    lat = np.array([(r[1] - r[0]) * 1e3 for r in rec.vel])
    return Response(tv, spt, spv, vel, lat,
                    _segments_with_starts([(s.name, s.duration_s) for s in seq]))


def replay(model: Any, resp: Response, *, dt_s: float = 0.01, lead_s: float = 1.0) -> np.ndarray:
    """The velocity (T, 3) a :mod:`swarm.sim` vehicle model gives for resp's setpoints.

    ``model`` is a ``[vehicle]`` config (anything :func:`swarm.sim.vehicle_model` takes).
    The model starts at rest ``lead_s`` before the first sample and gets, at each step,
    the last setpoint sent by then (the times the real vehicle got them), at dt_s.
    """
    from swarm import sim

    sp_t, sp = resp.setpoint_changes()
    veh = sim.vehicle_model(model, 1, 3)
    t = float(resp.t_s[0]) - lead_s
    t_end = float(resp.t_s[-1])
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    ts, vs = [t], [vel[0].copy()]
    zero = np.zeros((1, 3))
    while t < t_end:
        j = np.searchsorted(sp_t, t + 1e-9, side="right") - 1
        cmd = sp[j][None, :] if j >= 0 else zero
        pos, vel = veh.step(pos, vel, cmd, zero, t_s=t, dt_s=dt_s)
        t += dt_s
        ts.append(t)
        vs.append(vel[0].copy())
    ts_a, vs_a = np.array(ts), np.array(vs)
    return np.stack([np.interp(resp.t_s, ts_a, vs_a[:, k]) for k in range(3)], axis=1)


@dataclass(frozen=True)
class StepMetrics:
    """One step of the setpoint on one axis: times from the change to 10/50/90 % of it
    (s), overshoot (fraction of the step), largest |acceleration| (m/s²)."""

    t_change_s: float
    axis: int
    start_mps: float
    end_mps: float
    t10_s: float
    t50_s: float
    t90_s: float
    overshoot: float
    accel_max_mps2: float

    def label(self) -> str:
        return f"{'ENU'[self.axis]} {self.start_mps:+g} → {self.end_mps:+g}"


def _crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    k = int(np.argmax(y >= level))
    if y[k] < level:
        return math.nan
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * (t[k] - t[k - 1]))


def step_metrics(resp: Response, vel: np.ndarray | None = None, *, before_s: float = 1.0,
                 after_s: float = 2.5) -> list[StepMetrics]:
    """Every step in resp's setpoints (held ≥ before_s before and ≥ after_s after, a
    change ≥ 0.3 m/s on one axis), measured on ``vel`` (default: resp.vel)."""
    v = resp.vel if vel is None else vel
    sp_t, sp = resp.setpoint_changes()
    out = []
    for k in range(1, len(sp_t)):
        d = sp[k] - sp[k - 1]
        ax = int(np.argmax(np.abs(d)))
        if abs(d[ax]) < 0.3 or np.sum(np.abs(d) > 1e-6) != 1:
            continue
        t0 = sp_t[k]
        nxt = sp_t[k + 1:][np.any(np.abs(sp[k + 1:] - sp[k]) > 1e-6, axis=1)]
        hold_end = nxt[0] if nxt.size else resp.t_s[-1]
        if hold_end - t0 < after_s:
            continue
        before = sp[(sp_t > t0 - before_s) & (sp_t < t0)]
        if before.size and np.any(np.abs(before - sp[k - 1]) > 1e-6):
            continue
        m = (resp.t_s >= t0 - 0.1) & (resp.t_s < hold_end)
        tt = resp.t_s[m] - t0
        y = (v[m, ax] - sp[k - 1][ax]) / d[ax]
        acc = np.gradient(v[m, ax], resp.t_s[m])
        out.append(StepMetrics(float(t0), ax, float(sp[k - 1][ax]), float(sp[k][ax]),
                               _crossing(tt, y, 0.1), _crossing(tt, y, 0.5),
                               _crossing(tt, y, 0.9), float(max(0.0, y.max() - 1.0)),
                               float(np.abs(acc).max())))
    return out


@dataclass(frozen=True)
class FreqPoint:
    """Response to a sinusoidal setpoint: ω (rad/s), amplitude (m/s), gain |V/U|, phase
    (rad, negative: lagging) and the equivalent time lag −phase/ω (s)."""

    name: str
    omega_radps: float
    amplitude_mps: float
    gain: float
    phase_rad: float

    @property
    def lag_s(self) -> float:
        return -self.phase_rad / self.omega_radps


def freq_metrics(resp: Response, vel: np.ndarray | None = None) -> list[FreqPoint]:
    """Gain and phase of each sinusoidal segment ("sin …"/"cos … <period> s"), fitted by
    least squares at its frequency over the segment less its first period (transient)."""
    v = resp.vel if vel is None else vel
    out = []
    for name, t0, dur in resp.segments:
        parts = name.split()
        if parts[0] not in ("sin", "cos"):
            continue
        period = float(parts[-2])
        ax = "ENU".index(parts[1])
        amp = float(parts[2])
        w = 2.0 * math.pi / period
        skip = period if dur >= 2 * period else 0.25 * period
        m = (resp.t_s >= t0 + skip) & (resp.t_s < t0 + dur)
        tt = resp.t_s[m]
        basis = np.stack([np.sin(w * tt), np.cos(w * tt), np.ones_like(tt)], axis=1)
        cy = np.linalg.lstsq(basis, v[m, ax], rcond=None)[0]
        cu = np.linalg.lstsq(basis, resp.sp[m, ax], rcond=None)[0]
        h = complex(cy[0], cy[1]) / complex(cu[0], cu[1])
        out.append(FreqPoint(name, w, amp, abs(h), math.atan2(h.imag, h.real)))
    return out


def rms_error(resp: Response, vel: np.ndarray) -> float:
    """RMS over samples and the three axes of vel − resp.vel (m/s)."""
    return float(np.sqrt(np.mean((vel - resp.vel) ** 2)))


def table(resp: Response, model: Any) -> str:
    """README's table: SITL (resp) against ``model`` replayed on the same setpoints."""
    vel = replay(model, resp, dt_s=0.02)
    a_steps, b_steps = step_metrics(resp), step_metrics(resp, vel)
    groups: dict[str, list[tuple[StepMetrics, StepMetrics]]] = {}
    for a, b in zip(a_steps, b_steps, strict=True):
        size = abs(a.end_mps - a.start_mps)
        kind = "up/down" if a.axis == 2 else ("reversal" if a.start_mps * a.end_mps < 0 else
                                               "from/to hover")
        groups.setdefault(f"{size:g} m/s {kind}", []).append((a, b))

    def rng(xs: list[float], scale: float = 1.0, fmt: str = "{:.2f}") -> str:
        lo, hi = fmt.format(min(xs) * scale), fmt.format(max(xs) * scale)
        return lo if lo == hi else f"{lo}–{hi}"

    lines = ["| step (n) | 10 % SITL / model (s) | 50 % SITL / model (s) | "
             "90 % SITL / model (s) | overshoot SITL / model |", "|---|---|---|---|---|"]
    for name, pairs in sorted(groups.items(), key=lambda kv: (kv[0].endswith("up/down"),
                                                              float(kv[0].split()[0]))):
        cells = [f"{name} ({len(pairs)})"]
        for attr in ("t10_s", "t50_s", "t90_s"):
            cells.append(f"{rng([getattr(a, attr) for a, _ in pairs])} / "
                         f"{rng([getattr(b, attr) for _, b in pairs])}")
        cells.append(f"{rng([a.overshoot for a, _ in pairs], 100, '{:.0f}')} % / "
                     f"{rng([b.overshoot for _, b in pairs], 100, '{:.0f}')} %")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| sinusoid | ω (rad/s) | gain SITL / model | phase SITL / model | "
              "equivalent lag SITL / model (s) |", "|---|---|---|---|---|"]
    for fa, fb in zip(freq_metrics(resp), freq_metrics(resp, vel), strict=True):
        lines.append(f"| {fa.name} | {fa.omega_radps:.2f} | {fa.gain:.2f} / {fb.gain:.2f} | "
                     f"{math.degrees(fa.phase_rad):.0f}° / {math.degrees(fb.phase_rad):.0f}° | "
                     f"{fa.lag_s:.2f} / {fb.lag_s:.2f} |")
    lines.append("")
    lines.append(f"RMS velocity error over the flight: {rms_error(resp, vel):.3f} m/s")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="fly a sequence on SITL (or --url) and write the CSV")
    r.add_argument("--sitl", help="ArduCopter SITL binary (started here, instance --instance)")
    r.add_argument("--defaults", help="SITL defaults file (copter.parm)")
    r.add_argument("--instance", type=int, default=23)
    r.add_argument("--url", help="fly an already running vehicle at this pymavlink URL")
    r.add_argument("--sequence", choices=sorted(SEQUENCES), default="identify")
    r.add_argument("--out", required=True)
    r.add_argument("--workdir", default="/tmp/vel_response_sitl")
    tb = sub.add_parser("table", help="SITL dataset against the ArduCopter model: README table")
    tb.add_argument("data", help="a dataset CSV (.csv or .csv.gz)")
    tb.add_argument("--scenario", help="take [vehicle] from this scenario (default: the "
                    "ArduCopter model's calibrated defaults)")
    a = p.parse_args(argv)
    if a.cmd == "table":
        from swarm.config import VehicleConfig, load_scenario

        model = load_scenario(a.scenario).vehicle if a.scenario else VehicleConfig()
        print(table(load_csv(Path(a.data)), model))
        return 0

    def _stop(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)  # unwinds through sitl()'s finally: SITL stopped

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    seq = SEQUENCES[a.sequence]()
    if a.sitl:
        with sitl(a.sitl, instance=a.instance, workdir=Path(a.workdir),
                  defaults=a.defaults) as url:
            rec = fly(url, seq)
        source = f"ArduCopter SITL {Path(a.sitl).name} instance {a.instance}, copter.parm"
    else:
        rec = fly(a.url, seq)
        source = f"vehicle at {a.url}"
    write_csv(rec, seq, Path(a.out), source=f"{source}; sequence {a.sequence}")
    print(json.dumps(latency_figures(rec)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
