"""The MAVLink bridge's watchdog: a cmd's age counts from when the agent sent it.

A starved companion computer delivers its agent's commands late (zenoh's queue, a
callback thread that did not run). A track velocity that waited longer than
``cmd_timeout_s`` must go to the autopilot as a zero velocity, not as a command: the
autopilot flies the last setpoint until its own timeout (ArduCopter's GUID_TIMEOUT,
3 s). Commands that keep coming late are zeroed, never a reason for the failsafe (a
LAND, latched): that is for an agent that fell silent.
"""

from __future__ import annotations

import socket
import time

import pytest

from bridges._mav_watchdog import Watchdog
from bridges.mavlink import BridgeConfig, MavlinkBridge
from swarm.messages import VelocityCmd

TIMEOUT_S = 0.5
FAILSAFE_S = 2.0
VEL = (0.8, -0.2, 0.0)
ZERO = (0.0, 0.0, 0.0)


def _config(url: str = "udpin:127.0.0.1:0") -> BridgeConfig:
    return BridgeConfig(agent_id="uav1", swarm="t", url=url, cmd_timeout_s=TIMEOUT_S,
                        failsafe_timeout_s=FAILSAFE_S)


def _guard() -> Watchdog:
    g = Watchdog(_config())
    g.start_stream(100.0)
    return g


def test_a_cmd_that_waited_longer_than_the_timeout_is_a_zero_velocity() -> None:
    g = _guard()
    g.on_cmd(VEL, 101.0, sent_mono=100.95)
    assert g.velocity(101.0) == (VEL, None)
    assert g.state == "ok"
    # sent 0.6 s before it arrived: stale at once, although it has just arrived
    g.on_cmd(VEL, 102.0, sent_mono=101.4)
    assert g.velocity(102.0) == (ZERO, None)
    assert g.state == "zero"
    # 0.3 s in the queue, so 0.2 s of life left, not 0.5
    g.on_cmd(VEL, 103.0, sent_mono=102.7)
    assert g.velocity(103.15) == (VEL, None)
    assert g.velocity(103.25) == (ZERO, None)
    # fresh again: forwarded, the watchdog back to ok
    g.on_cmd(VEL, 104.0, sent_mono=104.0)
    assert g.velocity(104.0) == (VEL, None)
    assert g.state == "ok"


def test_cmds_that_keep_coming_late_are_zeroed_without_the_failsafe() -> None:
    g = _guard()
    t = 101.0
    while t < 101.0 + 3 * FAILSAFE_S:  # every 50 ms a cmd 0.7 s old
        g.on_cmd(VEL, t, sent_mono=t - 0.7)
        assert g.velocity(t) == (ZERO, None), t
        t += 0.05
    assert g.latched is None and g.state == "zero"
    g.on_cmd(VEL, t, sent_mono=t - 0.01)
    assert g.velocity(t) == (VEL, None)


def test_silence_still_takes_the_failsafe() -> None:
    g = _guard()
    g.on_cmd(VEL, 101.0, sent_mono=101.0)
    assert g.velocity(101.0 + TIMEOUT_S + 0.1) == (ZERO, None)
    vel, mode = g.velocity(101.0 + TIMEOUT_S + FAILSAFE_S + 0.1)
    assert vel is None and mode == "LAND"
    assert g.latched == "failsafe:land"


def test_a_send_time_after_the_arrival_counts_as_the_arrival() -> None:
    g = _guard()
    g.on_cmd(VEL, 101.0, sent_mono=105.0)  # a sender's clock ahead: never younger
    assert g.velocity(101.0 + TIMEOUT_S + 0.01) == (ZERO, None)


@pytest.fixture
def bridge():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    b = MavlinkBridge(_config(f"udpin:127.0.0.1:{port}"))
    try:
        yield b
    finally:
        b.close()


def _cmd(seq: int, t_ns: int, vel: tuple[float, float, float]) -> VelocityCmd:
    return VelocityCmd(agent="uav1", t_ns=t_ns, seq=seq, vel_mps=vel, yaw_rate_radps=0.0,
                       mode="track", reason="", src_t_ns=t_ns)


def test_the_bridge_dates_each_cmd_by_the_agents_stamp(bridge: MavlinkBridge) -> None:
    """Through the bridge's inbox: the agent's epoch-clock stamps, mapped onto the
    bridge's monotonic clock by the lower envelope of arrival vs send."""
    bridge._start_stream()
    for seq in range(1, 11):  # fresh ones: the mapping learns the clocks' offset
        bridge.on_cmd(_cmd(seq, time.time_ns(), VEL))
        assert bridge._drain_inbox()
        assert bridge.current_velocity(time.monotonic()) == VEL
        time.sleep(0.005)
    # one that the agent sent 0.8 s ago and that only arrives now
    bridge.on_cmd(_cmd(11, time.time_ns() - 800_000_000, (1.0, 1.0, 0.0)))
    assert bridge._drain_inbox()
    assert bridge.current_velocity(time.monotonic()) == ZERO
    assert bridge.guard.state == "zero"
    bridge.on_cmd(_cmd(12, time.time_ns(), VEL))
    assert bridge._drain_inbox()
    assert bridge.current_velocity(time.monotonic()) == VEL
    assert bridge.guard.state == "ok"
