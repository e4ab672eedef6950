"""The per-UAV agent daemon: ``swarm agent --id ID --scenario S``.

One process per UAV. It turns its own position samples and its neighbours' poses into
velocity commands with the FOV control law (:class:`swarm.control.AgentController`), and
keeps itself safe when data goes missing.

Data flow (keys from :mod:`swarm.keys`; ``<me>`` is ``--id``)::

    swarm/<s>/<me>/uwb     Uwb           own raw position     (--position-source uwb)
    swarm/<s>/<me>/state   VehicleState  own bridge: yaw, and with --position-source mavlink
                                         the position (scenario_pos_m)
    swarm/<s>/<j>/pose     Pose          every other agent of the scenario (see below)
    swarm/<s>/ctl          Control       start / hold / resume / land / emergency_stop
      -> swarm/<s>/<me>/cmd     VelocityCmd   every step (and zero holds by timer)
      -> swarm/<s>/<me>/pose    Pose          every step (filtered position, velocity)
      -> swarm/<s>/<me>/status  AgentStatus   ~5 Hz
      -> swarm/<s>/<me>/alive   liveliness token while running

Structure: :class:`AgentCore` is the whole state machine and is pure (no zenoh, no clocks,
no threads): every event carries the receiver's monotonic arrival time ``mono_ns`` and
the wall-clock time ``wall_ns`` to stamp outgoing messages with. :func:`run_agent` is the
thin zenoh shell: one lock owns the core; an own sample, a state or a control is handled
in the zenoh callback that brought it (no thread hand-over on the uwb -> cmd path);
neighbour poses and watchers' commands are only timestamped, decoded and queued in
theirs, and applied, in arrival order, before the next event; a timer thread sends the
hold commands, status, the collision gate's subscriptions and the resume file.

Rules the core implements (documented here once; tests in tests/unit/test_daemon_logic.py):

- **One step per own sample.** Each own position sample (``Uwb.pos_m``, or
  ``VehicleState.scenario_pos_m`` with a new ``pos_t_ns``, which is then the sample's
  time) runs exactly one ``AgentController.step`` with the
  latest fresh neighbour poses, then a ``cmd`` (``src_t_ns`` = the sample's ``t_ns``,
  ``nbr_seq`` = seq of each neighbour pose used) and a ``pose`` (``src_t_ns`` likewise)
  are published, the ``cmd`` first. A sample whose ``t_ns`` is not newer than the last
  stepped one (replayed / reordered), whose ``agent`` field is not this agent, or whose
  position is implausible (``|x| > 1e5 m``) is dropped and counted as invalid on its key.
- **Neighbours.** The out-neighbours of the sensing graph are required; with collision
  avoidance enabled every other agent of the scenario is a collision candidate (the
  simplest correct choice: anybody may come within R_c), so the daemon subscribes the
  ``pose`` of all other agents then, and only of its out-neighbours otherwise.
- **Staleness** is measured on this process's monotonic clock from the *arrival* of a
  sample (UAV clocks differ; sender ``t_ns`` is for tracing only): a neighbour pose is
  stale when, at the arrival of the own sample being stepped, it arrived more than
  ``stale_s`` earlier. A stale or missing out-neighbour -> HOLD (reason names it);
  stale collision candidates are left out of the step (their old position is wrong).
  When fresh data returns the agent resumes by itself.
- **Own position stale.** When no own sample has arrived for ``stale_s`` (or none ever),
  the worker's timer publishes zero ``cmd``s at ``hold_rate_hz`` (10 Hz) so the bridge
  sees the hold; these timer commands carry ``src_t_ns = 0`` and an empty ``nbr_seq``
  (they are not control steps; ``replay --verify`` skips them).
- **Idle before start.** Until a ``start`` Control arrives *every* agent, leader and
  followers alike, is idle: the filter runs and poses are published (so neighbours have
  data at start), commands are zero with ``mode = "idle"``. ``mode == "idle"`` in a cmd
  means exactly "not started"; a hold reason that applies already is given in ``reason``.
- **Controls** addressed to this agent or to ``*``: ``start`` (once; later starts are
  ignored), ``hold`` and ``land`` latch a hold until ``resume`` (the bridge carries out
  the landing; the agent stops commanding), ``emergency_stop`` latches (status mode
  ``estop``) until an explicit ``resume``. ``resume`` clears hold, land and estop but not
  the start. Precedence of hold reasons: emergency_stop > ctl hold/land > own position >
  neighbours.
- **Leader reference time** is reconstructible from recorded data: the first own sample
  stepped after the ``start`` Control is the reference origin, ``t_ref_s = (t_ns −
  t0_ns) / 1e9`` with both from the samples' own clock. ``t0_ns`` is the ``src_t_ns`` of
  the agent's first ``cmd`` with ``mode != "idle"`` and ``src_t_ns != 0`` (after start a
  stepped cmd is never idle); it is also reported in the log line at start.
- **Own bridge.** Once this agent has seen its MAVLink bridge's liveliness token
  (``process_alive_key(s, me, "bridge")``), losing it holds the agent (reason ``own
  bridge gone``) until it returns: nothing carries its commands to the autopilot, which
  stops by its own timeout (ArduCopter's GUID_TIMEOUT, PX4's offboard loss), and the
  agents that sense it hold with it. An agent never given a bridge is not affected.
- **Start gate.** After ``start`` an agent begins tracking only once its yaw is within
  ``safety.yaw_tolerance_rad`` of the scenario's and every out-target is inside s̃ (at
  the sample being stepped); until then it holds with reason ``start gate: ...``
  naming what is off. The gate opens once and stays open (a link that breaks in
  flight is the barrier's to recover, not a reason to stop). The leader's reference
  origin is the first sample stepped with the gate open.
- **Yaw.** Sectors turn with the yaw in the latest own ``VehicleState`` that reports one
  (``yaw_rad`` not None), else with the scenario's. When a reported yaw was used, the
  step's ``cmd.nbr_seq`` also holds this agent's own id -> the seq of that VehicleState
  (compatible use of the field, so replay can rebuild the yaw). Status flags
  ``yaw_mismatch`` when it differs from the scenario's by more than
  ``safety.yaw_tolerance_rad``.
- **Bad input never kills the daemon.** The bus drops and counts payloads that fail
  validation (neighbour poses arrive raw and the worker decodes them, counting the same
  way); the core adds its own semantic drops; an exception while handling one
  event is logged (at most once a second) and counted on that event's key.
  ``AgentStatus.invalid`` is the sum per key.
- **Shutdown** (SIGINT/SIGTERM): a final zero ``cmd`` (reason ``shutdown``) and status,
  the liveliness token undeclared, the session closed, exit code 0.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import math
import os
import queue
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm import keys
from swarm.messages import (
    AgentStatus,
    Control,
    LinkStatus,
    MessageError,
    Pose,
    Uwb,
    VehicleState,
    VelocityCmd,
    decode,
)

__all__ = [
    "AgentCore",
    "CollisionGate",
    "CoreConfig",
    "ResumeFile",
    "StepOutput",
    "build_controller",
    "core_config",
    "gate_for",
    "main",
    "run_agent",
    "watchers_of",
]

log = logging.getLogger("swarm.agent")

#: Positions beyond this (m, any axis) are taken as garbage, not as a place to fly to.
PLAUSIBLE_POS_M = 1.0e5
#: Barrier energies in status are clamped to this (the wire needs finite numbers).
ENERGY_CLAMP = 1.0e12
#: Reason strings (stable: tests, monitor and replay read them).
REASON_ESTOP = "emergency_stop"
REASON_CTL_HOLD = "ctl hold"
REASON_CTL_LAND = "ctl land"
REASON_SHUTDOWN = "shutdown"


def _wrap_rad(a: float) -> float:
    """Angle wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class CoreConfig:
    """Everything :class:`AgentCore` needs besides the controller.

    out_targets: ids of the out-neighbours in the controller's out-edge order; sectors:
    the sector index of each out-edge (same order). collision_ids: other agents whose
    pose is used for collision avoidance (empty when collision is disabled);
    attraction_ids: targets of the optional attraction term (their pose is needed too).
    watchers: agents that sense this one (an edge watcher -> me) and whose ``cmd`` mode
    this agent follows: while one of them holds, is idle or is silent, this agent holds
    too (``safety.hold_with_watchers``; edges on a directed cycle excluded, see
    :func:`watchers_of`).
    """

    agent_id: str
    swarm: str
    role: str
    out_targets: tuple[str, ...]
    sectors: tuple[int, ...]
    collision_ids: tuple[str, ...]
    scenario_yaw_rad: float
    yaw_tolerance_rad: float
    attraction_ids: tuple[str, ...] = ()
    stale_s: float = 0.5
    position_source: str = "uwb"  # "uwb" | "mavlink"
    hold_rate_hz: float = 10.0
    status_hz: float = 5.0
    altitude_m: float = 0.0
    watchers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.position_source not in ("uwb", "mavlink"):
            raise ValueError(
                f"position_source must be 'uwb' or 'mavlink', got {self.position_source!r}"
            )
        for name in ("stale_s", "hold_rate_hz", "status_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if len(self.sectors) != len(self.out_targets):
            raise ValueError("sectors must give one sector index per out-target")

    @property
    def subscribed_ids(self) -> tuple[str, ...]:
        """Agents whose pose this agent subscribes: out-neighbours then collision candidates."""
        seen = dict.fromkeys(self.out_targets)
        seen.update(dict.fromkeys(self.attraction_ids))
        seen.update(dict.fromkeys(self.collision_ids))
        seen.pop(self.agent_id, None)
        return tuple(seen)


@dataclass(frozen=True)
class StepOutput:
    """What one control step publishes, in this order: cmd, then pose."""

    cmd: VelocityCmd
    pose: Pose


@dataclass
class _Nbr:
    pos_m: tuple[float, float]
    vel_mps: tuple[float, float]
    seq: int
    arrival_mono_ns: int


@dataclass
class _Watcher:
    mode: str
    arrival_mono_ns: int


@dataclass
class _Counters:
    cmd: int = 0
    pose: int = 0
    status: int = 0


@dataclass
class AgentCore:
    """The agent's state machine; pure and single-threaded (see the module docstring).

    ``controller`` is an :class:`swarm.control.AgentController` (or anything with its
    ``step`` signature). All times are integers in ns: ``mono_ns`` on this process's
    monotonic clock (arrival), ``wall_ns`` the epoch clock used to stamp messages, and
    sample ``t_ns`` on the sender's clock.
    """

    config: CoreConfig
    controller: Any
    started: bool = False
    start_t0_ns: int | None = None
    #: Reference origin of a previous run of this agent (its state file after a crash):
    #: taken at start instead of the first sample, so the leader keeps its phase.
    resume_t0_ns: int | None = None
    hold_ctl: str | None = None
    estop: bool = False
    yaw_rad: float = 0.0
    yaw_state_seq: int | None = None
    own_armed: bool | None = None  # from the own bridge's latest VehicleState
    invalid: dict[str, int] = field(default_factory=dict)
    _nbrs: dict[str, _Nbr] = field(default_factory=dict)
    _watch: dict[str, _Watcher] = field(default_factory=dict)
    _seq: _Counters = field(default_factory=_Counters)
    _last_t_ns: int | None = None
    _last_own_mono_ns: int | None = None
    _boot_mono_ns: int | None = None
    _next_hold_mono_ns: int = 0
    _next_status_mono_ns: int = 0
    _steps_since_status: int = 0
    _last_status_mono_ns: int | None = None
    _last_mode: str = "idle"
    _last_reason: str = ""
    _last_result: Any = None
    _last_z_m: float = 0.0
    #: the start gate (yaw within tolerance, every target inside s̃) has let it track
    _gate_open: bool = False
    #: own MAVLink bridge: None = never seen (a bench or test feed), else its liveliness
    bridge_alive: bool | None = None

    def __post_init__(self) -> None:
        self.yaw_rad = float(self.config.scenario_yaw_rad)
        self._last_z_m = float(self.config.altitude_m)
        self._stale_ns = round(self.config.stale_s * 1e9)
        self._hold_period_ns = round(1e9 / self.config.hold_rate_hz)
        self._status_period_ns = round(1e9 / self.config.status_hz)
        self._subscribed = frozenset(self.config.subscribed_ids)
        self._pose_keys = {
            keys.agent_key(self.config.swarm, j, "pose"): j for j in self.config.subscribed_ids
        }
        self._watch_keys = {
            keys.agent_key(self.config.swarm, w, "cmd"): w for w in self.config.watchers
        }

    # ----------------------------------------------------------------- bookkeeping

    def count_invalid(self, key: str, n: int = 1) -> None:
        """Count ``n`` dropped payloads on ``key`` (reported in AgentStatus.invalid)."""
        self.invalid[key] = self.invalid.get(key, 0) + n

    def boot(self, mono_ns: int) -> None:
        """Mark the start of the process (the own-stale timer runs from here)."""
        self._boot_mono_ns = mono_ns
        self._next_hold_mono_ns = mono_ns + self._stale_ns
        self._next_status_mono_ns = mono_ns
        self._last_status_mono_ns = mono_ns

    # ----------------------------------------------------------------- events

    def on_uwb(self, key: str, msg: Uwb, mono_ns: int, wall_ns: int) -> StepOutput | None:
        """An own ``Uwb`` sample arrived: step (``--position-source uwb``), else ignore."""
        if self.config.position_source != "uwb":
            return None
        if msg.agent != self.config.agent_id:
            self.count_invalid(key)
            log.debug("%s: Uwb.agent %r is not this agent", key, msg.agent)
            return None
        return self._own_sample(key, msg.pos_m, msg.t_ns, mono_ns, wall_ns)

    def on_state(
        self, key: str, msg: VehicleState, mono_ns: int, wall_ns: int
    ) -> StepOutput | None:
        """Own bridge's ``VehicleState``: take its yaw; with mavlink source also step."""
        if msg.agent != self.config.agent_id:
            self.count_invalid(key)
            return None
        self.own_armed = bool(msg.armed)
        if msg.yaw_rad is not None:
            self.yaw_rad = float(msg.yaw_rad)
            self.yaw_state_seq = int(msg.seq)
        if self.config.position_source == "mavlink" and msg.scenario_pos_m is not None:
            # The autopilot's own measurement time when the bridge gives it: a state
            # published again with the same position (the bridge's timer) is no new sample.
            t_ns = msg.t_ns if msg.pos_t_ns is None else msg.pos_t_ns
            if self._last_t_ns is not None and t_ns == self._last_t_ns:
                return None
            return self._own_sample(key, msg.scenario_pos_m, t_ns, mono_ns, wall_ns)
        return None

    def on_pose(self, key: str, msg: Pose, mono_ns: int) -> None:
        """A neighbour's ``Pose`` arrived: remember it with its arrival time."""
        sender = self._pose_keys.get(key)
        if sender != msg.agent:
            self.count_invalid(key)
            return
        x, y = float(msg.pos_m[0]), float(msg.pos_m[1])
        if abs(x) > PLAUSIBLE_POS_M or abs(y) > PLAUSIBLE_POS_M:
            self.count_invalid(key)
            return
        vx, vy = float(msg.vel_mps[0]), float(msg.vel_mps[1])
        self._nbrs[sender] = _Nbr((x, y), (vx, vy), int(msg.seq), mono_ns)

    def on_watcher_cmd(self, key: str, msg: VelocityCmd, mono_ns: int) -> None:
        """A watcher's ``VelocityCmd`` arrived: remember its mode and arrival time."""
        sender = self._watch_keys.get(key)
        if sender != msg.agent:
            self.count_invalid(key)
            return
        self._watch[sender] = _Watcher(str(msg.mode), mono_ns)

    def _watcher_problems(self, mono_ns: int) -> list[str]:
        out = []
        for w in self.config.watchers:
            last = self._watch.get(w)
            if last is None:
                out.append(f"in-neighbour {w} missing")
                continue
            age_ns = mono_ns - last.arrival_mono_ns
            if age_ns > self._stale_ns:
                out.append(f"in-neighbour {w} silent ({age_ns / 1e9:.2f} s)")
            elif last.mode != "track":
                out.append(f"in-neighbour {w} {'holding' if last.mode == 'hold' else last.mode}")
        return out

    def on_bridge_alive(self, alive: bool) -> None:
        """The own bridge's liveliness token appeared (True) or went (False)."""
        if self.bridge_alive and not alive:
            log.warning("own bridge gone: holding (its autopilot stops on its own timeout)")
        self.bridge_alive = bool(alive)

    def on_control(self, key: str, msg: Control, mono_ns: int) -> None:
        """A ground ``Control``; ignored unless addressed to this agent or ``*``."""
        if msg.target not in ("*", self.config.agent_id):
            return
        action = msg.action
        if action == "start":
            if not self.started:
                self.started = True
                log.info("start from %s", msg.issuer)
        elif action == "hold":
            self.hold_ctl = REASON_CTL_HOLD
        elif action == "land":
            self.hold_ctl = REASON_CTL_LAND
        elif action == "emergency_stop":
            if not self.estop:
                log.warning("emergency stop from %s (latched until resume)", msg.issuer)
            self.estop = True
        elif action == "resume":
            self.hold_ctl = None
            self.estop = False

    # ----------------------------------------------------------------- the step

    def _latched_reason(self) -> str | None:
        if self.estop:
            return REASON_ESTOP
        return self.hold_ctl

    def _own_sample(
        self, key: str, pos_m: Sequence[float], t_ns: int, mono_ns: int, wall_ns: int
    ) -> StepOutput | None:
        x, y, z = float(pos_m[0]), float(pos_m[1]), float(pos_m[2])
        if abs(x) > PLAUSIBLE_POS_M or abs(y) > PLAUSIBLE_POS_M or abs(z) > PLAUSIBLE_POS_M:
            self.count_invalid(key)
            return None
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            self.count_invalid(key)  # replayed or reordered: the filter needs time to advance
            return None
        cfg = self.config

        # Neighbours: fresh ones are used; a stale/missing out-neighbour means HOLD.
        nbr_m: dict[str, Any] = {}
        nbr_v: dict[str, Any] = {}
        nbr_seq: dict[str, int] = {}
        problems: list[str] = []
        for j in cfg.subscribed_ids:
            nb = self._nbrs.get(j)
            if nb is not None:
                age_ns = mono_ns - nb.arrival_mono_ns
                if age_ns <= self._stale_ns:
                    nbr_m[j] = nb.pos_m
                    nbr_v[j] = nb.vel_mps
                    nbr_seq[j] = nb.seq
                    continue
                if j in cfg.out_targets:
                    problems.append(f"neighbour {j} stale ({age_ns / 1e9:.2f} s)")
            elif j in cfg.out_targets:
                problems.append(f"neighbour {j} missing")
        if self.started:
            problems.extend(self._watcher_problems(mono_ns))
        if self.bridge_alive is False:
            # nothing carries the commands to the autopilot: say so, and let the agents
            # that sense this one hold with it (hold_with_watchers)
            problems.append("own bridge gone")
        reason = self._latched_reason()
        if reason is None and problems:
            reason = "; ".join(problems)
        if self.started and not self._gate_open and reason is None:
            gate = self.start_gate_problems((x, y), nbr_m)
            if gate:
                reason = "start gate: " + "; ".join(gate)
            else:
                self._gate_open = True
                log.info("start gate open: yaw within tolerance, every target inside s~")

        if self._gate_open and self.start_t0_ns is None:
            resume = self.resume_t0_ns
            # Only mid-flight: a disarmed vehicle means a new flight, with a new origin.
            if resume is not None and resume <= t_ns and self.own_armed:
                self.start_t0_ns = resume
                log.warning("reference origin t0_ns=%d kept from the previous run "
                            "(t_ref %.2f s)", resume, (t_ns - resume) / 1e9)
            else:
                self.start_t0_ns = t_ns
                log.info("reference origin t0_ns=%d (first own sample after start)", t_ns)
        t_ref_s = (t_ns - self.start_t0_ns) / 1e9 if self.start_t0_ns is not None else 0.0
        if self.yaw_state_seq is not None:
            nbr_seq[cfg.agent_id] = self.yaw_state_seq

        result = self.controller.step(
            t_ns=t_ns,
            own_pos_m=(x, y),
            neighbours_m=nbr_m,
            yaw_rad=self.yaw_rad,
            started=self.started,
            hold_reason=reason,
            t_ref_s=t_ref_s,
            neighbour_vel_mps=nbr_v,
        )
        self._last_t_ns = t_ns
        self._last_own_mono_ns = mono_ns
        self._next_hold_mono_ns = mono_ns + self._stale_ns
        self._last_z_m = z
        self._last_result = result
        self._steps_since_status += 1
        mode = str(result.mode)
        out_reason = str(result.reason)
        if mode == "idle" and reason:
            out_reason = f"{out_reason}; {reason}"  # say what would hold it once started
        self._last_mode, self._last_reason = mode, out_reason

        ux, uy = float(result.cmd_xy_mps[0]), float(result.cmd_xy_mps[1])
        cmd = VelocityCmd(
            agent=cfg.agent_id,
            t_ns=wall_ns,
            seq=self._seq.cmd,
            vel_mps=(ux, uy, 0.0),
            yaw_rate_radps=0.0,
            mode=mode,
            reason=out_reason,
            src_t_ns=t_ns,
            nbr_seq=nbr_seq,
            ref_t0_ns=self.start_t0_ns,
        )
        self._seq.cmd += 1
        fp, fv = result.filtered_xy_m, result.vel_est_xy_mps
        pose = Pose(
            agent=cfg.agent_id,
            t_ns=wall_ns,
            seq=self._seq.pose,
            pos_m=(float(fp[0]), float(fp[1]), z),
            vel_mps=(float(fv[0]), float(fv[1]), 0.0),
            src_t_ns=t_ns,
        )
        self._seq.pose += 1
        return StepOutput(cmd=cmd, pose=pose)

    # ----------------------------------------------------------------- timers

    def own_stale(self, mono_ns: int) -> bool:
        """True when no own sample has arrived within ``stale_s`` (or none at all)."""
        last = self._last_own_mono_ns
        return last is None or mono_ns - last > self._stale_ns

    def _own_stale_reason(self, mono_ns: int) -> str:
        if self._last_own_mono_ns is None:
            return "no own position"
        return f"own position stale ({(mono_ns - self._last_own_mono_ns) / 1e9:.2f} s)"

    def zero_cmd(self, wall_ns: int, reason: str) -> VelocityCmd:
        """A zero command that is not a control step (``src_t_ns = 0``)."""
        cmd = VelocityCmd(
            agent=self.config.agent_id,
            t_ns=wall_ns,
            seq=self._seq.cmd,
            vel_mps=(0.0, 0.0, 0.0),
            yaw_rate_radps=0.0,
            mode="hold" if self.started else "idle",
            reason=reason,
            src_t_ns=0,
            nbr_seq={},
        )
        self._seq.cmd += 1
        return cmd

    def tick(self, mono_ns: int, wall_ns: int) -> VelocityCmd | None:
        """Timer: a zero HOLD cmd at ``hold_rate_hz`` while the own position is stale."""
        if mono_ns < self._next_hold_mono_ns or not self.own_stale(mono_ns):
            return None
        self._next_hold_mono_ns = mono_ns + self._hold_period_ns
        reason = self._latched_reason() or self._own_stale_reason(mono_ns)
        cmd = self.zero_cmd(wall_ns, reason)
        self._last_mode, self._last_reason = cmd.mode, reason
        self._last_result = None  # links unknown without own position
        return cmd

    def final(
        self, mono_ns: int, wall_ns: int, bus_invalid: Mapping[str, int] | None = None
    ) -> tuple[VelocityCmd, AgentStatus]:
        """The last zero ``cmd`` (reason ``shutdown``) and ``status`` before the process exits."""
        cmd = self.zero_cmd(wall_ns, REASON_SHUTDOWN)
        self._last_mode, self._last_reason = cmd.mode, REASON_SHUTDOWN
        self._last_result = None
        return cmd, self.status(mono_ns, wall_ns, bus_invalid)

    def status_due(self, mono_ns: int) -> bool:
        return mono_ns >= self._next_status_mono_ns

    def next_deadline_ns(self, mono_ns: int, status_grace_ns: int = 0) -> int:
        """Monotonic time of the next timer event (hold cmd, or status ``status_grace_ns``
        after it is due)."""
        nxt = self._next_status_mono_ns + status_grace_ns
        if self.own_stale(mono_ns) or self._last_own_mono_ns is None:
            nxt = min(nxt, self._next_hold_mono_ns)
        else:
            nxt = min(nxt, self._last_own_mono_ns + self._stale_ns + 1)
        return nxt

    def yaw_mismatch(self) -> bool:
        d = abs(_wrap_rad(self.yaw_rad - self.config.scenario_yaw_rad))
        return d > self.config.yaw_tolerance_rad

    def start_gate_problems(
        self, own_pos_m: Sequence[float], nbr_m: Mapping[str, Sequence[float]]
    ) -> list[str]:
        """Why this agent may not begin tracking yet (empty: it may), at the own sample
        ``own_pos_m`` with the fresh neighbour positions ``nbr_m`` (ENU m).

        The barrier's guarantee starts from a configuration inside s̃ with the sectors
        where the scenario put them: a yaw off by more than the tolerance (a copter put
        down facing elsewhere, still turning to its heading) or a target outside s̃
        would start it from outside that set, where the clamped gradient saturates the
        command.
        """
        out = []
        if self.yaw_mismatch():
            off = math.degrees(_wrap_rad(self.yaw_rad - self.config.scenario_yaw_rad))
            out.append(f"yaw {off:+.0f} deg off the scenario's "
                       f"(tolerance {math.degrees(self.config.yaw_tolerance_rad):.0f} deg)")
        margins = self.controller.edge_margins_m(own_pos_m, nbr_m, self.yaw_rad)
        for target, m in zip(self.config.out_targets, margins, strict=True):
            if m is not None and min(m) < 0.0:  # no position at all holds anyway
                out.append(f"{target} outside s~ (margin {min(m):.2f} m)")
        return out

    def status(
        self, mono_ns: int, wall_ns: int, bus_invalid: Mapping[str, int] | None = None
    ) -> AgentStatus:
        """The ``AgentStatus`` now; resets the loop-rate window."""
        self._next_status_mono_ns = mono_ns + self._status_period_ns
        last = self._last_status_mono_ns
        elapsed_ns = 0 if last is None else mono_ns - last
        loop_hz = self._steps_since_status * 1e9 / elapsed_ns if elapsed_ns > 0 else 0.0
        self._steps_since_status = 0
        self._last_status_mono_ns = mono_ns
        invalid = dict(self.invalid)
        for k, v in (bus_invalid or {}).items():
            invalid[k] = invalid.get(k, 0) + int(v)
        mode = "estop" if self.estop else self._last_mode
        msg = AgentStatus(
            agent=self.config.agent_id,
            t_ns=wall_ns,
            seq=self._seq.status,
            mode=mode,
            hold_reason=self._last_reason if mode != "track" else "",
            links=self._links(),
            loop_hz=loop_hz,
            invalid=invalid,
            yaw_rad=self.yaw_rad,
            yaw_mismatch=self.yaw_mismatch(),
        )
        self._seq.status += 1
        return msg

    def _links(self) -> tuple[LinkStatus, ...]:
        res = self._last_result
        if res is None:
            return ()
        out = []
        for k, target in enumerate(self.config.out_targets):
            margins = [float(v) for v in res.margins_m[k]]
            if not all(math.isfinite(v) for v in margins):
                continue  # no data for this link in the last step
            energy = float(res.energy[k])
            energy = ENERGY_CLAMP if not math.isfinite(energy) else min(energy, ENERGY_CLAMP)
            out.append(
                LinkStatus(
                    target=target,
                    sector=int(self.config.sectors[k]),
                    margins_m=(margins[0], margins[1], margins[2], margins[3]),
                    inside_sector=bool(res.inside_sector[k]),
                    inside_approx=bool(res.inside_s_tilde[k]),
                    in_collision=bool(res.in_collision[k]),
                    energy=energy,
                )
            )
        return tuple(out)

    def handle(
        self, kind: str, key: str, msg: Any, mono_ns: int, wall_ns: int
    ) -> StepOutput | None:
        """Dispatch one bus event by the subscription ``kind`` it came from."""
        if kind == "uwb":
            return self.on_uwb(key, msg, mono_ns, wall_ns)
        if kind == "state":
            return self.on_state(key, msg, mono_ns, wall_ns)
        if kind == "pose":
            self.on_pose(key, msg, mono_ns)
            return None
        if kind == "ctl":
            self.on_control(key, msg, mono_ns)
            return None
        if kind == "watch":
            self.on_watcher_cmd(key, msg, mono_ns)
            return None
        if kind == "bridge":
            self.on_bridge_alive(bool(msg))
            return None
        raise ValueError(f"unknown event kind {kind!r}")


# --------------------------------------------------------------------- construction


def build_controller(scenario: Any, agent_id: str) -> Any:
    """The :class:`swarm.control.AgentController` of ``agent_id`` in ``scenario``: that
    of its :func:`swarm.plan.plan_for` (the one derivation, shared with the simulator and
    ``swarm replay --verify``)."""
    from swarm import plan

    return plan.controller_for(plan.plan_for(scenario, agent_id))


def core_config(
    scenario: Any,
    agent_id: str,
    *,
    position_source: str = "uwb",
    stale_s: float | None = None,
    status_hz: float = 5.0,
) -> CoreConfig:
    """The :class:`CoreConfig` of ``agent_id`` in ``scenario`` (stale_s None: the
    scenario's), from its :func:`swarm.plan.plan_for`."""
    from swarm import plan

    p = plan.plan_for(scenario, agent_id)
    return CoreConfig(
        agent_id=p.agent_id,
        swarm=p.swarm,
        role=p.role,
        out_targets=p.out_targets,
        sectors=p.sectors,
        collision_ids=p.collision_ids,
        scenario_yaw_rad=p.yaw_rad,
        attraction_ids=p.attraction_ids,
        yaw_tolerance_rad=p.yaw_tolerance_rad,
        stale_s=p.stale_s if stale_s is None else stale_s,
        position_source=position_source,
        status_hz=status_hz,
        altitude_m=p.altitude_m,
        watchers=p.watchers,
    )


def watchers_of(scenario: Any, agent_id: str) -> tuple[str, ...]:
    """Agents with an edge to ``agent_id`` whose holds it follows, in edge order (edges on
    a directed cycle left out): :func:`swarm.plan.watchers_of`."""
    from swarm import plan

    return plan.watchers_of(scenario, agent_id)


class CollisionGate:
    """Which collision candidates' ``pose`` the agent needs now; pure (times passed in).

    The collision term is exactly zero for a candidate at d >= R_c, so leaving out the
    pose of one that cannot get within R_c changes no command (the controller skips
    those; replay rebuilds each step from ``nbr_seq``). The coarse positions that decide
    it come from the candidates' ``VehicleState.scenario_pos_m`` (their bridges publish
    it at 10 Hz, 5x fewer samples than the 50 Hz poses). A candidate is *far* when its
    latest state is at most ``max_age_ns`` old and, on it, the distance to this agent's
    own latest raw position exceeds ``enter_m``; it stays far until that distance falls
    to ``enter_m`` or below (then it is needed again at once), and once near it becomes
    far again only beyond ``leave_m`` (hysteresis, fewer re-subscriptions). Without a fresh state or
    a position (none yet, too old, ``scenario_pos_m`` None) a candidate is needed: the
    gate only ever removes candidates it knows to be far.

    :func:`gate_for` sizes ``enter_m`` so that a candidate seen just outside it on a state
    ``max_age_ns`` old cannot reach R_c before its first pose arrives after subscribing.
    """

    def __init__(self, candidates: Sequence[str], *, enter_m: float, leave_m: float,
                 max_age_ns: int) -> None:
        if not (0 < enter_m <= leave_m) or max_age_ns <= 0:
            raise ValueError(f"CollisionGate: need 0 < enter_m <= leave_m and max_age_ns > 0, "
                             f"got {enter_m}, {leave_m}, {max_age_ns}")
        self.candidates = tuple(candidates)
        self.enter_m = float(enter_m)
        self.leave_m = float(leave_m)
        self.max_age_ns = int(max_age_ns)
        self._pos: dict[str, tuple[float, float, int]] = {}
        self._far: set[str] = set()
        self._near: set[str] = set()  # judged within enter_m, until beyond leave_m
        self._own: tuple[float, float] | None = None

    def on_own(self, pos_m: Sequence[float]) -> None:
        """This agent's latest raw position (x, y ENU m)."""
        self._own = (float(pos_m[0]), float(pos_m[1]))

    def on_state(self, agent: str, pos_m: Sequence[float] | None, mono_ns: int) -> None:
        """A candidate's ``VehicleState`` arrived at ``mono_ns`` (its scenario_pos_m)."""
        if agent not in self.candidates:
            return
        if pos_m is None or not (math.isfinite(pos_m[0]) and math.isfinite(pos_m[1])):
            self._pos.pop(agent, None)
            return
        self._pos[agent] = (float(pos_m[0]), float(pos_m[1]), int(mono_ns))

    def needed(self, mono_ns: int) -> frozenset[str]:
        """The candidates whose pose is needed at ``mono_ns`` (updates the far set)."""
        own = self._own
        for j in self.candidates:
            p = self._pos.get(j)
            if own is None or p is None or mono_ns - p[2] > self.max_age_ns:
                self._far.discard(j)  # unknown: needed, and judged afresh on new data
                self._near.discard(j)
                continue
            d = math.hypot(p[0] - own[0], p[1] - own[1])
            if d <= self.enter_m:
                self._far.discard(j)
                self._near.add(j)
            elif j not in self._near or d > self.leave_m:
                self._near.discard(j)
                self._far.add(j)
        return frozenset(j for j in self.candidates if j not in self._far)


def gate_for(scenario: Any, candidates: Sequence[str], stale_s: float) -> CollisionGate:
    """The :class:`CollisionGate` of ``scenario`` for the given candidates, sized by
    :meth:`swarm.plan.GateSpec.sizing` (states count while at most ``0.6 * stale_s``
    old; enter = R_c + the distance two agents can close in that time; leave = enter +
    1 m)."""
    from swarm import plan

    size = plan.gate_spec(scenario).sizing(stale_s)
    return CollisionGate(candidates, enter_m=size.enter_m, leave_m=size.leave_m,
                         max_age_ns=size.max_age_ns)


# --------------------------------------------------------------------- the zenoh shell

#: How late the timer thread lets the status be before it sends it itself, ns: while
#: own samples arrive (50 Hz) the step after the due time sends it.
STATUS_GRACE_NS = 50_000_000

#: How often the worker re-decides which candidates' poses it subscribes, ns.
GATE_PERIOD_NS = 50_000_000


class _RateLimitedLog:
    """Log at most once a second per key (bad input must not flood the log)."""

    def __init__(self) -> None:
        self._last: dict[str, float] = {}

    def warning(self, key: str, text: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= 1.0:
            self._last[key] = now
            log.warning(text, *args)


#: A resume file older than this (s, wall) is a previous flight's, not a crash's.
RESUME_WINDOW_S = 60.0
#: How often a started agent refreshes its resume file (ns, monotonic).
RESUME_PERIOD_NS = 1_000_000_000


def default_state_dir() -> Path:
    """``$XDG_RUNTIME_DIR/fovswarm``, else ``<tmp>/fovswarm-<uid>``: cleared at reboot, as a
    crash-resume record should be."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return Path(runtime) / "fovswarm"
    return Path(tempfile.gettempdir()) / f"fovswarm-{os.getuid()}"


class ResumeFile:
    """The agent's crash-resume record, ``<dir>/<swarm>-<agent>.json``.

    Holds the leader reference's origin (``ref_t0_ns``, own sample clock) and the wall time
    of its last refresh. A started agent refreshes it every second; a clean stop removes
    it. A restarted agent whose file is younger than :data:`RESUME_WINDOW_S`, and whose
    vehicle is armed at ``start``, keeps that origin: the leader continues its profile's
    phase instead of starting it again from t = 0 (for the cosine: its 1 m/s peak) in the
    middle of a flight. Any problem with the file is logged and the file ignored.
    """

    def __init__(self, directory: Path, swarm: str, agent: str) -> None:
        self.path = Path(directory) / f"{swarm}-{agent}.json"
        self.swarm, self.agent = swarm, agent

    def load(self, wall_ns: int, window_s: float = RESUME_WINDOW_S) -> int | None:
        """The ``ref_t0_ns`` of a crashed run of this agent, or None."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.warning("resume file %s unreadable (%s): ignored", self.path, exc)
            return None
        try:
            data = json.loads(raw)
            t0, updated = data["ref_t0_ns"], data["updated_ns"]
            if data.get("swarm") != self.swarm or data.get("agent") != self.agent:
                raise ValueError(f"it is {data.get('swarm')!r}/{data.get('agent')!r}'s")
            if not (isinstance(t0, int) and isinstance(updated, int)) or isinstance(t0, bool):
                raise ValueError("ref_t0_ns and updated_ns must be integers")
        except (ValueError, KeyError, TypeError) as exc:
            log.warning("resume file %s invalid (%s): ignored", self.path, exc)
            return None
        age_s = (wall_ns - updated) / 1e9
        if not 0.0 <= age_s <= window_s:
            log.info("resume file %s is %.0f s old: a previous flight's, ignored", self.path, age_s)
            return None
        log.warning("resume file %s: a crashed run %.1f s ago, reference origin %d",
                    self.path, age_s, t0)
        return t0

    def save(self, ref_t0_ns: int, wall_ns: int) -> None:
        """Write atomically (a crash mid-write leaves the old file or none)."""
        data = {"swarm": self.swarm, "agent": self.agent, "ref_t0_ns": int(ref_t0_ns),
                "updated_ns": int(wall_ns)}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, self.path)

    def remove(self) -> None:
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def run_agent(
    scenario: Any,
    agent_id: str,
    bus_options: Any,
    *,
    position_source: str = "uwb",
    stale_s: float | None = None,
    status_hz: float = 5.0,
    stop: threading.Event | None = None,
    ready: Any = None,
    state_dir: Path | None = None,
) -> int:
    """Run the agent until ``stop`` is set; returns the exit code (0 on a clean stop).

    Opens the bus, subscribes (own uwb/state, the neighbours' pose, ctl), declares the
    liveliness token, calls ``ready()`` and runs the worker thread. On stop: a final zero
    cmd and status, the token dropped, the session closed. ``state_dir``: where the
    :class:`ResumeFile` lives (None: no resume across restarts).
    """
    from swarm import bus as busmod

    cfg = core_config(
        scenario, agent_id, position_source=position_source, stale_s=stale_s, status_hz=status_hz
    )
    core = AgentCore(config=cfg, controller=build_controller(scenario, agent_id))
    resume = ResumeFile(state_dir, cfg.swarm, agent_id) if state_dir is not None else None
    if resume is not None:
        core.resume_t0_ns = resume.load(time.time_ns())
    next_resume_ns = [0]
    errors = _RateLimitedLog()
    stop = stop or threading.Event()
    # Neighbour poses (and watchers' commands) only matter at the next own sample, so
    # their callbacks take no lock and wake nobody: they go to ``poses``, and before each
    # event and timer the lock holder applies those that arrived no later than it, so the
    # order of arrival is kept.
    poses: queue.SimpleQueue[Any] = queue.SimpleQueue()
    pending: collections.deque[Any] = collections.deque()
    sw = cfg.swarm
    mono = time.monotonic_ns

    # One lock owns the core. Events that need a reaction (own samples, state, controls)
    # are handled at once in the zenoh callback that brought them: a hand-over to another
    # thread cost a wake-up on the uwb -> cmd path (its p99, on two loaded cores).
    lock = threading.Lock()
    closed = [False]  # after the final command nothing more is published
    # Own samples and states are dropped until the zenoh links have settled (see
    # Bus.wait_settled below): the first cmd and pose must not fall into the gap.
    # Controls count from the start (a ``start`` must not be lost), and so do states
    # when they are not the position source (they publish nothing; armed and yaw count).
    live = [False]
    early_kinds = ("ctl", "bridge") if position_source == "mavlink" else ("ctl", "state", "bridge")

    def handle(kind: str, key: str, msg: Any, arrival_ns: int) -> None:
        """One event, with the lock held."""
        apply_poses(arrival_ns)
        if gate is not None:
            if kind == "uwb" and position_source == "uwb":
                gate.on_own(msg.pos_m)
            elif kind == "state" and position_source == "mavlink" and (
                    msg.scenario_pos_m is not None):
                gate.on_own(msg.scenario_pos_m)
        try:
            out = core.handle(kind, key, msg, arrival_ns, time.time_ns())
            if out is not None:
                pub_cmd.put(out.cmd)  # the command first: it is what is waited on
                pub_pose.put(out.pose)
                # The status goes out right after a step, in the quiet time before the next
                # sample, not from the timer thread when a sample may be waiting for the lock.
                if core.status_due(arrival_ns):
                    publish_status()
        except Exception as exc:
            core.count_invalid(key)
            errors.warning(key, "%s: dropped an event that failed: %r", key, exc)

    def enqueue(kind: str) -> Any:
        def cb(key: str, msg: Any) -> None:
            arrival_ns = mono()
            with lock:
                if not closed[0] and (live[0] or kind in early_kinds):
                    handle(kind, key, msg, arrival_ns)

        return cb

    # Neighbour poses come raw: their zenoh callback timestamps and decodes them and hands
    # them over; the lock holder applies them (in arrival order, invalid ones counted on
    # their key).
    pose_keys = frozenset(keys.agent_key(sw, j, "pose") for j in cfg.subscribed_ids)
    # The watchers' commands (their mode: see CoreConfig.watchers) take the same path.
    watch_keys = frozenset(keys.agent_key(sw, w, "cmd") for w in cfg.watchers)
    # Collision candidates that are not out-neighbours or attraction targets are gated
    # by distance (CollisionGate): with 16 UAVs in a grid most of them are far, and their
    # 50 Hz poses were 15 of every 16 samples an agent received.
    gated_ids = [j for j in cfg.collision_ids
                 if j not in cfg.out_targets and j not in cfg.attraction_ids]
    gate = gate_for(scenario, gated_ids, cfg.stale_s) if gated_ids else None
    gate_q: queue.SimpleQueue[Any] = queue.SimpleQueue()
    next_gate = [0]

    def enqueue_pose(key: str, payload: bytes) -> None:
        # decoded here, on the subscriber's thread: off the lock and the uwb -> cmd path
        arrival_ns = mono()
        if key in pose_keys:
            cls: type[Any] = Pose
        elif key in watch_keys:
            cls = VelocityCmd
        else:
            return
        try:
            poses.put((key, decode(cls, payload), arrival_ns))
        except MessageError as exc:  # counted by the lock holder, in arrival order
            poses.put((key, exc, arrival_ns))

    def apply_poses(upto_ns: int) -> None:
        while True:
            try:
                pending.append(poses.get_nowait())
            except queue.Empty:
                break
        while pending and pending[0][2] <= upto_ns:
            key, msg, arrival_ns = pending.popleft()
            is_pose = key in pose_keys
            what = "pose" if is_pose else "cmd"
            if isinstance(msg, MessageError):  # counted on its key, as the bus counts others
                core.count_invalid(key)
                errors.warning(key, "%s: invalid %s dropped: %s", key, what, msg)
                continue
            try:
                if is_pose:
                    core.on_pose(key, msg, arrival_ns)
                else:
                    core.on_watcher_cmd(key, msg, arrival_ns)
            except Exception as exc:
                core.count_invalid(key)
                errors.warning(key, "%s: dropped a %s that failed: %r", key, what, exc)

    timer_stop = threading.Event()
    core.boot(mono())
    with busmod.Bus.open(bus_options) as bus:
        # cmd and pose are reliable (the bridge and replay must get every one) and express
        # (sent at once, not batched: small messages at 50 Hz where latency matters);
        # status is latest-wins and may drop under congestion.
        pub_cmd = bus.publisher(keys.agent_key(sw, agent_id, "cmd"), reliable=True, express=True)
        pub_pose = bus.publisher(
            keys.agent_key(sw, agent_id, "pose"), reliable=True, express=True
        )
        pub_status = bus.publisher(keys.agent_key(sw, agent_id, "status"), reliable=False)
        own_state_key = keys.agent_key(sw, agent_id, "state")
        on_own_state = enqueue("state")
        subs = [bus.subscribe(keys.ctl_key(sw), Control, enqueue("ctl"))]
        if gate is None:
            subs.append(bus.subscribe(own_state_key, VehicleState, on_own_state))
        else:
            state_agents = {keys.agent_key(sw, j, "state"): j for j in gate.candidates}

            def on_any_state(key: str, msg: VehicleState) -> None:
                if key == own_state_key:
                    on_own_state(key, msg)
                elif key in state_agents:  # gating data only: no wake-up
                    gate_q.put((state_agents[key], msg.scenario_pos_m, mono()))

            subs.append(bus.subscribe(keys.kind_glob(sw, "state"), VehicleState, on_any_state))
        if position_source == "uwb":
            subs.append(bus.subscribe(keys.agent_key(sw, agent_id, "uwb"), Uwb, enqueue("uwb")))
        subs.append(bus.subscribe_liveliness(keys.process_alive_key(sw, agent_id, "bridge"),
                                             enqueue("bridge")))
        # poses of the out-neighbours (and attraction targets) always; of the collision
        # candidates while the gate says they may come within R_c
        fixed = [j for j in cfg.subscribed_ids if gate is None or j not in gate.candidates]
        for j in fixed:
            subs.append(bus.subscribe_raw(keys.agent_key(sw, j, "pose"), enqueue_pose))
        for w in cfg.watchers:
            subs.append(bus.subscribe_raw(keys.agent_key(sw, w, "cmd"), enqueue_pose))
        gated: dict[str, Any] = {}

        def regate(now_ns: int) -> None:
            """Follow the collision gate: call without the lock (zenoh's (un)declare may
            wait for a running callback, which may be waiting for the lock)."""
            assert gate is not None
            with lock:
                while True:
                    try:
                        j, pos_m, t_ns = gate_q.get_nowait()
                    except queue.Empty:
                        break
                    gate.on_state(j, pos_m, t_ns)
                needed = gate.needed(now_ns)
            for j in needed - gated.keys():
                gated[j] = bus.subscribe_raw(keys.agent_key(sw, j, "pose"), enqueue_pose)
            for j in gated.keys() - needed:
                _undeclare(gated.pop(j))

        if gate is not None:
            regate(mono())
        # The first pose and cmd of a (re)started agent must not fall into the gap while
        # gossip moves its routes from a brokering peer to direct links.
        if not bus.wait_settled(quiet_s=0.3, timeout_s=3.0):
            log.warning("zenoh links still changing after 3 s; publishing anyway")
        with lock:
            live[0] = True
        token = bus.liveliness_token(keys.alive_key(sw, agent_id))

        def publish_status() -> None:
            pub_status.put(core.status(mono(), time.time_ns(), bus.invalid_counts()))

        def timers(now: int) -> int:
            """The timer events due at ``now`` (lock held); returns the next deadline."""
            apply_poses(now)
            try:
                cmd = core.tick(now, time.time_ns())
                if cmd is not None:
                    pub_cmd.put(cmd)
                # steps publish the status (see handle); without steps, the timer does
                if core.status_due(now - STATUS_GRACE_NS):
                    publish_status()
            except Exception as exc:
                errors.warning("timer", "timer step failed: %r", exc)
            nxt = core.next_deadline_ns(now, STATUS_GRACE_NS)
            if gate is not None:
                nxt = min(nxt, next_gate[0])
            return nxt

        def worker() -> None:
            """The timer thread: hold commands while the own position is stale, status,
            the collision gate's subscriptions and the resume file."""
            while not timer_stop.is_set():
                with lock:
                    now = mono()
                    deadline = timers(now)
                    gate_due = gate is not None and now >= next_gate[0]
                    t0 = core.start_t0_ns
                if gate_due:
                    next_gate[0] = now + GATE_PERIOD_NS
                    try:  # (un)subscribing outside the lock: zenoh may wait on a callback
                        regate(now)
                    except Exception as exc:
                        errors.warning("gate", "collision gate update failed: %r", exc)
                if resume is not None and t0 is not None and now >= next_resume_ns[0]:
                    next_resume_ns[0] = now + RESUME_PERIOD_NS
                    try:
                        resume.save(t0, time.time_ns())
                    except OSError as exc:  # a full disk must not stop the control loop
                        errors.warning("resume", "resume file %s: %s", resume.path, exc)
                timer_stop.wait(min(0.05, max(0.0, (deadline - mono()) / 1e9)))
            # Shutdown: a final zero command and a status the ground can see.
            with lock:
                closed[0] = True
                try:
                    cmd, status = core.final(mono(), time.time_ns(), bus.invalid_counts())
                    pub_cmd.put(cmd)
                    pub_status.put(status)
                except Exception as exc:
                    log.error("final command failed: %r", exc)

        thread = threading.Thread(target=worker, name=f"agent-{agent_id}-worker", daemon=True)
        thread.start()
        if ready is not None:
            ready()
        try:
            while not stop.wait(0.5):
                if not thread.is_alive():
                    log.error("worker thread ended unexpectedly")
                    return 1
        finally:
            timer_stop.set()
            thread.join(timeout=1.5)
            for sub in [*subs, *gated.values()]:
                _undeclare(sub)
            _undeclare(token)
    if resume is not None and not thread.is_alive():
        resume.remove()  # a clean stop: the next start is a new flight
    return 0


def _undeclare(handle: Any) -> None:
    fn = getattr(handle, "undeclare", None)
    if fn is not None:
        try:
            fn()
        except Exception as exc:
            log.debug("undeclare failed: %r", exc)


def _parser() -> argparse.ArgumentParser:
    from swarm import bus as busmod

    p = argparse.ArgumentParser(
        prog="swarm agent",
        description="Per-UAV agent daemon: own position and neighbours' poses in, "
        "FOV velocity commands out.",
    )
    p.add_argument("--id", required=True, help="this agent's id (as in the scenario)")
    p.add_argument("--scenario", required=True, help="built-in scenario name or TOML path")
    p.add_argument(
        "--position-source",
        choices=("uwb", "mavlink"),
        default="uwb",
        help="own position from the uwb key, or scenario_pos_m of the bridge's state (default uwb)",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=None,
        metavar="S",
        help="age (s) after which data is stale (default: the scenario's safety.stale_s)",
    )
    p.add_argument("--status-hz", type=float, default=5.0, help="status rate (default 5 Hz)")
    p.add_argument("--state-dir", type=Path, default=None, metavar="DIR",
                   help="where the crash-resume file lives, so that a restarted leader keeps "
                   "its reference phase (default: $XDG_RUNTIME_DIR/fovswarm or "
                   "/tmp/fovswarm-<uid>)")
    p.add_argument("--no-resume", action="store_true",
                   help="no crash-resume file: a restarted agent starts its reference anew")
    p.add_argument("--force", action="store_true", help="load a scenario that fails its checks")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")
    busmod.add_bus_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm agent``: run one agent daemon until SIGINT/SIGTERM (exit code 0).

    Prints ``ready agent <id> swarm <swarm>`` on stdout once every subscription and the
    liveliness token are declared. Exit codes: 0 clean stop, 1 bus failure or a dead
    worker, 2 bad arguments or scenario.
    """
    from swarm import bus as busmod
    from swarm.config import ConfigError, load_scenario

    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.WARNING),
        format="%(asctime)s %(name)s[" + args.id + "] %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        scenario = load_scenario(args.scenario, force=args.force)
        scenario.agent_index(args.id)
        if args.stale is not None and not (math.isfinite(args.stale) and args.stale > 0):
            raise ValueError(f"--stale must be a number of seconds > 0, got {args.stale}")
        if not (math.isfinite(args.status_hz) and args.status_hz > 0):
            raise ValueError(f"--status-hz must be > 0, got {args.status_hz}")
        opts = busmod.options_from_args(args)
    except (ConfigError, KeyError, ValueError) as exc:
        text = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"swarm agent: {text}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum: int, frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)

    def ready() -> None:
        print(f"ready agent {args.id} swarm {scenario.swarm}", flush=True)

    try:
        return run_agent(
            scenario,
            args.id,
            opts,
            position_source=args.position_source,
            stale_s=args.stale,
            status_hz=args.status_hz,
            stop=stop,
            ready=ready,
            state_dir=None if args.no_resume else (args.state_dir or default_state_dir()),
        )
    except busmod.BusError as exc:
        print(f"swarm agent: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
