"""The report (and the MCAP layout behind it) on simulations and on crafted recordings."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from logs import report
from logs._mcapio import McapFormatError, open_recording
from logs.recorder import RecordingWriter, recover, write_simulation
from logs.replay import iter_replay
from swarm import keys
from swarm.config import load_scenario
from swarm.messages import Uwb, encode
from swarm.sim import simulate

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def paper_sim(tmp_path_factory: pytest.TempPathFactory) -> tuple[object, Path]:
    sc = load_scenario("paper")
    result = simulate(sc)
    path = tmp_path_factory.mktemp("sim") / "paper.mcap"
    write_simulation(result, sc, path, start_ns=T0)
    return result, path


def test_report_verdict_agrees_with_simulate_paper(paper_sim: tuple[object, Path],
                                                   tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    result, path = paper_sim
    rc = report.main([str(path), "--json", "--out", str(tmp_path / "fig")])
    assert rc == 0
    v = json.loads(capsys.readouterr().out)
    for key in ("links_held", "min_margin_m", "min_distance_m", "max_speed_mps", "loss",
                "latency_ms"):
        assert key in v
    assert [x["held"] for x in v["links"].values()] == [bool(x) for x in result.links_held]
    assert v["links_held"] is bool(np.all(result.links_held))
    assert math.isclose(v["min_margin_m"], result.min_margin_m, abs_tol=1e-9)
    assert math.isclose(v["min_distance_m"], result.min_distance_m, abs_tol=1e-9)
    assert math.isclose(v["max_speed_mps"], result.max_speed_mps, abs_tol=1e-9)
    assert all(x["lost"] == 0 for x in v["loss"].values())
    assert v["ok"] is bool(np.all(result.links_held))
    figures = [Path(f) for f in v["figures"]]
    assert {f.name for f in figures} == {"commands.png", "positions.png", "margins.png",
                                         "distances.png", "trajectories.png"}
    for f in figures:
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and f.stat().st_size > 20_000


def test_simulation_file_is_indexed_mcap_with_schemas_and_foxglove(
        paper_sim: tuple[object, Path]) -> None:
    result, path = paper_sim
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.topic: c for c in summary.channels.values()}
        names = {summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert {"Uwb", "Pose", "VelocityCmd", "AgentStatus", "foxglove.PoseInFrame",
                "foxglove.SceneUpdate"} <= names
        steps = len(result.t_s)
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        for a in ("uav1", "uav2", "uav3", "uav4"):
            for kind in ("uwb", "pose", "cmd"):
                assert counts[keys.agent_key("paper", a, kind)] == steps
        assert "/foxglove/uav1/pose" in topics and "/foxglove/scene" in topics
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["fovswarm"]["scenario"] == "paper"
        assert {"fovswarm", "zenoh", "mcap", "python", "host"} <= set(meta["fovswarm"])
        (att,) = list(reader.iter_attachments())
        assert att.name == "scenario.toml" and b"uav4" in att.data


def test_replay_reader_matches_mcap_library_order(paper_sim: tuple[object, Path]) -> None:
    _, path = paper_sim
    with open(path, "rb") as f:
        ours_lib = [(c.topic, m.log_time, m.data) for _, c, m in
                    make_reader(f).iter_messages(log_time_order=True)
                    if not c.topic.startswith("/")]
    with open_recording(path) as rec:
        topics = {cid: ch.topic for cid, ch in rec.channels.items()}
        ours = [(topics[cid], log, data) for cid, _s, log, _p, data in iter_replay(rec)]
    assert len(ours) == len(ours_lib)
    assert [o[1] for o in ours] == [o[1] for o in ours_lib]
    assert sorted(ours) == sorted(ours_lib)


def _write(path: Path, seqs: list[int]) -> None:
    key = keys.agent_key("s", "a1", "uwb")
    with open(path, "wb") as f:
        w = RecordingWriter(f, swarm="s")
        for i, seq in enumerate(seqs):
            w.write_sample(key, encode(Uwb(agent="a1", t_ns=T0 + i, seq=seq,
                                           pos_m=(0.0, 0.0, 0.0), err_m=0.1)), T0 + i)
        w.write_sample(key, b"not json", T0 + len(seqs))
        w.write_sample("swarm/s/a1/nonsense", b'{"x": 1}', T0 + len(seqs) + 1)
        w.finish()


def test_invalid_and_unknown_samples_are_kept_on_schemaless_channels(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    _write(path, [0, 1, 2])
    with open_recording(path) as rec:
        raw = [c for c in rec.channels.values() if c.schema_id == 0]
        assert {(c.topic, c.message_encoding) for c in raw} == {
            ("swarm/s/a1/uwb", "application/octet-stream"), ("swarm/s/a1/nonsense", "json")}
        assert sum(1 for _ in rec.messages()) == 5


def test_loss_from_seq_gaps(tmp_path: Path) -> None:
    from logs.replay import load_recorded_scenario  # noqa: F401 - the report needs a scenario

    path = tmp_path / "gaps.mcap"
    _write(path, [0, 1, 2, 5, 6, 9])
    with open_recording(path) as rec:
        fd = report.load_flight(rec, load_scenario("paper"))
    v = report.compute_verdict(fd)
    assert v.loss["swarm/s/a1/uwb"] == {"received": 6, "lost": 4, "duplicates": 0}


@pytest.mark.parametrize("damage", ["truncate", "corrupt", "garbage", "empty"])
def test_damaged_file_gives_a_clear_error(paper_sim: tuple[object, Path], tmp_path: Path,
                                          damage: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    _, path = paper_sim
    data = bytearray(path.read_bytes())
    bad = tmp_path / f"{damage}.mcap"
    if damage == "truncate":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "corrupt":
        mid = len(data) // 3
        data[mid:mid + 64] = os.urandom(64)
        bad.write_bytes(data)
    elif damage == "garbage":
        bad.write_bytes(b"this is not an mcap file at all")
    else:
        bad.write_bytes(b"")
    rc = report.main([str(bad), "--no-figures"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "Traceback" not in err and str(bad) in err
    if damage == "truncate":
        assert "truncated" in err and "swarm log recover" in err


def test_recover_of_a_complete_file_keeps_everything(paper_sim: tuple[object, Path],
                                                     tmp_path: Path) -> None:
    _, path = paper_sim
    out = tmp_path / "r.mcap"
    res = recover(path, out)
    with open_recording(path) as a, open_recording(out) as b:
        assert res.complete and res.messages == a.statistics.message_count
        assert b.statistics.message_count == a.statistics.message_count
        assert [m[4] for m in a.messages()][:1000] == [m[4] for m in b.messages()][:1000]


def test_open_recording_names_a_missing_footer(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    _write(path, [0, 1])
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(McapFormatError, match="truncated"):
        open_recording(path)


def test_links_are_judged_from_the_first_track_command_to_the_landing() -> None:
    """A copter that starts facing elsewhere, turns on the ground and is only then started
    (the start gate) is not a broken link; neither is what happens after ``land``."""
    sc = load_scenario("paper")
    s = 1_000_000_000
    t = np.arange(10, dtype=np.int64) * s
    poses = {a.id: report.Series(t, np.tile(a.start_pos_m, (10, 1)).astype(float))
             for a in sc.agents}
    outside = np.array([9.0, 5.0])  # beside uav3, out of its forward sector
    poses["uav4"].values[1] = outside  # before uav3 tracks (t = 2 s)
    poses["uav4"].values[8] = outside  # after the land control (t = 7 s)

    def flight(track_at_s: int | None, land_at_s: int | None) -> report.FlightData:
        meta = {a.id: ([] if track_at_s is None else [(track_at_s * s, "track", "", 0, 0)])
                for a in sc.agents}
        empty = report.Series(np.zeros(0, np.int64), np.zeros((0, 2)))
        return report.FlightData(
            path="crafted", scenario=sc, ids=sc.ids, t0_ns=0, poses=poses,
            cmds={a: empty for a in sc.ids}, cmd_meta=meta,
            yaw={a: (np.zeros(0, np.int64), np.zeros(0)) for a in sc.ids}, seqs={},
            status_modes={}, land_ns=None if land_at_s is None else land_at_s * s)

    held = report.compute_verdict(flight(2, 7))
    assert held.ok and held.min_margin_per_edge_m["uav3>uav4"] > 0
    for track, land in ((None, 7), (2, None), (None, None)):
        v = report.compute_verdict(flight(track, land))
        assert not v.links_held["uav3>uav4"] and v.links_held["uav2>uav3"]


def test_holds_are_listed_with_their_reason_and_end() -> None:
    """Every stretch of hold commands of an agent, with the first reason and when it
    flew on (None: held to the end), in the JSON and the text."""
    sc = load_scenario("paper")
    s = 1_000_000_000
    waited = "own position 0.62 s old (waited)"
    meta = {a.id: [(1 * s, "idle", "not started", 0, 0), (2 * s, "track", "", 0, 0)]
            for a in sc.agents}
    meta["uav2"] += [(3 * s, "hold", waited, 0, 0), (4 * s, "hold", "other text", 0, 0),
                     (5 * s, "track", "", 0, 0), (6 * s, "hold", "ctl land", 0, 0)]
    empty = report.Series(np.zeros(0, np.int64), np.zeros((0, 2)))
    fd = report.FlightData(
        path="crafted", scenario=sc, ids=sc.ids, t0_ns=s, poses={a: empty for a in sc.ids},
        cmds={a: empty for a in sc.ids}, cmd_meta=meta,
        yaw={a: (np.zeros(0, np.int64), np.zeros(0)) for a in sc.ids}, seqs={},
        status_modes={}, land_ns=None)
    v = report.compute_verdict(fd)
    assert v.as_dict()["holds"] == [
        {"agent": "uav2", "from_s": 2.0, "to_s": 4.0, "reason": waited},
        {"agent": "uav2", "from_s": 5.0, "to_s": None, "reason": "ctl land"},
    ]
    text = report._text(v)
    assert "holds         2" in text and f"uav2 held 2.00 s to 4.00 s: {waited}" in text
    assert "uav2 held 5.00 s to end: ctl land" in text


def _write_timed(path: Path, speed: float, *, poses: bool) -> None:
    """uav1 of paper: a sample every 20 ms of wall time stamped on a clock running ``speed``
    times wall time (the simulated vehicles' clock), its cmd 2 ms (wall) after the recorder
    saw it and 3 ms after it was sent; with ``poses`` the agent's pose of each step,
    stamped with when the sample was sent (on the agent's clock)."""
    from swarm.messages import Pose, VelocityCmd

    uwb, cmd = keys.agent_key("paper", "uav1", "uwb"), keys.agent_key("paper", "uav1", "cmd")
    pose = keys.agent_key("paper", "uav1", "pose")
    ms = 1_000_000
    with open(path, "wb") as f:
        w = RecordingWriter(f, swarm="paper")
        for i in range(300):
            wall = T0 + i * 20 * ms
            stamp = T0 + round(i * 20 * ms * speed)
            w.write_sample(uwb, encode(Uwb(agent="uav1", t_ns=stamp, seq=i,
                                           pos_m=(0.0, 0.0, 1.0), err_m=0.1)), wall + ms)
            w.write_sample(cmd, encode(VelocityCmd(
                agent="uav1", t_ns=wall + 3 * ms, seq=i, vel_mps=(0.0, 0.0, 0.0),
                yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=stamp)), wall + 4 * ms)
            if poses:
                w.write_sample(pose, encode(Pose(
                    agent="uav1", t_ns=wall, seq=i, pos_m=(0.0, 0.0, 1.0),
                    vel_mps=(0.0, 0.0, 0.0), src_t_ns=stamp)), wall + 4 * ms)
        w.finish()


@pytest.mark.parametrize("poses", [True, False])
@pytest.mark.parametrize("speed", [1.0, 4.0])
def test_latencies_are_right_at_any_speed(tmp_path: Path, speed: float, poses: bool) -> None:
    """At --speed 4 the samples' stamps are simulated time: the step latency must still be
    the 3 ms from the sample's sending to the step, from the pose's stamp (the agent's
    reckoning of when it was sent), not stamp differences across two clocks (once
    −676,729 ms); a recording without poses falls back to the recorder's arrival (2 ms)."""
    path = tmp_path / "t.mcap"
    _write_timed(path, speed, poses=poses)
    with open_recording(path) as rec:
        fd = report.load_flight(rec, load_scenario("paper"))
    assert report.sample_clock_rate(fd.cmd_meta["uav1"]) == pytest.approx(speed, rel=1e-6)
    v = report.compute_verdict(fd)
    assert v.latency_ms["pipeline"]["p50"] == pytest.approx(3.0)
    assert v.latency_ms["step"]["p50"] == pytest.approx(3.0 if speed == 1 or poses else 2.0)
    if speed == 1:
        assert v.latency_ms["uwb_to_recorder"]["p50"] == pytest.approx(4.0)
    else:
        assert v.latency_ms["uwb_to_recorder"] is None
        assert any("4.00x the recorder's clock" in line for line in v.event_log)


def _write_turning(path: Path, *, states: bool) -> None:
    """uav3 and uav4 of paper at their start positions, uav3's last status (5 Hz) from
    while it was still turning (+40 deg off, uav4 out of its sector) and, with
    ``states``, its VehicleState (the autopilot's heading, ~50 Hz) since then at the
    scenario's yaw; uav3 tracks from its first pose."""
    from swarm.messages import AgentStatus, Pose, VehicleState, VelocityCmd

    sc = load_scenario("paper")
    ms = 1_000_000
    yaw = sc.agents[2].yaw_rad
    with open(path, "wb") as f:
        w = RecordingWriter(f, swarm="paper")
        w.write_sample(keys.agent_key("paper", "uav3", "status"), encode(AgentStatus(
            agent="uav3", t_ns=T0, seq=0, mode="idle", hold_reason="", links=(), loop_hz=0.0,
            invalid={}, yaw_rad=yaw + math.radians(40.0), yaw_mismatch=True)), T0)
        if states:
            w.write_sample(keys.agent_key("paper", "uav3", "state"), encode(VehicleState(
                agent="uav3", t_ns=T0 + 20 * ms, seq=0, autopilot="ardupilot", mode="GUIDED",
                armed=True, local_pos_m=None, local_vel_mps=None, yaw_rad=yaw, lat_deg=None,
                lon_deg=None, alt_m=None, scenario_pos_m=None, heartbeat_age_s=0.0,
                battery_v=None, battery_pct=None, link_lost=0, link_received=1,
                rejected_signing=0, malformed=0, watchdog="ok")), T0 + 20 * ms)
        for k, agent in ((3, "uav4"), (2, "uav3")):
            w.write_sample(keys.agent_key("paper", agent, "pose"), encode(Pose(
                agent=agent, t_ns=T0 + 40 * ms + 4 - k, seq=0,
                pos_m=(*sc.agents[k].start_pos_m[:2], 1.0),
                vel_mps=(0.0, 0.0, 0.0), src_t_ns=T0 + 40 * ms)), T0 + 40 * ms + 4 - k)
        w.write_sample(keys.agent_key("paper", "uav3", "cmd"), encode(VelocityCmd(
            agent="uav3", t_ns=T0 + 40 * ms, seq=0, vel_mps=(0.0, 0.0, 0.0),
            yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=T0 + 40 * ms)),
            T0 + 40 * ms)
        w.write_sample(keys.agent_key("paper", "uav3", "pose"), encode(Pose(
            agent="uav3", t_ns=T0 + 60 * ms, seq=1, pos_m=(*sc.agents[2].start_pos_m[:2], 1.0),
            vel_mps=(0.0, 0.0, 0.0), src_t_ns=T0 + 60 * ms)), T0 + 60 * ms)
        w.finish()


@pytest.mark.parametrize("states", [True, False])
def test_margins_turn_with_the_vehicles_heading_not_a_stale_status(tmp_path: Path,
                                                                   states: bool) -> None:
    """The sectors turn with the latest yaw of the vehicle's state (~50 Hz), not the
    agent's 5 Hz status: once in CI a status 0.2 s old, from a copter still turning at
    70 deg/s, judged a held link broken (-0.27 m) at its first tracked sample. Without
    states the status's yaw is the one there is."""
    path = tmp_path / "turn.mcap"
    _write_turning(path, states=states)
    with open_recording(path) as rec:
        fd = report.load_flight(rec, load_scenario("paper"))
    (m,) = [e for e in report.edge_margins(fd) if e.name == "uav3>uav4"]
    assert len(m.t_ns) == 2
    if states:
        assert np.all(m.margins_m > 0.0), m.margins_m
        assert report.compute_verdict(fd).links_held["uav3>uav4"]
    else:
        assert np.all(m.margins_m.min(axis=1) < 0.0), m.margins_m


def test_sample_times_follow_the_fastest_arrivals_of_a_clock_with_an_offset() -> None:
    """A pose's moment on the recorder's clock: its stamp plus the sender's offset read
    from the fastest arrivals near it, never after its arrival; a stepped clock is
    followed; stamps that are not a clock (all 0) leave the arrivals."""
    rng = np.random.default_rng(3)
    ms = 1_000_000
    stamp = T0 + np.arange(3000, dtype=np.int64) * 20 * ms  # 60 s of 50 Hz poses
    offset = np.where(np.arange(3000) < 1500, -3_000 * ms, 2_000 * ms)  # stepped at 30 s
    delay = rng.integers(ms // 2, 3 * ms, 3000)
    delay[200:260] += 400 * ms  # a backlog of 1.2 s
    arrival = stamp + offset + delay
    t = report.sample_times_ns(arrival, stamp)
    assert np.all(t <= arrival)
    late = np.abs(t - (stamp + offset)) / ms
    assert late[200:260].max() < 3.0 and late[:1400].max() < 3.0 and late[1600:].max() < 3.0
    assert np.array_equal(report.sample_times_ns(arrival, np.zeros(3000, np.int64)), arrival)
    assert len(report.sample_times_ns(arrival[:0], stamp[:0])) == 0


def _write_receding(path: Path, *, late_ms: int, out_at: int | None = None) -> None:
    """uav3 and uav4 of paper, uav4 7.9 m ahead (0.1 m inside uav3's sector radius), both
    flying −x at 1.5 m/s, a pose each every 20 ms stamped with its sample's moment; uav4's
    poses 100-150 reach the recorder ``late_ms`` late. With ``out_at`` uav4 stops there
    and so falls 0.3 m out of the sector in the next 200 ms."""
    from swarm.messages import Pose, VelocityCmd

    ms = 1_000_000
    with open(path, "wb") as f:
        w = RecordingWriter(f, swarm="paper")
        w.write_sample(keys.agent_key("paper", "uav3", "cmd"), encode(VelocityCmd(
            agent="uav3", t_ns=T0, seq=0, vel_mps=(-1.5, 0.0, 0.0), yaw_rate_radps=0.0,
            mode="track", reason="", src_t_ns=T0)), T0)
        for i in range(1, 300):
            t = T0 + i * 20 * ms
            x3 = 9.0 - 1.5 * i * 0.02
            x4 = x3 + 7.9 if out_at is None or i < out_at else 9.0 - 1.5 * out_at * 0.02 + 7.9
            late = late_ms * ms if 100 <= i < 150 else 0
            for agent, x, lag in (("uav3", x3, ms), ("uav4", x4, ms + late)):
                w.write_sample(keys.agent_key("paper", agent, "pose"), encode(Pose(
                    agent=agent, t_ns=t, seq=i, pos_m=(x, -0.5, 5.0),
                    vel_mps=(-1.5, 0.0, 0.0), src_t_ns=t)), t + lag)
        w.finish()


def _uav3_uav4(path: Path) -> float:
    with open_recording(path) as rec:
        fd = report.load_flight(rec, load_scenario("paper"))
    return report.compute_verdict(fd).min_margin_per_edge_m["uav3>uav4"]


def test_a_late_pose_is_paired_at_the_moment_it_describes(tmp_path: Path) -> None:
    """A target's poses that reached the recorder 200 ms late (a backlog) do not break a
    link that held: paired by arrival, uav3's fresh pose met uav4's 0.3 m old one (−0.2 m);
    paired by the moments they describe, the margin is the flight's 0.1 m. A target that
    truly left the sector is still judged broken however its poses arrived."""
    on_time, late, out = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    _write_receding(on_time, late_ms=0)
    _write_receding(late, late_ms=200)
    _write_receding(out, late_ms=200, out_at=125)
    assert _uav3_uav4(on_time) == pytest.approx(0.1, abs=1e-6)
    assert _uav3_uav4(late) == pytest.approx(0.1, abs=1e-6)
    with open_recording(late) as rec:
        fd = report.load_flight(rec, load_scenario("paper"))
    # the same flight paired by arrival, as the report did before
    fd.poses["uav4"].t_ns[99:149] += 200_000_000
    order = np.argsort(fd.poses["uav4"].t_ns, kind="stable")
    fd.poses["uav4"] = report.Series(fd.poses["uav4"].t_ns[order], fd.poses["uav4"].values[order])
    assert report.compute_verdict(fd).min_margin_per_edge_m["uav3>uav4"] < -0.15
    assert _uav3_uav4(out) < -2.0
