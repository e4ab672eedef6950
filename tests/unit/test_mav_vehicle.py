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


# ---- the UWB tags of the fleet range in turn


@pytest.fixture
def fleet16(tmp_path):
    """A Fleet of 16 vehicles (UDP sockets bound on free ports) that records its UWB."""
    from agents.launch.plan import free_udp_base
    from bridges.vehicle import Fleet
    from swarm.config import load_scenario
    from swarm.tools import scenario_new_main

    path = tmp_path / "s16.toml"
    assert scenario_new_main(["--agents", "16", "--out", str(path)]) == 0
    scenario = load_scenario(path)
    got: list[tuple[int, int, tuple[float, ...]]] = []
    fleet = Fleet(scenario, params=VehicleParams(), base_port=free_udp_base(16),
                  uwb_sink=lambda k, t_ns, pos: got.append((k, t_ns, tuple(pos))))
    yield fleet, got
    fleet.close()


def test_uwb_tags_range_in_turn_two_per_slot(fleet16) -> None:
    import numpy as np

    fleet, got = fleet16
    rate = fleet.scenario.noise.rate_hz
    assert rate == 50.0 and fleet.tags.group == 2  # 16 tags x 50 Hz: 1.25 ms < 2 ms apart
    for v in fleet.vehicles:
        v.vel_mps = np.array([1.0, 0.0, 0.0])
    # 1 ms steps for 3 periods of 20 ms, as the run loop's wake-ups would be
    for ms in range(60):
        fleet._uwb(ms / 1000.0)
    rounds: dict[int, list[tuple[int, int]]] = {}
    for k, t_ns, _pos in got:
        rel_ns = t_ns - fleet._t0_epoch_ns
        rounds.setdefault(rel_ns // 20_000_000, []).append((k, rel_ns % 20_000_000))
    assert sorted(rounds) == [0, 1, 2]
    for samples in rounds.values():
        assert [k for k, _ in samples] == list(range(16))  # each tag once, in turn
        # tag k at phase (k - k % 2) / (16 * 50 Hz): 8 slots 2.5 ms apart
        assert [off for _, off in samples] == [(k - k % 2) * 1_250_000 for k in range(16)]
    # between ticks a tag is where its velocity takes it from the last tick (t_sim 0 here)
    noise = fleet.scenario.noise.sigma_m
    k, t_ns, pos = got[-1]
    t_s = (t_ns - fleet._t0_epoch_ns) / 1e9
    start = fleet.vehicles[k].pos_m
    assert abs(pos[0] - (start[0] + t_s)) < 6 * noise + fleet.scenario.noise.nlos_bias_m + 1e-9


def test_uwb_slots_widen_with_speed_and_hold_one_tag_of_few(fleet16) -> None:
    from agents.launch.plan import free_udp_base
    from bridges.vehicle import Fleet
    from swarm.config import load_scenario

    for scenario, speed, want in ((fleet16[0].scenario, 2.0, 4), (load_scenario("paper"), 1.0, 1),
                                  (load_scenario("paper"), 4.0, 2)):
        n = len(scenario.agents)
        fleet = Fleet(scenario, params=VehicleParams(), base_port=free_udp_base(n), speed=speed,
                      uwb_sink=lambda *_: None)
        try:
            assert fleet.tags.group == want, (n, speed)
        finally:
            fleet.close()


def test_fleet_flies_the_scenarios_vehicle_model() -> None:
    """Fleet.step moves a GUIDED copter with the [vehicle] model of swarm.sim: the
    ArduCopter model's dead time and jerk-limited rise, the same numbers as the model."""
    import numpy as np

    from agents.launch.plan import free_udp_base
    from bridges.vehicle import Fleet
    from swarm import sim
    from swarm.config import VehicleConfig, load_scenario

    scenario = load_scenario("paper")
    model = VehicleConfig(model="arducopter", delay_s=0.1)
    fleet = Fleet(scenario, params=VehicleParams(model=model), base_port=free_udp_base(4))
    try:
        v = fleet.vehicles[0]
        v.mode, v.armed, v.flying = "GUIDED", True, True
        v.pos_m[2] = 5.0
        v.sp = type(v.sp)(vel_enu_mps=np.array([1.0, 0.0, 0.0]), t_s=0.0)
        v.guided_expired = False
        east = []
        for k in range(1, 201):  # 2 s in 10 ms ticks, as the run loop's
            fleet.step(k * 0.01)
            east.append(v.vel_mps[0])
        ref = sim.vehicle_model(model, 1, 3)
        pos, vel, want = np.zeros((1, 3)), np.zeros((1, 3)), []
        for k in range(200):
            pos, vel = ref.step(pos, vel, np.array([[1.0, 0.0, 0.0]]), np.zeros((1, 3)),
                                t_s=k * 0.01, dt_s=0.01)
            want.append(vel[0, 0])
        np.testing.assert_allclose(east, want, atol=1e-9)
        assert east[9] == 0.0 and 0.5 < east[-1] < 1.01  # dead time, then the rise
        for other in fleet.vehicles[1:]:  # on the ground: not moved
            assert np.all(other.vel_mps == 0.0)
    finally:
        fleet.close()


def test_a_starved_fleet_applies_each_setpoint_at_its_arrival() -> None:
    """Fleet.catch_up: a setpoint that waited in the socket while the process did not run
    takes effect when it arrived (the kernel's stamp), with the physics stepped to it,
    not when the late loop read it. A real autopilot is not starved by the companion
    computer's load; without this the vehicle flew the previous setpoint for the whole
    starvation."""
    import socket
    import time

    import numpy as np

    from agents.launch.plan import free_udp_base
    from bridges.vehicle import Fleet
    from swarm.config import load_scenario

    tags: list[tuple[int, float]] = []  # vehicle 0's UWB samples: (t_ns, east m)
    fleet = Fleet(load_scenario("paper"), params=VehicleParams(), base_port=free_udp_base(4),
                  uwb_sink=lambda k, t_ns, pos: tags.append((t_ns, float(pos[0]))) if k == 0
                  else None)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        v = fleet.vehicles[0]
        v.mode, v.armed, v.flying = "GUIDED", True, True
        v.pos_m[2] = 5.0
        v.vel_mps = np.array([1.0, 0.0, 0.0])
        fleet._t0_mono = time.monotonic()
        v.sp = type(v.sp)(vel_enu_mps=np.array([1.0, 0.0, 0.0]), t_s=0.0)
        v.guided_expired = False
        out = _Sink()
        mav = mavlink2.MAVLink(out, 255, 191)
        mav.set_position_target_local_ned_send(0, v.sysid, 1, R.MAV_FRAME_LOCAL_NED,
                                               TYPE_MASK_VEL_YAW, 0, 0, 0, 0.0, 0.0, 0.0,
                                               0, 0, 0, math.pi / 2, 0)  # stop, facing east
        time.sleep(0.1)
        sent_s = fleet.sim_time()
        tx.sendto(out.packets[0], ("127.0.0.1", fleet.ports[0]))
        time.sleep(0.5)  # starved: nobody reads the socket
        fleet.catch_up(fleet.sim_time())
        assert v.setpoints_received == 1
        assert fleet.catch_ups == 1 and fleet.max_lag_s > 0.5
        assert v.sp.t_s == pytest.approx(sent_s, abs=0.02)  # not the read, 0.5 s later
        assert v.sp.vel_enu_mps.tolist() == [0.0, 0.0, 0.0]
        assert fleet.t_sim_s >= sent_s + 0.5  # walked to the present
        # it has been slowing down since the arrival (read late, it would still fly 1 m/s)
        assert v.vel_mps[0] < 0.5, v.vel_mps
        # the tag ranged all along (50 Hz), where the vehicle was: slower after the stop
        assert len(tags) >= 25, len(tags)
        steps = np.diff([east for _t, east in tags])
        assert steps[:3].min() > 0.015  # 1 m/s at 50 Hz: 0.02 m per sample
        assert steps[-3:].max() < 0.6 * steps[:3].min(), steps
    finally:
        tx.close()
        fleet.close()
