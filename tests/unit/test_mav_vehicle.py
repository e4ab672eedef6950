"""The simulated vehicle's MAVLink state machine, driven with real packed MAVLink packets.

No sockets and no kinematics here (those are in tests/integration): a GCS-side pymavlink
endpoint packs commands, SimVehicle.receive() parses them, its replies are parsed back.
"""

from __future__ import annotations

import math
import os

import pytest

from bridges._mav import (
    PX4_MODES,
    TYPE_MASK_VEL_YAW,
    LinkCounters,
    enable_signing,
    mavlink2,
    parse_datagram,
)
from bridges.vehicle import SimVehicle, VehicleParams, vehicle_port

R = mavlink2
ADDR = ("127.0.0.1", 40000)


class _Sink:
    def __init__(self) -> None:
        self.peer = None
        self.packets: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.packets.append(bytes(buf))


class Gcs:
    """A ground-side endpoint that talks to one SimVehicle in memory."""

    def __init__(self, vehicle: SimVehicle, key: bytes | None = None) -> None:
        self.vehicle = vehicle
        self.out = _Sink()
        self.mav = mavlink2.MAVLink(self.out, 255, 191)
        if key is not None:
            enable_signing(self.mav, key)
        self.counters = LinkCounters()
        self.t_s = 0.0

    def replies(self) -> list:
        msgs = []
        for pkt in self.vehicle.writer.packets:
            msgs += parse_datagram(self.mav, pkt, self.counters)
        self.vehicle.writer.packets.clear()
        return msgs

    def push(self) -> None:
        for pkt in self.out.packets:
            self.vehicle.receive(pkt, ADDR, self.t_s, int(self.t_s * 1e9))
        self.out.packets.clear()

    def command(self, cmd: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(self.vehicle.sysid, 1, cmd, 0, *p)
        self.push()
        acks = [m for m in self.replies() if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert len(acks) == 1, f"expected one COMMAND_ACK for {cmd}"
        return int(acks[0].result)

    def setpoint(self, vel_ned: tuple[float, float, float], yaw_ned: float = 0.0,
                 mask: int = TYPE_MASK_VEL_YAW) -> None:
        self.mav.set_position_target_local_ned_send(0, self.vehicle.sysid, 1,
                                                    R.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0,
                                                    *vel_ned, 0, 0, 0, yaw_ned, 0)
        self.push()


def make(autopilot: str = "ardupilot", key: bytes | None = None) -> tuple[SimVehicle, Gcs]:
    v = SimVehicle(index=2, agent_id="uav3", start_pos_m=(9.0, -0.5), yaw_rad=0.0,
                   origin=(37.2, -80.4, 600.0),
                   params=VehicleParams(autopilot=autopilot, ekf_delay_s=5.0),
                   writer=_Sink(), signing_key=key)
    return v, Gcs(v, key)


def test_port_layout() -> None:
    assert [vehicle_port(5760, k) for k in range(3)] == [5760, 5770, 5780]


def test_heartbeat_is_an_arducopter() -> None:
    v, g = make()
    v.emit(0.0, 0)
    (hb,) = [m for m in g.replies() if m.get_type() == "HEARTBEAT"]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (
        R.MAV_TYPE_QUADROTOR, R.MAV_AUTOPILOT_ARDUPILOTMEGA, 0)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (3, 1)
    assert not hb.base_mode & R.MAV_MODE_FLAG_SAFETY_ARMED


def test_only_heartbeat_until_streams_are_requested() -> None:
    v, g = make()
    v.emit(0.0, 0)
    assert {m.get_type() for m in g.replies()} == {"HEARTBEAT"}
    assert g.command(R.MAV_CMD_SET_MESSAGE_INTERVAL,
                     R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000) == R.MAV_RESULT_ACCEPTED
    assert g.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 50_000) == R.MAV_RESULT_DENIED
    v.emit(0.5, 500)
    assert "LOCAL_POSITION_NED" in {m.get_type() for m in g.replies()}


def test_ekf_gate_then_guided_arm_takeoff() -> None:
    v, g = make()
    g.t_s = 1.0
    guided = (R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4)
    assert g.command(R.MAV_CMD_DO_SET_MODE, *guided) == R.MAV_RESULT_FAILED
    assert g.command(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_FAILED
    g.t_s = 6.0  # past the EKF delay
    assert g.command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == R.MAV_RESULT_FAILED
    assert g.command(R.MAV_CMD_DO_SET_MODE, *guided) == R.MAV_RESULT_ACCEPTED
    assert v.mode == "GUIDED"
    assert g.command(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_ACCEPTED
    assert v.armed
    assert g.command(R.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 5) == R.MAV_RESULT_ACCEPTED
    assert v.flying and v.taking_off_to_m == 5.0
    assert v.target_velocity(6.1)[2] > 0  # climbing
    g.setpoint((1.0, 0.0, 0.0))
    assert v.sp.t_s == -math.inf  # setpoints are ignored during the take-off
    # in flight, a normal disarm is refused
    assert g.command(R.MAV_CMD_COMPONENT_ARM_DISARM, 0) == R.MAV_RESULT_FAILED


def test_guided_velocity_ned_to_enu_and_timeout() -> None:
    v, g = make()
    v.mode, v.armed, v.flying = "GUIDED", True, True
    g.t_s = 10.0
    g.setpoint((1.0, 2.0, -0.5), yaw_ned=0.0)  # north 1, east 2, up 0.5
    assert list(v.target_velocity(10.1)) == pytest.approx([2.0, 1.0, 0.5])
    assert v.sp.yaw_enu_rad == pytest.approx(math.pi / 2)  # NED 0 = facing north
    assert list(v.target_velocity(12.9)) == pytest.approx([2.0, 1.0, 0.5])
    assert list(v.target_velocity(13.1)) == [0.0, 0.0, 0.0]  # GUID_TIMEOUT = 3 s


def test_landed_copter_ignores_velocity() -> None:
    v, g = make()
    v.mode, v.armed = "GUIDED", True
    g.t_s = 10.0
    g.setpoint((0.0, 0.0, -2.0))
    assert list(v.target_velocity(10.1)) == [0.0, 0.0, 0.0]


def test_px4_offboard_needs_prestream() -> None:
    v, g = make("px4")
    v.emit(0.0, 0)
    (hb,) = [m for m in g.replies() if m.get_type() == "HEARTBEAT"]
    assert hb.autopilot == R.MAV_AUTOPILOT_PX4
    offboard = (R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *PX4_MODES["OFFBOARD"])
    g.t_s = 6.0
    assert g.command(R.MAV_CMD_DO_SET_MODE, *offboard) == R.MAV_RESULT_TEMPORARILY_REJECTED
    for k in range(6):  # 0.6 s of 10 Hz: not long enough
        g.t_s = 6.0 + 0.1 * k
        g.setpoint((0.0, 0.0, 0.0))
    assert g.command(R.MAV_CMD_DO_SET_MODE, *offboard) == R.MAV_RESULT_TEMPORARILY_REJECTED
    for k in range(6, 13):
        g.t_s = 6.0 + 0.1 * k
        g.setpoint((0.0, 0.0, 0.0))
    assert g.command(R.MAV_CMD_DO_SET_MODE, *offboard) == R.MAV_RESULT_ACCEPTED
    assert v.mode == "OFFBOARD"
    assert g.command(R.MAV_CMD_COMPONENT_ARM_DISARM, 1) == R.MAV_RESULT_ACCEPTED
    g.setpoint((0.0, 0.0, -1.0))  # climb by velocity
    assert v.target_velocity(g.t_s)[2] == pytest.approx(1.0)
    assert v.flying
    v.target_velocity(g.t_s + 1.05)  # COM_OF_LOSS_T = 1 s
    assert v.mode == "AUTO.LOITER"


def test_signed_vehicle_rejects_unsigned_and_wrong_key() -> None:
    key = os.urandom(32)
    v, g = make(key=key)
    g.t_s = 6.0
    assert g.command(R.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000) == R.MAV_RESULT_ACCEPTED
    for other in (None, os.urandom(32)):
        intruder = Gcs(v, other)
        intruder.mav.command_long_send(3, 1, R.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                       0, 0)
        intruder.push()
        assert not v.armed
    assert v.counters.rejected_signing == 2
    v.receive(b"\xfe\x05garbage", ADDR, 6.0, 0)
    assert v.counters.malformed == 1
