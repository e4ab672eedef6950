"""Bad input on the MAVLink side: datagrams into the bridge and the simulated vehicle.

Both parse each UDP datagram with ``bridges._mav.parse_datagram`` (a fresh parser per
datagram). Contract (issue 7, item 2): no byte sequence raises, a corrupt packet is never
delivered as a message, damage is counted (``malformed`` / ``rejected_signing``), and the
endpoint still answers correctly afterwards. The vehicle is fed through its public
per-datagram entry point ``SimVehicle.receive``; the bridge, which has no such entry
point, gets real UDP datagrams while it streams to a real simulated vehicle.
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridges._mav import LinkCounters, enable_signing, mavlink2, parse_datagram
from bridges.mavlink import BridgeConfig, MavlinkBridge
from bridges.vehicle import Fleet, SimVehicle, VehicleParams
from swarm.config import load_scenario
from swarm.messages import VehicleState, decode, encode

R = mavlink2
FUZZ = settings(max_examples=150, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
WAIT_S = 10.0
ORIGIN = (37.2296, -80.4139, 600.0)


class _Capture:
    """pymavlink output sink for a SimVehicle (its writer): keeps every packet it sends."""

    def __init__(self) -> None:
        self.peer: tuple[str, int] | None = None
        self.out: list[bytes] = []

    def write(self, buf: bytes) -> None:
        self.out.append(bytes(buf))


class _Gcs:
    """A MAVLink 2 sender (system 255) whose packets carry increasing sequence numbers."""

    def __init__(self, system: int = 255, component: int = 190) -> None:
        self.sink = _Capture()
        self.mav = R.MAVLink(self.sink, system, component)

    def pack(self, msg: Any) -> bytes:
        self.sink.out.clear()
        self.mav.send(msg)
        return self.sink.out[-1]


# ------------------------------------------------------------------ packets
f32 = st.floats(width=32)  # NaN and infinities included: a link may carry them
u8, u16, u32 = st.integers(0, 255), st.integers(0, 65535), st.integers(0, 2**32 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
commands = st.sampled_from([R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAV_CMD_DO_SET_MODE,
                            R.MAV_CMD_COMPONENT_ARM_DISARM, R.MAV_CMD_NAV_TAKEOFF,
                            R.MAV_CMD_NAV_LAND, 0, 65535])
encoders = {
    "heartbeat": st.tuples(u8, u8, u8, u32, u8),
    "command_long": st.tuples(st.sampled_from([0, 1, 2, 255]), st.sampled_from([0, 1, 7]),
                              commands, u8, f32, f32, f32, f32, f32, f32, f32),
    "set_position_target_local_ned": st.tuples(
        u32, st.sampled_from([0, 1, 2]), u8, st.sampled_from([1, 7, 8]), u16,
        f32, f32, f32, f32, f32, f32, f32, f32, f32, f32, f32),
    "local_position_ned": st.tuples(u32, f32, f32, f32, f32, f32, f32),
    "attitude": st.tuples(u32, f32, f32, f32, f32, f32, f32),
    "global_position_int": st.tuples(u32, i32, i32, i32, i32, st.integers(-32768, 32767),
                                     st.integers(-32768, 32767), st.integers(-32768, 32767),
                                     u16),
    "command_ack": st.tuples(u16, u8, u8, i32, u8, u8),
    "statustext": st.tuples(u8, st.binary(min_size=0, max_size=50)),
}


@st.composite
def packets(draw: Any, gcs: _Gcs | None = None) -> bytes:
    name = draw(st.sampled_from(sorted(encoders)))
    args = draw(encoders[name])
    sender = gcs or _Gcs(system=draw(st.sampled_from([1, 255])),
                         component=draw(st.sampled_from([1, 190])))
    return sender.pack(getattr(sender.mav, f"{name}_encode")(*args))


@st.composite
def damaged(draw: Any) -> bytes:
    """A valid packet, then bit-flipped, truncated, extended or spliced with another."""
    data = bytearray(draw(packets()))
    for _ in range(draw(st.integers(1, 4))):
        how = draw(st.sampled_from(["flip", "truncate", "concat", "garbage", "zero"]))
        if how == "flip" and data:
            bit = draw(st.integers(0, 8 * len(data) - 1))
            data[bit // 8] ^= 1 << (bit % 8)
        elif how == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
        elif how == "concat":
            data += draw(packets())
        elif how == "garbage":
            data[draw(st.integers(0, len(data))):0] = draw(st.binary(max_size=40))
        elif data:
            at = draw(st.integers(0, len(data) - 1))
            data[at:at + draw(st.integers(1, 8))] = bytes(8)[: len(data[at:at + 8])]
    return bytes(data)


any_datagram = st.binary(max_size=600) | damaged() | st.lists(packets(), max_size=4).map(b"".join)


def _fields(msg: Any) -> dict[str, Any]:
    return {k: getattr(msg, k) for k in msg.get_fieldnames()}


def _same(a: Any, b: Any) -> bool:
    """Field-wise equality where NaN equals NaN (bitwise, as packed)."""
    if a.get_msgId() != b.get_msgId():
        return False
    for k, va in _fields(a).items():
        vb = getattr(b, k)
        if isinstance(va, float) and math.isnan(va):
            if not (isinstance(vb, float) and math.isnan(vb)):
                return False
        elif va != vb:
            return False
    return True


# ------------------------------------------------------------------ parse_datagram (pure)
def _parser() -> Any:
    return R.MAVLink(None, 1, 1)


@FUZZ
@given(data=any_datagram)
def test_parse_datagram_never_raises_and_counts(data: bytes) -> None:
    counters = LinkCounters()
    good = parse_datagram(_parser(), data, counters)
    assert counters.received == len(good)
    assert counters.lost >= 0 and counters.malformed >= 0
    for m in good:
        assert m.get_type() not in ("BAD_DATA", "UNKNOWN") and m.get_msgId() >= 0
    # the next datagram parses cleanly whatever came before (fresh parser per datagram)
    hb = _Gcs().pack(R.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    after = LinkCounters()
    assert [m.get_type() for m in parse_datagram(_parser(), hb, after)] == ["HEARTBEAT"]
    assert after.malformed == 0


@FUZZ
@given(pkts=st.lists(packets(), min_size=1, max_size=5))
def test_valid_packets_parse_back_exactly(pkts: list[bytes]) -> None:
    counters = LinkCounters()
    good = parse_datagram(_parser(), b"".join(pkts), counters)
    expected = [parse_datagram(_parser(), p, LinkCounters())[0] for p in pkts]
    assert len(good) == len(pkts)
    assert all(_same(a, b) for a, b in zip(good, expected, strict=True))
    assert counters.malformed == 0 and counters.rejected_signing == 0


@FUZZ
@given(pkt=packets(), where=st.data())
def test_single_bit_flip_never_delivered_and_counted(pkt: bytes, where: st.DataObject) -> None:
    bit = where.draw(st.integers(0, 8 * len(pkt) - 1))
    data = bytearray(pkt)
    data[bit // 8] ^= 1 << (bit % 8)
    counters = LinkCounters()
    good = parse_datagram(_parser(), bytes(data), counters)
    assert good == [], f"bit {bit} flipped, still delivered {good}"  # CRC-16 catches it
    msgid = int.from_bytes(data[7:10], "little") if data[0] == 0xFD else data[5]
    if 7 <= bit // 8 <= 9 and msgid not in R.mavlink_map:
        return  # now an id this dialect does not know: ignored by design, like any other
    assert counters.malformed + counters.rejected_signing >= 1, f"bit {bit}: {counters}"


@FUZZ
@given(pkt=packets())
def test_truncated_packet_counted(pkt: bytes) -> None:
    for n in range(1, len(pkt)):
        counters = LinkCounters()
        assert parse_datagram(_parser(), pkt[:n], counters) == []
        assert counters.malformed >= 1, f"{n} of {len(pkt)} bytes: {counters}"


@settings(max_examples=60, deadline=None, derandomize=True)
@given(data=any_datagram)
def test_signing_rejects_unsigned_and_keeps_accepting_signed(data: bytes) -> None:
    key = bytes(range(32))
    receiver = R.MAVLink(None, 1, 1)
    enable_signing(receiver, key)
    counters = LinkCounters()
    good = parse_datagram(receiver, data, counters)
    assert good == [] or all(m.get_signed() for m in good)
    sender = _Gcs()
    enable_signing(sender.mav, key, link_id=3)
    signed = sender.pack(R.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
    after = LinkCounters()
    assert [m.get_type() for m in parse_datagram(receiver, signed, after)] == ["HEARTBEAT"]
    assert after.rejected_signing == 0


# ------------------------------------------------------------------ the simulated vehicle
def _vehicle(autopilot: str = "ardupilot") -> tuple[SimVehicle, _Capture]:
    sink = _Capture()
    v = SimVehicle(index=0, agent_id="uav1", start_pos_m=(1.0, 2.0), yaw_rad=0.3,
                   origin=ORIGIN, params=VehicleParams(autopilot=autopilot, ekf_delay_s=0.0),
                   writer=sink)
    return v, sink


def _replies(sink: _Capture) -> list[Any]:
    out: list[Any] = []
    for buf in sink.out:
        out += parse_datagram(_parser(), buf, LinkCounters())
    sink.out.clear()
    return out


def _check_vehicle_answers(v: SimVehicle, sink: _Capture, t_s: float) -> None:
    """A correct COMMAND_LONG still gets its COMMAND_ACK; streams and state stay sane."""
    gcs = _Gcs()
    ask = gcs.pack(gcs.mav.command_long_encode(
        1, 1, R.MAV_CMD_SET_MESSAGE_INTERVAL, 0, R.MAVLINK_MSG_ID_ATTITUDE, 100_000.0,
        0, 0, 0, 0, 0))
    sink.out.clear()
    v.receive(ask, ("127.0.0.1", 14550), t_s, 0)
    acks = [m for m in _replies(sink) if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [
        (R.MAV_CMD_SET_MESSAGE_INTERVAL, R.MAV_RESULT_ACCEPTED)]
    for msg_id, interval_s in v.streams.items():
        assert math.isfinite(interval_s) and interval_s >= 1.0 / v.params.max_stream_hz, (
            f"stream {msg_id} every {interval_s} s")
    v.emit(t_s, int(t_s * 1000))  # the telemetry still packs
    assert all(math.isfinite(c) for c in (*v.pos_m, *v.vel_mps, v.yaw_rad))


@FUZZ
@given(datagrams=st.lists(any_datagram, min_size=1, max_size=6),
       autopilot=st.sampled_from(["ardupilot", "px4"]))
def test_vehicle_survives_any_datagram_and_still_answers(datagrams: list[bytes],
                                                         autopilot: str) -> None:
    v, sink = _vehicle(autopilot)
    expected_bad = 0
    for k, data in enumerate(datagrams):
        probe = LinkCounters()
        parse_datagram(_parser(), data, probe)
        expected_bad += probe.malformed
        v.receive(data, ("127.0.0.1", 14550), 1.0 + 0.01 * k, k)
    # the vehicle counts at least what the parser refuses (plus packets it cannot act on)
    assert v.counters.malformed >= expected_bad
    _check_vehicle_answers(v, sink, 2.0)


@pytest.mark.parametrize("interval_us", [math.inf, -math.inf, math.nan, 1e-45, 3.4e38])
def test_vehicle_message_interval_extremes(interval_us: float) -> None:
    """FINDING (bridges/vehicle.py, SimVehicle._command, SET_MESSAGE_INTERVAL):
    param2 = +inf gives hz = 0 and ``1.0 / min(hz, max_stream_hz)`` raises
    ZeroDivisionError, which receive() does not catch: Fleet.run dies, taking every
    vehicle with it. param2 = NaN is accepted as a NaN interval (telemetry then goes out
    on every physics tick, past max_stream_hz)."""
    v, sink = _vehicle()
    gcs = _Gcs()
    pkt = gcs.pack(gcs.mav.command_long_encode(
        1, 1, R.MAV_CMD_SET_MESSAGE_INTERVAL, 0, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        interval_us, 0, 0, 0, 0, 0))
    v.receive(pkt, ("127.0.0.1", 14550), 1.0, 0)
    acks = [m for m in _replies(sink) if m.get_type() == "COMMAND_ACK"]
    bad = v.counters.malformed == 1
    assert len(acks) == 1 or bad, "neither answered nor counted"
    _check_vehicle_answers(v, sink, 2.0)


# ------------------------------------------------------------------ real UDP: fleet + bridge
def _one_vehicle_scenario() -> Any:
    sc = load_scenario("paper")
    return sc.with_changes(agents=sc.agents[:1], edges=(), attraction=())


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(cond: Any, what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)  # polling a condition set by the other thread, bounded


class _Rig:
    """A real Fleet (one simulated vehicle on UDP) and a real bridge streaming to it."""

    def __init__(self, **bridge_cfg: Any) -> None:
        self.stop = threading.Event()
        self.fleet = Fleet(_one_vehicle_scenario(), params=VehicleParams(ekf_delay_s=0.0),
                           base_port=_free_udp_port(), tick_hz=100.0)
        self.vehicle = self.fleet.vehicles[0]
        self.states: list[VehicleState] = []
        self.state_errors = 0
        cfg = BridgeConfig(agent_id="uav1", swarm="paper",
                           url=f"udpout:127.0.0.1:{self.fleet.ports[0]}", origin=ORIGIN,
                           cmd_timeout_s=30.0, failsafe_timeout_s=30.0, heartbeat_timeout_s=10.0,
                           **bridge_cfg)
        self.bridge = MavlinkBridge(cfg, publish_state=self._publish)
        self.errors: list[BaseException] = []
        self.threads = [threading.Thread(target=self._run, args=(f,), name=n, daemon=True)
                        for n, f in (("fz-fleet", lambda: self.fleet.run(self.stop)),
                                     ("fz-bridge", lambda: self.bridge.run(self.stop)))]

    def _publish(self, state: VehicleState) -> None:
        self.states.append(decode(VehicleState, encode(state)))  # what the bus would carry

    def _run(self, fn: Any) -> None:
        try:
            fn()
        except BaseException as err:  # surfaced by the test, not lost in the thread
            self.errors.append(err)

    def start(self) -> None:
        for t in self.threads:
            t.start()
        _wait(lambda: self.bridge.streaming and self.vehicle.setpoints_received > 5,
              "the bridge streaming setpoints to the vehicle")

    def bridge_addr(self) -> tuple[str, int]:
        return ("127.0.0.1", int(self.bridge.conn.port.getsockname()[1]))

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5.0)
        self.bridge.close()
        self.fleet.close()
        assert not any(t.is_alive() for t in self.threads), "a thread did not stop"


@pytest.fixture
def rig() -> Iterator[_Rig]:
    r = _Rig()
    try:
        r.start()
        yield r
    finally:
        r.close()


def test_bridge_asks_the_autopilot_for_its_telemetry_rate() -> None:
    """--telemetry-hz sets the position and attitude streams; the slow ones stay slower."""
    r = _Rig(telemetry_hz=5.0)
    try:
        r.start()
        _wait(lambda: R.MAVLINK_MSG_ID_SYS_STATUS in r.vehicle.streams, "the slow streams set")
        streams = dict(r.vehicle.streams)
    finally:
        r.close()
    for msg_id in (R.MAVLINK_MSG_ID_LOCAL_POSITION_NED, R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                   R.MAVLINK_MSG_ID_ATTITUDE):
        assert streams[msg_id] == pytest.approx(0.2), msg_id  # s between messages
    assert streams[R.MAVLINK_MSG_ID_SYS_STATUS] == pytest.approx(0.5)


def _burst() -> list[bytes]:
    """Reproducible garbage and damaged packets for a UDP burst."""
    import random

    rng = random.Random(11)
    gcs = _Gcs(system=1, component=1)  # spoofs the autopilot's ids
    good = [gcs.pack(R.MAVLink_heartbeat_message(2, 3, 0x59, 4, 4, 3)),
            gcs.pack(R.MAVLink_command_ack_message(R.MAV_CMD_DO_SET_MODE, 4, 0, 0, 255, 0))]
    out: list[bytes] = []
    for i in range(120):
        base = bytearray(good[i % 2])
        kind = i % 4
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
        elif kind == 1:
            base[rng.randrange(10, len(base))] ^= 1 << rng.randrange(8)  # payload/CRC
            out.append(bytes(base))
        elif kind == 2:
            out.append(bytes(base[: rng.randrange(1, len(base))]))
        else:
            out.append(b"\xfd" + bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40))))
    return out


@pytest.mark.integration
def test_bridge_survives_a_udp_burst_counts_it_and_keeps_streaming(rig: _Rig) -> None:
    burst = _burst()
    expected = 0
    for data in burst:
        probe = LinkCounters()
        parse_datagram(_parser(), data, probe)
        expected += probe.malformed
    assert expected >= len(burst) // 2
    before = rig.bridge.counters.malformed
    sent_before = rig.vehicle.setpoints_received
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for data in burst:
            s.sendto(data, rig.bridge_addr())
    _wait(lambda: rig.bridge.counters.malformed - before >= expected, "the burst counted")
    _wait(lambda: rig.vehicle.setpoints_received > sent_before + 20, "setpoints after the burst")
    n = len(rig.states)
    _wait(lambda: len(rig.states) > n + 2, "states after the burst")
    assert rig.states[-1].malformed - before == expected
    assert rig.states[-1].mode == rig.vehicle.mode_name()  # its own autopilot still tracked
    assert rig.errors == [] and all(t.is_alive() for t in rig.threads)


@pytest.mark.integration
@pytest.mark.parametrize("kind", ["local_position_ned", "attitude"])
def test_bridge_counts_non_finite_telemetry(rig: _Rig, kind: str) -> None:
    """FINDING (bridges/mavlink.py, MavlinkBridge._handle, LOCAL_POSITION_NED / ATTITUDE):
    NaN/inf telemetry is stored as is: not counted in ``malformed`` (the vehicle side
    counts a NaN setpoint), and every VehicleState fails validation ("state not
    published") until the next finite sample replaces it."""
    gcs = _Gcs(system=rig.vehicle.sysid, component=1)
    nan = math.nan
    msg = (gcs.mav.local_position_ned_encode(0, nan, 1.0, -2.0, 0.0, math.inf, 0.0)
           if kind == "local_position_ned" else
           gcs.mav.attitude_encode(0, 0.0, 0.0, nan, 0.0, 0.0, 0.0))
    before = rig.bridge.counters.malformed
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for _ in range(3):
            s.sendto(gcs.pack(msg), rig.bridge_addr())
    n = len(rig.states)
    _wait(lambda: len(rig.states) > n + 3, "states after the bad telemetry")
    assert rig.errors == []
    assert rig.bridge.counters.malformed - before == 3, "non-finite telemetry not counted"


@pytest.mark.integration
def test_fleet_survives_message_interval_inf_over_udp() -> None:
    """The ZeroDivisionError above, end to end: a real Fleet on UDP gets
    SET_MESSAGE_INTERVAL(interval = inf); it must keep running and answer a HEARTBEAT
    request (COMMAND_LONG) afterwards."""
    stop = threading.Event()
    fleet = Fleet(_one_vehicle_scenario(), params=VehicleParams(ekf_delay_s=0.0),
                  base_port=_free_udp_port(), tick_hz=100.0)
    errors: list[BaseException] = []

    def run() -> None:
        try:
            fleet.run(stop)
        except BaseException as err:
            errors.append(err)

    thread = threading.Thread(target=run, name="fz-fleet", daemon=True)
    thread.start()
    gcs = _Gcs()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.settimeout(0.2)
            addr = ("127.0.0.1", fleet.ports[0])
            s.sendto(gcs.pack(gcs.mav.command_long_encode(
                1, 1, R.MAV_CMD_SET_MESSAGE_INTERVAL, 0, R.MAVLINK_MSG_ID_ATTITUDE, math.inf,
                0, 0, 0, 0, 0)), addr)
            ask = gcs.pack(gcs.mav.command_long_encode(
                1, 1, R.MAV_CMD_SET_MESSAGE_INTERVAL, 0, R.MAVLINK_MSG_ID_SYS_STATUS,
                200_000.0, 0, 0, 0, 0, 0))
            acked = heartbeat = False
            deadline = time.monotonic() + WAIT_S
            while not (acked and heartbeat) and not errors and time.monotonic() < deadline:
                s.sendto(ask, addr)
                try:
                    data = s.recv(4096)
                except TimeoutError:
                    continue
                for m in parse_datagram(_parser(), data, LinkCounters()):
                    heartbeat |= m.get_type() == "HEARTBEAT"
                    acked |= (m.get_type() == "COMMAND_ACK"
                              and m.command == R.MAV_CMD_SET_MESSAGE_INTERVAL
                              and m.result == R.MAV_RESULT_ACCEPTED)
        assert errors == [], f"the fleet died: {errors[0]!r}"
        assert acked and heartbeat
    finally:
        stop.set()
        thread.join(timeout=5.0)
        fleet.close()
