"""Simulated multicopters that speak MAVLink as ArduCopter (or PX4) does, and their UWB tags.

``swarm vehicles --scenario S`` hosts the scenario's N vehicles in one process. Vehicle k
(0-based, in scenario order) is system id k + 1, component 1, and listens on UDP
``HOST:base_port + 10*k`` (SITL's instance spacing; default base port 5760, host
127.0.0.1). It answers the last address that sent it a valid (and, with signing, correctly
signed) packet, so connect with ``--mavlink udpout:127.0.0.1:<port>``.

What it copies from ArduCopter 4.7 (DESIGN.md "ArduCopter behaviour"):

* HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, copter custom modes
  STABILIZE 0, GUIDED 4, LOITER 5, RTL 6, LAND 9). Nothing else until asked for with
  MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED (relative to the vehicle's own home),
  GLOBAL_POSITION_INT (scenario origin + position), ATTITUDE, SYS_STATUS,
  EKF_STATUS_REPORT, HOME_POSITION.
* The EKF gate: GUIDED, LOITER and arming are refused (MAV_RESULT_FAILED and a STATUSTEXT
  "PreArm: Need Position Estimate") until ``--ekf-delay`` seconds after boot.
* MAV_CMD_NAV_TAKEOFF (GUIDED, armed, landed; param7 = altitude above home, m), climbing
  at 2.5 m/s; velocity setpoints are ignored while taking off and do not lift a landed
  copter. An armed copter that has not taken off disarms after DISARM_DELAY = 10 s.
* SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED honouring type_mask: velocity,
  with an absolute yaw, a yaw rate, or (yaw ignored) turning to face the direction of
  travel. Setpoints expire after GUID_TIMEOUT = 3 s: the copter stops and holds.
* LAND descends at 0.5 m/s and disarms on touch-down; LOITER holds position.

With ``--autopilot px4``: HEARTBEAT from MAV_AUTOPILOT_PX4 with PX4 custom modes (main
mode in bits 16-23, sub mode in 24-31), ESTIMATOR_STATUS instead of EKF_STATUS_REPORT,
the OFFBOARD rule (the switch is refused with MAV_RESULT_TEMPORARILY_REJECTED unless
setpoints have been arriving for >= 1 s with no gap over 0.5 s, i.e. > 2 Hz), climbing by
velocity in OFFBOARD, and the offboard-loss failsafe: no setpoint for COM_OF_LOSS_T = 1 s
-> AUTO.LOITER (hold; PX4's action is configurable, hold is what we copy).

Time. Simulated time runs ``--speed`` times wall time; every MAVLink rate and timeout
above is in simulated seconds. A fleet that falls behind (this process starved of CPU,
as the overload test does to the whole swarm) acts on each datagram at its arrival, the
kernel's stamp, with the physics stepped to it (``Fleet.catch_up``): an autopilot is not
starved by its companion computer's load. Kinematics (the scenario's ``[vehicle]`` model of the
autopilot's velocity response, by default ArduCopter's as identified on SITL, and wind)
come from :mod:`swarm.sim`. Each vehicle also acts as its UAV's UWB tag: ``uwb`` samples
(true ENU position plus the scenario's noise, dropouts and NLOS bias) at the scenario's
UWB rate (simulated time) on ``swarm/<swarm>/<agent>/uwb``. The tags range in turn, as
UWB tags sharing one channel do (Pozyx polls them one after another): tag k of n is
sampled at phase k/(n·rate) of each period, not all at once (tags closer than
``UWB_MIN_SLOT_S`` of wall time share the slot of the first of them). (All at once, every agent
of a large swarm would wake in the same millisecond and queue for the CPU.)

Robustness: every datagram is parsed on its own; malformed datagrams and packets with a
bad or missing signature are counted and dropped, never acted on.

``--trace FILE`` writes JSON lines: ``sp`` (each setpoint's arrival, monotonic ns), ``ev``
(mode changes, arming, timeouts), ``state`` (positions, 10 Hz wall) and ``stats``
(counters, 1 Hz wall and at exit); the benchmark and the tests read it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import selectors
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import IO, TYPE_CHECKING, Any, Final

import numpy as np

from bridges._mav import (
    COPTER_MODES,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MODES,
    LinkCounters,
    copter_mode_name,
    enable_signing,
    enu_to_geodetic,
    load_signing_key,
    mask_uses,
    mavlink2,
    ned_to_enu,
    parse_datagram,
    px4_custom_mode,
    px4_mode_name,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from swarm.process import add_log_options, settle_heap, setup_logging, stop_event_on_signals

if TYPE_CHECKING:
    from swarm.config import Scenario

log = logging.getLogger("swarm.vehicles")

__all__ = ["Fleet", "SimVehicle", "UwbPublisher", "VehicleParams", "main", "vehicle_port"]

DEFAULT_BASE_PORT: Final[int] = 5760
PORT_STRIDE: Final[int] = 10
#: the physics' longest sub-step, simulated s
SUBSTEP_S: Final[float] = 0.02
#: physics this many ticks behind (starved, not jitter): Fleet.catch_up, datagrams first
CATCH_UP_TICKS: Final[float] = 5.0
_FORCE_DISARM_MAGIC: Final[int] = 21196
_EKF_OK_FLAGS: Final[int] = 0x37F  # attitude, velocities, positions (rel/abs), predictions
_EKF_BOOT_FLAGS: Final[int] = mavlink2.EKF_ATTITUDE | mavlink2.EKF_CONST_POS_MODE
_STREAMABLE: Final[frozenset[int]] = frozenset(
    {
        mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE,
        mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    }
)


#: Least wall time between two UWB slots (see the module docstring), s.
UWB_MIN_SLOT_S = 0.002


def vehicle_port(base_port: int, index: int) -> int:
    """UDP port of vehicle ``index`` (0-based): ``base_port + 10*index``, as SITL spaces
    its instances."""
    return int(base_port) + PORT_STRIDE * int(index)


@dataclass(frozen=True)
class VehicleParams:
    """Autopilot behaviour of a simulated vehicle (times in simulated seconds)."""

    autopilot: str = "ardupilot"  # "ardupilot" | "px4"
    ekf_delay_s: float = 2.0
    guid_timeout_s: float = 3.0  # ArduCopter GUID_TIMEOUT
    disarm_delay_s: float = 10.0  # ArduCopter DISARM_DELAY / PX4 COM_DISARM_PRFLT
    offboard_loss_s: float = 1.0  # PX4 COM_OF_LOSS_T
    offboard_prestream_s: float = 1.0  # PX4: setpoints for this long before OFFBOARD
    offboard_max_gap_s: float = 0.5  # PX4: > 2 Hz
    takeoff_speed_mps: float = 2.5  # WPNAV_SPEED_UP
    land_speed_mps: float = 0.5  # LAND_SPEED
    yaw_rate_max_radps: float = math.radians(90.0)
    default_stream_hz: float = 10.0
    max_stream_hz: float = 50.0
    tau_s: float = 0.3  # the first-order model's, when no `model` is given
    a_max_mps2: float = 4.0
    #: the scenario's ``[vehicle]`` (``swarm.config.VehicleConfig``) for
    #: :func:`swarm.sim.vehicle_model`; None: first-order with tau_s and a_max_mps2
    model: Any = None

    def __post_init__(self) -> None:
        if self.autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot: expected 'ardupilot' or 'px4', got {self.autopilot!r}")
        if not self.ekf_delay_s >= 0:
            raise ValueError(f"ekf_delay_s: must be >= 0, got {self.ekf_delay_s}")


class _Writer:
    """File-like sink for pymavlink: sends each packed packet as one datagram."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.peer: tuple[str, int] | None = None
        self.errors = 0

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(buf, self.peer)
        except OSError:  # peer gone (ICMP unreachable) or buffer full: telemetry is lossy
            self.errors += 1


@dataclass
class _Setpoint:
    vel_enu_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_enu_rad: float | None = None
    yaw_rate_radps: float | None = None
    t_s: float = -math.inf


class SimVehicle:
    """One simulated multicopter: its MAVLink state machine and kinematic state.

    pos_m / vel_mps: (3,) ENU in the scenario frame (true state). home_m: (3,) where it
    booted, the origin of its LOCAL_POSITION_NED. The fleet integrates the motion; this
    object decides the velocity target (:meth:`target_velocity`) and reacts to messages.
    """

    def __init__(
        self,
        *,
        index: int,
        agent_id: str,
        start_pos_m: Sequence[float],
        yaw_rad: float,
        origin: tuple[float, float, float],
        params: VehicleParams,
        writer: Any,
        signing_key: bytes | None = None,
        emit: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.index = index
        self.agent_id = agent_id
        self.sysid = index + 1
        self.params = params
        self.px4 = params.autopilot == "px4"
        self.origin = origin
        self.home_m = np.array([float(start_pos_m[0]), float(start_pos_m[1]), 0.0])
        self.pos_m = self.home_m.copy()
        self.vel_mps = np.zeros(3)
        self.yaw_rad = float(yaw_rad)
        self.yaw_rate_radps = 0.0
        self.writer = writer
        self.mav = mavlink2.MAVLink(writer, self.sysid, 1)
        if signing_key is not None:
            enable_signing(self.mav, signing_key, link_id=self.sysid)
        self.counters = LinkCounters()
        self._emit = emit or (lambda rec: None)
        self.armed = False
        self.flying = False
        self.mode = "AUTO.LOITER" if self.px4 else "STABILIZE"
        self.taking_off_to_m: float | None = None
        self.armed_at_s = 0.0
        self.hold_pos_m: np.ndarray | None = None
        self.sp = _Setpoint()
        self.guided_expired = True
        self._sp_times: deque[float] = deque(maxlen=256)
        self.streams: dict[int, float] = {}  # msg id -> interval s (simulated)
        self._next_due: dict[int, float] = {}
        self._next_heartbeat_s = 0.0
        self.battery_v = 16.8
        self.gcs: tuple[int, int] = (255, 0)
        self.setpoints_received = 0

    # ------------------------------------------------------------ helpers
    def _event(self, t_s: float, what: str, **extra: Any) -> None:
        log.info("vehicle %s (sys %d) t=%.2f: %s", self.agent_id, self.sysid, t_s, what)
        self._emit({"k": "ev", "v": self.index, "t_sim": round(t_s, 4), "ev": what, **extra})

    def ekf_ok(self, t_s: float) -> bool:
        return t_s >= self.params.ekf_delay_s

    def _statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_CRITICAL) -> None:
        self.mav.statustext_send(severity, text.encode()[:50])

    def _ack(self, command: int, result: int) -> None:
        self.mav.command_ack_send(command, result, 0, 0, self.gcs[0], self.gcs[1])

    def custom_mode(self) -> int:
        if self.px4:
            return px4_custom_mode(*PX4_MODES[self.mode])
        return COPTER_MODES[self.mode]

    def mode_name(self) -> str:
        return px4_mode_name(self.custom_mode()) if self.px4 else copter_mode_name(
            self.custom_mode()
        )

    def _set_mode(self, t_s: float, mode: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self._event(t_s, f"mode {mode}")
        if mode in ("LOITER", "AUTO.LOITER", "POSCTL"):
            self.hold_pos_m = self.pos_m.copy()
        if mode in ("GUIDED", "OFFBOARD"):
            self.sp = _Setpoint()
            self.guided_expired = True

    def _disarm(self, t_s: float, why: str) -> None:
        if self.armed:
            self.armed = False
            self.taking_off_to_m = None
            self._event(t_s, "disarmed", why=why)

    # ------------------------------------------------------------ input
    def receive(self, data: bytes, addr: tuple[str, int], t_s: float, t_ns: int) -> None:
        """Handle one datagram from ``addr`` at simulated time ``t_s`` (arrival ``t_ns``)."""
        for msg in parse_datagram(self.mav, data, self.counters):
            # only a valid (correctly signed) packet may take over the link
            self.writer.peer = addr
            try:
                self._handle(msg, t_s, t_ns)
            except (ValueError, TypeError, ArithmeticError) as err:  # NaN fields and the like
                self.counters.malformed += 1
                log.warning("vehicle %s: bad %s ignored: %s", self.agent_id, msg.get_type(), err)

    def _handle(self, msg: Any, t_s: float, t_ns: int) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, 1):
                return
            self.gcs = (msg.get_srcSystem(), msg.get_srcComponent())
            self._command(msg, t_s)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system not in (0, self.sysid):
                return
            self._setpoint(msg, t_s, t_ns)

    def _setpoint(self, msg: Any, t_s: float, t_ns: int) -> None:
        values = (msg.vx, msg.vy, msg.vz, msg.yaw, msg.yaw_rate)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("non-finite field in SET_POSITION_TARGET_LOCAL_NED")
        self.setpoints_received += 1
        self._emit(
            {
                "k": "sp",
                "v": self.index,
                "t_ns": t_ns,
                "t_sim": round(t_s, 4),
                "mask": msg.type_mask,
                "frame": msg.coordinate_frame,
                "vel_ned": [round(msg.vx, 4), round(msg.vy, 4), round(msg.vz, 4)],
                "yaw_ned": round(msg.yaw, 4),
            }
        )
        self._sp_times.append(t_s)
        if msg.coordinate_frame != mavlink2.MAV_FRAME_LOCAL_NED:
            return  # the sim supports the local NED frame only; the stream still counts
        mask = msg.type_mask
        if not all(mask_uses(mask, f) for f in ("vx", "vy", "vz")):
            return  # position and acceleration targets are not simulated
        if self.mode not in ("GUIDED", "OFFBOARD"):
            return
        if self.taking_off_to_m is not None:
            return  # ArduCopter ignores setpoints until the take-off completes
        sp = _Setpoint(t_s=t_s)
        sp.vel_enu_mps = np.array(ned_to_enu((msg.vx, msg.vy, msg.vz)))
        if mask_uses(mask, "yaw"):
            sp.yaw_enu_rad = yaw_ned_to_enu(msg.yaw)
        elif mask_uses(mask, "yaw_rate"):
            sp.yaw_rate_radps = -float(msg.yaw_rate)  # NED yaw rate is clockwise
        self.sp = sp
        if self.guided_expired:
            self.guided_expired = False
            self._event(t_s, "setpoints")

    def _prestream_ok(self, t_s: float) -> bool:
        times = [t for t in self._sp_times if t <= t_s]
        if not times or t_s - times[-1] > self.params.offboard_max_gap_s:
            return False
        start = times[-1]
        for t in reversed(times[:-1]):
            if start - t > self.params.offboard_max_gap_s:
                break
            start = t
        return times[-1] - start >= self.params.offboard_prestream_s

    def _command(self, msg: Any, t_s: float) -> None:
        cmd = msg.command
        R = mavlink2
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), msg.param2
            ekf_msg = (R.MAVLINK_MSG_ID_ESTIMATOR_STATUS if self.px4
                       else R.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
            if msg_id not in _STREAMABLE and msg_id != ekf_msg:
                self._ack(cmd, R.MAV_RESULT_DENIED)
                return
            if not math.isfinite(interval_us) or (interval_us < 0 and interval_us != -1):
                # MAVLink: -1 disables, 0 asks for the default rate; nothing else below 0
                self._ack(cmd, R.MAV_RESULT_DENIED)
                return
            if interval_us < 0:
                self.streams.pop(msg_id, None)
            else:
                hz = self.params.default_stream_hz if interval_us == 0 else 1e6 / interval_us
                self.streams[msg_id] = 1.0 / min(hz, self.params.max_stream_hz)
                self._next_due[msg_id] = t_s
            self._ack(cmd, R.MAV_RESULT_ACCEPTED)
        elif cmd == R.MAV_CMD_DO_SET_MODE:
            self._ack(cmd, self._do_set_mode(msg, t_s))
        elif cmd == R.MAV_CMD_COMPONENT_ARM_DISARM:
            self._ack(cmd, self._arm_disarm(msg, t_s))
        elif cmd == R.MAV_CMD_NAV_TAKEOFF:
            self._ack(cmd, self._takeoff(msg, t_s))
        elif cmd == R.MAV_CMD_NAV_LAND:
            self._set_mode(t_s, "AUTO.LAND" if self.px4 else "LAND")
            self._ack(cmd, R.MAV_RESULT_ACCEPTED)
        else:
            self._ack(cmd, R.MAV_RESULT_UNSUPPORTED)

    def _do_set_mode(self, msg: Any, t_s: float) -> int:
        R = mavlink2
        if not int(msg.param1) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_UNSUPPORTED
        if self.px4:
            pair = (int(msg.param2), int(msg.param3) if int(msg.param2) == PX4_MAIN_AUTO else 0)
            names = {v: k for k, v in PX4_MODES.items()}
            name = names.get(pair)
            if name is None:
                return R.MAV_RESULT_DENIED
            needs_pos = name in ("OFFBOARD", "POSCTL", "AUTO.LOITER", "AUTO.TAKEOFF", "AUTO.RTL")
            if needs_pos and not self.ekf_ok(t_s):
                self._statustext("Switching to mode denied: no position estimate")
                return R.MAV_RESULT_TEMPORARILY_REJECTED
            if pair[0] == PX4_MAIN_OFFBOARD and not self._prestream_ok(t_s):
                self._statustext("Switching to Offboard denied: no setpoint stream")
                return R.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_mode(t_s, name)
            if name == "OFFBOARD":  # the stream that allowed the switch is live now
                self.sp = _Setpoint(t_s=t_s)
                self.guided_expired = False
            return R.MAV_RESULT_ACCEPTED
        name = copter_mode_name(int(msg.param2))
        if name not in COPTER_MODES or name not in ("STABILIZE", "GUIDED", "LOITER", "RTL", "LAND"):
            return R.MAV_RESULT_FAILED
        if name in ("GUIDED", "LOITER", "RTL") and not self.ekf_ok(t_s):
            self._statustext("Flight mode change failed: Need Position Estimate")
            return R.MAV_RESULT_FAILED
        self._set_mode(t_s, name)
        return R.MAV_RESULT_ACCEPTED

    def _arm_disarm(self, msg: Any, t_s: float) -> int:
        R = mavlink2
        if msg.param1 == 1.0:
            if self.armed:
                return R.MAV_RESULT_ACCEPTED
            if not self.ekf_ok(t_s):
                self._statustext(
                    "Arming denied: no position estimate" if self.px4
                    else "PreArm: Need Position Estimate"
                )
                return R.MAV_RESULT_FAILED if not self.px4 else R.MAV_RESULT_DENIED
            armable = ("OFFBOARD", "POSCTL", "AUTO.LOITER", "AUTO.TAKEOFF") if self.px4 else (
                "STABILIZE", "GUIDED", "LOITER")
            if self.mode not in armable:
                self._statustext(f"Arm: Mode not armable ({self.mode})")
                return R.MAV_RESULT_FAILED
            self.armed = True
            self.armed_at_s = t_s
            self._event(t_s, "armed")
            return R.MAV_RESULT_ACCEPTED
        if msg.param1 == 0.0:
            if self.flying and int(msg.param2) != _FORCE_DISARM_MAGIC:
                self._statustext("Disarm: vehicle is flying")
                return R.MAV_RESULT_FAILED
            self._disarm(t_s, "command")
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_DENIED

    def _takeoff(self, msg: Any, t_s: float) -> int:
        R = mavlink2
        if self.px4:
            if not self.armed or self.flying:
                return R.MAV_RESULT_DENIED
            alt = msg.param7 - self.origin[2] if math.isfinite(msg.param7) else 2.5
            self.taking_off_to_m = max(1.0, float(alt))
            self._set_mode(t_s, "AUTO.TAKEOFF")
            self.flying = True
            return R.MAV_RESULT_ACCEPTED
        if self.mode != "GUIDED" or not self.armed or self.flying:
            self._statustext("Takeoff: need GUIDED, armed and landed")
            return R.MAV_RESULT_FAILED
        if not (math.isfinite(msg.param7) and msg.param7 > 0):
            return R.MAV_RESULT_DENIED
        self.taking_off_to_m = float(msg.param7)
        self.flying = True
        self._event(t_s, "takeoff", alt_m=self.taking_off_to_m)
        return R.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------ control
    def target_velocity(self, t_s: float) -> np.ndarray:
        """(3,) ENU velocity the autopilot's inner loop tracks now; also runs timeouts."""
        p = self.params
        if not self.armed:
            return np.zeros(3)
        if self.taking_off_to_m is not None:
            return self._takeoff_velocity(t_s)
        if self.mode in ("LAND", "AUTO.LAND"):
            return np.array([0.0, 0.0, -p.land_speed_mps])
        if self.mode in ("LOITER", "AUTO.LOITER", "POSCTL") and self.hold_pos_m is not None:
            err_m = self.hold_pos_m - self.pos_m
            return np.clip(err_m, -1.0, 1.0)  # a gentle position hold
        if self.mode in ("RTL", "AUTO.RTL"):
            err_m = self.home_m - self.pos_m
            err_m[2] = 0.0
            if np.linalg.norm(err_m) < 0.3:
                self._set_mode(t_s, "AUTO.LAND" if self.px4 else "LAND")
            return np.clip(err_m, -3.0, 3.0)
        if self.mode in ("GUIDED", "OFFBOARD"):
            return self._setpoint_velocity(t_s)
        return np.zeros(3)

    def _takeoff_velocity(self, t_s: float) -> np.ndarray:
        """The climb to the take-off altitude; at it, the autopilot's post-take-off hold."""
        err = self.taking_off_to_m - (self.pos_m[2] - self.home_m[2])
        if err > 0.05:
            return np.array([0.0, 0.0, min(self.params.takeoff_speed_mps, 1.5 * err + 0.2)])
        self.taking_off_to_m = None
        self._event(t_s, "takeoff_done", alt_m=round(float(self.pos_m[2]), 3))
        if self.px4:
            self._set_mode(t_s, "AUTO.LOITER")
        else:
            self.sp = _Setpoint()
            self.guided_expired = True
        return np.zeros(3)

    def _setpoint_velocity(self, t_s: float) -> np.ndarray:
        """GUIDED / OFFBOARD: the setpoint's velocity, or zero once it is too old (each
        autopilot's own timeout) or before lift-off."""
        p = self.params
        age = t_s - self.sp.t_s
        if self.px4 and age > p.offboard_loss_s and self.mode == "OFFBOARD":
            self._event(t_s, "offboard_loss")
            self._set_mode(t_s, "AUTO.LOITER")
            return np.zeros(3)
        if not self.px4 and age > p.guid_timeout_s:
            if not self.guided_expired:
                self.guided_expired = True
                self._event(t_s, "guided_timeout")
            return np.zeros(3)
        vel = self.sp.vel_enu_mps.copy()
        if not self.flying:
            if self.px4 and vel[2] > 0.1:
                self.flying = True  # PX4 climbs by velocity in OFFBOARD
                self._event(t_s, "liftoff")
            else:
                return np.zeros(3)
        return vel

    def update_yaw(self, t_s: float, dt_s: float, vel_target_mps: np.ndarray) -> None:
        """Slew the heading toward the setpoint's yaw (rate-limited); see the module doc."""
        target: float | None = None
        rate = 0.0
        if self.flying and self.mode in ("GUIDED", "OFFBOARD") and not self.guided_expired:
            if self.sp.yaw_enu_rad is not None:
                target = self.sp.yaw_enu_rad
            elif self.sp.yaw_rate_radps is not None:
                rate = self.sp.yaw_rate_radps
            elif not self.px4 and math.hypot(vel_target_mps[0], vel_target_mps[1]) > 0.2:
                # ArduCopter with yaw ignored faces its direction of travel
                target = math.atan2(vel_target_mps[1], vel_target_mps[0])
        lim = self.params.yaw_rate_max_radps
        if target is not None:
            err = wrap_pi(target - self.yaw_rad)
            rate = max(-lim, min(lim, err / max(dt_s, 1e-6)))
        rate = max(-lim, min(lim, rate))
        self.yaw_rate_radps = rate
        self.yaw_rad = wrap_pi(self.yaw_rad + rate * dt_s)

    def after_motion(self, t_s: float) -> None:
        """Ground contact, landing and auto-disarm after the fleet moved the vehicle."""
        if self.pos_m[2] <= 0.0:
            self.pos_m[2] = 0.0
            if self.flying and self.vel_mps[2] <= 0.0 and self.taking_off_to_m is None:
                self.flying = False
                self.vel_mps[:] = 0.0
                self._event(t_s, "landed")
                if self.mode in ("LAND", "AUTO.LAND"):
                    self._disarm(t_s, "landed")
                else:
                    self.armed_at_s = t_s  # DISARM_DELAY counts from touch-down
        if self.armed and not self.flying and t_s - self.armed_at_s > self.params.disarm_delay_s:
            self._disarm(t_s, "disarm_delay")
        # a 4S pack draining over ~20 min of flight
        if self.armed:
            self.battery_v = max(13.2, self.battery_v - 0.003 * 0.02)

    # ------------------------------------------------------------ output
    def emit(self, t_s: float, t_boot_ms: int) -> None:
        """Send the HEARTBEAT and every requested stream that is due at ``t_s``."""
        R = mavlink2
        if t_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = t_s + 1.0
            base = R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | R.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode in ("GUIDED", "OFFBOARD"):
                base |= R.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.armed:
                base |= R.MAV_MODE_FLAG_SAFETY_ARMED
            status = R.MAV_STATE_ACTIVE if self.armed else R.MAV_STATE_STANDBY
            autopilot = R.MAV_AUTOPILOT_PX4 if self.px4 else R.MAV_AUTOPILOT_ARDUPILOTMEGA
            self.mav.heartbeat_send(R.MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode(),
                                    status)
        for msg_id, interval in self.streams.items():
            if t_s + 1e-9 < self._next_due.get(msg_id, 0.0):
                continue
            nxt = self._next_due.get(msg_id, t_s) + interval
            self._next_due[msg_id] = nxt if nxt > t_s else t_s + interval
            self._send_stream(msg_id, t_s, t_boot_ms)

    def _send_stream(self, msg_id: int, t_s: float, t_boot_ms: int) -> None:
        R = mavlink2
        rel = self.pos_m - self.home_m
        n, e, d = rel[1], rel[0], -rel[2]
        vn, ve, vd = self.vel_mps[1], self.vel_mps[0], -self.vel_mps[2]
        if msg_id == R.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            self.mav.local_position_ned_send(t_boot_ms, n, e, d, vn, ve, vd)
        elif msg_id == R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = enu_to_geodetic(self.pos_m, self.origin)
            hdg = round(math.degrees(yaw_enu_to_ned(self.yaw_rad)) % 360.0 * 100) % 36000
            self.mav.global_position_int_send(
                t_boot_ms, round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                round(rel[2] * 1000), round(vn * 100), round(ve * 100), round(vd * 100), hdg,
            )
        elif msg_id == R.MAVLINK_MSG_ID_ATTITUDE:
            self.mav.attitude_send(t_boot_ms, 0.0, 0.0, yaw_enu_to_ned(self.yaw_rad), 0.0, 0.0,
                                   -self.yaw_rate_radps)
        elif msg_id == R.MAVLINK_MSG_ID_SYS_STATUS:
            pct = round(100 * (self.battery_v - 13.2) / (16.8 - 13.2))
            sensors = 0x3FFFFF
            self.mav.sys_status_send(sensors, sensors, sensors, 200, round(self.battery_v * 1000),
                                     -1, pct, 0, self.counters.malformed & 0xFFFF, 0, 0, 0, 0)
        elif msg_id == R.MAVLINK_MSG_ID_EKF_STATUS_REPORT:
            flags = _EKF_OK_FLAGS if self.ekf_ok(t_s) else _EKF_BOOT_FLAGS
            self.mav.ekf_status_report_send(flags, 0.1, 0.1, 0.1, 0.1, 0.0)
        elif msg_id == R.MAVLINK_MSG_ID_ESTIMATOR_STATUS:
            flags = _EKF_OK_FLAGS if self.ekf_ok(t_s) else _EKF_BOOT_FLAGS
            self.mav.estimator_status_send(t_boot_ms * 1000, flags, 0.1, 0.1, 0.1, 0.1, 0.1,
                                           0.1, 0.0, 0.0)
        elif msg_id == R.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = enu_to_geodetic(self.home_m, self.origin)
            self.mav.home_position_send(round(lat * 1e7), round(lon * 1e7), round(alt * 1000),
                                        0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def stats(self) -> dict[str, Any]:
        c = self.counters
        return {"k": "stats", "v": self.index, "id": self.agent_id, "received": c.received,
                "lost": c.lost, "rejected_signing": c.rejected_signing, "malformed": c.malformed,
                "setpoints": self.setpoints_received, "mode": self.mode, "armed": self.armed}


# Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS) is not exported by Python's socket module
_SO_TIMESTAMPNS: Final[int | None] = 35 if sys.platform == "linux" else None
_TIMESPEC = struct.Struct("@qq")
_ANC_SIZE: Final[int] = socket.CMSG_SPACE(_TIMESPEC.size) if _SO_TIMESTAMPNS else 0


def _kernel_stamp_ns(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    """The SCM_TIMESTAMPNS receive stamp in ``ancdata`` (epoch ns), if there is one."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec
    return None


class UwbPublisher:
    """The tags' ``uwb`` samples onto the bus: call it as ``sink(index, t_ns, pos_m)``.

    One publisher per UAV (scenario order) on ``swarm/<swarm>/<agent>/uwb``, with the bus's
    policy for uwb (reliable, blocking: the recording must hold every sample the agents
    stepped on, for ``swarm replay --verify``); ``seq`` counts per tag from 1; ``err_m`` is
    the scenario's σ. Shared by ``swarm vehicles`` and ``swarm sitl-tags``.
    """

    def __init__(self, bus: Any, scenario: Scenario) -> None:
        from swarm.keys import agent_key

        self.ids = scenario.ids
        self.pubs = [bus.publisher(agent_key(scenario.swarm, a, "uwb")) for a in self.ids]
        self.seqs = [0] * len(self.ids)
        self.err_m = float(scenario.noise.sigma_m)

    def __call__(self, index: int, t_ns: int, pos_m: np.ndarray) -> None:
        from swarm.messages import Uwb

        self.seqs[index] += 1
        self.pubs[index].put(Uwb(agent=self.ids[index], t_ns=int(t_ns), seq=self.seqs[index],
                                 pos_m=tuple(float(c) for c in pos_m), err_m=self.err_m))


class Fleet:
    """The scenario's vehicles on their UDP sockets, paced against the wall clock.

    ``run(stop)`` serves until ``stop`` is set: it waits on the sockets until the next
    physics tick (a deadline, so the tick rate does not drift), hands each datagram to its
    vehicle, integrates the motion of all vehicles with :func:`swarm.sim.vehicle_step`
    and sends the due telemetry. ``uwb_sink(index, t_ns, pos_m)`` receives each valid UWB
    sample of vehicle ``index`` at its tag's slot (see the module docstring), stamped on
    the simulation's clock: ``t_ns`` is the epoch time at which
    the simulation started plus the simulated time elapsed. At ``--speed 1`` that is the
    wall clock; at other speeds it is the clock the vehicles live on, so that agents, which
    take every duration from their samples' stamps (filter, acceleration limit, leader
    reference), run the same control law as in real time.
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        params: VehicleParams,
        base_port: int = DEFAULT_BASE_PORT,
        host: str = "127.0.0.1",
        speed: float = 1.0,
        tick_hz: float = 100.0,
        signing_key: bytes | None = None,
        trace: IO[str] | None = None,
        uwb_sink: Callable[[int, int, np.ndarray], None] | None = None,
        seed: int | None = None,
    ) -> None:
        from swarm.sim import FirstOrderVehicle, UwbNoise, UwbTags, WindModel, vehicle_model

        if not speed > 0:
            raise ValueError(f"speed: must be > 0, got {speed}")
        self.scenario = scenario
        self.params = params
        self.speed = float(speed)
        self.tick_s = 1.0 / float(tick_hz)
        self.trace = trace
        self.uwb_sink = uwb_sink
        self.catch_ups = 0  # times the run loop found the physics CATCH_UP_TICKS behind
        self.max_lag_s = 0.0  # the most it was behind then, simulated s
        self.max_lag_at_s = 0.0  # from when, simulated s
        rng = np.random.default_rng(scenario.seed if seed is None else seed)
        self.wind = WindModel(scenario.wind, rng)
        self.noise = UwbNoise(scenario.noise, rng)
        origin = (scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
        self.socks: list[socket.socket] = []
        self.vehicles: list[SimVehicle] = []
        try:
            for k, agent in enumerate(scenario.agents):
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
                if _SO_TIMESTAMPNS is not None:  # kernel arrival stamps (see _drain)
                    with contextlib.suppress(OSError):
                        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                port = vehicle_port(base_port, k)
                try:
                    sock.bind((host, port))
                except OSError as err:
                    sock.close()
                    raise OSError(err.errno, f"vehicle {agent.id}: cannot bind UDP {host}:{port}: "
                                  f"{err.strerror}") from err
                sock.setblocking(False)
                self.socks.append(sock)
                self.vehicles.append(
                    SimVehicle(index=k, agent_id=agent.id, start_pos_m=agent.start_pos_m,
                               yaw_rad=agent.yaw_rad, origin=origin, params=params,
                               writer=_Writer(sock), signing_key=signing_key, emit=self._trace)
                )
        except BaseException:
            self.close()
            raise
        self.ports = [s.getsockname()[1] for s in self.socks]
        n = len(self.vehicles)
        self.dynamics = (FirstOrderVehicle(params.tau_s, params.a_max_mps2) if params.model is None
                         else vehicle_model(params.model, n, 3))
        self._t0_mono = time.monotonic()
        self.t_sim_s = 0.0
        # the tags' TDMA rounds (swarm.sim.UwbTags); slots no closer than UWB_MIN_SLOT_S of
        # wall time (16 tags at 50 Hz: 8 slots of 2 tags, 2.5 ms apart; each slot is a
        # wake-up here)
        self.tags = (UwbTags(self.noise, len(self.vehicles),
                             min_slot_s=UWB_MIN_SLOT_S * self.speed)
                     if uwb_sink is not None and self.vehicles else None)
        self._t0_epoch_ns = time.time_ns()

    def _trace(self, rec: dict[str, Any]) -> None:
        if self.trace is not None:
            self.trace.write(json.dumps(rec, separators=(",", ":")) + "\n")

    def sim_time(self) -> float:
        return (time.monotonic() - self._t0_mono) * self.speed

    def close(self) -> None:
        for s in self.socks:
            s.close()
        self.socks = []

    @staticmethod
    def _read(sock: socket.socket) -> Iterator[tuple[bytes, tuple[str, int], int, int]]:
        """Every queued datagram: (data, sender, arrival ns, read ns), CLOCK_MONOTONIC.

        The arrival is the kernel's receive stamp (SO_TIMESTAMPNS) where Linux gives one,
        so that setpoint intervals measure the sender's stream and not how late this loop
        got round to the socket; else the time of the read.
        """
        while True:
            try:
                data, ancdata, _flags, addr = sock.recvmsg(65535, _ANC_SIZE)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP errors surface on the next recv: nothing to do
                return
            now_mono_ns = time.monotonic_ns()
            t_ns = now_mono_ns
            stamp = _kernel_stamp_ns(ancdata)
            if stamp is not None:  # the kernel stamps CLOCK_REALTIME: shift to monotonic
                t_ns = min(now_mono_ns, stamp - (time.time_ns() - now_mono_ns))
            yield data, addr, t_ns, now_mono_ns

    def _sim_s(self, mono_ns: int) -> float:
        return (mono_ns / 1e9 - self._t0_mono) * self.speed

    def _drain(self, sock: socket.socket, vehicle: SimVehicle) -> None:
        """Hand every queued datagram to ``vehicle``, as of now (the physics is at most a
        tick behind: :meth:`catch_up` is for when it is further)."""
        for data, addr, t_ns, read_ns in self._read(sock):
            vehicle.receive(data, addr, self._sim_s(read_ns), t_ns)

    def catch_up(self, t_s: float) -> None:
        """Advance to simulated time ``t_s`` when this process fell behind (starved): each
        datagram that waited in a socket takes effect at its arrival, and each UWB slot
        on the way is sampled from the physics of its time.

        A real autopilot is not starved by its companion computer's load: it acts on a
        setpoint when the setpoint arrives, and a tag ranges where the UAV is. So the
        datagrams are read first and the physics walks to ``t_s`` in sub-steps
        (``SUBSTEP_S``), each datagram applied at the first sub-step boundary at or after
        its arrival, the tag slots due by each boundary sent from there. Read late and
        applied at the read, a setpoint that came during the starvation acted only from
        then, and the vehicle flew the one before it the whole time.
        """
        self.catch_ups += 1
        if t_s - self.t_sim_s > self.max_lag_s:
            self.max_lag_s, self.max_lag_at_s = t_s - self.t_sim_s, self.t_sim_s
        # (arrival ns, vehicle index, data, sender), in order of arrival; a stable sort on
        # (arrival, index) keeps one socket's datagrams of one stamp in the order read
        pending = sorted(((t_ns, k, data, addr) for k, sock in enumerate(self.socks)
                          for data, addr, t_ns, _read_ns in self._read(sock)),
                         key=lambda item: (item[0], item[1]))
        i = 0
        while True:
            while i < len(pending) and self._sim_s(pending[i][0]) <= self.t_sim_s:
                t_ns, k, data, addr = pending[i]
                self.vehicles[k].receive(data, addr, self.t_sim_s, t_ns)
                i += 1
            if self.t_sim_s >= t_s:
                break
            self.step(min(t_s, self.t_sim_s + SUBSTEP_S))
            self._uwb(self.t_sim_s)
        for t_ns, k, data, addr in pending[i:]:  # arrived after t_s was read: now
            self.vehicles[k].receive(data, addr, self.t_sim_s, t_ns)

    def step(self, t_s: float) -> None:
        """Advance every vehicle to simulated time ``t_s`` (sub-steps of <= SUBSTEP_S)."""
        n = len(self.vehicles)
        dt_total = t_s - self.t_sim_s
        if dt_total <= 0:
            return
        steps = max(1, math.ceil(dt_total / SUBSTEP_S))
        dt = dt_total / steps
        for s in range(steps):
            t0 = self.t_sim_s + s * dt
            t = t0 + dt
            pos = np.array([v.pos_m for v in self.vehicles])
            vel = np.array([v.vel_mps for v in self.vehicles])
            cmd = np.array([v.target_velocity(t) for v in self.vehicles])
            dist = np.zeros((n, 3))
            dist[:, :2] = self.wind.disturbance_mps(t, n)
            flying = np.array([v.flying for v in self.vehicles])
            dist[~flying] = 0.0
            # a vehicle on the ground starts its velocity path afresh when it lifts off
            self.dynamics.reset(~flying, np.zeros((n, 3)))
            new_pos, new_vel = self.dynamics.step(pos, vel, cmd, dist, t_s=t0, dt_s=dt)
            for i, v in enumerate(self.vehicles):
                if v.flying:
                    v.pos_m = np.array(new_pos[i], dtype=float)
                    v.vel_mps = np.array(new_vel[i], dtype=float)
                else:
                    v.vel_mps = np.zeros(3)
                v.update_yaw(t, dt, cmd[i])
                v.after_motion(t)
        self.t_sim_s = t_s

    def _uwb_slot_s(self) -> float | None:
        """Simulated time of the next UWB tag slot (None: no UWB)."""
        return None if self.tags is None else self.tags.next_slot_s()

    def _uwb(self, t_s: float) -> None:
        """Send every tag sample whose slot is due by simulated time ``t_s``.

        A tag between physics ticks is where its last tick's velocity takes it (at most
        one tick of extrapolation: 10 ms of simulated time as ``swarm up`` runs the fleet).
        """
        if self.tags is None:
            return
        assert self.uwb_sink is not None  # no tags without a sink
        for k, slot_s, offset_m in self.tags.due(t_s):
            v = self.vehicles[k]
            pos_m = v.pos_m + v.vel_mps * (slot_s - self.t_sim_s) + offset_m
            self.uwb_sink(k, self._t0_epoch_ns + round(slot_s * 1e9), pos_m)

    def run(self, stop: threading.Event, *, ready: Callable[[], None] | None = None) -> None:
        """Serve until ``stop`` is set (see the class docstring)."""
        self._t0_mono = time.monotonic()
        self._t0_epoch_ns = time.time_ns()
        if ready is not None:
            ready()
        # one epoll set for the run, not a select() fd list rebuilt at each of the ~1000
        # wake-ups/s (ticks, UWB slots, datagrams) of a 16-vehicle fleet
        poller = selectors.DefaultSelector()
        for sock, veh in zip(self.socks, self.vehicles, strict=True):
            poller.register(sock, selectors.EVENT_READ, veh)
        try:
            self._serve(stop, poller)
        finally:
            poller.close()
        for v in self.vehicles:
            self._trace(v.stats())
        if self.catch_ups:
            log.warning("the fleet fell behind %d time(s), by up to %.0f ms of simulated time "
                        "(from t = %.2f s; this process starved of CPU, or a UWB put blocked); "
                        "each datagram took effect at its arrival", self.catch_ups,
                        1000 * self.max_lag_s, self.max_lag_at_s)

    def _serve(self, stop: threading.Event, poller: selectors.BaseSelector) -> None:
        """The run loop: UWB slots, datagrams and physics ticks, each at its deadline."""
        next_tick = next_state = next_stats = self._t0_mono
        catch_up_s = CATCH_UP_TICKS * self.tick_s * self.speed  # simulated
        while not stop.is_set():
            now = time.monotonic()
            t_now_s = (now - self._t0_mono) * self.speed
            slot_s = self._uwb_slot_s()
            behind = t_now_s - self.t_sim_s > catch_up_s
            # far behind, the tick first: the tags' positions come from the caught-up
            # physics then, not extrapolated across the starvation
            if slot_s is not None and slot_s <= t_now_s and not behind:
                self._uwb(t_now_s)
                continue
            if now < next_tick and not behind:
                wake = next_tick if slot_s is None else min(
                    next_tick, self._t0_mono + slot_s / self.speed)
                for key, _mask in poller.select(max(0.0, wake - now)):
                    self._drain(key.fileobj, key.data)  # type: ignore[arg-type]
                continue
            # deadline scheduling: the next tick is one period after this one, unless we
            # fell more than a period behind (then skip, do not burst)
            next_tick += self.tick_s
            if next_tick < now:
                next_tick = now + self.tick_s
            t_s = t_now_s
            if behind:
                self.catch_up(t_s)
            else:
                self.step(t_s)
            t_boot_ms = int(t_s * 1000) & 0xFFFFFFFF
            for v in self.vehicles:
                v.emit(t_s, t_boot_ms)
            self._uwb(t_s)
            if now >= next_state:
                next_state = now + 0.1
                for v in self.vehicles:
                    self._trace({"k": "state", "v": v.index, "t_sim": round(t_s, 3),
                                 "pos_m": [round(float(c), 4) for c in v.pos_m],
                                 "vel_mps": [round(float(c), 4) for c in v.vel_mps],
                                 "yaw_rad": round(v.yaw_rad, 4), "mode": v.mode,
                                 "armed": v.armed, "flying": v.flying})
            if now >= next_stats:
                next_stats = now + 1.0
                for v in self.vehicles:
                    self._trace(v.stats())


# ---------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm vehicles",
        description="Simulated MAVLink vehicles (ArduCopter or PX4 behaviour) and their UWB tags.",
    )
    p.add_argument("--scenario", default="paper", help="scenario name or TOML path")
    p.add_argument("--base-port", type=int, default=DEFAULT_BASE_PORT,
                   help="vehicle k listens on UDP base_port + 10*k (default %(default)s)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default %(default)s)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated time / wall time")
    p.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--ekf-delay", type=float, default=2.0,
                   help="simulated seconds until the EKF has a position (default %(default)s)")
    p.add_argument("--tick-hz", type=float, default=100.0,
                   help="physics and telemetry tick, wall Hz (default %(default)s)")
    p.add_argument("--signing-key", help="MAVLink 2 signing key file (32 bytes)")
    p.add_argument("--trace", help="write JSON-lines trace (setpoints, events, state) here")
    p.add_argument("--no-uwb", action="store_true",
                   help="do not publish uwb samples (no zenoh session)")
    p.add_argument("--seed", type=int, default=None, help="noise/wind seed (default: scenario)")
    add_log_options(p)
    try:
        from swarm.bus import add_bus_arguments
    except ImportError:  # the wire layer is optional for --no-uwb
        pass
    else:
        add_bus_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm vehicles``: run the simulated fleet until SIGINT/SIGTERM."""
    args = build_parser().parse_args(argv)

    setup_logging(args)
    from swarm.config import ConfigError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        key = load_signing_key(args.signing_key) if args.signing_key else None
        params = VehicleParams(autopilot=args.autopilot, ekf_delay_s=args.ekf_delay,
                               model=scenario.vehicle)
    except (ConfigError, ValueError, OSError) as err:
        print(f"swarm vehicles: {err}", file=sys.stderr)
        return 2
    stop = stop_event_on_signals()
    trace = open(args.trace, "w", buffering=1, encoding="utf-8") if args.trace else None  # noqa: SIM115
    bus = None
    try:
        uwb_sink = None
        if not args.no_uwb:
            from swarm.bus import Bus, options_from_args

            bus = Bus.open(options_from_args(args))
            uwb_sink = UwbPublisher(bus, scenario)

        try:
            fleet = Fleet(scenario, params=params, base_port=args.base_port, host=args.host,
                          speed=args.speed, tick_hz=args.tick_hz, signing_key=key, trace=trace,
                          uwb_sink=uwb_sink, seed=args.seed)
        except OSError as err:
            print(f"swarm vehicles: {err}", file=sys.stderr)
            return 1

        def _ready() -> None:
            info = [{"id": v.agent_id, "sysid": v.sysid, "port": port}
                    for v, port in zip(fleet.vehicles, fleet.ports, strict=True)]
            print(json.dumps({"vehicles": info, "autopilot": args.autopilot}), flush=True)

        # The tags' samples must all reach the recorder: the first ones, put while gossip
        # moves the route from the brokering peer to a direct link, could be lost (a CI
        # run's recording missed uav4's uwb seq 7 of the first 8). Waited for after the
        # MAVLink ports are bound, so that the launcher's free ports stay ours.
        if bus is not None and not bus.wait_settled(quiet_s=0.3, timeout_s=3.0):
            log.warning("zenoh links still changing after 3 s; publishing anyway")
        # before the run: its one collection is then not spent on the simulation's clock
        settle_heap()
        try:
            fleet.run(stop, ready=_ready)
        finally:
            fleet.close()
    finally:
        if bus is not None:
            bus.close()
        if trace is not None:
            trace.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
