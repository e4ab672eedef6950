"""The pure parts of the PX4 SIH back-end (bridges/px4_sih.py) and ``swarm up
--autopilot px4-sih``'s checks and plan: no PX4 is run here (tests/sitl/test_px4_sih.py
flies it)."""

from __future__ import annotations

import argparse
import io
import os
import socket
import stat
from pathlib import Path

import pytest

from bridges import px4_sih, sitl
from bridges._mav import geodetic_to_enu, mavlink2
from swarm.config import load_scenario


def _px4_dir(tmp_path: Path) -> Path:
    """A directory laid out as the archive unpacks (bin/px4 and etc/init.d-posix/rcS)."""
    root = tmp_path / "px4"
    (root / "bin").mkdir(parents=True)
    (root / "etc" / "init.d-posix").mkdir(parents=True)
    exe = root / "bin" / "px4"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    (root / "etc" / "init.d-posix" / "rcS").write_text("#!/bin/sh\n")
    return root


def test_px4_dir_from_flag_or_env_and_what_is_missing(tmp_path: Path) -> None:
    root = _px4_dir(tmp_path)
    assert px4_sih.resolve_px4_dir(str(root), env={}) == root.resolve()
    assert px4_sih.resolve_px4_dir(None, env={px4_sih.PX4_ENV: str(root)}) == root.resolve()
    with pytest.raises(sitl.SitlError, match=r"--px4-dir DIR or set SWARM_SITL_PX4"):
        px4_sih.resolve_px4_dir(None, env={})
    with pytest.raises(sitl.SitlError, match=r"SWARM_SITL_PX4: no executable bin/px4"):
        px4_sih.resolve_px4_dir(None, env={px4_sih.PX4_ENV: str(tmp_path / "nowhere")})
    (root / "etc" / "init.d-posix" / "rcS").unlink()
    with pytest.raises(sitl.SitlError, match=r"--px4-dir: no etc/init.d-posix/rcS"):
        px4_sih.resolve_px4_dir(str(root), env={})


def test_ports_of_an_instance_are_its_own() -> None:
    p = px4_sih.px4_ports(12)
    assert p == {"gcs": 18582, "api": 14592, "display": 19462, "bridge": 14612,
                 "truth": 19422}
    seen: set[int] = set()
    for n in range(px4_sih.FIRST_INSTANCE, px4_sih.LIMIT):
        ports = set(px4_sih.px4_ports(n).values())
        assert len(ports) == 5 and not ports & seen, n
        assert 14549 not in ports and 14550 not in ports  # PX4's shared ones
        seen |= ports
    with pytest.raises(sitl.SitlError, match="0-99"):
        px4_sih.px4_ports(100)


def test_specs_homes_env_and_hooks(tmp_path: Path) -> None:
    root = _px4_dir(tmp_path)
    sc = load_scenario("paper")
    backend = sitl.backend_named("px4-sih", px4_dir=root)
    specs = backend.plan(sc, instances=[13, 10, 11, 19], run_dir=tmp_path / "run")
    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    for spec, agent in zip(specs, sc.agents, strict=True):
        env = spec.env({"PATH": "/usr/bin"})
        lat, lon = int(env["PX4_HOME_LAT"]) * 1e-7, int(env["PX4_HOME_LON"]) * 1e-7
        e, n, _ = geodetic_to_enu(lat, lon, spec.home[2], origin)
        assert abs(e - agent.start_pos_m[0]) < 0.02 and abs(n - agent.start_pos_m[1]) < 0.02
        assert env["PATH"] == f"{spec.hook_dir}:/usr/bin" and "PX4_HOME_ALT" not in env
        assert env["PX4_SYS_AUTOSTART"] == "10040" and env["PX4_SIMULATOR"] == "sihsim"
    s = specs[0]
    assert (s.agent, s.instance, s.sysid) == ("uav1", 13, 14)
    assert s.argv() == [str(root / "bin" / "px4"), "-i", "13", "-d", str(root / "etc")]
    assert s.bridge_url == "udpin:127.0.0.1:14613"
    s.prepare()
    params = (s.hook_dir / "px4-rc.params").read_text().splitlines()
    assert "param set SIH_LOC_H0 600" in params
    assert "param set COM_OBL_RC_ACT 5" in params and "param set COM_OF_LOSS_T 1" in params
    assert "param set EKF2_GYR_NOISE 0.1" in params and "param set EKF2_GPS_DELAY 0" in params
    mav = (s.hook_dir / "px4-rc.mavlink").read_text()
    assert "-u 14593 -r 4000000 -f -m custom -o 14613" in mav
    assert "-u 19463 -r 400000 -m custom -o 19423" in mav
    assert "mavlink stream -r 50 -s HIL_STATE_QUATERNION -u 19463" in mav
    with pytest.raises(sitl.SitlError, match="repeat"):
        backend.plan(sc, instances=[10, 10, 11, 12], run_dir=tmp_path)


def test_a_scenario_with_wind_is_refused_with_the_reason() -> None:
    with pytest.raises(sitl.SitlError, match="SIH simulator has no wind model"):
        px4_sih.Px4Sih.check_scenario(load_scenario("paper-outdoor"))
    px4_sih.Px4Sih.check_scenario(load_scenario("paper"))


def _ns(**kw: object) -> argparse.Namespace:
    """``swarm up``'s parsed arguments (its own parser's defaults) with ``kw`` set."""
    from agents.launch.cli import build_parser

    ns = build_parser().parse_args([])
    for name, value in kw.items():
        setattr(ns, name, value)
    return ns


def test_up_arguments_for_px4(tmp_path: Path) -> None:
    from agents.launch.cli import config_from_args

    root = _px4_dir(tmp_path)
    cfg = config_from_args(_ns(autopilot="px4-sih", px4_dir=str(root)))
    assert cfg.px4_dir == root.resolve() and cfg.sitl_binary is None
    for kw, words in ((dict(scenario="paper-outdoor"), "no wind model"),
                      (dict(speed=2.0), "--speed 2: --autopilot px4-sih runs at --speed 1"),
                      (dict(sitl_heading=0.0), "--sitl-heading need"),
                      (dict(mavlink=["uav1=udpin:x:1", "uav2=udpin:x:2", "uav3=udpin:x:3",
                                     "uav4=udpin:x:4"]), "excludes --autopilot px4-sih")):
        with pytest.raises(ValueError, match=words):
            config_from_args(_ns(autopilot="px4-sih", px4_dir=str(root), **kw))
    with pytest.raises(ValueError, match="--px4-dir needs --autopilot px4-sih"):
        config_from_args(_ns(px4_dir=str(root)))


def test_launch_plan_with_px4(tmp_path: Path) -> None:
    from agents.launch import UpConfig
    from agents.launch.run import Launch

    root = _px4_dir(tmp_path)
    launch = Launch(UpConfig(scenario="paper", out_dir=tmp_path / "run", autopilot="px4-sih",
                             px4_dir=root, position_source="uwb"), out=io.StringIO())
    try:
        launch.plan("tcp/127.0.0.1:7447")
        instances = launch.sitl_lease.instances
        assert all(px4_sih.FIRST_INSTANCE <= n < px4_sih.LIMIT for n in instances)
        children = {p.child.name: p for p in launch.procs}
        for k, agent in enumerate(launch.ids):
            px4 = children[f"sitl-{agent}"].child
            assert px4.argv[:3] == [str(root / "bin" / "px4"), "-i", str(instances[k])]
            assert px4.cwd == tmp_path / "run" / "sitl" / agent
            assert (px4.cwd / "rc-hook" / "px4-rc.mavlink").is_file()
            # each PX4 on one CPU, the instances spread over the CPUs we may use
            cpus = sorted(os.sched_getaffinity(0))
            assert px4.cpus == (cpus[k % len(cpus)],), px4.cpus
            assert children[f"bridge-{agent}"].child.cpus is None
            bridge = children[f"bridge-{agent}"].child.argv
            port = px4_sih.px4_ports(instances[k])["bridge"]
            assert bridge[bridge.index("--mavlink") + 1] == f"udpin:127.0.0.1:{port}"
        tags = children["sitl-tags"].child.argv
        assert tags[tags.index("--autopilot") + 1] == "px4-sih"
        assert tags[tags.index("--instances") + 1] == ",".join(map(str, instances))
    finally:
        launch.sitl_lease.release()


def test_truth_link_reads_hil_state_quaternion_over_udp() -> None:
    """A PX4-like display link on loopback: HEARTBEAT and HIL_STATE_QUATERNION datagrams
    to the tags' port; the link asks for the stream on PX4's port and takes the truth."""
    import time

    sc = load_scenario("paper")
    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    px4 = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    px4.bind(("127.0.0.1", 0))
    px4.settimeout(2.0)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        ours = probe.getsockname()[1]
    link = sitl.TruthLink(index=0, agent="uav1", host="127.0.0.1", port=ours, origin=origin,
                          rate_hz=50.0, transport="udp", peer_port=px4.getsockname()[1])
    try:
        assert link.try_connect(time.monotonic())
        mav = mavlink2.MAVLink(None, 11, 1)
        send = lambda m: px4.sendto(m.pack(mav), ("127.0.0.1", ours))  # noqa: E731
        send(mav.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3))
        end = time.monotonic() + 2.0
        while link.target is None and time.monotonic() < end:
            link.read()
            time.sleep(0.01)
        assert link.target == (11, 1)
        link.maintain(time.monotonic())  # no truth yet: asks for the stream
        got = {}
        for _ in range(2):  # the stream request and a TIMESYNC, one datagram each
            data, _ = px4.recvfrom(1024)
            for m in mavlink2.MAVLink(None, 0, 0).parse_buffer(data) or []:
                got[m.get_type()] = m
        assert got["COMMAND_LONG"].command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
        assert got["COMMAND_LONG"].param1 == 115 and "TIMESYNC" in got
        lat = round((sc.origin.lat_deg + 1e-5) * 1e7)
        send(mav.hil_state_quaternion_encode(
            0, [1, 0, 0, 0], 0, 0, 0, lat, round(sc.origin.lon_deg * 1e7),
            round((sc.origin.alt_m + 5.0) * 1000), 150, -50, -20, 0, 0, 0, 0, 0))
        end = time.monotonic() + 2.0
        while link.truth is None and time.monotonic() < end:
            link.read()
            time.sleep(0.01)
        assert link.truth is not None
        assert link.truth.pos_m[1] == pytest.approx(1.11, abs=0.01)  # 1e-5 deg north
        assert link.truth.pos_m[2] == pytest.approx(5.0, abs=1e-3)
        assert list(link.truth.vel_mps) == pytest.approx([-0.5, 1.5, 0.2])
    finally:
        link.close()
        px4.close()


def test_the_bridge_pull_toward_a_hold_point_is_bounded() -> None:
    from bridges._mav_px4 import PULL_GAIN_PER_S, PULL_MAX_MPS
    from bridges._mav_px4 import pull as _pull

    near = _pull((1.0, 2.0, 5.0), (0.9, 2.0, 5.1))
    assert near == pytest.approx((0.1 * PULL_GAIN_PER_S, 0.0, -0.1 * PULL_GAIN_PER_S))
    far = _pull((10.0, 0.0, 5.0), (0.0, 0.0, 5.0))
    assert far == pytest.approx((PULL_MAX_MPS, 0.0, 0.0))
    assert _pull((1.0, 1.0, 1.0), (1.0, 1.0, 1.0)) == (0.0, 0.0, 0.0)


def test_px4_setpoints_climb_straight_up_then_hold_where_the_climb_ended() -> None:
    from bridges._mav_px4 import CLIMB_MIN_MPS, PULL_MAX_MPS, Px4Setpoints

    sp = Px4Setpoints(climb_mps=1.0)
    sp.climb_to = 5.0
    # climbing: straight up whatever the watchdog's velocity, slowing near the altitude
    assert sp.shape((0.0, 0.0, 0.0), None) == (0.0, 0.0, 1.0)
    assert sp.shape((0.0, 0.0, 0.0), (1.5, -2.0, 1.0)) == (0.0, 0.0, 1.0)
    assert sp.shape((0.0, 0.0, 0.0), (1.5, -2.0, 4.6)) == pytest.approx((0.0, 0.0, 0.4))
    assert sp.shape((0.0, 0.0, 0.0), (1.5, -2.0, 4.99)) == (0.0, 0.0, CLIMB_MIN_MPS)
    sp.climb_to = None
    # the climb is over: a zero velocity holds the point where it began (not the ground)
    assert sp.shape((0.0, 0.0, 0.0), (1.5, -2.0, 4.9)) == (0.0, 0.0, 0.0)
    back = sp.shape((0.0, 0.0, 0.0), (1.8, -2.0, 4.9))
    assert back == pytest.approx((-0.3, 0.0, 0.0))
    far = sp.shape((0.0, 0.0, 0.0), (11.5, -2.0, 4.9))
    assert far == pytest.approx((-PULL_MAX_MPS, 0.0, 0.0))
    # a command passes unchanged and forgets the hold point; the next zero holds anew
    assert sp.shape((0.5, 0.0, 0.0), (11.5, -2.0, 4.9)) == (0.5, 0.0, 0.0)
    assert sp.shape((0.0, 0.0, 0.0), (12.0, -2.0, 4.9)) == (0.0, 0.0, 0.0)
    # no local position yet: nothing to hold, the velocity passes
    fresh = Px4Setpoints(climb_mps=1.0)
    assert fresh.shape((0.0, 0.0, 0.0), None) == (0.0, 0.0, 0.0)


def test_px4_pre_arm_check_and_estimator_health_from_telemetry() -> None:
    """SYS_STATUS's PREARM_CHECK bit and ESTIMATOR_STATUS's flags, as PX4 sends them,
    fold into the bridge's telemetry and its VehicleState.ekf_ok."""
    from bridges._mav import LinkCounters, ekf_ready
    from bridges._mav_telemetry import AutopilotTelemetry

    R = mavlink2
    mav = R.MAVLink(None, 11, 1)

    def parsed(msg):  # through the real encoder and parser, as from the wire
        return R.MAVLink(None, 0, 0).parse_buffer(msg.pack(mav))[0]

    ap = AutopilotTelemetry("uav1")
    ap.handle(parsed(mav.heartbeat_encode(2, R.MAV_AUTOPILOT_PX4, 0, 0, 3)))
    assert ap.autopilot == "px4" and ap.tel.prearm_ok is None
    prearm = R.MAV_SYS_STATUS_PREARM_CHECK

    def sys_status(health: int):
        return mav.sys_status_encode(prearm, prearm, health, 0, 12000, -1, -1, 0, 0, 0, 0,
                                     0, 0)

    ap.handle(parsed(sys_status(0)))
    assert ap.tel.prearm_ok is False
    ap.handle(parsed(sys_status(prearm)))
    assert ap.tel.prearm_ok is True
    state = ap.vehicle_state(1, origin=None, counters=LinkCounters(), watchdog="start",
                             since_mono=0.0)
    assert state.ekf_ok is None  # no estimator report yet
    flags = 0x1FF & ~R.ESTIMATOR_CONST_POS_MODE
    ap.handle(parsed(mav.estimator_status_encode(0, flags, 0, 0, 0, 0, 0, 0, 0, 0)))
    state = ap.vehicle_state(2, origin=None, counters=LinkCounters(), watchdog="start",
                             since_mono=0.0)
    assert state.ekf_ok is ekf_ready(flags)
def test_px4_profile_response_is_a_dead_time_then_first_order() -> None:
    import math

    import numpy as np

    from swarm.sim import Px4SihProfile, SimError, profile_response

    prof = Px4SihProfile(delay_s=0.2, tau_s=0.3, a_max_mps2=100.0)
    t = np.arange(0.0, 5.0, 0.02)
    cmd = np.where(t >= 1.0, 1.0, 0.0)
    v = profile_response(prof, t, cmd)
    assert np.all(v[t < 1.2 - 1e-9] == 0.0)  # nothing before the dead time is over
    t50 = t[np.argmax(v >= 0.5)] - 1.0
    assert t50 == pytest.approx(0.2 + 0.3 * math.log(2.0), abs=0.03)
    assert v[-1] == pytest.approx(1.0, abs=1e-3)
    slow = profile_response(Px4SihProfile(a_max_mps2=1.0), t, 2.0 * cmd)
    assert np.max(np.diff(slow) / 0.02) <= 1.0 + 1e-6  # the acceleration limit
    with pytest.raises(SimError, match="must be"):
        profile_response(prof, t, cmd[:-1])




def test_px4_sih_vehicle_model_from_the_scenario_flies_in_the_batch_simulator() -> None:
    """``[vehicle] model = "px4-sih"``: the profile's dead time by default, its keys only,
    the same vehicle in swarm.sim.vehicle_model (2-D batch simulator, 3-D swarm vehicles)."""
    import numpy as np

    from swarm.config import ConfigError, parse_scenario
    from swarm.sim import Px4SihProfile, Px4SihVehicle, vehicle_model

    text = load_scenario("paper").source_text
    head, rest = text.split("[vehicle]", 1)
    tail = rest[rest.index("[noise]"):]
    sc = parse_scenario(head + '[vehicle]\nmodel = "px4-sih"\ntau_s = 0.25\n\n' + tail)
    assert (sc.vehicle.model, sc.vehicle.delay_s, sc.vehicle.tau_s) == ("px4-sih", 0.2, 0.25)
    with pytest.raises(ConfigError, match="lag_s: is a key of model 'arducopter'"):
        parse_scenario(head + '[vehicle]\nmodel = "px4-sih"\nlag_s = 0.1\n\n' + tail)
    for dim in (2, 3):
        v = vehicle_model(sc.vehicle, 2, dim)
        assert isinstance(v, Px4SihVehicle) and v.p == Px4SihProfile(tau_s=0.25)
    # a step: nothing during the dead time, then the first-order rise
    v = vehicle_model(sc.vehicle, 1, 2)
    pos, vel = np.zeros((1, 2)), np.zeros((1, 2))
    speeds = []
    for k in range(100):
        pos, vel = v.step(pos, vel, np.array([[1.0, 0.0]]), np.zeros((1, 2)),
                          t_s=k * 0.01, dt_s=0.01)
        speeds.append(float(vel[0, 0]))
    assert max(speeds[:20]) == 0.0 and speeds[20] > 0.0 and speeds[-1] > 0.9  # 0.2 s dead
