"""MAVLink bridge: an agent's ``cmd`` -> autopilot setpoints, autopilot telemetry -> ``state``.

``swarm bridge mavlink --id ID --mavlink URL`` (URL as pymavlink takes it: ``udpin:``,
``udpout:``, ``tcp:``, or a serial device with ``,BAUD``).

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
   wait for the altitude; PX4: stream setpoints (> 2 Hz) for >= 1.2 s, OFFBOARD (custom
   main mode 6), arm, climb by velocity to ``--takeoff``.
4. Streaming: SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED at ``--rate`` Hz on a
   deadline schedule, from the latest ``cmd``: ENU -> NED (north = y, east = x, down =
   -z) with a held yaw (type_mask 0x09C7, yaw_ned = pi/2 - the scenario's yaw) or
   velocity only (``--yaw-mode ignore``, 0x0DC7). The command's yaw rate is not used: the
   cameras' sectors are fixed to the body, so the heading is held.

Watchdog (monotonic clock of this process, from each ``cmd``'s arrival): a ``cmd`` older
than ``--cmd-timeout`` (0.5 s), or the agent's liveliness token gone -> zero velocity
(``watchdog = "zero"``); still nothing after a further ``--failsafe-timeout`` -> the
``--failsafe-action`` (LOITER/hold or LAND), after which streaming stops and the autopilot
holds or lands on its own (``watchdog = "failsafe:<action>"``, latched). Before the first
``cmd`` the clock starts when streaming starts.

Controls on ``swarm/<swarm>/ctl``: ``land`` -> LAND; ``emergency_stop`` -> zero velocity at
once, then LAND (latched). We do not force-disarm: that would drop the drone from the
sky; an operator who must cut the motors does it on the RC link.

Published: ``VehicleState`` on ``swarm/<swarm>/<id>/state`` (latest-wins) right after each
new GLOBAL_POSITION_INT (so an agent flying on the autopilot's positions gets each one
as soon as it arrives, not up to a state period later), and at ``--state-hz`` when no
position came; a liveliness token ``swarm/<swarm>/<id>/alive/bridge``
(:func:`bridge_alive_key`). ``VehicleState.pos_t_ns`` is when the autopilot measured that
position: its ``time_boot_ms`` mapped to our wall clock with a one-way-delay-robust
offset estimate (:class:`swarm.clock.OffsetEstimator`), never later than the arrival. A
GLOBAL_POSITION_INT without a fix (ArduPilot sends lat = lon = 0 before it has one) is
not a position: ``scenario_pos_m`` stays None until the first real one.

Signing: ``--signing-key FILE`` (32 bytes) signs what we send and rejects unsigned or
wrongly signed packets, which are counted in ``VehicleState.rejected_signing``; bytes that
do not parse are counted in ``malformed``. Neither ever stops the bridge.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import select
import sys
import threading
import time
from collections.abc import Generator, Sequence
from dataclasses import dataclass
from typing import Any, Final

from bridges._mav import (
    COPTER_MODES,
    PX4_MODES,
    TYPE_MASK_VEL,
    TYPE_MASK_VEL_YAW,
    LinkCounters,
    SigningKeyError,
    cmd_name,
    copter_mode_name,
    ekf_ready,
    enu_to_ned,
    geodetic_to_enu,
    load_signing_key,
    mavlink2,
    ned_to_enu,
    parse_datagram,
    px4_mode_name,
    result_name,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from swarm.clock import OffsetEstimator
from swarm.errors import SwarmError
from swarm.process import add_log_options, setup_logging, stop_event_on_signals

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
_STEP = Generator[None, None, Any]  # a sequencer step: resumed once per loop turn
_IDLE_WAIT_S: Final[float] = 0.05



def _finite(kind: str, values: tuple[float, ...]) -> tuple[float, ...]:
    """``values`` if all are finite; a ValueError naming the message otherwise.

    A NaN stored in the telemetry would make every later VehicleState unencodable, so
    such a message is refused (and counted malformed) instead.
    """
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{kind}: non-finite field in {values}")
    return values

class BridgeError(SwarmError, RuntimeError):
    """The bridge cannot go on (no heartbeat, EKF never ready, take-off not reached)."""


class CommandError(BridgeError):
    """A MAVLink command was refused or never acknowledged.

    Attributes: command (MAV_CMD id), result (MAV_RESULT or None for no ACK).
    """

    def __init__(self, command: int, result: int | None, detail: str = "") -> None:
        self.command = command
        self.result = result
        what = "no COMMAND_ACK" if result is None else result_name(result)
        text = f"{cmd_name(command)}: {what}"
        super().__init__(f"{text} ({detail})" if detail else text)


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


@dataclass
class _Telemetry:
    """Latest autopilot telemetry (ENU where it says so; None = not received yet)."""

    mode: str = "UNKNOWN"
    armed: bool = False
    local_pos_m: tuple[float, float, float] | None = None
    local_vel_mps: tuple[float, float, float] | None = None
    yaw_rad: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    relative_alt_m: float | None = None
    battery_v: float | None = None
    battery_pct: float | None = None
    ekf_flags: int | None = None
    heartbeat_mono: float | None = None
    statustext: str = ""
    #: when the autopilot measured lat/lon/alt (our wall clock, ns), see the module doc
    pos_t_ns: int | None = None


class MavlinkBridge:
    """One vehicle's bridge: a pymavlink connection, the sequencer and the watchdog.

    Single-threaded: :meth:`run` owns all state. Bus callbacks (zenoh threads) only put
    into ``self.inbox``; :meth:`on_cmd`, :meth:`on_alive`, :meth:`on_control` are the
    thread-safe entry points. ``publish_state(VehicleState)`` is called at ``state_hz``.
    """

    def __init__(self, config: BridgeConfig, *, publish_state: Any = None) -> None:
        from pymavlink import mavutil

        self.cfg = config
        self.publish_state = publish_state
        self.inbox: queue.SimpleQueue[tuple[str, Any, float]] = queue.SimpleQueue()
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
        self.tel = _Telemetry()
        self.target: tuple[int, int] | None = None
        self.autopilot = "unknown"
        self._t_start = time.monotonic()
        self._acks: dict[int, tuple[int, float]] = {}  # command -> (result, mono)
        self.streaming = False
        self._stream_since: float | None = None
        self._cmd_vel_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._cmd_mono: float | None = None
        self._agent_alive: bool | None = None
        self._lost_mono: float | None = None
        self._override_vel: tuple[float, float, float] | None = None
        self.watchdog = "start"
        self._latched: str | None = None  # "land", "estop", "failsafe:<action>"
        self._seq_state = 0
        self.error: BaseException | None = None
        self.sent_setpoints = 0
        self._task: _STEP | None = None
        self._side_task: _STEP | None = None
        self._boot_clock = OffsetEstimator()
        self._new_position = False  # a GLOBAL_POSITION_INT not yet published in a state

    # ------------------------------------------------------------ bus entry points
    def on_cmd(self, msg: Any) -> None:
        self.inbox.put(("cmd", msg, time.monotonic()))

    def on_alive(self, alive: bool) -> None:
        self.inbox.put(("alive", alive, time.monotonic()))

    def on_control(self, msg: Any) -> None:
        self.inbox.put(("ctl", msg, time.monotonic()))

    def _drain_inbox(self) -> None:
        while True:
            try:
                kind, item, mono = self.inbox.get_nowait()
            except queue.Empty:
                return
            if kind == "cmd":
                if item.agent != self.cfg.agent_id:
                    continue
                self._cmd_vel_enu = tuple(float(c) for c in item.vel_mps)  # type: ignore[assignment]
                self._cmd_mono = mono
            elif kind == "alive":
                self._agent_alive = bool(item)
                self._lost_mono = None if item else mono
                if not item:
                    log.warning("%s: agent liveliness lost -> zero velocity", self.cfg.agent_id)
            elif kind == "ctl" and item.target in ("*", self.cfg.agent_id):
                self._control(item.action)

    def _control(self, action: str) -> None:
        if action in ("land", "emergency_stop") and self._latched not in ("land", "estop"):
            log.warning("%s: control %s -> LAND", self.cfg.agent_id, action)
            self._latched = "estop" if action == "emergency_stop" else "land"
            self.watchdog = self._latched
            if self._task is not None:
                self._task.close()
                self._task = None
            if action == "emergency_stop":
                self._send_setpoint((0.0, 0.0, 0.0))  # zero velocity now, before the LAND
            self.streaming = False
            self._side_task = self._set_mode_step("LAND")

    # ------------------------------------------------------------ MAVLink I/O
    def _poll(self, timeout_s: float) -> None:
        fd = getattr(self.conn, "fd", None)
        if timeout_s > 0:
            if fd is not None:
                try:
                    select.select([fd], [], [], timeout_s)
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
                try:
                    self._handle(msg)
                except (ValueError, TypeError, OverflowError) as err:
                    self.counters.malformed += 1
                    log.warning("bad %s ignored: %s", msg.get_type(), err)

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
                try:
                    self._handle(msg)
                except (ValueError, TypeError, OverflowError) as err:
                    self.counters.malformed += 1
                    log.warning("bad %s ignored: %s", msg.get_type(), err)

    def _handle(self, msg: Any) -> None:
        """Fold one autopilot message into the telemetry; ValueError: counted malformed."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            if msg.autopilot == R.MAV_AUTOPILOT_INVALID or src[1] != 1:
                return  # a GCS, a camera, another companion computer
            if self.target is None:
                self.target = src
                self.autopilot = "px4" if msg.autopilot == R.MAV_AUTOPILOT_PX4 else "ardupilot"
                log.info("%s: found %s autopilot, system %d component %d", self.cfg.agent_id,
                         self.autopilot, *src)
            if src != self.target:
                return
            self.tel.heartbeat_mono = time.monotonic()
            self.tel.armed = bool(msg.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)
            self.tel.mode = (px4_mode_name(msg.custom_mode) if self.autopilot == "px4"
                             else copter_mode_name(msg.custom_mode))
            return
        if self.target is None or src[0] != self.target[0]:
            return
        if kind == "COMMAND_ACK":
            self._acks[msg.command] = (msg.result, time.monotonic())
        elif kind == "LOCAL_POSITION_NED":
            pos = _finite(kind, (msg.x, msg.y, msg.z))
            vel = _finite(kind, (msg.vx, msg.vy, msg.vz))
            self.tel.local_pos_m = ned_to_enu(pos)
            self.tel.local_vel_mps = ned_to_enu(vel)
        elif kind == "GLOBAL_POSITION_INT":
            self.tel.relative_alt_m = msg.relative_alt / 1000.0
            if msg.lat == 0 and msg.lon == 0:
                return  # no fix yet: not a place on Earth to fly from
            self.tel.lat_deg = msg.lat / 1e7
            self.tel.lon_deg = msg.lon / 1e7
            self.tel.alt_m = msg.alt / 1000.0
            self.tel.pos_t_ns = self._sample_time_ns(int(msg.time_boot_ms))
            self._new_position = True
        elif kind == "ATTITUDE":
            self.tel.yaw_rad = yaw_ned_to_enu(_finite(kind, (msg.yaw,))[0])
        elif kind == "SYS_STATUS":
            mv, pct = msg.voltage_battery, msg.battery_remaining
            self.tel.battery_v = mv / 1000.0 if mv != 65535 else None
            self.tel.battery_pct = float(pct) if pct >= 0 else None
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            self.tel.ekf_flags = int(msg.flags)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            self.tel.statustext = text
            log.info("%s autopilot: %s", self.cfg.agent_id, text)

    def _sample_time_ns(self, time_boot_ms: int) -> int:
        """Our wall-clock time of an autopilot sample stamped ``time_boot_ms``.

        Never after its arrival (now) and never before the previous sample's time, so an
        agent that steps on these times sees them strictly increase.
        """
        now_ns = time.time_ns()
        boot_ns = time_boot_ms * 1_000_000
        self._boot_clock.add(boot_ns, now_ns)
        mapped = self._boot_clock.to_local(boot_ns)
        t_ns = now_ns if mapped is None else min(now_ns, mapped)
        prev = self.tel.pos_t_ns
        if prev is not None and t_ns <= prev:
            t_ns = min(now_ns, prev + 1)
        return t_ns

    def _command_long(self, command: int, params: Sequence[float], confirmation: int) -> None:
        assert self.target is not None
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.target[0], self.target[1], command, confirmation, *p)

    def _send_setpoint(self, vel_enu: tuple[float, float, float]) -> None:
        if self.target is None:
            return
        n, e, d = enu_to_ned(vel_enu)
        yaw = yaw_enu_to_ned(self.cfg.yaw_enu_rad)
        t_boot_ms = int((time.monotonic() - self._t_start) * 1000) & 0xFFFFFFFF
        self.mav.set_position_target_local_ned_send(
            t_boot_ms, self.target[0], self.target[1], R.MAV_FRAME_LOCAL_NED,
            self.cfg.type_mask, 0.0, 0.0, 0.0, n, e, d, 0.0, 0.0, 0.0, yaw, 0.0,
        )
        self.sent_setpoints += 1

    # ------------------------------------------------------------ sequencer steps
    def _wait(self, seconds: float) -> _STEP:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            yield

    def command(self, command: int, params: Sequence[float]) -> _STEP:
        """Send ``command`` until its COMMAND_ACK says ACCEPTED (see the module doc)."""
        last: int | None = None
        for attempt in range(self.cfg.retries):
            self._acks.pop(command, None)
            sent = time.monotonic()
            self._command_long(command, params, attempt)
            deadline = sent + self.cfg.ack_timeout_s
            while time.monotonic() < deadline:
                ack = self._acks.get(command)
                if ack is None:
                    yield
                    continue
                result = ack[0]
                if result == R.MAV_RESULT_ACCEPTED:
                    return
                if result == R.MAV_RESULT_IN_PROGRESS:
                    self._acks.pop(command, None)
                    deadline = time.monotonic() + self.cfg.ack_timeout_s
                    continue
                last = result
                if result != R.MAV_RESULT_TEMPORARILY_REJECTED:
                    raise CommandError(command, result, self._detail())
                yield from self._wait(max(0.0, deadline - time.monotonic()))
                break
        raise CommandError(command, last, self._detail(self.cfg.retries))

    def _detail(self, attempts: int | None = None) -> str:
        parts = []
        if attempts is not None:
            parts.append(f"after {attempts} attempts")
        if self.tel.statustext:
            parts.append(f"autopilot said {self.tel.statustext!r}")
        if self.counters.rejected_signing:
            parts.append(f"{self.counters.rejected_signing} packets rejected for bad signature")
        return "; ".join(parts)

    def _set_mode_step(self, mode: str) -> _STEP:
        """DO_SET_MODE for ``mode``: ArduCopter names (GUIDED, LOITER, LAND) map to PX4's
        OFFBOARD, AUTO.LOITER, AUTO.LAND on PX4."""
        flag = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.autopilot == "px4":
            px4 = {"GUIDED": "OFFBOARD", "LOITER": "AUTO.LOITER", "LAND": "AUTO.LAND"}.get(
                mode, mode)
            main, sub = PX4_MODES[px4]
            yield from self.command(R.MAV_CMD_DO_SET_MODE, (flag, main, sub))
        else:
            yield from self.command(R.MAV_CMD_DO_SET_MODE, (flag, COPTER_MODES[mode]))
        log.info("%s: mode %s accepted", self.cfg.agent_id, mode)

    def _sequence(self) -> _STEP:
        cfg = self.cfg
        end = time.monotonic() + cfg.heartbeat_timeout_s
        while self.target is None:
            if time.monotonic() > end:
                raise BridgeError(
                    f"no autopilot HEARTBEAT on {cfg.url} within {cfg.heartbeat_timeout_s:g} s"
                    + (f" ({self._detail()})" if self._detail() else "")
                )
            yield
        fast_us = 1e6 / cfg.telemetry_hz
        slow_us = 1e6 / min(cfg.telemetry_hz, cfg.slow_telemetry_hz)
        ekf_msg = (R.MAVLINK_MSG_ID_ESTIMATOR_STATUS if self.autopilot == "px4"
                   else R.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
        for msg_id in (R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                       R.MAVLINK_MSG_ID_ATTITUDE, R.MAVLINK_MSG_ID_SYS_STATUS, ekf_msg):
            slow = msg_id in (R.MAVLINK_MSG_ID_SYS_STATUS, ekf_msg)
            interval_us = slow_us if slow else fast_us
            try:
                yield from self.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval_us))
            except CommandError as err:
                if msg_id in (ekf_msg, R.MAVLINK_MSG_ID_SYS_STATUS) and err.result is not None:
                    log.warning("%s: %s (continuing without it)", cfg.agent_id, err)
                    continue
                raise
        if not cfg.arm:
            self._start_stream()
            return
        end = time.monotonic() + cfg.ekf_timeout_s
        while self.tel.ekf_flags is None or not ekf_ready(self.tel.ekf_flags):
            if time.monotonic() > end:
                flags = "none received" if self.tel.ekf_flags is None else hex(self.tel.ekf_flags)
                raise BridgeError(f"EKF has no position estimate after {cfg.ekf_timeout_s:g} s "
                                  f"(flags {flags})")
            yield
        log.info("%s: EKF ready", cfg.agent_id)
        if self.autopilot == "px4":
            yield from self._px4_takeoff()
        else:
            yield from self._ardupilot_takeoff()

    def _ardupilot_takeoff(self) -> _STEP:
        cfg = self.cfg
        # A restarted bridge may find its vehicle flying: ArduCopter refuses NAV_TAKEOFF
        # unless landed, so then GUIDED (and the stream) is all it takes to pick up again.
        end = time.monotonic() + 2.0
        while self._altitude() is None and time.monotonic() < end:
            yield
        alt = self._altitude()
        airborne = (self.tel.armed and alt is not None and cfg.takeoff_alt_m is not None
                    and alt >= 0.5 * cfg.takeoff_alt_m)
        yield from self._set_mode_step("GUIDED")
        yield from self.command(R.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        log.info("%s: armed", cfg.agent_id)
        if airborne:
            log.info("%s: already airborne at %.2f m: no take-off", cfg.agent_id, alt)
        elif cfg.takeoff_alt_m is not None:
            # within DISARM_DELAY of arming, or ArduCopter disarms again
            try:
                yield from self.command(R.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0,
                                                                cfg.takeoff_alt_m))
            except CommandError as err:
                # A resend after a lost ACK: the first one took, and ArduCopter refuses a
                # take-off while it climbs ("need ... landed"). Climbing means it took.
                alt = self._altitude()
                if err.result != R.MAV_RESULT_FAILED or alt is None or alt < 0.1:
                    raise
                log.warning("%s: take-off already under way at %.2f m (its ACK was lost)",
                            cfg.agent_id, alt)
            yield from self._wait_altitude(cfg.takeoff_alt_m)
        self._start_stream()

    def _px4_takeoff(self) -> _STEP:
        cfg = self.cfg
        self._override_vel = (0.0, 0.0, 0.0)
        self._start_stream()  # PX4 refuses OFFBOARD without a live stream
        yield from self._wait(cfg.prestream_s)
        yield from self._set_mode_step("GUIDED")
        yield from self.command(R.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        log.info("%s: armed", cfg.agent_id)
        if cfg.takeoff_alt_m is not None:
            self._override_vel = (0.0, 0.0, cfg.climb_mps)
            yield from self._wait_altitude(cfg.takeoff_alt_m - 0.1)
        self._override_vel = None
        self._cmd_mono = None
        self._stream_since = time.monotonic()  # watchdog counts from the end of take-off

    def _altitude(self) -> float | None:
        if self.tel.local_pos_m is not None:
            return self.tel.local_pos_m[2]
        return self.tel.relative_alt_m

    def _wait_altitude(self, alt_m: float) -> _STEP:
        end = time.monotonic() + 30.0 + alt_m / 0.5
        while True:
            alt = self._altitude()
            if alt is not None and alt >= 0.95 * alt_m:
                log.info("%s: take-off reached %.2f m", self.cfg.agent_id, alt)
                return
            if time.monotonic() > end:
                raise BridgeError(f"take-off to {alt_m:g} m not reached (altitude {alt})")
            yield

    def _start_stream(self) -> None:
        self.streaming = True
        self._stream_since = time.monotonic()
        self.watchdog = "ok"

    # ------------------------------------------------------------ watchdog
    def current_velocity(self, now: float) -> tuple[float, float, float] | None:
        """The setpoint to send now (ENU), or None to stop streaming (failsafe taken)."""
        if self._override_vel is not None:
            return self._override_vel
        if self._latched is not None:
            return None
        since = self._cmd_mono if self._cmd_mono is not None else self._stream_since
        age = now - (since if since is not None else now)
        lost = self._agent_alive is False
        if not lost and self._cmd_mono is not None and age <= self.cfg.cmd_timeout_s:
            self.watchdog = "ok"
            return self._cmd_vel_enu
        stale_for = age - self.cfg.cmd_timeout_s
        if lost and self._lost_mono is not None:
            stale_for = max(stale_for, now - self._lost_mono)
        if stale_for > self.cfg.failsafe_timeout_s:
            action = self.cfg.failsafe_action
            self._latched = f"failsafe:{action}"
            self.watchdog = self._latched
            log.warning("%s: no fresh cmd for %.2f s -> %s", self.cfg.agent_id, age,
                        action.upper())
            self._side_task = self._set_mode_step("LAND" if action == "land" else "LOITER")
            return None
        if self.watchdog != "zero":
            log.warning("%s: cmd stale (%.2f s%s) -> zero velocity", self.cfg.agent_id, age,
                        ", agent gone" if lost else "")
        self.watchdog = "zero"
        return (0.0, 0.0, 0.0)

    # ------------------------------------------------------------ state
    def vehicle_state(self, seq: int) -> Any:
        from swarm.messages import VehicleState

        t = self.tel
        now = time.monotonic()
        scen = None
        if self.cfg.origin is not None and t.lat_deg is not None and t.lon_deg is not None:
            try:
                scen = geodetic_to_enu(t.lat_deg, t.lon_deg, t.alt_m or 0.0, self.cfg.origin)
            except ValueError:
                scen = None
        hb = t.heartbeat_mono if t.heartbeat_mono is not None else self._t_start
        lat_ok = t.lat_deg is not None and -90 <= t.lat_deg <= 90
        lon_ok = t.lon_deg is not None and -180 <= t.lon_deg <= 180
        return VehicleState(
            agent=self.cfg.agent_id, t_ns=time.time_ns(), seq=seq, autopilot=self.autopilot,
            mode=t.mode, armed=t.armed, local_pos_m=t.local_pos_m, local_vel_mps=t.local_vel_mps,
            yaw_rad=t.yaw_rad, lat_deg=t.lat_deg if lat_ok else None,
            lon_deg=t.lon_deg if lon_ok else None, alt_m=t.alt_m, scenario_pos_m=scen,
            pos_t_ns=t.pos_t_ns if scen is not None else None,
            heartbeat_age_s=max(0.0, now - hb), battery_v=t.battery_v,
            battery_pct=(min(100.0, max(0.0, t.battery_pct)) if t.battery_pct is not None
                         else None),
            link_lost=self.counters.lost, link_received=self.counters.received,
            rejected_signing=self.counters.rejected_signing, malformed=self.counters.malformed,
            watchdog=self.watchdog,
        )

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
        self._task = self._sequence()
        while not stop.is_set():
            now = time.monotonic()
            if self.streaming and now >= next_sp:
                # deadline schedule: the k-th setpoint is due at t0 + k*period; if we fell
                # more than a period behind, resynchronise instead of bursting
                next_sp += period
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
            self._drain_inbox()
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


# ---------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    from swarm.bus import add_bus_arguments

    p = argparse.ArgumentParser(
        prog="swarm bridge mavlink",
        description="Bridge an agent's velocity commands to an ArduPilot/PX4 autopilot.",
    )
    p.add_argument("--id", required=True, help="agent id (as in the scenario)")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="pymavlink URL: udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
                        "/dev/ttyACM0,921600")
    p.add_argument("--scenario", default="paper", help="scenario name or TOML path")
    p.add_argument("--arm", action="store_true", help="set GUIDED/OFFBOARD and arm")
    p.add_argument("--takeoff", type=float, metavar="ALT_M", help="take off to ALT_M (needs --arm)")
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes)")
    p.add_argument("--rate", type=float, default=20.0, help="setpoint rate, Hz (>= 10)")
    p.add_argument("--state-hz", type=float, default=10.0,
                   help="VehicleState publishing rate, Hz (default 10)")
    p.add_argument("--telemetry-hz", type=float, default=10.0,
                   help="rate asked of the autopilot for LOCAL_POSITION_NED, "
                        "GLOBAL_POSITION_INT and ATTITUDE, Hz (default 10)")
    p.add_argument("--yaw-mode", choices=("hold", "ignore"), default="hold",
                   help="hold the scenario's yaw (0x09C7) or send velocity only (0x0DC7)")
    p.add_argument("--cmd-timeout", type=float, default=0.5, help="cmd age -> zero velocity, s")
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


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bridge mavlink``: run until SIGINT/SIGTERM; exit 1 on a fatal MAVLink error."""
    args = build_parser().parse_args(argv)

    setup_logging(args)
    from swarm.bus import Bus, BusError, options_from_args
    from swarm.config import ConfigError, load_scenario
    from swarm.keys import agent_key, alive_key, ctl_key
    from swarm.messages import Control, VelocityCmd

    prog = "swarm bridge mavlink"
    try:
        scenario = load_scenario(args.scenario)
        agent = scenario.agents[scenario.agent_index(args.id)]
        key = load_signing_key(args.signing_key) if args.signing_key else None
        cfg = BridgeConfig(
            agent_id=args.id, swarm=scenario.swarm, url=args.mavlink, yaw_enu_rad=agent.yaw_rad,
            origin=(scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m),
            arm=args.arm, takeoff_alt_m=args.takeoff, signing_key=key, rate_hz=args.rate,
            state_hz=args.state_hz, telemetry_hz=args.telemetry_hz,
            yaw_mode=args.yaw_mode, cmd_timeout_s=args.cmd_timeout,
            failsafe_timeout_s=args.failsafe_timeout, failsafe_action=args.failsafe_action,
            heartbeat_timeout_s=args.heartbeat_timeout,
            ekf_timeout_s=args.ekf_timeout / max(args.speed, 1.0),
            source_system=args.source_system,
        )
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
    bridge: MavlinkBridge | None = None
    try:
        state_pub = bus.publisher(agent_key(cfg.swarm, cfg.agent_id, "state"), reliable=False)
        bridge = MavlinkBridge(cfg, publish_state=state_pub.put)
        b = bridge
        bus.subscribe(agent_key(cfg.swarm, cfg.agent_id, "cmd"), VelocityCmd,
                      lambda _k, m: b.on_cmd(m))
        bus.subscribe(ctl_key(cfg.swarm), Control, lambda _k, m: b.on_control(m))
        bus.subscribe_liveliness(alive_key(cfg.swarm, cfg.agent_id),
                                 lambda _k, alive: b.on_alive(alive))
        bus.liveliness_token(bridge_alive_key(cfg.swarm, cfg.agent_id))
        return bridge.run(stop)
    except BridgeError as err:
        print(f"{prog} {args.id}: {err}", file=sys.stderr)
        return 1
    finally:
        if bridge is not None:
            bridge.close()
        bus.close()


if __name__ == "__main__":
    raise SystemExit(main())
