"""The MAVLink bridge's view of its autopilot: which one it is, its latest telemetry, its
COMMAND_ACKs, and the ``VehicleState`` made of them (see :mod:`bridges.mavlink`).

Frames: ENU (x east, y north, z up) wherever a field says so; the autopilot's NED is
converted on arrival. Owned by the bridge's one thread.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from bridges._mav import (
    LinkCounters,
    copter_mode_name,
    ekf_ready,
    geodetic_to_enu,
    mavlink2,
    ned_to_enu,
    px4_mode_name,
    yaw_ned_to_enu,
)
from swarm.clock import OffsetEstimator

if TYPE_CHECKING:
    from swarm.messages import VehicleState

log = logging.getLogger("swarm.bridge.mavlink")

__all__ = ["AutopilotTelemetry", "Telemetry"]

R = mavlink2


def _finite(kind: str, values: tuple[float, ...]) -> tuple[float, ...]:
    """``values`` if all are finite; a ValueError naming the message otherwise.

    A NaN stored in the telemetry would make every later VehicleState unencodable, so
    such a message is refused (and counted malformed) instead.
    """
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{kind}: non-finite field in {values}")
    return values


@dataclass
class Telemetry:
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
    #: the autopilot's own pre-arm checks (SYS_STATUS health bit PREARM_CHECK; None: not
    #: reported). PX4 sets it with "Ready for takeoff"; its EKF flags say ready earlier,
    #: while its velocity estimate may still be settling ("horizontal velocity unstable")
    prearm_ok: bool | None = None
    heartbeat_mono: float | None = None
    statustext: str = ""
    #: when the autopilot measured lat/lon/alt (our wall clock, ns), see bridges.mavlink
    pos_t_ns: int | None = None


class AutopilotTelemetry:
    """The autopilot found on the link and what it reported.

    ``target``: (system, component) of the first HEARTBEAT from an autopilot (autopilot
    != MAV_AUTOPILOT_INVALID, component 1); ``autopilot``: ``ardupilot``/``px4``/
    ``unknown``; ``acks``: MAV_CMD -> (MAV_RESULT, monotonic s) of its latest ACK.
    """

    def __init__(self, agent_id: str) -> None:
        self.agent_id = agent_id
        self.tel = Telemetry()
        self.target: tuple[int, int] | None = None
        self.autopilot = "unknown"
        self.acks: dict[int, tuple[int, float]] = {}
        self._boot_clock = OffsetEstimator()

    def handle(self, msg: Any) -> bool:
        """Fold one autopilot message into the telemetry; True when it brought a new
        position (a GLOBAL_POSITION_INT with a fix). ValueError: counted malformed."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            self._heartbeat(msg, src)
            return False
        if self.target is None or src[0] != self.target[0]:
            return False
        if kind == "COMMAND_ACK":
            self.acks[msg.command] = (msg.result, time.monotonic())
        elif kind == "LOCAL_POSITION_NED":
            pos = _finite(kind, (msg.x, msg.y, msg.z))
            vel = _finite(kind, (msg.vx, msg.vy, msg.vz))
            self.tel.local_pos_m = ned_to_enu(pos)
            self.tel.local_vel_mps = ned_to_enu(vel)
        elif kind == "GLOBAL_POSITION_INT":
            return self._global_position(msg)
        elif kind == "ATTITUDE":
            self.tel.yaw_rad = yaw_ned_to_enu(_finite(kind, (msg.yaw,))[0])
        elif kind == "SYS_STATUS":
            mv, pct = msg.voltage_battery, msg.battery_remaining
            self.tel.battery_v = mv / 1000.0 if mv != 65535 else None
            self.tel.battery_pct = float(pct) if pct >= 0 else None
            prearm = R.MAV_SYS_STATUS_PREARM_CHECK
            self.tel.prearm_ok = (None if not msg.onboard_control_sensors_present & prearm
                                  else bool(msg.onboard_control_sensors_health & prearm))
        elif kind in ("EKF_STATUS_REPORT", "ESTIMATOR_STATUS"):
            self.tel.ekf_flags = int(msg.flags)
        elif kind == "STATUSTEXT":
            text = msg.text.rstrip("\x00") if isinstance(msg.text, str) else str(msg.text)
            self.tel.statustext = text
            # warnings and worse (PX4's failsafe reasons, pre-arm failures) reach the log
            level = logging.WARNING if msg.severity <= R.MAV_SEVERITY_WARNING else logging.INFO
            log.log(level, "%s autopilot: %s", self.agent_id, text)
        return False

    def _heartbeat(self, msg: Any, src: tuple[int, int]) -> None:
        if msg.autopilot == R.MAV_AUTOPILOT_INVALID or src[1] != 1:
            return  # a GCS, a camera, another companion computer
        if self.target is None:
            self.target = src
            self.autopilot = "px4" if msg.autopilot == R.MAV_AUTOPILOT_PX4 else "ardupilot"
            log.info("%s: found %s autopilot, system %d component %d", self.agent_id,
                     self.autopilot, *src)
        if src != self.target:
            return
        self.tel.heartbeat_mono = time.monotonic()
        self.tel.armed = bool(msg.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED)
        self.tel.mode = (px4_mode_name(msg.custom_mode) if self.autopilot == "px4"
                         else copter_mode_name(msg.custom_mode))

    def _global_position(self, msg: Any) -> bool:
        self.tel.relative_alt_m = msg.relative_alt / 1000.0
        if msg.lat == 0 and msg.lon == 0:
            return False  # no fix yet: not a place on Earth to fly from
        self.tel.lat_deg = msg.lat / 1e7
        self.tel.lon_deg = msg.lon / 1e7
        self.tel.alt_m = msg.alt / 1000.0
        self.tel.pos_t_ns = self._sample_time_ns(int(msg.time_boot_ms))
        return True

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

    def altitude(self) -> float | None:
        """Height above home, m: the local position's z, else GLOBAL_POSITION_INT's."""
        if self.tel.local_pos_m is not None:
            return self.tel.local_pos_m[2]
        return self.tel.relative_alt_m

    def vehicle_state(self, seq: int, *, origin: tuple[float, float, float] | None,
                      counters: LinkCounters, watchdog: str, since_mono: float) -> VehicleState:
        """The VehicleState now. ``origin``: the scenario's geodetic origin (lat deg, lon
        deg, alt m) for ``scenario_pos_m``; ``since_mono``: the heartbeat age's reference
        before any heartbeat."""
        from swarm.messages import VehicleState

        t = self.tel
        now = time.monotonic()
        scen = None
        if origin is not None and t.lat_deg is not None and t.lon_deg is not None:
            try:
                scen = geodetic_to_enu(t.lat_deg, t.lon_deg, t.alt_m or 0.0, origin)
            except ValueError:
                scen = None
        hb = t.heartbeat_mono if t.heartbeat_mono is not None else since_mono
        lat_ok = t.lat_deg is not None and -90 <= t.lat_deg <= 90
        lon_ok = t.lon_deg is not None and -180 <= t.lon_deg <= 180
        return VehicleState(
            agent=self.agent_id, t_ns=time.time_ns(), seq=seq, autopilot=self.autopilot,
            mode=t.mode, armed=t.armed, local_pos_m=t.local_pos_m, local_vel_mps=t.local_vel_mps,
            yaw_rad=t.yaw_rad, lat_deg=t.lat_deg if lat_ok else None,
            lon_deg=t.lon_deg if lon_ok else None, alt_m=t.alt_m, scenario_pos_m=scen,
            pos_t_ns=t.pos_t_ns if scen is not None else None,
            heartbeat_age_s=max(0.0, now - hb), battery_v=t.battery_v,
            battery_pct=(min(100.0, max(0.0, t.battery_pct)) if t.battery_pct is not None
                         else None),
            link_lost=counters.lost, link_received=counters.received,
            rejected_signing=counters.rejected_signing, malformed=counters.malformed,
            watchdog=watchdog,
            ekf_ok=None if t.ekf_flags is None else ekf_ready(t.ekf_flags),
        )
