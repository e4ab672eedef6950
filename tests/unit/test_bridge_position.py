"""The MAVLink bridge's own-position path: real MAVLink packets, parsed by the bridge.

A GLOBAL_POSITION_INT without a fix is no position; each one with a fix is stamped with
the autopilot's measurement time (time_boot_ms through the offset estimate), never after
its arrival and strictly increasing, and marks a state to publish at once.
"""

from __future__ import annotations

import socket
import time

import pytest

from bridges._mav import mavlink2 as R
from bridges.mavlink import BridgeConfig, MavlinkBridge

ORIGIN = (37.2296, -80.4139, 600.0)


@pytest.fixture
def bridge():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    b = MavlinkBridge(BridgeConfig(agent_id="uav1", swarm="t", url=f"udpin:127.0.0.1:{port}",
                                   origin=ORIGIN))
    try:
        yield b
    finally:
        b.close()


def _feed(bridge: MavlinkBridge, msg) -> None:
    """Pack ``msg`` as the autopilot (system 1, component 1) would and parse it back."""
    mav = R.MAVLink(None, srcSystem=1, srcComponent=1)
    data = msg.pack(mav)
    parsed = bridge.mav.parse_buffer(data)
    for m in parsed or []:
        bridge._handle(m)


def _position(boot_ms: int, lat_e7: int, lon_e7: int):
    return R.MAVLink_global_position_int_message(boot_ms, lat_e7, lon_e7, 605_000, 5_000,
                                                 0, 0, 0, 0)


def test_no_fix_is_no_position_and_fixes_are_stamped_with_the_autopilot_time(bridge):
    _feed(bridge, R.MAVLink_heartbeat_message(R.MAV_TYPE_QUADROTOR,
                                              R.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 4, 4, 3))
    assert bridge.target == (1, 1)
    _feed(bridge, _position(1000, 0, 0))  # what ArduCopter sends before its first fix
    st = bridge.vehicle_state(1)
    assert st.scenario_pos_m is None and st.pos_t_ns is None and not bridge._new_position
    before = time.time_ns()
    _feed(bridge, _position(2000, 372296000, -804139000))
    st = bridge.vehicle_state(2)
    assert bridge._new_position
    assert st.scenario_pos_m == pytest.approx((0.0, 0.0, 5.0), abs=0.02)
    assert before <= st.pos_t_ns <= time.time_ns()
    # a later sample 20 ms on the autopilot's clock, arriving late: stamped by its own time
    first = st.pos_t_ns
    time.sleep(0.05)
    _feed(bridge, _position(2020, 372296001, -804139000))
    second = bridge.vehicle_state(3).pos_t_ns
    assert second - first == pytest.approx(20_000_000, abs=2_000_000)
    # a repeated time_boot_ms (or one that goes back a little) still increases strictly
    _feed(bridge, _position(2020, 372296002, -804139000))
    assert bridge.vehicle_state(4).pos_t_ns > second
