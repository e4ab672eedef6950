"""The MAVLink bridge against the simulated vehicles, over real UDP on 127.0.0.1.

Processes: ``python -m bridges.vehicle`` (speed 5, EKF delay 1 s) and
``python -m bridges.mavlink``; the test is the agent (VelocityCmd on zenoh, a liveliness
token) and reads the bridge's VehicleState on zenoh and the vehicles' JSON-lines trace
(setpoint arrivals, events). A UDP relay between bridge and vehicle injects garbage and
unsigned packets.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from _mavproc import Proc, Relay, StateWatch, Trace, procs

from agents.launch.plan import free_udp_base
from bridges._mav import PX4_MODES, mavlink2
from swarm.bus import Bus, BusOptions
from swarm.keys import agent_key, alive_key
from swarm.messages import VehicleState, VelocityCmd

pytestmark = pytest.mark.integration

SPEED = 5.0
RATE_HZ = 20.0
CMD_TIMEOUT_S = 0.5
FAILSAFE_S = 1.0
R = mavlink2


def _vehicles(tmp: Path, base: int, *extra: str) -> tuple[Proc, Trace]:
    trace = tmp / "trace.jsonl"
    p = Proc(tmp, "vehicles", "bridges.vehicle", "--scenario", "paper", "--base-port", str(base),
             "--speed", str(SPEED), "--ekf-delay", "1", "--trace", str(trace), *extra)
    p.wait_stdout(lambda line: line.startswith('{"vehicles"'), 15)
    return p, Trace(trace)


def _bridge(tmp: Path, name: str, agent: str, port: int, endpoint: str, *extra: str) -> Proc:
    return Proc(tmp, name, "bridges.mavlink", "--id", agent, "--mavlink",
                f"udpout:127.0.0.1:{port}", "--rate", str(RATE_HZ), "--cmd-timeout",
                str(CMD_TIMEOUT_S), "--failsafe-timeout", str(FAILSAFE_S), "--speed", str(SPEED),
                "--heartbeat-timeout", "5", "--connect", endpoint, *extra)


@contextlib.contextmanager
def _one_flying(tmp: Path, endpoint: str, *bridge_args: str) -> Iterator[
        tuple[Bus, StateWatch, Trace]]:
    """uav1's simulated vehicle (no UWB) and its bridge (``bridge_args`` added), taken
    off to 5 m, with the agent's liveliness token: (bus, uav1's state watch, trace)."""
    base = free_udp_base(1)
    watch = StateWatch()
    with procs() as ps, Bus.open(BusOptions(listen=(endpoint,))) as bus:
        bus.subscribe(agent_key("paper", "uav1", "state"), VehicleState, watch)
        token = bus.liveliness_token(alive_key("paper", "uav1"))
        veh, trace = _vehicles(tmp, base, "--no-uwb")
        ps.append(veh)
        ps.append(Proc(tmp, "bridge", "bridges.mavlink", "--id", "uav1", "--mavlink",
                       f"udpout:127.0.0.1:{base}", "--speed", str(SPEED), "--heartbeat-timeout",
                       "5", "--connect", endpoint, "--arm", "--takeoff", "5", *bridge_args))
        watch.wait(lambda m: m.armed and m.local_pos_m is not None and m.local_pos_m[2] > 4.7,
                   20, "take-off to 5 m")
        yield bus, watch, trace
        del token


def _cmd(bus_pub, agent: str, seq: int, vel: tuple[float, float, float]) -> None:
    bus_pub.put(VelocityCmd(agent=agent, t_ns=time.time_ns(), seq=seq, vel_mps=vel,
                            yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=time.time_ns()))


def _fly_leg(pub, agent: str, vel: tuple[float, float, float], wall_s: float) -> float:
    """Publish ``vel`` at 20 Hz for ``wall_s``; return the monotonic time of the last."""
    seq = 0
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        seq += 1
        _cmd(pub, agent, seq, vel)
        time.sleep(0.05)  # the agent's own publishing rate, not a synchronisation
    return time.monotonic()


def _unsigned_packet(build, key: bytes | None = None) -> bytes:
    from bridges._mav import enable_signing

    class Sink:
        data = b""

        def write(self, b: bytes) -> None:
            Sink.data = bytes(b)

    mav = R.MAVLink(Sink(), 250, 190)
    if key is not None:
        enable_signing(mav, key)  # signed, but with a key that is not ours
    build(mav)
    return Sink.data


def test_ardupilot_signed_flight_watchdog_and_sigkill(tmp_path: Path, zenoh_endpoint: str) -> None:
    key = tmp_path / "key.bin"
    key.write_bytes(os.urandom(32))
    base = free_udp_base(4)
    watch1, watch2 = StateWatch(), StateWatch()
    with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        bus.subscribe(agent_key("paper", "uav1", "state"), VehicleState, watch1)
        bus.subscribe(agent_key("paper", "uav2", "state"), VehicleState, watch2)
        token = bus.liveliness_token(alive_key("paper", "uav1"))
        veh, trace = _vehicles(tmp_path, base, "--no-uwb", "--signing-key", str(key))
        ps.append(veh)
        relay = Relay(base)
        try:
            br = _bridge(tmp_path, "bridge1", "uav1", relay.port, zenoh_endpoint, "--arm",
                         "--takeoff", "5", "--signing-key", str(key))
            ps.append(br)
            # discovery, GUIDED, arm, take-off to 5 m
            st = watch1.wait(lambda m: m.armed and m.mode == "GUIDED" and m.local_pos_m
                             is not None and m.local_pos_m[2] > 4.7, 20, "take-off to 5 m")
            assert st.autopilot == "ardupilot"
            # intruders: garbage both ways, an unsigned LAND command to the vehicle and an
            # unsigned HEARTBEAT claiming LAND to the bridge
            land = _unsigned_packet(lambda m: m.command_long_send(
                1, 1, R.MAV_CMD_DO_SET_MODE, 0, 1, 9, 0, 0, 0, 0, 0))
            fake_hb = _unsigned_packet(lambda m: m.heartbeat_send(2, 3, 1, 9, 4))
            wrong_hb = _unsigned_packet(lambda m: m.heartbeat_send(2, 3, 1, 9, 4), os.urandom(32))
            for _ in range(5):
                relay.to_bridge(wrong_hb)
                relay.to_vehicle(b"\xfd\x20" + os.urandom(40))
                relay.to_vehicle(land)
                relay.to_bridge(os.urandom(25))
                relay.to_bridge(fake_hb)
            x0, y0, _ = st.local_pos_m
            # velocity tracking: ENU (1, -0.5, 0) -> east grows, north shrinks
            t_last = _fly_leg(bus.publisher(agent_key("paper", "uav1", "cmd"),
                                                   reliable=True), "uav1", (1.0, -0.5, 0.0), 1.6)
            st = watch1.latest()
            assert st.mode == "GUIDED", "unsigned LAND must not be obeyed"
            assert st.local_pos_m[0] - x0 > 3.0
            assert st.local_pos_m[1] - y0 < -1.5
            assert st.scenario_pos_m is not None
            assert st.scenario_pos_m[0] == pytest.approx(st.local_pos_m[0], abs=0.3)
            sps = trace.records("sp", 0)
            moving = [r for r in sps if r["vel_ned"][1] > 0.5]
            assert moving and moving[-1]["vel_ned"] == pytest.approx([-0.5, 1.0, 0.0])
            assert moving[-1]["mask"] == 0x09C7
            assert moving[-1]["yaw_ned"] == pytest.approx(1.5708, abs=1e-3)  # yaw 0 ENU
            # watchdog: zero velocity within the timeout plus one period of the last cmd
            zero = trace.wait(lambda r: r["t_ns"] > moving[-1]["t_ns"] and r["vel_ned"] == [
                0.0, 0.0, 0.0], 5, "sp", 0)
            gap_s = (zero["t_ns"] - moving[-1]["t_ns"]) / 1e9
            assert gap_s <= CMD_TIMEOUT_S + 1 / RATE_HZ + 0.03, gap_s
            # ... and LAND after the second timeout, then the copter lands and disarms
            trace.wait(lambda r: r["ev"] == "mode LAND", 5, "ev", 0)
            land_wall = time.monotonic() - t_last
            assert land_wall >= CMD_TIMEOUT_S + FAILSAFE_S - 0.1
            st = watch1.wait(lambda m: m.mode == "LAND" and not m.armed, 15, "landed+disarmed")
            assert st.watchdog == "failsafe:land"
            assert st.rejected_signing >= 10 and st.malformed >= 1
            stats = trace.wait(lambda r: r["rejected_signing"] >= 5 and r["malformed"] >= 5, 5,
                               "stats", 0)
            assert stats["id"] == "uav1"
            assert "disarmed" in trace.events(0)
        finally:
            relay.close()
        # SIGKILL of a flying bridge: the vehicle's own GUID_TIMEOUT (3 s sim) stops it
        br2 = _bridge(tmp_path, "bridge2", "uav2", base + 10, zenoh_endpoint, "--arm", "--takeoff",
                      "5", "--signing-key", str(key), "--failsafe-timeout", "30")
        ps.append(br2)
        watch2.wait(lambda m: m.armed and m.local_pos_m is not None and m.local_pos_m[2] > 4.7,
                    20, "uav2 take-off")
        bus.liveliness_token(alive_key("paper", "uav2"))
        pub2 = bus.publisher(agent_key("paper", "uav2", "cmd"), reliable=True)
        _fly_leg(pub2, "uav2", (0.0, 1.0, 0.0), 0.8)
        br2.kill()
        last_sp = trace.records("sp", 1)[-1]
        ev = trace.wait(lambda r: r["ev"] == "guided_timeout" and r["t_sim"] > last_sp["t_sim"],
                        5, "ev", 1)
        assert ev["t_sim"] - last_sp["t_sim"] == pytest.approx(3.0, abs=0.25)
        stopped = trace.wait(lambda r: r["t_sim"] > ev["t_sim"] + 1.5, 5, "state", 1)
        assert max(abs(c) for c in stopped["vel_mps"]) < 0.05
        assert stopped["mode"] == "GUIDED" and stopped["armed"]
        del token


def test_wrong_key_and_unsigned_bridge_are_rejected(tmp_path: Path, zenoh_endpoint: str) -> None:
    key, wrong = tmp_path / "key.bin", tmp_path / "wrong.bin"
    key.write_bytes(os.urandom(32))
    wrong.write_bytes(os.urandom(32))
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"0123")
    base = free_udp_base(4)
    with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))):
        veh, trace = _vehicles(tmp_path, base, "--no-uwb", "--signing-key", str(key))
        ps.append(veh)
        b_wrong = _bridge(tmp_path, "wrong", "uav1", base, zenoh_endpoint, "--arm",
                          "--signing-key", str(wrong), "--heartbeat-timeout", "2")
        b_none = _bridge(tmp_path, "unsigned", "uav2", base + 10, zenoh_endpoint, "--arm",
                         "--heartbeat-timeout", "2")
        b_bad = _bridge(tmp_path, "badkey", "uav3", base + 20, zenoh_endpoint,
                        "--signing-key", str(bad))
        ps += [b_wrong, b_none, b_bad]
        for b in (b_wrong, b_none, b_bad):
            b.p.wait(15)
        assert b_wrong.p.returncode == 1
        assert "no autopilot HEARTBEAT" in b_wrong.stderr()
        assert b_none.p.returncode == 1
        assert b_bad.p.returncode == 2
        assert "expected 32 raw bytes" in b_bad.stderr() and "bad.bin" in b_bad.stderr()
        for v in (0, 1):
            trace.wait(lambda r: r["rejected_signing"] > 0 and not r["armed"], 5, "stats", v)
        assert trace.records("sp", 0) == [] and trace.records("sp", 1) == []


def test_px4_prestream_offboard_and_offboard_loss(tmp_path: Path, zenoh_endpoint: str) -> None:
    from swarm.messages import Uwb

    base = free_udp_base(4)
    watch = StateWatch()
    uwb = StateWatch()
    with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        bus.subscribe(agent_key("paper", "uav3", "state"), VehicleState, watch)
        bus.subscribe(agent_key("paper", "uav3", "uwb"), Uwb, uwb)
        veh, trace = _vehicles(tmp_path, base, "--autopilot", "px4", "--connect", zenoh_endpoint)
        ps.append(veh)
        # the vehicle is also the UWB tag: true position (noise-free scenario)
        u = uwb.wait(lambda m: True, 10, "a uwb sample")
        assert u.pos_m == pytest.approx((9.0, -0.5, 0.0), abs=1e-6)
        br = _bridge(tmp_path, "bridge", "uav3", base + 20, zenoh_endpoint, "--arm", "--takeoff",
                     "3", "--failsafe-timeout", "30")
        ps.append(br)
        st = watch.wait(lambda m: m.mode == "OFFBOARD" and m.armed and m.local_pos_m is not None
                        and m.local_pos_m[2] > 2.8, 20, "OFFBOARD climb to 3 m")
        assert st.autopilot == "px4"
        sps = trace.records("sp", 2)
        offboard = trace.wait(lambda r: r["ev"] == "mode OFFBOARD", 1, "ev", 2)
        assert offboard["t_sim"] - sps[0]["t_sim"] >= 1.0  # pre-stream before the switch
        assert "liftoff" in trace.events(2)
        bus.liveliness_token(alive_key("paper", "uav3"))
        y0 = watch.latest().local_pos_m[1]
        _fly_leg(bus.publisher(agent_key("paper", "uav3", "cmd"), reliable=True), "uav3",
                 (0.0, 1.0, 0.0), 1.0)
        assert watch.latest().local_pos_m[1] - y0 > 2.0
        assert uwb.latest().pos_m[1] > -0.5 + 2.0  # the tag moved with the vehicle
        br.kill()
        last_sp = trace.records("sp", 2)[-1]
        ev = trace.wait(lambda r: r["ev"] == "offboard_loss", 5, "ev", 2)
        assert ev["t_sim"] - last_sp["t_sim"] == pytest.approx(1.0, abs=0.2)
        assert "mode AUTO.LOITER" in trace.events(2)
        assert PX4_MODES["OFFBOARD"] == (6, 0)


def test_lost_takeoff_ack_does_not_fail_the_takeoff(tmp_path: Path, zenoh_endpoint: str) -> None:
    """The first COMMAND_ACK of MAV_CMD_NAV_TAKEOFF is lost on the way back: the bridge
    sends the command again, and the vehicle (already climbing) refuses it, as ArduCopter
    does ("need ... landed"). That refusal must not end the take-off: the bridge climbs on
    and streams. (Under 5 % loss this killed a bridge in 2 of 5 CI runs.)"""
    base = free_udp_base(1)
    parser = R.MAVLink(None)
    parser.robust_parsing = True
    dropped: list[int] = []

    def first_takeoff_ack(data: bytes) -> bool:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # not ours to judge: pass it on
            return False
        hit = any(m.get_type() == "COMMAND_ACK" and m.command == R.MAV_CMD_NAV_TAKEOFF
                  for m in msgs)
        if hit and not dropped:
            dropped.append(1)
            return True
        return False

    watch = StateWatch()
    with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        bus.subscribe(agent_key("paper", "uav1", "state"), VehicleState, watch)
        token = bus.liveliness_token(alive_key("paper", "uav1"))
        veh, _trace = _vehicles(tmp_path, base, "--no-uwb")
        ps.append(veh)
        relay = Relay(base, drop_to_bridge=first_takeoff_ack)
        try:
            br = _bridge(tmp_path, "bridge1", "uav1", relay.port, zenoh_endpoint, "--arm",
                         "--takeoff", "5")
            ps.append(br)
            watch.wait(lambda m: m.armed and m.local_pos_m is not None
                       and m.local_pos_m[2] > 4.7 and m.watchdog != "start", 25,
                       "take-off to 5 m and streaming")
            assert dropped, "the relay never saw the take-off ACK"
            assert br.p.poll() is None, br.stderr()
            assert "take-off already under way" in br.stderr(), br.stderr()[-2000:]
        finally:
            relay.close()
            token.undeclare()


def test_each_cmd_reaches_the_autopilot_at_once(tmp_path: Path, zenoh_endpoint: str) -> None:
    """A new cmd is a setpoint at once, whatever ``--rate`` (the stream only fills gaps).

    At ``--rate 10`` (what ``swarm up`` gives the bridges of 8 UAVs and more) the bridge
    used to sample the latest cmd every 100 ms, a wake-up late: commands reached the
    autopilot 0-200 ms after they were sent and most of a 50 Hz agent's never did, which
    broke a 16-UAV line's links. Here 30 cmds, each with its own velocity, 40 ms apart:
    each must arrive at the vehicle as a setpoint of its own, soon after it was put."""
    with _one_flying(tmp_path, zenoh_endpoint, "--rate", "10") as (bus, _watch, trace):
        pub = bus.publisher(agent_key("paper", "uav1", "cmd"), reliable=True)
        sent: dict[float, int] = {}  # east velocity -> monotonic ns of the put
        for k in range(30):
            east = round(0.2 + 0.01 * k, 4)
            sent[east] = time.monotonic_ns()
            _cmd(pub, "uav1", k + 1, (east, 0.0, 0.0))
            time.sleep(0.04)  # the agent's rate (25 Hz here), not a synchronisation
        last = max(sent)
        trace.wait(lambda r: r["vel_ned"][1] == pytest.approx(last), 5, "sp", 0)
        arrived: dict[float, int] = {}
        for r in trace.records("sp", 0):
            east = round(r["vel_ned"][1], 4)
            if east in sent and east not in arrived:
                arrived[east] = r["t_ns"]
        missing = sorted(set(sent) - set(arrived))
        assert not missing, f"cmds never sent as setpoints (east m/s): {missing}"
        # both clocks are this machine's CLOCK_MONOTONIC; 10 Hz sampling took 0-200 ms
        lags_ms = sorted((arrived[e] - sent[e]) / 1e6 for e in sent)
        assert lags_ms[len(lags_ms) // 2] < 30.0, lags_ms


def test_a_cmd_that_waited_goes_to_the_autopilot_as_zero(tmp_path: Path,
                                                         zenoh_endpoint: str) -> None:
    """A cmd's age counts from the agent's stamp, not from its arrival at the bridge.

    A starved companion computer hands the bridge its agent's commands late. A track
    velocity the agent sent more than ``--cmd-timeout`` ago must reach the autopilot as
    a zero velocity (which it holds), not as a command that it flies until its own
    GUID_TIMEOUT (3 s). Here, after fresh cmds east, cmds stamped 0.8 s in the past come
    at 20 Hz for 2.5 s (longer than ``--failsafe-timeout``): every setpoint meanwhile is
    zero and no failsafe is taken; fresh cmds then fly again."""
    with _one_flying(tmp_path, zenoh_endpoint, "--rate", str(RATE_HZ), "--cmd-timeout",
                     str(CMD_TIMEOUT_S), "--failsafe-timeout", str(FAILSAFE_S)) as (
            bus, watch, trace):
        pub = bus.publisher(agent_key("paper", "uav1", "cmd"), reliable=True)
        _fly_leg(pub, "uav1", (0.5, 0.0, 0.0), 1.0)
        late_from_ns = time.monotonic_ns()
        seq = 100
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            seq += 1
            stamp = time.time_ns() - 800_000_000
            pub.put(VelocityCmd(agent="uav1", t_ns=stamp, seq=seq, vel_mps=(0.0, 0.9, 0.0),
                                yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=stamp))
            time.sleep(0.05)
        late_to_ns = time.monotonic_ns()
        st = watch.latest()
        assert st.watchdog == "zero", st.watchdog
        assert st.mode == "GUIDED" and st.armed  # zeroed, not the failsafe's LAND
        _fly_leg(pub, "uav1", (0.0, -0.4, 0.0), 0.5)
        trace.wait(lambda r: r["vel_ned"] == pytest.approx([-0.4, 0.0, 0.0]), 5, "sp", 0)
        sps = trace.records("sp", 0)
        late = [r for r in sps if late_from_ns + 60_000_000 < r["t_ns"] < late_to_ns]
        assert len(late) >= 20, len(late)  # the stream went on: zero setpoints
        assert all(r["vel_ned"] == [0.0, 0.0, 0.0] for r in late), \
            sorted({tuple(r["vel_ned"]) for r in late})
        assert not any(r["vel_ned"][0] > 0.5 for r in sps), "a late cmd was forwarded"
        assert "mode LAND" not in trace.events(0)
