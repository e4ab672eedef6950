"""The agent's state machine, :class:`AgentCore`: pure (no zenoh, no clocks, no threads).

Every event carries the receiver's monotonic handling time ``mono_ns`` and the wall-clock
time ``wall_ns`` to stamp outgoing messages with; :class:`agents.agent.runtime.AgentRuntime`
is the zenoh shell around it (its docstring lists the keys and the threads).

Rules the core implements (documented here once; tests in tests/unit/test_daemon_logic.py):

- **One step per own sample.** Each own position sample (``Uwb.pos_m``, or
  ``VehicleState.scenario_pos_m`` with a new ``pos_t_ns``, which is then the sample's
  time) runs exactly one ``AgentController.step`` with the
  latest fresh neighbour poses, then a ``cmd`` (``src_t_ns`` = the sample's ``t_ns``,
  ``nbr_seq`` = seq of each neighbour pose used) and a ``pose`` (``src_t_ns`` likewise)
  are published, the ``cmd`` first (the ``pose`` stamped with the own sample's send time
  on this agent's epoch clock: see *Ages include waiting*). A sample whose ``t_ns`` is
  not newer than the last stepped one (replayed / reordered), whose ``agent`` field is
  not this agent, or whose position is implausible (``|x| > 1e5 m``) is dropped and
  counted as invalid on its key.
- **Stragglers.** A neighbour pose or watcher cmd older than the one kept (its seq and
  its stamp both not newer) is dropped and counted as invalid on its key: a sample
  delivered late, after a newer one, must not make the neighbour look stale or move it
  back, nor, over 1 s old, pass for a clock step that restarts the clock mapping. One
  stamped more than 10 s before the kept one is a sender restarted with its clock set
  back, and is taken.
- **Neighbours.** The out-neighbours of the sensing graph are required; with collision
  avoidance enabled every other agent of the scenario is a collision candidate (the
  simplest correct choice: anybody may come within R_c), so the runtime subscribes the
  ``pose`` of all other agents then, and only of its out-neighbours otherwise.
- **Ages include waiting.** Every input (neighbour pose, watcher cmd, own sample) is
  dated by its *send* time on this process's monotonic clock: the sender's stamp
  (``Pose.t_ns``, ``VelocityCmd.t_ns``, ``Uwb.t_ns``, ``VehicleState.pos_t_ns`` or
  ``t_ns``) mapped by :class:`swarm.clock.SenderClocks` (per key, the lower envelope
  of handling vs send time: a windowed minimum with the rate of the sender's clock
  fitted, robust to one-way delay, blind to any constant offset between the clocks and
  to a sender clock at another rate, as the vehicles' at ``swarm up --speed 0.5``,
  never later than the handling; the poses and cmds of other agents, stamped on their
  epoch clocks, at rate 1, not fitted: under a load, fits read 0.78-2.1 from backlogs
  and made their ages seconds wrong; the own samples at ``own_clock_rate`` when the
  launch knows it, as ``swarm up`` does for its simulated vehicles). So a sample that waited in a
  socket, in zenoh's queue or behind a starved thread is as old as it is, not as old
  as its callback. ``mono_ns`` of an event is when it is handled.
- **Staleness**: a neighbour pose is stale when, at the handling of the own sample
  being stepped, it was sent more than ``stale_s`` earlier. A stale or missing
  out-neighbour -> HOLD (reason names it); stale collision candidates are left out of
  the step (their old position is wrong). When fresh data returns the agent resumes by
  itself.
- **Own sample old.** An own sample sent more than ``stale_s`` before it is handled, or
  one in a run of late own samples that has lasted ``own_wait_s`` (``safety.own_wait_s``,
  0.15 s; at most ``stale_s``; a run starts with a sample that waited more than
  ``own_wait_s`` and ends with one back under half of it) is stepped as a HOLD with
  reason ``own position <age> s old (waited)`` (the filter still advances; the start
  gate does not open on it). A single late sample or a burst that drains sooner tracks:
  a speed-4 soak on a saturated machine, holding on every late sample, counted 1324
  holds (each travels along the links to the leader) and broke its links. A healthy
  agent handles its own sample within a few ms; one that steps 0.1-0.4 s behind for
  seconds, still under ``stale_s``, spent a 16-UAV line's margin in CI before this
  limit.
- **Own position stale.** When no own sample has been sent for ``stale_s`` (or none
  ever arrived), the runtime's timer publishes zero ``cmd``s at ``hold_rate_hz`` (10 Hz)
  so the bridge sees the hold; these timer commands carry ``src_t_ns = 0`` and an empty
  ``nbr_seq`` (they are not control steps; ``replay --verify`` skips them).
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
  t0_ns) / 1e9`` with both from the samples' own clock. **The reference stands still
  while the agent holds**: the origin moves on by every interval between stepped samples
  that followed a step that did not track, and by what exceeds ``stale_s`` of one that
  did (a gap that long was a hold whether or not a step said so). A leader that held
  then resumes its reference where it stopped and the swarm flies the trajectory it was
  flying, late, instead of one that the held time skipped ahead to (after a 12 s hold
  the leader of a 16-UAV line resumed at another phase of its cosine, going the other
  way, and the tail's links broke 10 s later). Every cmd carries the origin its step
  used (``ref_t0_ns``), so replay rebuilds the pauses. Until the first pause ``t0_ns``
  is the ``src_t_ns`` of the agent's first ``cmd`` with ``mode != "idle"`` and
  ``src_t_ns != 0`` (after start a stepped cmd is never idle); it is also reported in
  the log line at start.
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
  step's ``cmd.state_seq`` is the seq of that VehicleState (so replay can rebuild the
  yaw). Status flags
  ``yaw_mismatch`` when it differs from the scenario's by more than
  ``safety.yaw_tolerance_rad``.
- **Bad input never kills the agent.** The bus drops and counts payloads that fail
  validation (neighbour poses arrive raw and the runtime decodes them, counting the same
  way); the core adds its own semantic drops; an exception while handling one
  event is logged (at most once a second) and counted on that event's key.
  ``AgentStatus.invalid`` is the sum per key.
- **Shutdown** (SIGINT/SIGTERM): a final zero ``cmd`` (reason ``shutdown``) and status,
  the liveliness token undeclared, the session closed, exit code 0.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

from swarm import keys
from swarm.clock import SenderClocks, check_known_rate
from swarm.messages import AgentStatus, Control, LinkStatus, Pose, Uwb, VehicleState, VelocityCmd

__all__ = [
    "ENERGY_CLAMP",
    "PLAUSIBLE_POS_M",
    "REASON_CTL_HOLD",
    "REASON_CTL_LAND",
    "REASON_ESTOP",
    "REASON_SHUTDOWN",
    "AgentCore",
    "CoreConfig",
    "StepOutput",
]

log = logging.getLogger("swarm.agent")
#: the rate of another agent's clock against ours: its poses and cmds are stamped on its
#: epoch clock, at any --speed, so their rate is known, not fitted (swarm.clock)
AGENT_CLOCK_RATE = 1.0
#: a stale out-neighbour is explained in the log at most this often, ns
STALE_LOG_NS = 10_000_000_000
#: a neighbour message stamped at most this much before the kept one, with no newer
#: seq, is a late copy and dropped; one older still is a sender restarted with its
#: clock set back, and taken (its clock mapping starts afresh), ns
STRAGGLER_MAX_NS = 10_000_000_000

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
    out_targets: tuple[str, ...]
    sectors: tuple[int, ...]
    collision_ids: tuple[str, ...]
    scenario_yaw_rad: float
    yaw_tolerance_rad: float
    attraction_ids: tuple[str, ...] = ()
    stale_s: float = 0.5
    #: an own sample handled more than this after it was sent holds (<= stale_s)
    own_wait_s: float = 0.15
    #: the rate of the own samples' clock against this host's, when it is known (the
    #: simulated vehicles' at ``swarm up --speed X``: X); None: fitted (a real tag's or
    #: autopilot's clock, whose drift nobody told us)
    own_clock_rate: float | None = None
    position_source: str = "uwb"  # "uwb" | "mavlink"
    # the look-ahead's own velocity: "filter" (from the positions) | "autopilot" (the
    # state's local_vel_mps, with position_source "mavlink"; README "Flying PX4 SITL")
    velocity_source: str = "filter"
    hold_rate_hz: float = 10.0
    status_hz: float = 5.0
    altitude_m: float = 0.0
    watchers: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.position_source not in ("uwb", "mavlink"):
            raise ValueError(
                f"position_source must be 'uwb' or 'mavlink', got {self.position_source!r}"
            )
        if self.velocity_source not in ("filter", "autopilot") or (
                self.velocity_source == "autopilot" and self.position_source != "mavlink"):
            raise ValueError(
                f"velocity_source must be 'filter', or 'autopilot' with position_source "
                f"'mavlink', got {self.velocity_source!r} with {self.position_source!r}")
        for name in ("stale_s", "own_wait_s", "hold_rate_hz", "status_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if len(self.sectors) != len(self.out_targets):
            raise ValueError("sectors must give one sector index per out-target")
        check_known_rate("own_clock_rate", self.own_clock_rate)

    @cached_property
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
    sent_mono_ns: int  # send time on this process's monotonic clock (SenderClocks)
    handled_mono_ns: int  # when it was handled, on the same clock
    t_ns: int  # its stamp, on its sender's clock


@dataclass
class _Watcher:
    mode: str
    sent_mono_ns: int
    seq: int
    t_ns: int


def _straggler(last: _Nbr | _Watcher | None, seq: int, t_ns: int) -> bool:
    """Whether a message (``seq``, sender stamp ``t_ns``) is older than ``last``, the one
    kept: a copy delivered late. Both must be older: a restarted sender counts its seq
    from 0 again, a sender clock stepped back stamps older times with newer seqs. A
    stamp more than :data:`STRAGGLER_MAX_NS` older is a sender that restarted with its
    clock set back (a companion computer before its time sync), not a late copy."""
    return (last is not None and seq <= last.seq
            and 0 <= last.t_ns - t_ns <= STRAGGLER_MAX_NS)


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
    monotonic clock (when the event is handled), ``wall_ns`` the epoch clock used to
    stamp messages, and sample ``t_ns`` on the sender's clock.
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
    #: send time of the last stepped own sample on the monotonic clock (SenderClocks)
    _last_own_mono_ns: int | None = None
    #: send time of the first own sample of the current run of late ones (None: prompt)
    _late_since_ns: int | None = None
    #: per input key: its sender's clock mapped onto ours (ages include waiting)
    _clocks: SenderClocks = field(default_factory=SenderClocks)
    #: out-neighbour -> when its stale pose was last explained in the log
    _stale_logged: dict[str, int] = field(default_factory=dict)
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
        self._own_wait_ns = min(round(self.config.own_wait_s * 1e9), self._stale_ns)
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
            vel = (msg.local_vel_mps if self.config.velocity_source == "autopilot" else None)
            return self._own_sample(key, msg.scenario_pos_m, t_ns, mono_ns, wall_ns,
                                    own_vel_mps=vel)
        return None

    def on_pose(self, key: str, msg: Pose, mono_ns: int) -> None:
        """A neighbour's ``Pose`` handled at ``mono_ns``: remember it with its send time."""
        sender = self._pose_keys.get(key)
        if sender != msg.agent:
            self.count_invalid(key)
            return
        x, y = float(msg.pos_m[0]), float(msg.pos_m[1])
        if abs(x) > PLAUSIBLE_POS_M or abs(y) > PLAUSIBLE_POS_M:
            self.count_invalid(key)
            return
        vx, vy = float(msg.vel_mps[0]), float(msg.vel_mps[1])
        seq, t_ns = int(msg.seq), int(msg.t_ns)
        if _straggler(self._nbrs.get(sender), seq, t_ns):
            # delivered late, after a newer one (another route, a replay): the newer
            # position stays, and the clock mapping does not see it (one over 1 s old
            # would look like a clock step); dropped, like a reordered own sample
            self.count_invalid(key)
            return
        sent_ns = self._clocks.observe(key, t_ns, mono_ns, known_rate=AGENT_CLOCK_RATE)
        self._nbrs[sender] = _Nbr((x, y), (vx, vy), seq, sent_ns, mono_ns, t_ns)

    def on_watcher_cmd(self, key: str, msg: VelocityCmd, mono_ns: int) -> None:
        """A watcher's ``VelocityCmd`` handled at ``mono_ns``: its mode and send time."""
        sender = self._watch_keys.get(key)
        if sender != msg.agent:
            self.count_invalid(key)
            return
        seq, t_ns = int(msg.seq), int(msg.t_ns)
        if _straggler(self._watch.get(sender), seq, t_ns):
            self.count_invalid(key)  # the newer mode stays (see on_pose)
            return
        sent_ns = self._clocks.observe(key, t_ns, mono_ns, known_rate=AGENT_CLOCK_RATE)
        self._watch[sender] = _Watcher(str(msg.mode), sent_ns, seq, t_ns)

    def _watcher_problems(self, mono_ns: int) -> list[str]:
        out = []
        for w in self.config.watchers:
            last = self._watch.get(w)
            if last is None:
                out.append(f"in-neighbour {w} missing")
                continue
            age_ns = mono_ns - last.sent_mono_ns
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
        self, key: str, pos_m: Sequence[float], t_ns: int, mono_ns: int, wall_ns: int,
        *, own_vel_mps: Sequence[float] | None = None,
    ) -> StepOutput | None:
        """One control step on an own position sample (ENU m, ``t_ns`` on its sender's
        clock, handled at ``mono_ns``); None when the sample is dropped. ``own_vel_mps``:
        the velocity (ENU m/s) measured with it, for the look-ahead (None: the filter's)."""
        x, y, z = float(pos_m[0]), float(pos_m[1]), float(pos_m[2])
        if abs(x) > PLAUSIBLE_POS_M or abs(y) > PLAUSIBLE_POS_M or abs(z) > PLAUSIBLE_POS_M:
            self.count_invalid(key)
            return None
        if self._last_t_ns is not None and t_ns <= self._last_t_ns:
            self.count_invalid(key)  # replayed or reordered: the filter needs time to advance
            return None
        sent_ns = self._clocks.observe(key, int(t_ns), mono_ns,
                                       known_rate=self.config.own_clock_rate)
        nbr_m, nbr_v, nbr_seq, problems = self._fresh_neighbours(mono_ns)
        own_age_ns = mono_ns - sent_ns
        if self._own_waited(own_age_ns, sent_ns):
            # it waited (a backlog, a starved thread): the vehicle is no longer there, and
            # steering on it is dead time the barrier's margin pays for (README Limitations)
            problems.insert(0, f"own position {own_age_ns / 1e9:.2f} s old (waited)")
        reason = self._hold_reason(problems, (x, y), nbr_m, mono_ns)
        if self.start_t0_ns is not None and self._last_t_ns is not None:
            self.start_t0_ns += self._paused_ns(t_ns - self._last_t_ns)
        self._take_origin(t_ns)
        t_ref_s = (t_ns - self.start_t0_ns) / 1e9 if self.start_t0_ns is not None else 0.0

        result = self.controller.step(
            t_ns=t_ns,
            own_pos_m=(x, y),
            neighbours_m=nbr_m,
            yaw_rad=self.yaw_rad,
            started=self.started,
            hold_reason=reason,
            t_ref_s=t_ref_s,
            neighbour_vel_mps=nbr_v,
            own_vel_mps=None if own_vel_mps is None else own_vel_mps[:2],
        )
        self._last_t_ns = t_ns
        self._last_own_mono_ns = sent_ns
        self._next_hold_mono_ns = sent_ns + self._stale_ns
        self._last_z_m = z
        self._last_result = result
        self._steps_since_status += 1
        mode = str(result.mode)
        out_reason = str(result.reason)
        if mode == "idle" and reason:
            out_reason = f"{out_reason}; {reason}"  # say what would hold it once started
        self._last_mode, self._last_reason = mode, out_reason
        return self._step_output(result, t_ns, z, nbr_seq, wall_ns, own_age_ns=own_age_ns)

    def _own_waited(self, own_age_ns: int, sent_ns: int) -> bool:
        """Whether the own sample sent at ``sent_ns`` and ``own_age_ns`` old when handled
        holds: older than ``stale_s``, or in a run of late samples (the first more than
        ``own_wait_s`` old, none since back under half of it) that has lasted
        ``own_wait_s`` of send time. One late sample, or a burst that drains within
        ``own_wait_s``, is scheduling jitter and costs less margin than a hold, which
        travels up the links to the leader; a starvation lasts and holds."""
        if own_age_ns > self._own_wait_ns and self._late_since_ns is None:
            self._late_since_ns = sent_ns
        elif own_age_ns <= self._own_wait_ns // 2:
            self._late_since_ns = None
        if own_age_ns > self._stale_ns:
            return True
        return (self._late_since_ns is not None and own_age_ns > self._own_wait_ns // 2
                and sent_ns - self._late_since_ns >= self._own_wait_ns)

    def _paused_ns(self, dt_ns: int) -> int:
        """How much of the ``dt_ns`` since the previous stepped sample the leader
        reference stood still: all of it after a step (or a timer's zero cmd) that did
        not track, what exceeds ``stale_s`` after one that did. Causal: this step's
        reference is known before its mode is."""
        if self._last_mode == "track":
            return max(0, dt_ns - self._stale_ns)
        return dt_ns

    def _fresh_neighbours(
        self, mono_ns: int
    ) -> tuple[dict[str, Any], dict[str, Any], dict[str, int], list[str]]:
        """The neighbour poses fresh at ``mono_ns``: positions and velocities (x, y) and
        the seq of each by id, and what is wrong with the out-neighbours (stale, missing:
        a HOLD)."""
        cfg = self.config
        nbr_m: dict[str, Any] = {}
        nbr_v: dict[str, Any] = {}
        nbr_seq: dict[str, int] = {}
        problems: list[str] = []
        for j in cfg.subscribed_ids:
            nb = self._nbrs.get(j)
            if nb is not None:
                age_ns = mono_ns - nb.sent_mono_ns
                if age_ns <= self._stale_ns:
                    nbr_m[j] = nb.pos_m
                    nbr_v[j] = nb.vel_mps
                    nbr_seq[j] = nb.seq
                    continue
                if j in cfg.out_targets:
                    problems.append(f"neighbour {j} stale ({age_ns / 1e9:.2f} s)")
                    self._say_stale(j, nb, mono_ns)
            elif j in cfg.out_targets:
                problems.append(f"neighbour {j} missing")
        return nbr_m, nbr_v, nbr_seq, problems

    def _say_stale(self, j: str, nb: _Nbr, mono_ns: int) -> None:
        """Log, once per stretch, why out-neighbour ``j``'s pose is stale: whether it
        stopped coming (handled long ago) or comes but old (sent long ago), and how its
        sender's clock is mapped; a hold that lasts needs this to be diagnosed."""
        if j in self._stale_logged and mono_ns - self._stale_logged[j] < STALE_LOG_NS:
            return
        self._stale_logged[j] = mono_ns
        key = keys.agent_key(self.config.swarm, j, "pose")
        log.warning("%s: neighbour %s stale: last pose seq %d sent %.3f s ago, handled "
                    "%.3f s ago (%s)", self.config.agent_id, j, nb.seq,
                    (mono_ns - nb.sent_mono_ns) / 1e9, (mono_ns - nb.handled_mono_ns) / 1e9,
                    self._clocks.describe(key))

    def _hold_reason(
        self, problems: list[str], own_xy: tuple[float, float],
        nbr_m: Mapping[str, Sequence[float]], mono_ns: int,
    ) -> str | None:
        """Why this step holds (None: it may track), in the precedence of the module
        docstring; opens the start gate when nothing else holds. ``problems``: the
        neighbours' (extended here)."""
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
            gate = self.start_gate_problems(own_xy, nbr_m)
            if gate:
                reason = "start gate: " + "; ".join(gate)
            else:
                self._gate_open = True
                log.info("start gate open: yaw within tolerance, every target inside s~")
        return reason

    def _take_origin(self, t_ns: int) -> None:
        """Fix the reference origin at the first sample stepped with the start gate open
        (a crashed run's origin when it resumes mid-flight)."""
        if not self._gate_open or self.start_t0_ns is not None:
            return
        resume = self.resume_t0_ns
        # Only mid-flight: a disarmed vehicle means a new flight, with a new origin.
        if resume is not None and resume <= t_ns and self.own_armed:
            self.start_t0_ns = resume
            log.warning("reference origin t0_ns=%d kept from the previous run "
                        "(t_ref %.2f s)", resume, (t_ns - resume) / 1e9)
        else:
            self.start_t0_ns = t_ns
            log.info("reference origin t0_ns=%d (first own sample after start)", t_ns)

    def _step_output(
        self, result: Any, t_ns: int, z_m: float, nbr_seq: dict[str, int], wall_ns: int,
        *, own_age_ns: int,
    ) -> StepOutput:
        """The ``cmd`` and ``pose`` of the step ``result`` on the own sample ``t_ns``, which
        was ``own_age_ns`` old when handled: the pose is stamped with when that sample was
        sent (``wall_ns − own_age_ns``), so the ages its receivers count include every
        wait before it, here too."""
        cfg = self.config
        ux, uy = float(result.cmd_xy_mps[0]), float(result.cmd_xy_mps[1])
        cmd = VelocityCmd(
            agent=cfg.agent_id,
            t_ns=wall_ns,
            seq=self._seq.cmd,
            vel_mps=(ux, uy, 0.0),
            yaw_rate_radps=0.0,
            mode=self._last_mode,
            reason=self._last_reason,
            src_t_ns=t_ns,
            nbr_seq=nbr_seq,
            ref_t0_ns=self.start_t0_ns,
            state_seq=self.yaw_state_seq,
            own_vel=self.config.velocity_source,  # type: ignore[arg-type]
        )
        self._seq.cmd += 1
        fp, fv = result.filtered_xy_m, result.vel_est_xy_mps
        pose = Pose(
            agent=cfg.agent_id,
            t_ns=wall_ns - own_age_ns,
            seq=self._seq.pose,
            pos_m=(float(fp[0]), float(fp[1]), z_m),
            vel_mps=(float(fv[0]), float(fv[1]), 0.0),
            src_t_ns=t_ns,
        )
        self._seq.pose += 1
        return StepOutput(cmd=cmd, pose=pose)

    # ----------------------------------------------------------------- timers

    def own_stale(self, mono_ns: int) -> bool:
        """True when no own sample has been sent within ``stale_s`` (or none arrived)."""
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

