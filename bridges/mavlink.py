"""MAVLink bridge: an agent's ``cmd`` -> autopilot setpoints, autopilot telemetry -> ``state``.

``swarm bridge mavlink --id ID --mavlink URL`` (URL as pymavlink takes it: ``udpin:``,
``udpout:``, ``tcp:``, or a serial device with ``,BAUD``). A bridge host for simulation,
``--ids A,B,... --mavlink URL_A --mavlink URL_B ...``, runs one :class:`MavlinkBridge`
per id (each its own MAVLink link, in its own thread) on one shared zenoh session.

Sequence (each command is a COMMAND_LONG checked by its COMMAND_ACK: no ACK within
``ack_timeout_s`` or MAV_RESULT_TEMPORARILY_REJECTED -> resend, up to ``retries`` times;
DENIED/FAILED/UNSUPPORTED or no ACK at all -> :class:`CommandError` naming the command,
the MAV_RESULT and the autopilot's last STATUSTEXT):

1. Discovery: the first HEARTBEAT from an autopilot (autopilot != MAV_AUTOPILOT_INVALID,
   component 1) gives the target system/component and the flavour (ArduPilot or PX4).
2. Telemetry: MAV_CMD_SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
   ATTITUDE, SYS_STATUS and EKF_STATUS_REPORT (ArduPilot) / ESTIMATOR_STATUS (PX4). A link
   carries little else until asked.
3. With ``--arm``: the EKF gate (those status flags show an absolute horizontal position),
   then ArduPilot: GUIDED, arm, MAV_CMD_NAV_TAKEOFF (``--takeoff``, within DISARM_DELAY),
   wait for the altitude; PX4: PX4's pre-arm checks (SYS_STATUS PREARM_CHECK, when it
   reports them), stream setpoints (> 2 Hz) for >= 1.2 s, OFFBOARD (custom main mode 6),
   arm (a denial retried for PX4_ARM_RETRY_S), climb by velocity to ``--takeoff``, the
   scenario's yaw held.
4. Streaming: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED, each new ``cmd``
   sent at once (the bus callback wakes the loop), and at ``--rate`` Hz on a deadline
   schedule from the latest ``cmd`` while none comes (the watchdog's zero velocity, PX4's
   > 2 Hz stream). Why at once: a stream that samples the latest ``cmd`` at 10 Hz holds
   each command 0-100 ms (and the loop used to take it up a wake-up late, up to another
   period), which on a 16-UAV chain added 0.15-0.2 s of loop delay and broke its links.
   ENU -> NED (north = y, east = x, down = -z) with a held yaw (type_mask 0x09C7,
   yaw_ned = pi/2 - the scenario's yaw) or velocity only (``--yaw-mode ignore``, 0x0DC7).
   The command's yaw rate is not used: the cameras' sectors are fixed to the body, so the
   heading is held.

Watchdog (monotonic clock of this process): a ``cmd`` older than ``--cmd-timeout`` (0.5 s),
counted from when the agent sent it (its ``t_ns``, mapped onto our clock by
:class:`swarm.clock.SenderClocks`: the time it waited in zenoh's queue or behind a starved
thread counts), or the agent's liveliness token gone -> zero velocity (``watchdog =
"zero"``); no ``cmd`` arriving for a further ``--failsafe-timeout`` -> the
``--failsafe-action`` (LOITER/hold or LAND), after which streaming stops and the autopilot
holds or lands on its own (``watchdog = "failsafe:<action>"``, latched). Before the first
``cmd`` the clock starts when streaming starts.

Controls on ``swarm/<swarm>/ctl``: ``land`` -> LAND; ``emergency_stop`` -> zero velocity at
once, then LAND (latched); on PX4 also ``hold`` -> Hold (AUTO.LOITER; the stream goes on)
and ``resume`` -> OFFBOARD (elsewhere the agents' zero-velocity hold is the hold). On PX4
LAND is AUTO.LAND and LOITER AUTO.LOITER; a zero velocity is sent as a hold of the
position where it began (velocity-only OFFBOARD setpoints hold no position on PX4,
:mod:`bridges._mav_px4`). We do not force-disarm: that would drop the drone from the
sky; an operator who must cut the motors does it on the RC link.

Published: ``VehicleState`` on ``swarm/<swarm>/<id>/state`` (latest-wins) right after each
new GLOBAL_POSITION_INT (so an agent flying on the autopilot's positions gets each one
as soon as it arrives, not up to a state period later), and at ``--state-hz`` when no
position came; a liveliness token ``swarm/<swarm>/<id>/alive/bridge``
(:func:`bridge_alive_key`). ``VehicleState.pos_t_ns`` is when the autopilot measured that
position: its ``time_boot_ms`` mapped to our wall clock with a one-way-delay-robust
offset and rate estimate (:class:`swarm.clock.OffsetEstimator`; a SITL's speed-up is a
rate), never later than the arrival. A
GLOBAL_POSITION_INT without a fix (ArduPilot sends lat = lon = 0 before it has one) is
not a position: ``scenario_pos_m`` stays None until the first real one.

Signing: ``--signing-key FILE`` (32 bytes) signs what we send and rejects unsigned or
wrongly signed packets, which are counted in ``VehicleState.rejected_signing``; bytes that
do not parse are counted in ``malformed``. Neither ever stops the bridge.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import queue
import select
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

from bridges._mav import (
    TYPE_MASK_VEL,
    TYPE_MASK_VEL_YAW,
    LinkCounters,
    SigningKeyError,
    enu_to_ned,
    load_signing_key,
    mavlink2,
    parse_datagram,
    yaw_enu_to_ned,
)
from bridges._mav_px4 import Px4Setpoints
from bridges._mav_sequence import STEP, BridgeError, CommandError, Sequencer
from bridges._mav_telemetry import AutopilotTelemetry
from bridges._mav_watchdog import Watchdog
from swarm.clock import SenderClocks
from swarm.process import add_log_options, settle_heap, setup_logging, stop_event_on_signals

if TYPE_CHECKING:
    from swarm.messages import VehicleState

log = logging.getLogger("swarm.bridge.mavlink")

__all__ = [
    "BridgeConfig",
    "BridgeError",
    "CommandError",
    "MavlinkBridge",
    "bridge_alive_key",
    "main",
]

R = mavlink2
_IDLE_WAIT_S: Final[float] = 0.05


def bridge_alive_key(swarm: str, agent: str) -> str:
    """``swarm/<swarm>/<agent>/alive/bridge``: the MAVLink bridge's liveliness token.

    One chunk below the agent's own token, so ``swarm/<s>/*/alive`` (agents) does not
    match it and ``swarm/<s>/*/alive/bridge`` finds every bridge.
    """
    from swarm import keys

    return keys.process_alive_key(swarm, agent, "bridge")


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the bridge needs (see the module docstring for the behaviour).

    yaw_enu_rad: the heading to hold (ENU, rad). origin: the scenario's geodetic origin
    (lat deg, lon deg, alt m) for ``scenario_pos_m``. Times in seconds, rates in Hz.
    """

    agent_id: str
    swarm: str
    url: str
    yaw_enu_rad: float = 0.0
    origin: tuple[float, float, float] | None = None
    arm: bool = False
    takeoff_alt_m: float | None = None
    signing_key: bytes | None = None
    rate_hz: float = 20.0
    yaw_mode: str = "hold"
    cmd_timeout_s: float = 0.5
    failsafe_timeout_s: float = 2.0
    failsafe_action: str = "land"
    state_hz: float = 10.0
    telemetry_hz: float = 10.0
    #: SYS_STATUS (battery) and the EKF report change slowly: at most this rate (SITL's
    #: SR0_EXT_STAT default is 2 Hz too); at 16 UAVs that is 256 fewer datagrams/s to
    #: pack in the simulated vehicles and to parse here.
    slow_telemetry_hz: float = 2.0
    heartbeat_timeout_s: float = 30.0
    ekf_timeout_s: float = 120.0
    ack_timeout_s: float = 1.0
    #: sends of one command before giving up: a radio (or a lossy test link) drops a
    #: command or its ACK now and then, and a take-off must not fail for one lost packet
    retries: int = 5
    prestream_s: float = 1.2
    climb_mps: float = 1.0
    source_system: int = 255
    source_component: int = R.MAV_COMP_ID_ONBOARD_COMPUTER

    def __post_init__(self) -> None:
        if not self.rate_hz >= 10.0:
            raise ValueError(f"rate: must be >= 10 Hz (PX4 needs > 2 Hz), got {self.rate_hz}")
        if self.yaw_mode not in ("hold", "ignore"):
            raise ValueError(f"yaw-mode: expected 'hold' or 'ignore', got {self.yaw_mode!r}")
        if self.failsafe_action not in ("loiter", "land"):
            raise ValueError(
                f"failsafe-action: expected 'loiter' or 'land', got {self.failsafe_action!r}"
            )
        for name in ("cmd_timeout_s", "failsafe_timeout_s", "ack_timeout_s", "telemetry_hz",
                     "slow_telemetry_hz", "state_hz"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if self.takeoff_alt_m is not None and not (self.takeoff_alt_m > 0):
            raise ValueError(f"takeoff: altitude must be > 0 m, got {self.takeoff_alt_m}")
        if self.takeoff_alt_m is not None and not self.arm:
            raise ValueError("takeoff: needs --arm")

    @property
    def type_mask(self) -> int:
        return TYPE_MASK_VEL_YAW if self.yaw_mode == "hold" else TYPE_MASK_VEL


class MavlinkBridge:
    """One vehicle's bridge: a pymavlink connection and the loop that owns it.

    Single-threaded: :meth:`run` owns all state. Bus callbacks (zenoh threads) only put
    into ``self.inbox``; :meth:`on_cmd`, :meth:`on_alive`, :meth:`on_control` are the
    thread-safe entry points. ``publish_state(VehicleState)`` is called at ``state_hz``.

    Its parts, each with one job: ``telemetry`` (:class:`AutopilotTelemetry`: the
    autopilot found, its telemetry and ACKs -> VehicleState), ``guard``
    (:class:`Watchdog`: cmd freshness -> setpoint or failsafe), ``px4``
    (:class:`Px4Setpoints`: PX4's climb and zero-velocity hold) and ``sequencer``
    (:class:`Sequencer`: commands and the start-up); this class does the I/O and the
    schedule (setpoints, heartbeat, states).
    """

    def __init__(self, config: BridgeConfig, *, publish_state: Any = None) -> None:
        from pymavlink import mavutil

        self.cfg = config
        self.publish_state = publish_state
        self.inbox: queue.SimpleQueue[tuple[str, Any, float]] = queue.SimpleQueue()
        # the bus callbacks wake the loop through this pair (a byte per event), so that
        # a cmd goes to the autopilot when it arrives, not at the next poll timeout
        self._wake_rx, self._wake_tx = socket.socketpair()
        self._wake_rx.setblocking(False)
        self._wake_tx.setblocking(False)
        try:
            self.conn = mavutil.mavlink_connection(
                config.url, source_system=config.source_system,
                source_component=config.source_component, autoreconnect=True,
            )
        except (OSError, ValueError) as err:
            raise BridgeError(f"cannot open MAVLink connection {config.url!r}: {err}") from err
        self.mav = self.conn.mav
        self._udp = isinstance(self.conn, mavutil.mavudp)
        self.mav.robust_parsing = True
        if config.signing_key is not None:
            self.conn.setup_signing(config.signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=None)
        self.counters = LinkCounters()
        self.telemetry = AutopilotTelemetry(config.agent_id)
        self.guard = Watchdog(config)
        # when each cmd was sent, on our clock: the agent's t_ns (its epoch clock, rate 1)
        # mapped by the lower envelope of arrival vs send (robust to one-way delay)
        self._clocks = SenderClocks()
        self.px4 = Px4Setpoints(config.climb_mps)
        self.sequencer = Sequencer(config, self.telemetry, self.guard, self.counters,
                                   command_long=self._command_long,
                                   start_stream=self._start_stream, px4=self.px4)
        self._t_start = time.monotonic()
        self.streaming = False
        self._task: STEP | None = None  # the start-up sequence
        self._side_task: STEP | None = None  # a mode change (LAND, failsafe)
        self._new_position = False  # a GLOBAL_POSITION_INT not yet published in a state
        self._held = False  # PX4: a ctl hold put it in AUTO.LOITER (resume: OFFBOARD)

    @property
    def target(self) -> tuple[int, int] | None:
        """(system, component) of the autopilot, once its HEARTBEAT came."""
        return self.telemetry.target

    # ------------------------------------------------------------ bus entry points
    def on_cmd(self, msg: Any) -> None:
        self._post(("cmd", msg, time.monotonic()))

    def on_alive(self, alive: bool) -> None:
        self._post(("alive", alive, time.monotonic()))

    def on_control(self, msg: Any) -> None:
        self._post(("ctl", msg, time.monotonic()))

    def _post(self, event: tuple[str, Any, float]) -> None:
        """Into the inbox, and wake the loop (a full socket buffer means a wake-up is
        already pending; a closed one, that the bridge is going)."""
        self.inbox.put(event)
        with contextlib.suppress(OSError):
            self._wake_tx.send(b"\0")

    def _drain_inbox(self) -> bool:
        """Apply the bus events; True when a new ``cmd`` for this vehicle came."""
        with contextlib.suppress(OSError):
            while self._wake_rx.recv(4096):
                pass
        new_cmd = False
        while True:
            try:
                kind, item, mono = self.inbox.get_nowait()
            except queue.Empty:
                return new_cmd
            if kind == "cmd":
                if item.agent != self.cfg.agent_id:
                    continue
                vel = tuple(float(c) for c in item.vel_mps)
                sent_ns = self._clocks.observe("cmd", int(item.t_ns), round(mono * 1e9),
                                               known_rate=1.0)
                self.guard.on_cmd(vel, mono, sent_ns / 1e9)  # type: ignore[arg-type]
                new_cmd = True
            elif kind == "alive":
                self.guard.on_alive(bool(item), mono)
            elif kind == "ctl" and item.target in ("*", self.cfg.agent_id):
                self._control(item.action)

    def _control(self, action: str) -> None:
        if self.telemetry.autopilot == "px4" and action in ("hold", "resume"):
            self._px4_hold_mode(action == "hold")
            return
        if not self.guard.control(action):
            return
        log.warning("%s: control %s -> LAND", self.cfg.agent_id, action)
        if self._task is not None:
            self._task.close()
            self._task = None
        if action == "emergency_stop":
            self._send_setpoint((0.0, 0.0, 0.0))  # zero velocity now, before the LAND
        self.streaming = False
        self._side_task = self.sequencer.set_mode("LAND")

    def _px4_hold_mode(self, hold: bool) -> None:
        """PX4: ``hold`` -> Hold (AUTO.LOITER), ``resume`` -> OFFBOARD again. Only after
        take-off and before a land; the setpoint stream goes on meanwhile (the agents'
        zero-velocity hold), so OFFBOARD can be taken back at once."""
        if self._task is not None or self.guard.latched is not None or not self.streaming:
            return
        if hold == self._held:
            return
        self._held = hold
        log.warning("%s: control %s -> %s", self.cfg.agent_id, "hold" if hold else "resume",
                    "AUTO.LOITER" if hold else "OFFBOARD")
        self._side_task = self.sequencer.set_mode("LOITER" if hold else "GUIDED")

    # ------------------------------------------------------------ MAVLink I/O
    def _poll(self, timeout_s: float) -> None:
        fd = getattr(self.conn, "fd", None)
        if timeout_s > 0:
            if fd is not None:
                try:
                    select.select([fd, self._wake_rx], [], [], timeout_s)
                except (OSError, ValueError):
                    time.sleep(min(timeout_s, 0.001))
            else:
                time.sleep(min(timeout_s, 0.001))
        if self._udp:
            self._poll_udp()
            return
        for _ in range(1000):  # bounded: never starve the setpoint stream
            try:
                msg = self.conn.recv_msg()
            except (OSError, mavlink2.MAVError, ValueError, IndexError, TypeError) as err:
                self.counters.malformed += 1
                log.debug("receive error: %s", err)
                continue
            if msg is None:
                return
            if self.counters.note(msg):
                self._handle_counted(msg)

    def _poll_udp(self) -> None:
        # One datagram is a whole number of packets: parse each on its own so garbage in
        # one cannot swallow the next (a stream parser would carry it over).
        for _ in range(1000):
            try:
                data = self.conn.recv()
            except OSError as err:
                log.debug("receive error: %s", err)
                return
            if not data:
                return
            for msg in parse_datagram(self.mav, data, self.counters):
                self._handle_counted(msg)

    def _handle_counted(self, msg: Any) -> None:
        try:
            self._handle(msg)
        except (ValueError, TypeError, OverflowError) as err:
            self.counters.malformed += 1
            log.warning("bad %s ignored: %s", msg.get_type(), err)

    def _handle(self, msg: Any) -> None:
        """Fold one autopilot message into the telemetry; ValueError: counted malformed."""
        if self.telemetry.handle(msg):
            self._new_position = True

    def _command_long(self, command: int, params: Sequence[float], confirmation: int) -> None:
        target = self.telemetry.target
        assert target is not None
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(target[0], target[1], command, confirmation, *p)

    def _send_setpoint(self, vel_enu: tuple[float, float, float]) -> None:
        target = self.telemetry.target
        if target is None:
            return
        n, e, d = enu_to_ned(vel_enu)
        yaw = yaw_enu_to_ned(self.cfg.yaw_enu_rad)
        t_boot_ms = int((time.monotonic() - self._t_start) * 1000) & 0xFFFFFFFF
        self.mav.set_position_target_local_ned_send(
            t_boot_ms, target[0], target[1], R.MAV_FRAME_LOCAL_NED,
            self.cfg.type_mask, 0.0, 0.0, 0.0, n, e, d, 0.0, 0.0, 0.0, yaw, 0.0,
        )

    def _start_stream(self) -> None:
        self.streaming = True
        self.guard.start_stream(time.monotonic())

    # ------------------------------------------------------------ watchdog and state
    def current_velocity(self, now: float) -> tuple[float, float, float] | None:
        """The setpoint to send now (ENU), or None to stop streaming (failsafe taken)."""
        vel, mode = self.guard.velocity(now)
        if mode is not None:
            self._side_task = self.sequencer.set_mode(mode)
        if vel is not None and self.telemetry.autopilot == "px4":
            return self.px4.shape(vel, self.telemetry.tel.local_pos_m)
        return vel

    def vehicle_state(self, seq: int) -> VehicleState:
        return self.telemetry.vehicle_state(seq, origin=self.cfg.origin, counters=self.counters,
                                            watchdog=self.guard.state, since_mono=self._t_start)

    # ------------------------------------------------------------ main loop
    def _resume(self, attr: str) -> None:
        task = getattr(self, attr)
        if task is None:
            return
        try:
            next(task)
        except StopIteration:
            setattr(self, attr, None)
        except BridgeError as err:
            setattr(self, attr, None)
            if attr == "_task":
                raise
            log.error("%s: %s", self.cfg.agent_id, err)

    def run(self, stop: threading.Event) -> int:
        """Serve until ``stop`` is set; returns 0, or raises BridgeError on a fatal
        start-up failure (after which the caller exits non-zero)."""
        period = 1.0 / self.cfg.rate_hz
        now = time.monotonic()
        next_sp = now
        next_state = now
        next_hb = now
        state_seq = 0
        self._task = self.sequencer.start_up()
        while not stop.is_set():
            now = time.monotonic()
            # the bus's events first: a cmd that arrived is the setpoint sent now
            new_cmd = self._drain_inbox()
            if self.streaming and (new_cmd or now >= next_sp):
                # deadline schedule: the k-th setpoint is due at t0 + k*period; if we fell
                # more than a period behind, resynchronise instead of bursting; a new cmd
                # is sent at once and the stream resumes a period after it
                next_sp = now + period if new_cmd else next_sp + period
                if next_sp < now:
                    next_sp = now + period
                vel = self.current_velocity(now)
                if vel is None:
                    self.streaming = False
                else:
                    self._send_setpoint(vel)
            elif not self.streaming:
                next_sp = max(next_sp, now)
            if now >= next_hb:
                next_hb = now + 1.0
                self.mav.heartbeat_send(R.MAV_TYPE_ONBOARD_CONTROLLER, R.MAV_AUTOPILOT_INVALID,
                                        0, 0, R.MAV_STATE_ACTIVE)
            if self.publish_state is not None and (now >= next_state or self._new_position):
                self._new_position = False
                next_state = now + 1.0 / self.cfg.state_hz
                state_seq += 1
                try:
                    self.publish_state(self.vehicle_state(state_seq))
                except ValueError as err:  # a telemetry value the schema refuses
                    log.warning("%s: state not published: %s", self.cfg.agent_id, err)
            self._resume("_task")
            self._resume("_side_task")
            wake = min(next_sp if self.streaming else now + _IDLE_WAIT_S, next_hb,
                       next_state if self.publish_state is not None else now + _IDLE_WAIT_S)
            if self._task is not None or self._side_task is not None:
                wake = min(wake, now + 0.01)
            self._poll(max(0.0, wake - time.monotonic()))
        return 0

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
        self._wake_rx.close()
        self._wake_tx.close()


# ---------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    from swarm.bus import add_bus_arguments

    p = argparse.ArgumentParser(
        prog="swarm bridge mavlink",
        description="Bridge an agent's velocity commands to an ArduPilot/PX4 autopilot.",
    )
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", help="agent id (as in the scenario)")
    who.add_argument("--ids", metavar="ID,ID,...",
                     help="a bridge host: these agents' bridges in one process on one zenoh "
                          "session (one --mavlink per id, in the same order)")
    p.add_argument("--mavlink", required=True, action="append", metavar="URL",
                   help="pymavlink URL: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "/dev/ttyACM0,921600 (once per id)")
    p.add_argument("--scenario", default="paper", help="scenario name or TOML path")
    p.add_argument("--arm", action="store_true", help="set GUIDED/OFFBOARD and arm")
    p.add_argument("--takeoff", type=float, metavar="ALT_M", help="take off to ALT_M (needs --arm)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes)")
    p.add_argument("--rate", type=float, default=20.0,
                   help="setpoint rate while no new cmd comes, Hz (>= 10; each new cmd is "
                   "sent at once)")
    p.add_argument("--state-hz", type=float, default=10.0,
                   help="VehicleState publishing rate, Hz (default 10)")
    p.add_argument("--telemetry-hz", type=float, default=10.0,
                   help="rate asked of the autopilot for LOCAL_POSITION_NED, "
                        "GLOBAL_POSITION_INT and ATTITUDE, Hz (default 10)")
    p.add_argument("--yaw-mode", choices=("hold", "ignore"), default="hold",
                   help="hold the scenario's yaw (0x09C7) or send velocity only (0x0DC7)")
    p.add_argument("--cmd-timeout", type=float, default=0.5,
                   help="cmd age, counted from when the agent sent it -> zero velocity, s")
    p.add_argument("--failsafe-timeout", type=float, default=2.0,
                   help="further seconds without cmd -> failsafe action")
    p.add_argument("--failsafe-action", choices=("loiter", "land"), default="land")
    p.add_argument("--heartbeat-timeout", type=float, default=30.0,
                   help="give up when no autopilot HEARTBEAT within this many seconds")
    p.add_argument("--ekf-timeout", type=float, default=120.0,
                   help="give up when the EKF has no position within this many seconds")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated vehicles' time factor: shortens the bound on waiting for "
                        "the EKF; the stream and the watchdog stay wall-clock")
    p.add_argument("--source-system", type=int, default=255, help="our MAVLink system id")
    add_log_options(p)
    add_bus_arguments(p)
    return p


def _ids_and_urls(args: argparse.Namespace) -> list[tuple[str, str]]:
    """(agent id, MAVLink URL) of each bridge of this process; ValueError naming the flag
    when the ids are empty or repeated or the --mavlink count differs."""
    ids = [args.id] if args.id is not None else [x.strip() for x in args.ids.split(",")]
    if any(not x for x in ids):
        raise ValueError(f"--ids: an empty id in {args.ids!r}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"--ids: an id given twice in {args.ids!r}")
    if len(args.mavlink) != len(ids):
        raise ValueError(f"{len(ids)} id(s) but {len(args.mavlink)} --mavlink URL(s): give "
                         "one --mavlink per id, in the same order")
    return list(zip(ids, args.mavlink, strict=True))


def _bridge_config(args: argparse.Namespace, scenario: Any, agent_id: str, url: str,
                   key: bytes | None) -> BridgeConfig:
    agent = scenario.agents[scenario.agent_index(agent_id)]
    return BridgeConfig(
        agent_id=agent_id, swarm=scenario.swarm, url=url, yaw_enu_rad=agent.yaw_rad,
        origin=(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m),
        arm=args.arm, takeoff_alt_m=args.takeoff, signing_key=key, rate_hz=args.rate,
        state_hz=args.state_hz, telemetry_hz=args.telemetry_hz,
        yaw_mode=args.yaw_mode, cmd_timeout_s=args.cmd_timeout,
        failsafe_timeout_s=args.failsafe_timeout, failsafe_action=args.failsafe_action,
        heartbeat_timeout_s=args.heartbeat_timeout,
        ekf_timeout_s=args.ekf_timeout / max(args.speed, 1.0),
        source_system=args.source_system,
    )


def _attach(bus: Any, cfg: BridgeConfig) -> tuple[MavlinkBridge, list[Any]]:
    """A bridge (its MAVLink link opened) on ``bus``: its state publisher, its cmd,
    control and agent-liveliness subscriptions and its token; returns the bridge and
    those handles (undeclared by the caller when the bridge ends in a host)."""
    from swarm.keys import agent_key, alive_key, ctl_key
    from swarm.messages import Control, VelocityCmd

    state_pub = bus.publisher(agent_key(cfg.swarm, cfg.agent_id, "state"), reliable=False)
    bridge = MavlinkBridge(cfg, publish_state=state_pub.put)
    handles = [
        state_pub,
        bus.subscribe(agent_key(cfg.swarm, cfg.agent_id, "cmd"), VelocityCmd,
                      lambda _k, m: bridge.on_cmd(m)),
        bus.subscribe(ctl_key(cfg.swarm), Control, lambda _k, m: bridge.on_control(m)),
        bus.subscribe_liveliness(alive_key(cfg.swarm, cfg.agent_id),
                                 lambda _k, alive: bridge.on_alive(alive)),
        bus.liveliness_token(bridge_alive_key(cfg.swarm, cfg.agent_id)),
    ]
    return bridge, handles


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bridge mavlink``: run until SIGINT/SIGTERM; exit 1 on a fatal MAVLink error
    (in a host: of any of its bridges, the others running on until the stop)."""
    args = build_parser().parse_args(argv)

    setup_logging(args)
    from swarm.bus import Bus, BusError, options_from_args
    from swarm.config import ConfigError, load_scenario

    prog = "swarm bridge mavlink"
    try:
        pairs = _ids_and_urls(args)
        scenario = load_scenario(args.scenario)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        cfgs = [_bridge_config(args, scenario, a, url, key) for a, url in pairs]
        opts = options_from_args(args)
    except (ConfigError, SigningKeyError, KeyError, ValueError) as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 2
    stop = stop_event_on_signals()
    try:
        bus = Bus.open(opts)
    except BusError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    settle_heap()
    try:
        if args.id is not None:
            return _run_one(bus, cfgs[0], stop)
        return _run_host(bus, cfgs, stop)
    finally:
        bus.close()


def _run_one(bus: Any, cfg: BridgeConfig, stop: threading.Event) -> int:
    """One bridge in this thread (the real deployment: one process per UAV)."""
    bridge: MavlinkBridge | None = None
    try:
        bridge, _handles = _attach(bus, cfg)
        return bridge.run(stop)
    except BridgeError as err:
        print(f"swarm bridge mavlink {cfg.agent_id}: {err}", file=sys.stderr)
        return 1
    finally:
        if bridge is not None:
            bridge.close()


def _run_host(bus: Any, cfgs: list[BridgeConfig], stop: threading.Event) -> int:
    """K bridges on one shared session, each :meth:`MavlinkBridge.run` in its own thread
    (each bridge is single-threaded on its own state). A bridge that fails ends alone:
    its link closed, its token and subscriptions undeclared (its agent holds: "own
    bridge gone"), the others run on. Returns 1 if any failed, else 0 (at the stop)."""
    failed: list[str] = []

    def serve(cfg: BridgeConfig) -> None:
        bridge: MavlinkBridge | None = None
        handles: list[Any] = []
        try:
            bridge, handles = _attach(bus, cfg)
            bridge.run(stop)
        except Exception as err:  # a host must not lose the others to one bridge
            failed.append(cfg.agent_id)
            print(f"swarm bridge mavlink {cfg.agent_id}: {err}", file=sys.stderr, flush=True)
        finally:
            for handle in handles:
                handle.undeclare()
            if bridge is not None:
                bridge.close()

    threads = [threading.Thread(target=serve, args=(cfg,), name=f"bridge-{cfg.agent_id}",
                                daemon=True) for cfg in cfgs]
    for t in threads:
        t.start()
    while not stop.wait(0.5) and any(t.is_alive() for t in threads):
        pass
    stop.set()  # every bridge gone by itself: nothing left to serve
    for t in threads:
        t.join(timeout=5.0)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
