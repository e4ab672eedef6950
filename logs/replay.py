"""``swarm replay``: a recording back onto zenoh (paced), or re-run offline (``--verify``).

Paced replay republishes the raw channels (topics that are zenoh keys, typed and
schemaless alike; not the derived ``/foxglove/...`` channels) with the payload bytes as
recorded, in log_time order, sleeping so that message k goes out at
``(log_time_k − log_time_first) / speed`` after the first: the monitor and the recorder
see a replay as they see a live swarm. ``--start``/``--end`` cut the recording (seconds
from its first message), ``--topics GLOB`` (repeatable; fnmatch on the key) selects keys.

``--verify`` re-runs each agent's :class:`swarm.control.AgentController` (built exactly as
the daemon builds it, from :func:`swarm.plan.plan_for`) on that agent's recorded
inputs, one step per recorded control-step command (``cmd.src_t_ns != 0``; the daemon's
timer holds carry 0 and are skipped): the own position sample with ``t_ns ==
cmd.src_t_ns`` (``uwb``, or the ``state``'s ``scenario_pos_m``, and its ``local_vel_mps``
when ``cmd.own_vel`` is ``autopilot``), the neighbour poses named by ``cmd.nbr_seq``, the
yaw of the VehicleState named by ``cmd.state_seq`` (in recordings made before that
field, by the own id in ``nbr_seq``),
started = ``cmd.mode != "idle"``, the hold reason when ``cmd.mode == "hold"``, and the
leader's reference time from the first non-idle step (the daemon's rule). It reports the
largest deviation |u_replayed − u_recorded| (m/s, max norm over x, y) per agent. The
scenario comes from the recording's ``scenario.toml`` attachment, or ``--scenario``.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from logs._mcapio import McapFormatError, RawMessage, Recording, open_recording
from swarm import keys as _keys
from swarm import messages as _msgs
from swarm.process import catch_stop_signals

if TYPE_CHECKING:
    from swarm.config import Scenario

__all__ = [
    "AgentVerify",
    "VerifyReport",
    "iter_replay",
    "load_recorded_scenario",
    "main",
    "replay",
    "select_channels",
    "verify",
]


def select_channels(rec: Recording, globs: Sequence[str] | None = None) -> list[int]:
    """Channel ids of the raw (zenoh-key) channels, filtered by fnmatch ``globs``."""
    out = []
    for cid, ch in rec.channels.items():
        if ch.topic.startswith("/") or ch.metadata.get("fovswarm.derived"):
            continue  # derived Foxglove channels are not zenoh keys
        if globs and not any(fnmatch.fnmatchcase(ch.topic, g) for g in globs):
            continue
        out.append(cid)
    return sorted(out)


def iter_replay(rec: Recording, *, start_s: float | None = None, end_s: float | None = None,
                globs: Sequence[str] | None = None) -> Iterator[RawMessage]:
    """The raw messages to replay, in log_time order, within [start_s, end_s] of the start."""
    t0 = rec.start_ns
    lo = None if start_s is None else t0 + int(start_s * 1e9)
    hi = None if end_s is None else t0 + int(end_s * 1e9)
    return rec.messages(channel_ids=select_channels(rec, globs), start_ns=lo, end_ns=hi)


@dataclass
class ReplayStats:
    """Counts of a paced replay."""

    sent: int = 0
    per_key: dict[str, int] = field(default_factory=dict)
    duration_s: float = 0.0
    max_lag_s: float = 0.0


def replay(rec: Recording, put: Any, *, speed: float = 1.0, start_s: float | None = None,
           end_s: float | None = None, globs: Sequence[str] | None = None,
           stop: threading.Event | None = None) -> ReplayStats:
    """Publish the selected raw messages with ``put(key, payload)`` at the recorded pace.

    speed: time factor (2 = twice as fast; ``math.inf`` = as fast as possible).
    stop: set it to end early. Returns the counts.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    stop = stop or threading.Event()
    topics = {cid: ch.topic for cid, ch in rec.channels.items()}
    stats = ReplayStats()
    wall0: float | None = None
    log0 = 0
    for cid, _seq, log_ns, _pub, data in iter_replay(rec, start_s=start_s, end_s=end_s,
                                                     globs=globs):
        if stop.is_set():
            break
        now = time.monotonic()
        if wall0 is None:
            wall0, log0 = now, log_ns
        elif math.isfinite(speed):
            due = wall0 + (log_ns - log0) / 1e9 / speed
            if due > now:
                if stop.wait(due - now):
                    break
            else:
                stats.max_lag_s = max(stats.max_lag_s, now - due)
        key = topics[cid]
        put(key, data)
        stats.sent += 1
        stats.per_key[key] = stats.per_key.get(key, 0) + 1
    if wall0 is not None:
        stats.duration_s = time.monotonic() - wall0
    return stats


# ------------------------------------------------------------------------- verify
def load_recorded_scenario(rec: Recording, override: str | None = None) -> Scenario:
    """The scenario: ``override`` (name or path) or the recording's attachment.

    Raises ValueError when there is neither (naming the file) or it does not parse.
    """
    from swarm.config import load_scenario, parse_scenario

    if override:
        return load_scenario(override)
    for name, _media, data in rec.attachments:
        if name == "scenario.toml":
            try:
                text = data.decode("utf-8")
            except UnicodeDecodeError as err:
                raise ValueError(f"{rec.path}: scenario.toml attachment is not UTF-8 "
                                 f"({err})") from None
            return parse_scenario(text, source=f"{rec.path}:scenario.toml")
    raise ValueError(f"{rec.path}: no scenario.toml attachment (record with --scenario, "
                     "or pass --scenario)")


@dataclass
class AgentVerify:
    """Result of re-running one agent: steps compared and the largest deviation (m/s)."""

    agent: str
    steps: int = 0
    skipped: int = 0
    max_deviation_mps: float = 0.0
    worst_seq: int | None = None
    problems: list[str] = field(default_factory=list)


@dataclass
class VerifyReport:
    """Per-agent verification and the overall largest deviation."""

    agents: dict[str, AgentVerify]

    @property
    def max_deviation_mps(self) -> float:
        return max((a.max_deviation_mps for a in self.agents.values()), default=0.0)

    @property
    def steps(self) -> int:
        return sum(a.steps for a in self.agents.values())

    def as_dict(self) -> dict[str, Any]:
        return {
            "max_deviation_mps": self.max_deviation_mps,
            "steps": self.steps,
            "agents": {a.agent: {"steps": a.steps, "skipped": a.skipped,
                                 "max_deviation_mps": a.max_deviation_mps,
                                 "worst_seq": a.worst_seq, "problems": a.problems[:20]}
                       for a in self.agents.values()},
        }


def _decoded(rec: Recording) -> dict[tuple[str, str], list[Any]]:
    """Typed messages per (agent, kind), in log_time order (valid channels only)."""
    wanted: dict[int, tuple[str, str, type]] = {}
    for cid, ch in rec.channels.items():
        if ch.schema_id == 0 or ch.topic.startswith("/"):
            continue
        try:
            parts = _keys.parse_key(ch.topic)
        except _keys.KeyFormatError:
            continue
        cls = _keys.KINDS.get(parts.kind)
        if cls is not None and parts.agent is not None:
            wanted[cid] = (parts.agent, parts.kind, cls)
    out: dict[tuple[str, str], list[Any]] = {}
    for cid, _seq, _log, _pub, data in rec.messages(channel_ids=wanted):
        agent, kind, cls = wanted[cid]
        out.setdefault((agent, kind), []).append(_msgs.decode(cls, data))
    return out


def _recorded_inputs(
    cmd: Any, agent: str, data: Mapping[tuple[str, str], list[Any]],
    poses: dict[str, dict[int, Any]], *, state_yaw: Mapping[int, float | None],
    problems: list[str],
) -> tuple[dict[str, tuple[float, float]], dict[str, tuple[float, float]], float | None, bool]:
    """The neighbour positions and velocities (x, y by id) and the yaw that ``cmd``'s step
    read, looked up by the seqs it names; True when one is not in the recording (said in
    ``problems``). ``poses``: a per-neighbour seq table, filled as needed."""
    nbrs: dict[str, tuple[float, float]] = {}
    nbr_v: dict[str, tuple[float, float]] = {}
    yaw: float | None = None
    missing = False
    # recordings made before cmd.state_seq named that state by the own id in nbr_seq
    yaw_seq = cmd.state_seq if cmd.state_seq is not None else cmd.nbr_seq.get(agent)
    if yaw_seq is not None:
        yaw = state_yaw.get(yaw_seq)
        if yaw is None:
            missing = True
            problems.append(f"cmd seq {cmd.seq}: no state seq {yaw_seq} for yaw")
    for j, seq in cmd.nbr_seq.items():
        if j == agent:
            continue
        table = poses.get(j)
        if table is None:
            table = poses[j] = {m.seq: m for m in data.get((j, "pose"), [])}
        pose = table.get(seq)
        if pose is None:
            missing = True
            problems.append(f"cmd seq {cmd.seq}: pose {j} seq {seq} not recorded")
            continue
        nbrs[j] = (pose.pos_m[0], pose.pos_m[1])
        nbr_v[j] = (pose.vel_mps[0], pose.vel_mps[1])
    return nbrs, nbr_v, yaw, missing


def verify(rec: Recording, scenario: Scenario) -> VerifyReport:
    """Re-run every agent's controller on its recorded inputs (see the module docstring)."""
    from swarm.plan import controller_for, plan_for

    data = _decoded(rec)
    report = VerifyReport({})
    for agent in scenario.ids:
        cmds = [c for c in data.get((agent, "cmd"), []) if c.src_t_ns != 0]
        if not cmds:
            continue
        res = report.agents[agent] = AgentVerify(agent)
        uwb = {m.t_ns: m.pos_m for m in data.get((agent, "uwb"), [])}
        states = data.get((agent, "state"), [])
        state_pos = {(m.t_ns if m.pos_t_ns is None else m.pos_t_ns): m.scenario_pos_m
                     for m in states if m.scenario_pos_m is not None}
        state_vel = {(m.t_ns if m.pos_t_ns is None else m.pos_t_ns): m.local_vel_mps
                     for m in states if m.scenario_pos_m is not None}
        state_yaw = {m.seq: m.yaw_rad for m in states}
        poses: dict[str, dict[int, Any]] = {}
        agent_plan = plan_for(scenario, agent)
        ctrl = controller_for(agent_plan)
        t0_ns: int | None = None
        prev_seq = -1
        for cmd in cmds:
            if cmd.seq < prev_seq:  # the agent restarted: a new filter and a new start
                ctrl = controller_for(agent_plan)
                t0_ns = None
            prev_seq = cmd.seq
            own = uwb.get(cmd.src_t_ns)
            own_vel = None
            if own is None:
                own = state_pos.get(cmd.src_t_ns)
                if cmd.own_vel == "autopilot":
                    own_vel = state_vel.get(cmd.src_t_ns)
            if own is None:
                res.skipped += 1
                res.problems.append(f"cmd seq {cmd.seq}: no own sample with t_ns {cmd.src_t_ns}")
                continue
            nbrs, nbr_v, yaw, missing = _recorded_inputs(
                cmd, agent, data, poses, state_yaw=state_yaw, problems=res.problems)
            started = cmd.mode != "idle"
            if cmd.ref_t0_ns is not None:
                t0_ns = cmd.ref_t0_ns  # recorded (kept across a restart of the agent)
            elif started and t0_ns is None:
                t0_ns = cmd.src_t_ns  # recordings made before the field existed
            t_ref_s = (cmd.src_t_ns - t0_ns) / 1e9 if t0_ns is not None else 0.0
            result = ctrl.step(t_ns=cmd.src_t_ns, own_pos_m=(own[0], own[1]), neighbours_m=nbrs,
                               yaw_rad=yaw, started=started,
                               hold_reason=(cmd.reason if cmd.mode == "hold" else None),
                               t_ref_s=t_ref_s, neighbour_vel_mps=nbr_v,
                               own_vel_mps=None if own_vel is None else own_vel[:2])
            if missing:
                res.skipped += 1  # stepped (the filter must advance) but not comparable
                continue
            dev = max(abs(float(result.cmd_mps[0]) - cmd.vel_mps[0]),
                      abs(float(result.cmd_mps[1]) - cmd.vel_mps[1]))
            if result.mode != cmd.mode:
                res.problems.append(f"cmd seq {cmd.seq}: mode {result.mode} != recorded {cmd.mode}")
            res.steps += 1
            if dev > res.max_deviation_mps or res.worst_seq is None:
                res.max_deviation_mps = max(res.max_deviation_mps, dev)
                res.worst_seq = cmd.seq
    return report


# ------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    from swarm import bus as _bus

    p = argparse.ArgumentParser(prog="swarm replay", description=__doc__.split("\n")[0])
    p.add_argument("file", help="an MCAP recording (swarm record or swarm simulate --out)")
    p.add_argument("--speed", type=float, default=1.0, help="time factor (default 1; 0 = max)")
    p.add_argument("--start", type=float, default=None, metavar="S",
                   help="start at S seconds after the first message")
    p.add_argument("--end", type=float, default=None, metavar="S",
                   help="stop at S seconds after the first message")
    p.add_argument("--topics", action="append", default=[], metavar="GLOB",
                   help="only keys matching GLOB, e.g. 'swarm/*/uav1/*' (repeatable)")
    p.add_argument("--verify", action="store_true",
                   help="re-run the control law offline and report the deviation")
    p.add_argument("--scenario", default=None, help="scenario for --verify (default: attached)")
    p.add_argument("--tolerance", type=float, default=1e-9,
                   help="--verify fails (exit 1) above this deviation, m/s (default 1e-9)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    from logs.foxglove_live import add_foxglove_arguments

    add_foxglove_arguments(p, control=False)
    _bus.add_bus_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm replay FILE [--speed X] [--start S] [--end S] [--topics GLOB] [--verify]``."""

    from swarm import bus as _bus

    args = _parser().parse_args(argv)
    try:
        rec = open_recording(args.file)
    except (McapFormatError, OSError) as err:
        msg = err if isinstance(err, McapFormatError) else f"{args.file}: {err.strerror or err}"
        print(f"swarm replay: {msg}", file=sys.stderr)
        return 1
    with rec:
        if args.verify:
            try:
                scenario = load_recorded_scenario(rec, args.scenario)
                report = verify(rec, scenario)
            except (McapFormatError, ValueError) as err:
                print(f"swarm replay --verify: {err}", file=sys.stderr)
                return 1
            ok = report.steps > 0 and report.max_deviation_mps <= args.tolerance
            if args.json:
                print(json.dumps({**report.as_dict(), "ok": ok}))
            else:
                for a in report.agents.values():
                    print(f"{a.agent}: {a.steps} steps, max deviation {a.max_deviation_mps:.3g} m/s"
                          + (f", {a.skipped} skipped" if a.skipped else ""))
                print(f"verify: max deviation {report.max_deviation_mps:.3g} m/s over "
                      f"{report.steps} steps: {'OK' if ok else 'FAILED'}")
            return 0 if ok else 1
        speed = math.inf if args.speed == 0 else args.speed
        if not speed > 0:
            print("swarm replay: --speed must be > 0 (0 = as fast as possible)", file=sys.stderr)
            return 2
        if args.foxglove is not None:
            return _serve_foxglove(rec, args, speed)
        try:
            opts = _bus.options_from_args(args)
        except ValueError as err:
            print(f"swarm replay: {err}", file=sys.stderr)
            return 2
        stop = threading.Event()
        restore = catch_stop_signals(stop)
        try:
            with _bus.Bus.open(opts) as bus:
                print(f"ready: replaying {args.file} ({len(select_channels(rec, args.topics))} "
                      f"keys) at speed {args.speed:g}", flush=True)
                stats = replay(rec, bus.put_raw, speed=speed, start_s=args.start,
                               end_s=args.end, globs=args.topics, stop=stop)
        except (McapFormatError, _bus.BusError) as err:
            print(f"swarm replay: {err}", file=sys.stderr)
            return 1
        finally:
            restore()
        if args.json:
            print(json.dumps({"sent": stats.sent, "per_key": stats.per_key,
                              "duration_s": stats.duration_s, "max_lag_s": stats.max_lag_s}))
        else:
            print(f"swarm replay: sent {stats.sent} messages on {len(stats.per_key)} keys in "
                  f"{stats.duration_s:.1f} s (max lag {stats.max_lag_s * 1e3:.1f} ms)")
    return 0


def _serve_foxglove(rec: Recording, args: argparse.Namespace, speed: float) -> int:
    """``swarm replay FILE --foxglove [HOST:]PORT``: the recording to Foxglove (not zenoh),
    at its timing with Foxglove's playback controls, until SIGINT/SIGTERM."""

    from logs import foxglove_live

    try:
        endpoint = foxglove_live.check_foxglove_arguments(args)
        assert endpoint is not None
        try:
            scenario = load_recorded_scenario(rec, args.scenario)
        except ValueError:
            scenario = None  # no attachment: the scene shows UAVs and links only
        swarm = scenario.swarm if scenario is not None else _recorded_swarm(rec)
        live = foxglove_live.FoxgloveLive(
            swarm=swarm, scenario=scenario, host=endpoint[0], port=endpoint[1],
            backlog=args.foxglove_backlog, playback_range_ns=(rec.start_ns, rec.end_ns))
    except (ValueError, OSError) as err:
        print(f"swarm replay: {err}", file=sys.stderr)
        return 2 if isinstance(err, ValueError) else 1
    stop = threading.Event()
    restore = catch_stop_signals(stop)
    try:
        player = foxglove_live.RecordingPlayer(rec, live, select_channels(rec, args.topics),
                                               speed=foxglove_live.finite_speed(speed))
        thread = player.start()
        print(foxglove_live.ready_line(live, f"replaying {args.file}"), flush=True)
        stop.wait()
        player.stop.set()
        thread.join(5.0)
    finally:
        live.close()
        restore()
    print(f"swarm replay: {player.sent} messages replayed; {live.status_line()}", flush=True)
    return foxglove_live.exit_process(0, live)


def _recorded_swarm(rec: Recording) -> str:
    """The swarm id of the recording's keys (``swarm/<swarm>/...``), or ValueError."""
    for ch in rec.channels.values():
        try:
            return _keys.parse_key(ch.topic).swarm
        except _keys.KeyFormatError:
            continue
    raise ValueError(f"{rec.path}: no zenoh-key channel names the swarm")
