"""The pure parts of the ArduCopter SITL back-end (bridges/sitl.py) and ``swarm up``'s
SITL options: homes, parameter files, instance numbers and ports, the wind mapping, the
argument errors, the ground-truth tags' arithmetic. No SITL is started here
(tests/sitl/ flies the real firmware)."""

from __future__ import annotations

import io
import math
import random
import re
import socket
import stat
from pathlib import Path

import numpy as np
import pytest

from bridges import sitl
from swarm.config import ConfigError, WindConfig, load_scenario, parse_scenario


def _exe(path: Path) -> Path:
    path.write_text("#!/bin/sh\nexit 0\n")
    path.chmod(path.stat().st_mode | stat.S_IXUSR)
    return path


# ---------------------------------------------------------------- homes
@pytest.mark.parametrize(("yaw_deg", "heading"), [(0.0, 90.0), (90.0, 0.0), (180.0, 270.0),
                                                   (-90.0, 180.0), (45.0, 45.0), (-1e-13, 90.0)])
def test_compass_heading_of_enu_yaw(yaw_deg: float, heading: float) -> None:
    assert sitl.compass_heading_deg(math.radians(yaw_deg)) == pytest.approx(heading, abs=1e-9)


def test_home_is_the_start_position_through_the_origin() -> None:
    from bridges._mav import geodetic_to_enu

    sc = load_scenario("paper")
    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    for agent in sc.agents:
        home = sitl.home_of(agent.start_pos_m, agent.yaw_rad, origin)
        back = geodetic_to_enu(home.lat_deg, home.lon_deg, home.alt_m, origin)
        assert back == pytest.approx((*agent.start_pos_m, 0.0), abs=1e-6)
        assert home.heading_deg == pytest.approx(90.0)  # yaw 0 = east = compass 90
    # uav2 at (4.5, 1.0) m: 1 m is 9.0e-6 deg of latitude, 4.5 m 5.08e-5 deg of longitude
    home = sitl.home_of((4.5, 1.0), 0.0, origin, heading_deg=0.0)
    assert home.heading_deg == 0.0
    assert home.lat_deg - origin[0] == pytest.approx(1.0 / 111_000, rel=0.01)
    assert home.lon_deg - origin[1] == pytest.approx(4.5 / (111_320 * math.cos(
        math.radians(origin[0]))), rel=0.01)
    assert re.fullmatch(r"37\.\d{8},-80\.\d{8},600\.000,0\.00", home.arg())
    lat, lon, alt, _hdg = (float(w) for w in home.arg().split(","))
    # 8 decimals of a degree are ~1 mm: the parsed home is the start within 1 cm
    assert geodetic_to_enu(lat, lon, alt, origin)[:2] == pytest.approx((4.5, 1.0), abs=0.01)


@pytest.mark.parametrize("heading", [-1.0, 360.0, math.nan, math.inf])
def test_home_heading_out_of_range_is_refused(heading: float) -> None:
    with pytest.raises(sitl.SitlError, match="--sitl-heading"):
        sitl.home_of((0.0, 0.0), 0.0, (37.0, -80.0, 600.0), heading_deg=heading)


# ---------------------------------------------------------------- wind and parm files
def test_wind_mapping_of_the_scenarios() -> None:
    calm = sitl.wind_params(load_scenario("paper").wind)
    assert calm == {"SIM_WIND_SPD": 0.0, "SIM_WIND_DIR": 0.0, "SIM_WIND_TURB": 0.0,
                    "SIM_WIND_TC": sitl.GUST_TC_S, "SIM_WIND_T": 1.0}
    assert not sitl.has_gusts(load_scenario("paper").wind)
    outdoor = load_scenario("paper-outdoor").wind
    out = sitl.wind_params(outdoor)
    assert out["SIM_WIND_SPD"] == pytest.approx(4.47)  # 10 mph
    assert out["SIM_WIND_DIR"] == pytest.approx(270.0)  # blowing east: from the west
    assert out["SIM_WIND_TURB"] == 0.0  # the gusts are the simulator's, from sitl-wind
    assert out["SIM_WIND_T"] == 1.0  # full speed at 5 m, not the sqrt profile's 29 %
    assert sitl.has_gusts(outdoor) and sitl.has_gusts(load_scenario("paper-noisy").wind)


def test_paper_outdoor_is_the_paper_formation_and_law_in_wind() -> None:
    paper, outdoor = load_scenario("paper"), load_scenario("paper-outdoor")
    for part in ("agents", "edges", "collision", "limits", "reference", "vehicle",
                 "safety", "swarm", "altitude_m", "duration_s", "origin"):
        assert getattr(outdoor, part) == getattr(paper, part), part
    # in gusts, paper-noisy's stiffer barrier (k_fov 15), otherwise paper's FOV law
    assert outdoor.fov == load_scenario("paper-noisy").fov
    assert outdoor.wind.mean_mps == (4.47, 0.0) and outdoor.noise.sigma_m == 0.1


def test_sitl_wind_is_the_simulators_wind_unscaled() -> None:
    from swarm.sim import WindModel

    outdoor = load_scenario("paper-outdoor").wind
    a = WindModel(outdoor, np.random.default_rng(5))
    b = WindModel(outdoor, np.random.default_rng(5))
    speeds = []
    for k in range(1, 200):
        w = a.wind_mps(0.2 * k, 4)
        assert b.disturbance_mps(0.2 * k, 4) == pytest.approx(outdoor.rejection * w)
        speeds += list(np.hypot(w[:, 0], w[:, 1]))
    assert max(speeds) <= outdoor.gust_max_mps + 1e-9
    assert 3.0 < float(np.mean(speeds)) < outdoor.gust_max_mps  # around the 4.47 m/s mean


def test_wind_bearing_is_unwrapped_near_the_last_one() -> None:
    assert sitl.wind_from_deg(0.0, -1.0) == pytest.approx(0.0)  # blowing south: from north
    # from 359 deg, then from 1 deg: 361, not a sweep back through 180
    # (blowing south and a little west comes from 1 deg, a little east from 359 deg)
    assert sitl.wind_from_deg(-0.01745, -1.0) == pytest.approx(1.0, abs=0.01)
    assert sitl.wind_from_deg(-0.01745, -1.0, near_deg=359.0) == pytest.approx(361.0, abs=0.01)
    assert sitl.wind_from_deg(0.01745, -1.0, near_deg=1.0) == pytest.approx(-1.0, abs=0.01)
    assert sitl.wind_from_deg(1.0, 0.0, near_deg=-90.0) == pytest.approx(-90.0)


def test_wind_link_sends_param_sets() -> None:
    from bridges._mav import mavlink2

    link = sitl.WindLink(index=0, agent="uav1", host="127.0.0.1", port=5763)
    ours, theirs = socket.socketpair()
    try:
        link.sock = ours
        link.mav = mavlink2.MAVLink(sitl._SockWriter(ours), 253, 190)
        link.set_wind(4.0, 0.0)  # no target yet: nothing sent
        link.target = (3, 1)
        link.set_wind(4.0, 0.0)
        link.set_wind(0.0, 0.0)  # calm: the direction stays
        theirs.settimeout(1.0)
        data = b""
        while data.count(b"SIM_WIND") < 4:  # bounded by the socket's 1 s timeout
            data += theirs.recv(4096)
        msgs = mavlink2.MAVLink(None, 3, 1).parse_buffer(data)
        got = [(m.param_id, round(m.param_value, 3), m.target_system) for m in msgs]
        assert got == [("SIM_WIND_DIR", 270.0, 3), ("SIM_WIND_SPD", 4.0, 3),
                       ("SIM_WIND_DIR", 270.0, 3), ("SIM_WIND_SPD", 0.0, 3)]
    finally:
        theirs.close()
        link.close()


@pytest.mark.parametrize(("mean", "from_deg"), [((0.0, -3.0), 0.0), ((-2.0, 0.0), 90.0),
                                                ((0.0, 2.0), 180.0), ((1.0, 1.0), 225.0)])
def test_wind_direction_is_where_it_comes_from(mean, from_deg) -> None:
    got = sitl.wind_params(WindConfig(gust_max_mps=5.0, mean_mps=mean))
    assert got["SIM_WIND_DIR"] == pytest.approx(from_deg)
    assert got["SIM_WIND_SPD"] == pytest.approx(math.hypot(*mean), abs=1e-4)


def test_a_mean_wind_above_the_peak_is_a_config_error() -> None:
    text = load_scenario("paper-outdoor").source_text.replace("gust_max_mps = 6.7",
                                                              "gust_max_mps = 3.0")
    with pytest.raises(ConfigError, match=r"wind.gust_max_mps.*>= \|mean_mps\| = 4.47"):
        parse_scenario(text, source="outdoor.toml")


def test_parm_text() -> None:
    text = sitl.parm_text({"SIM_WIND_SPD": 4.47, "SIM_WIND_T": 1.0}, comment="a\nb")
    assert text == "# a\n# b\nSIM_WIND_SPD 4.47\nSIM_WIND_T 1\n"
    with pytest.raises(sitl.SitlError, match="not finite"):
        sitl.parm_text({"SIM_WIND_SPD": math.nan})
    with pytest.raises(sitl.SitlError, match="parameter name"):
        sitl.parm_text({"sim wind": 1.0})


# ---------------------------------------------------------------- instances and ports
def test_ports_of_an_instance() -> None:
    assert sitl.serial_port(0) == 5760
    assert (sitl.serial_port(3, 0), sitl.serial_port(3, 1), sitl.serial_port(3, 2)) == (
        5790, 5792, 5793)
    tcp, udp = sitl.instance_ports(7)
    assert tcp == (5830, 5832, 5833) and udp == tuple(range(5570, 5576))
    with pytest.raises(sitl.SitlError):
        sitl.serial_port(0, 3)


def test_leases_are_disjoint_skip_taken_ports_and_run_out(tmp_path: Path) -> None:
    locks = tmp_path / "locks"
    with sitl.lease_instances(4, lock_dir=locks, rng=random.Random(1)) as first:
        assert len(set(first.instances)) == 4
        assert all(0 <= n < sitl.MAX_INSTANCES for n in first.instances)
        with sitl.lease_instances(4, lock_dir=locks) as second:
            assert not set(first.instances) & set(second.instances)  # the locks hold
        # a port of an instance taken by someone else (here: SERIAL1 on all interfaces)
        free = [n for n in range(sitl.MAX_INSTANCES) if n not in first.instances]
        blocker = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            victim = next(n for n in free if _bind(blocker, sitl.serial_port(n, 1)))
            blocker.listen()
            for seed in range(5):  # whatever the random start
                with sitl.lease_instances(3, lock_dir=locks, rng=random.Random(seed)) as lease:
                    assert victim not in lease.instances
        finally:
            blocker.close()
        with pytest.raises(sitl.SitlError, match=r"only \d+ of the 20 SITL instances"):
            sitl.lease_instances(20, lock_dir=locks)
    # released: the same numbers can be leased again
    with sitl.lease_instances(1, lock_dir=locks, exclude=[n for n in range(20)
                                                          if n != first.instances[0]]) as again:
        assert again.instances == (first.instances[0],)
    with pytest.raises(sitl.SitlError, match="only 20"):
        sitl.lease_instances(21, lock_dir=locks)


def _bind(sock: socket.socket, port: int) -> bool:
    try:
        sock.bind(("0.0.0.0", port))
    except OSError:
        return False
    return True


# ---------------------------------------------------------------- specs and the plan
def test_instance_specs_argv_and_parm_file(tmp_path: Path) -> None:
    binary = _exe(tmp_path / "arducopter")
    defaults = tmp_path / "copter.parm"
    defaults.write_text("FRAME_CLASS 1\n")
    sc = load_scenario("paper-outdoor")
    specs = sitl.plan_instances(sc, binary=binary, defaults=defaults, instances=[5, 2, 9, 11],
                                run_dir=tmp_path / "run")
    assert [s.agent for s in specs] == ["uav1", "uav2", "uav3", "uav4"]
    s = specs[1]
    assert (s.instance, s.sysid) == (2, 2)
    assert s.workdir == tmp_path / "run" / "sitl" / "uav2"
    argv = s.argv()
    assert argv[0] == str(binary)
    assert argv[argv.index("--defaults") + 1] == f"{defaults},{s.parm_path}"
    assert argv[argv.index("-I") + 1] == "2" and argv[argv.index("--sysid") + 1] == "2"
    assert argv[argv.index("--model") + 1] == "+" and "--wipe" in argv
    assert argv[argv.index("--home") + 1] == s.home.arg()
    assert (s.bridge_url, s.truth_url) == ("tcp:127.0.0.1:5780", "tcp:127.0.0.1:5782")
    s.write_parm()
    lines = s.parm_path.read_text().splitlines()
    assert lines[0].startswith("# fovswarm: uav2 (sysid 2, SITL instance 2)")
    assert "SIM_WIND_SPD 4.47" in lines and "SIM_WIND_DIR 270" in lines
    assert "SIM_WIND_T 1" in lines
    no_defaults = sitl.plan_instances(sc, binary=binary, defaults=None, instances=[0, 1, 2, 3],
                                      run_dir=tmp_path / "run", heading_deg=0.0)
    argv = no_defaults[0].argv()
    assert argv[argv.index("--defaults") + 1] == str(no_defaults[0].parm_path)
    assert argv[argv.index("--home") + 1].endswith(",0.00")
    with pytest.raises(sitl.SitlError, match="repeat"):
        sitl.plan_instances(sc, binary=binary, defaults=None, instances=[1, 1, 2, 3],
                            run_dir=tmp_path)


def test_launch_plan_with_sitl(tmp_path: Path) -> None:
    from agents.launch import UpConfig
    from agents.launch.run import Launch

    binary = _exe(tmp_path / "arducopter")
    for source in ("mavlink", "uwb"):
        launch = Launch(UpConfig(scenario="paper", out_dir=tmp_path / source,
                                 autopilot="arducopter-sitl", sitl_binary=binary,
                                 position_source=source), out=io.StringIO())
        try:
            launch.plan("tcp/127.0.0.1:7447")
            by_group: dict[str, list] = {}
            for p in launch.procs:
                by_group.setdefault(p.group, []).append(p.child)
            sitls = {c.name: c for c in by_group["sitl"]}
            assert sorted(sitls) == ["sitl-uav1", "sitl-uav2", "sitl-uav3", "sitl-uav4"]
            instances = launch.sitl_lease.instances
            for k, agent in enumerate(launch.ids):
                child = sitls[f"sitl-{agent}"]
                assert child.cwd == tmp_path / source / "sitl" / agent
                assert (child.cwd / "swarm.parm").is_file()
                assert child.argv[child.argv.index("-I") + 1] == str(instances[k])
                bridge = next(c for c in by_group["bridge"] if c.name == f"bridge-{agent}")
                url = bridge.argv[bridge.argv.index("--mavlink") + 1]
                assert url == f"tcp:127.0.0.1:{5760 + 10 * instances[k]}"
            assert "vehicles" not in by_group or source == "uwb"
            if source == "uwb":
                (tags,) = by_group["vehicles"]
                assert tags.argv[3] == "sitl-tags"
                assert tags.argv[tags.argv.index("--instances") + 1] == ",".join(
                    str(n) for n in instances)
            assert launch.position_source == source
        finally:
            launch.sitl_lease.release()
    # a scenario with gusts also gets swarm sitl-wind (paper has none)
    launch = Launch(UpConfig(scenario="paper-outdoor", out_dir=tmp_path / "outdoor",
                             autopilot="arducopter-sitl", sitl_binary=binary),
                    out=io.StringIO())
    try:
        launch.plan("tcp/127.0.0.1:7447")
        vehicles = [p.child for p in launch.procs if p.group == "vehicles"]
        assert [c.name for c in vehicles] == ["sitl-wind"]
        assert vehicles[0].argv[vehicles[0].argv.index("--instances") + 1] == ",".join(
            str(n) for n in launch.sitl_lease.instances)
        assert launch.position_source == "mavlink"  # GPS/EKF by default on SITL
    finally:
        launch.sitl_lease.release()


# ---------------------------------------------------------------- argument errors
def _config(argv: list[str]):
    from agents.launch.cli import build_parser, config_from_args

    return config_from_args(build_parser().parse_args(argv))


def test_sitl_binary_errors_name_the_flag_and_the_variable(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(sitl.SITL_ENV, raising=False)
    with pytest.raises(ValueError, match=f"--sitl-binary PATH or set {sitl.SITL_ENV}"):
        _config(["paper", "--autopilot", "arducopter-sitl"])
    with pytest.raises(ValueError, match="--sitl-binary: no such file"):
        _config(["paper", "--autopilot", "arducopter-sitl", "--sitl-binary", "/nonexistent/x"])
    plain = tmp_path / "arducopter"
    plain.write_text("not a program")
    plain.chmod(0o644)
    monkeypatch.setenv(sitl.SITL_ENV, str(plain))
    with pytest.raises(ValueError, match=f"{sitl.SITL_ENV}: .* is not executable"):
        _config(["paper", "--autopilot", "arducopter-sitl"])
    _exe(plain)
    cfg = _config(["paper", "--autopilot", "arducopter-sitl"])
    assert (cfg.sitl_binary, cfg.sitl_defaults, cfg.autopilot) == (plain.resolve(), None,
                                                                     "arducopter-sitl")
    (tmp_path / "copter.parm").write_text("")
    cfg = _config(["paper", "--autopilot", "arducopter-sitl", "--sitl-heading", "0"])
    assert cfg.sitl_defaults == (tmp_path / "copter.parm").resolve()
    assert cfg.sitl_heading_deg == 0.0
    mine = tmp_path / "mine.parm"
    mine.write_text("")
    cfg = _config(["paper", "--autopilot", "arducopter-sitl", "--sitl-defaults", str(mine)])
    assert cfg.sitl_defaults == mine.resolve()
    with pytest.raises(ValueError, match="--sitl-defaults: no such file"):
        _config(["paper", "--autopilot", "arducopter-sitl", "--sitl-defaults", "/no/such"])


def test_sitl_option_conflicts(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(sitl.SITL_ENV, str(_exe(tmp_path / "arducopter")))
    with pytest.raises(ValueError, match=r"--speed 4: .* --speed 1 only .* wall clock"):
        _config(["paper", "--autopilot", "arducopter-sitl", "--speed", "4"])
    with pytest.raises(ValueError, match=r"--mavlink .* excludes --autopilot arducopter-sitl"):
        _config(["paper", "--autopilot", "arducopter-sitl",
                 *(f"--mavlink=uav{k}=tcp:127.0.0.1:{5760 + 10 * k}" for k in range(1, 5))])
    with pytest.raises(ValueError, match=r"--sitl-heading need.* --autopilot arducopter-sitl"):
        _config(["paper", "--sitl-heading", "0"])
    with pytest.raises(ValueError, match="--sitl-heading: expected degrees in"):
        _config(["paper", "--autopilot", "arducopter-sitl", "--sitl-heading", "400"])


def test_swarm_up_exits_2_on_a_refused_speed(tmp_path: Path, monkeypatch, capsys) -> None:
    from agents.launch import main

    monkeypatch.setenv(sitl.SITL_ENV, str(_exe(tmp_path / "arducopter")))
    with pytest.raises(SystemExit) as exc:
        main(["paper", "--autopilot", "arducopter-sitl", "--speed", "2"])
    assert exc.value.code == 2
    assert "--speed 2" in capsys.readouterr().err


# ---------------------------------------------------------------- ground truth and tags
def _sim_state(lat_deg: float, lon_deg: float, alt_m: float, vel_ned=(0.0, 0.0, 0.0), *,
               float_scale: float = 1e7, ints: bool = True):
    from bridges._mav import mavlink2

    return mavlink2.MAVLink_sim_state_message(
        1, 0, 0, 0, 0, 0, 0, 0, 0, -9.8, 0, 0, 0, lat_deg * float_scale, lon_deg * float_scale,
        alt_m, 0, 0, *vel_ned, round(lat_deg * 1e7) if ints else 0,
        round(lon_deg * 1e7) if ints else 0)


def test_sim_state_latitude_longitude_units() -> None:
    # ArduPilot 4.7: degE7 in the float fields and in lat_int/lon_int
    assert sitl.sim_state_latlon_deg(_sim_state(37.2296, -80.4139, 600)) == pytest.approx(
        (37.2296, -80.4139), abs=1e-9)
    # the definition's float degrees (no extension fields)
    assert sitl.sim_state_latlon_deg(_sim_state(37.2296, -80.4139, 600, float_scale=1.0,
                                                ints=False)) == pytest.approx(
        (37.2296, -80.4139), abs=1e-5)
    # degE7 in the floats and no extension fields
    assert sitl.sim_state_latlon_deg(_sim_state(37.2296, -80.4139, 600, ints=False)) == (
        pytest.approx((37.2296, -80.4139), abs=1e-6))


def test_truth_from_sim_state_and_latency_from_timesync() -> None:
    from bridges._mav import enu_to_geodetic, mavlink2

    origin = (37.2296, -80.4139, 600.0)
    link = sitl.TruthLink(index=1, agent="uav2", host="127.0.0.1", port=5772, origin=origin,
                          rate_hz=50.0)
    # three round trips of 4, 6 and 100 ms: the median's half
    for rtt_ms in (4, 6, 100):
        link.handle(mavlink2.MAVLink_timesync_message(123, 1_000_000_000), 1_000_000_000
                    + rtt_ms * 1_000_000)
    assert link.latency_ns == 3_000_000
    lat, lon, alt = enu_to_geodetic((4.5, 1.0, 5.0), origin)
    link.handle(_sim_state(lat, lon, alt, vel_ned=(1.0, 2.0, -0.5)), 2_000_000_000)
    assert link.truth is not None
    assert link.truth.t_mono_ns == 2_000_000_000 - 3_000_000
    assert link.truth.pos_m == pytest.approx([4.5, 1.0, 5.0], abs=0.02)  # degE7: ~1 cm
    assert link.truth.vel_mps == pytest.approx([2.0, 1.0, 0.5])  # ENU from NED
    with pytest.raises(ValueError, match="non-finite"):
        link.handle(_sim_state(lat, lon, math.nan), 3_000_000_000)


def test_tdma_slots_and_noise_do_not_depend_on_the_call_times() -> None:
    from swarm.sim import NoiseParams, UwbNoise, UwbTags

    def run(step_ms: float) -> list[tuple[int, float, tuple[float, ...]]]:
        tags = UwbTags(UwbNoise(NoiseParams(50.0, 0.1, 0.1), np.random.default_rng(3)), 4)
        out = []
        t = 0.0
        while t < 0.1:
            out += [(k, round(s, 9), tuple(o)) for k, s, o in tags.due(t)]
            t += step_ms / 1000.0
        return out

    fine, coarse = run(0.5), run(7.0)
    assert fine == coarse  # same samples, same slots, same noise
    # tag k at k x 5 ms of each 20 ms round; dropped samples (10 %) are missing
    for k, s, _ in fine:
        rounds = (s - 0.005 * k) / 0.02
        assert abs(rounds - round(rounds)) < 1e-6, (k, s)
    assert 14 <= len(fine) <= 20
    grouped = UwbTags(UwbNoise(NoiseParams(50.0), np.random.default_rng(0)), 16,
                      min_slot_s=0.002)
    assert grouped.group == 2
    assert [round(s, 6) for _, s, _ in grouped.due(0.0199)] == [
        round((k - k % 2) * 0.00125, 6) for k in range(16)]


def test_sitl_tags_extrapolate_truth_to_the_slot_and_skip_stale(monkeypatch) -> None:
    sc = load_scenario("paper")
    links = [sitl.TruthLink(index=k, agent=a, host="127.0.0.1", port=5762 + 10 * k,
                            origin=(0.0, 0.0, 0.0), rate_hz=50.0) for k, a in enumerate(sc.ids)]
    got: list[tuple[int, int, tuple[float, ...]]] = []
    tags = sitl.SitlTags(sc, links, lambda k, t_ns, pos: got.append((k, t_ns, tuple(pos))))
    t0 = tags._t0_mono_ns
    # uav1: taken at t0, moving east at 2 m/s; uav3: a second old; the others: none
    links[0].truth = sitl.Truth(t0, np.array([1.0, 2.0, 5.0]), np.array([2.0, 0.0, 0.0]))
    links[2].truth = sitl.Truth(t0 - 1_000_000_000, np.zeros(3), np.zeros(3))
    monkeypatch.setattr(tags, "t_s", lambda: 0.02 - 1e-9)  # one round: slots 0, 5, 10, 15 ms
    tags.publish_due()
    assert [k for k, _, _ in got] == [0]
    _k, t_ns, pos = got[0]
    assert t_ns == tags._t0_epoch_ns  # the slot's time on the epoch clock
    assert pos == pytest.approx((1.0, 2.0, 5.0))  # sigma 0 in `paper`
    assert (tags.missing, tags.stale) == ([0, 1, 0, 1], [0, 0, 1, 0])
