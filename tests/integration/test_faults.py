"""Faults the swarm must survive: each test flies the paper scenario with real processes
(simulated vehicles, MAVLink bridges, agents, recorders, zenoh on 127.0.0.1), injects one
fault, and ends with the swarm landed, every process stopped, and the recording read back:
no seq gap on any reliable key (uwb, pose, cmd, ctl) and ``swarm report --json`` saying
every link held.

Times are wall seconds at ``--speed 2`` (the launcher's scaling: stale 0.25 s, bridge cmd
timeout 0.25 s, setpoints at 40 Hz). The bridges' LAND failsafe (``--failsafe-timeout``)
is set to 8 s wall in the agent test, so that the restart (a Python process with numpy and
zenoh: 0.3-1.5 s here on two loaded cores, plus the monitor check) comes back before the
vehicle lands; with the launcher's default at this speed (cmd timeout + failsafe = 1.25 s
wall) a restarted agent would find its vehicle landing.

Rejoin after an agent's SIGKILL: the agent that senses it holds, and the hold travels along
the links to the leader (``safety.hold_with_watchers``), so nobody flies away from the dead
agent; the test restarts it and sends it ``start``, and the swarm flies on by itself. A
restarted *leader* keeps its reference phase (its resume file): before that it started its
profile again at t = 0 (the cosine's 1 m/s peak) from a formation frozen mid-manoeuvre,
which broke uav3->uav4 and uav2->uav3 in trials (margins -0.36 m and -1.6 m).
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
from _swarm import (
    assert_nothing_lost,
    monitor_snapshot,
    read_seqs,
    recover,
    report_json,
    router_sessions,
    seq_runs,
    speed_mps,
    start_monitor,
    swarm,
    trace_records,
)

pytestmark = [pytest.mark.integration, pytest.mark.slow]

LEADER = "uav4"  # paper: sensing chain uav1 -> uav2 -> uav3 -> uav4, uav4 the leader

LEADER_INDEX = 3  # its vehicle, 0-based


def _held(verdict: dict[str, object]) -> None:
    assert verdict["links_held"] is True, verdict
    links = verdict["links"]
    assert isinstance(links, dict), verdict
    assert set(links) == {"uav1>uav2", "uav2>uav3", "uav3>uav4"}, links
    assert all(v["held"] for v in links.values()), links  # type: ignore[index]


@pytest.mark.timeout(150)
def test_sigkill_agent_zero_velocity_hold_lost_then_rejoin(tmp_path: Path) -> None:
    mcap = tmp_path / "run.mcap"
    victim, sensor, index = "uav3", "uav2", 2  # uav2 senses uav3
    with swarm(tmp_path, recorders={"recorder": mcap}, failsafe_timeout_s=8.0) as s:
        s.up()
        s.start_flying()
        obs = s.obs
        assert obs is not None
        # Kill it while the leader slows down (its cosine reference near the end of the
        # first quarter period, 0.1-0.3 m/s), so that the leader, until its hold, pulls the
        # dead agent's link little. First past its peak: on the way up from rest at start
        # it also crosses 0.1-0.3 m/s, before the others move.
        obs.wait("the leader past its peak", lambda: speed_mps(
            obs.last(LEADER, "cmd").vel_mps) > 0.6, 15.0)
        obs.wait("the leader slowing to 0.1-0.3 m/s", lambda: 0.1 < speed_mps(
            obs.last(LEADER, "cmd").vel_mps) < 0.3, 15.0)
        s.wait_tracking(time.monotonic_ns() - 200_000_000)
        moving = obs.last(victim, "cmd")
        assert moving.mode == "track" and speed_mps(moving.vel_mps) > 0.02, moving
        t_kill = s.kill(f"agent-{victim}")

        # 1. Its bridge zeroes the velocity within the cmd timeout (+ one setpoint period).
        budget_s = s.cmd_timeout_s + 1.0 / s.rate_hz + 0.15

        def first_zero() -> dict[str, object] | None:
            sps = [r for r in trace_records(s.trace, "sp", index) if r["t_ns"] >= t_kill]
            for r in sps:
                if all(abs(c) < 1e-9 for c in r["vel_ned"]):  # type: ignore[union-attr]
                    return r
            return None

        zero = obs.wait("a zero setpoint from the dead agent's bridge", first_zero, 5.0)
        dt_zero_s = (zero["t_ns"] - t_kill) / 1e9
        assert dt_zero_s <= budget_s, f"zero setpoint {dt_zero_s:.3f} s after SIGKILL"
        obs.wait("watchdog=zero in the bridge's state", lambda: obs.first_since(
            victim, "state", t_kill, lambda st: st.watchdog == "zero"), 3.0)

        # 2. The agent that senses it holds, and says why.
        hold = obs.wait(f"{sensor} in HOLD naming {victim} stale", lambda: obs.first_since(
            sensor, "status", t_kill,
            lambda st: st.mode == "hold" and victim in st.hold_reason
            and "stale" in st.hold_reason), 3.0)
        hold_after_s = (hold[0] - t_kill) / 1e9
        # The leader, which the dead agent kept in view, holds by itself: a hold travels
        # along the links (safety.hold_with_watchers), so it does not fly away from it.
        lead = obs.wait(f"{LEADER} in HOLD naming {victim} silent", lambda: obs.first_since(
            LEADER, "cmd", t_kill, lambda c: c.mode == "hold"
            and f"in-neighbour {victim} silent" in c.reason), 3.0)
        lead_after_s = (lead[0] - t_kill) / 1e9
        # ... and the vehicle stops (its reported velocity).
        obs.wait("the dead agent's vehicle at rest", lambda: obs.first_since(
            victim, "state", t_kill, lambda st: speed_mps(st.local_vel_mps) < 0.05), 5.0)

        # 3. The monitor (started now, as an operator would) shows it lost.
        snap = monitor_snapshot(s, start_monitor(s, wait_s=1.5))
        lost = [a for a in snap["alarms"] if a["kind"] == "lost" and a["agent"] == victim]
        assert lost, snap["alarms"]

        # 4. Same command line again: it rejoins. It is idle until told to start (the safe
        # default for a new process), and the leader holds while it is ("in-neighbour
        # idle"); once started it tracks, and so the whole swarm flies on by itself.
        t_restart = time.monotonic_ns()
        s.restart(f"agent-{victim}")
        st = obs.last(victim, "state")
        assert st.watchdog in ("zero", "ok") and st.armed, st  # not landing: failsafe not hit
        t_rejoin = time.monotonic_ns()
        obs.wait(f"{LEADER} holding while {victim} is idle", lambda: obs.first_since(
            LEADER, "cmd", t_rejoin, lambda c: f"in-neighbour {victim} idle" in c.reason), 3.0)
        obs.send("start", victim)
        s.wait_tracking(t_rejoin)
        obs.wait("the bridge streaming its agent's commands again", lambda: obs.first_since(
            victim, "state", t_rejoin, lambda st: st.watchdog == "ok"), 3.0)
        s.fly_for(2.0)
        s.wait_tracking(time.monotonic_ns())
        rejoin_s = (t_rejoin - t_restart) / 1e9
        s.land()
    print(f"\nagent SIGKILL: zero setpoint after {dt_zero_s * 1e3:.0f} ms (budget "
          f"{budget_s * 1e3:.0f}), {sensor} hold after {hold_after_s * 1e3:.0f} ms, "
          f"{LEADER} after {lead_after_s * 1e3:.0f} ms, restart to up {rejoin_s:.2f} s")
    assert_nothing_lost(mcap, restarted={victim: 1}, agents=s.ids)
    _held(report_json(mcap, tmp_path / "report"))


@pytest.mark.timeout(150)
def test_sigkill_leader_and_restart_keeps_its_reference_phase(tmp_path: Path) -> None:
    """The leader dies mid-profile; uav3 (which senses it) holds, and so does everyone
    upstream of nothing: uav1 and uav2 follow a still uav3. The restarted leader finds its
    resume file (vehicle armed: mid-flight) and continues the cosine profile where the
    clock says it is, not from t = 0; every link holds and nothing is lost."""
    mcap = tmp_path / "run.mcap"
    with swarm(tmp_path, recorders={"recorder": mcap}, failsafe_timeout_s=8.0) as s:
        s.up()
        s.start_flying()
        obs = s.obs
        assert obs is not None
        s.fly_for(2.0)
        t0_ns = obs.last(LEADER, "cmd").ref_t0_ns
        assert t0_ns is not None
        t_kill = s.kill(f"agent-{LEADER}")
        obs.wait(f"uav3 in HOLD naming {LEADER} stale", lambda: obs.first_since(
            "uav3", "status", t_kill, lambda st: st.mode == "hold"
            and LEADER in st.hold_reason and "stale" in st.hold_reason), 3.0)
        t_restart = time.monotonic_ns()
        s.restart(f"agent-{LEADER}")
        obs.send("start", LEADER)
        s.wait_tracking(t_restart)
        hit = obs.first_since(LEADER, "cmd", t_restart, lambda c: c.mode == "track")
        assert hit is not None
        first = hit[1]
        assert first.ref_t0_ns == t0_ns, (first.ref_t0_ns, t0_ns)  # the phase is kept
        flown_s = (first.src_t_ns - t0_ns) / 1e9
        assert flown_s > 2.0, flown_s
        s.fly_for(2.0)
        s.wait_tracking(time.monotonic_ns())
        s.land()
    print(f"\nleader SIGKILL: restarted at reference t = {flown_s:.2f} s (kept, not 0)")
    assert_nothing_lost(mcap, restarted={LEADER: 1}, agents=s.ids)
    _held(report_json(mcap, tmp_path / "report"))


@pytest.mark.timeout(150)
def test_sigkill_bridge_guided_timeout_stops_the_vehicle_and_a_restarted_bridge_picks_up(
        tmp_path: Path) -> None:
    mcap = tmp_path / "run.mcap"
    name = f"bridge-{LEADER}"
    with swarm(tmp_path, recorders={"recorder": mcap}) as s:
        s.up()
        s.start_flying()
        obs = s.obs
        assert obs is not None
        s.fly_for(1.0)
        obs.wait("the leader moving", lambda: speed_mps(obs.last(LEADER, "cmd").vel_mps) > 0.3,
                 5.0)
        def timeouts() -> list[dict[str, object]]:
            return [r for r in trace_records(s.trace, "ev", LEADER_INDEX)
                    if r.get("ev") == "guided_timeout"]

        n_before = len(timeouts())
        t_kill = s.kill(name)
        obs.wait("the bridge's liveliness token gone", lambda: not obs.is_alive(
            s.specs[name].token or ""), 5.0)

        # 1. Nothing commands the vehicle now; its own GUID_TIMEOUT (3 s simulated) stops it.
        ev = obs.wait("the vehicle's guided timeout", lambda: timeouts()[n_before:],
                      3.0 / s.speed + 5.0)
        t_timeout_sim = ev[-1]["t_sim"]
        sps = [r for r in trace_records(s.trace, "sp", LEADER_INDEX) if r["t_ns"] < t_kill + 10**9]
        last_sp_sim = max(r["t_sim"] for r in sps)
        expired_after_s = t_timeout_sim - last_sp_sim
        assert 2.9 <= expired_after_s <= 3.3, (last_sp_sim, t_timeout_sim)

        def at_rest() -> bool:
            st = [r for r in trace_records(s.trace, "state", LEADER_INDEX)
                  if r.get("t_sim", 0) > t_timeout_sim]
            return bool(st) and speed_mps(st[-1]["vel_mps"]) < 0.05

        obs.wait("the vehicle at rest after its guided timeout", at_rest, 5.0,
                 lambda: str(trace_records(s.trace, "state", LEADER_INDEX)[-1:]))
        # The agent knows nothing of it (it commands on, in track): the others are fine.
        s.check_running()

        # 2. The same command line again: discovery, GUIDED (already), no take-off (flying),
        # streaming the agent's commands.
        t_restart = time.monotonic_ns()
        s.restart(name)
        first_sp = obs.wait("setpoints from the new bridge", lambda: [
            r for r in trace_records(s.trace, "sp", LEADER_INDEX) if r["t_ns"] > t_restart], 10.0)
        picked_up_s = (first_sp[0]["t_ns"] - t_restart) / 1e9
        obs.wait("watchdog=ok from the new bridge", lambda: obs.first_since(
            LEADER, "state", t_restart, lambda st: st.watchdog == "ok" and st.armed), 5.0)
        obs.wait("the vehicle following its agent again", lambda: obs.first_since(
            LEADER, "state", t_restart, lambda st: speed_mps(st.local_vel_mps) > 0.1), 10.0)
        s.check_running([name])
        assert "Traceback" not in s.log(name), s.log(name)[-2000:]
        # no second take-off asked of a flying copter (ArduCopter refuses it unless landed)
        takeoffs = [r for r in trace_records(s.trace, "ev", LEADER_INDEX) if r["ev"] == "takeoff"]
        assert len(takeoffs) == 1, takeoffs
        s.fly_for(1.0)
        s.wait_tracking(time.monotonic_ns())
        s.land()
    print(f"\nbridge SIGKILL: guided timeout {expired_after_s:.2f} s (sim) after the last "
          f"setpoint; restarted bridge streaming after {picked_up_s:.2f} s")
    assert_nothing_lost(mcap, agents=s.ids)
    _held(report_json(mcap, tmp_path / "report"))


@pytest.mark.timeout(150)
def test_router_restart_every_session_reconnects_and_nothing_crashes(tmp_path: Path) -> None:
    # swarm up --router's set-up: a router, every process a peer connected to it (peers
    # also mesh directly through zenoh's gossip, so data keeps flowing while it is down).
    mcap = tmp_path / "run.mcap"
    with swarm(tmp_path, recorders={"recorder": mcap}, router=True) as s:
        s.up()
        s.start_flying()
        obs = s.obs
        assert obs is not None
        n_sessions = len(s.children) - 1 + 1  # every child but the router, plus the test's
        obs.wait(f"{n_sessions} sessions on the router", lambda: len(
            router_sessions(s)) >= n_sessions, 10.0, lambda: str(len(router_sessions(s))))
        s.fly_for(1.0)
        s.kill("router")
        s.fly_for(0.5)  # the swarm flies on without it (direct peer links)
        t_back = time.monotonic()
        s.start_router()
        t_ready = time.monotonic()
        back = obs.wait("every session back on the new router within 5 s", lambda: len(
            router_sessions(s, timeout_s=0.5)) >= n_sessions, 5.0,
            lambda: f"{len(router_sessions(s))} of {n_sessions}")
        reconnect_s = time.monotonic() - t_ready
        assert back
        s.check_running()  # no process crashed
        for a in s.ids:  # everyone still commanding after the restart
            assert obs.since(a, "cmd", time.monotonic_ns() - 500_000_000), a
        s.fly_for(1.0)
        s.wait_tracking(time.monotonic_ns())
        s.land()
        codes = s.stop()
    print(f"\nrouter restart: router up again in {t_ready - t_back:.2f} s, all {n_sessions} "
          f"sessions back {reconnect_s:.2f} s after that")
    assert all(c in (0, -signal.SIGINT) for c in codes.values()), codes
    assert_nothing_lost(mcap, agents=s.ids)
    _held(report_json(mcap, tmp_path / "report"))


def _mount_tmpfs(where: Path, size: str) -> bool:
    import subprocess

    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True, check=False)
    return done.returncode == 0


@pytest.mark.timeout(150)
def test_recorder_killed_and_recorder_disk_full_the_swarm_flies_on(tmp_path: Path) -> None:
    import subprocess

    full_dir = tmp_path / "small"
    mounted = _mount_tmpfs(full_dir, "512k")
    if not mounted:
        pytest.skip("cannot mount a tmpfs here (not root / not permitted): no disk-full case")
    try:
        main, killed = tmp_path / "main.mcap", tmp_path / "killed.mcap"
        full = full_dir / "full.mcap"
        with swarm(tmp_path, recorders={"recorder": main, "rec-killed": killed,
                                        "rec-full": full}) as s:
            s.may_exit.add("rec-full")
            s.up()
            s.start_flying()
            obs = s.obs
            assert obs is not None
            s.fly_for(1.0)
            s.kill("rec-killed")
            # The small disk fills: that recorder says so and exits 1, the others go on.
            rec_full = s.children["rec-full"]
            obs.wait("the recorder on the full disk giving up", lambda: not rec_full.running(),
                     40.0)
            assert rec_full.returncode == 1, rec_full.tail()
            text = rec_full.log_text()
            assert "failed" in text and "swarm log recover" in text, text[-2000:]
            assert "Traceback" not in text, text[-2000:]
            del s.children["rec-full"]
            s.old.append(rec_full)
            # The swarm flies on: everyone commanding, every bridge streaming, links held.
            t_after = time.monotonic_ns()
            s.fly_for(1.5)
            for a in s.ids:
                cmds = obs.since(a, "cmd", t_after)
                assert len(cmds) > 20 and all(c.mode == "track" for c in cmds), a
                assert obs.last(a, "state").watchdog == "ok", a
            s.wait_tracking(time.monotonic_ns())
            s.land()
        # What each failed recorder wrote is kept by recovery: a gapless prefix of what the
        # reference recorder got on every reliable key.
        ref = read_seqs(main)
        kept: dict[str, int] = {}
        for name, path in (("killed", killed), ("full", full)):
            fixed = tmp_path / f"{name}.recovered.mcap"
            out = recover(path, fixed)
            got = read_seqs(fixed)
            kept[name] = sum(len(v) for v in got.values())
            assert kept[name] > 0, out
            for key, seqs in got.items():
                if key.rsplit("/", 1)[-1] not in ("uwb", "pose", "cmd"):
                    continue
                r = seq_runs(seqs)
                assert r.gaps == 0 and r.duplicates == 0 and len(r.runs) == 1, (name, key, r)
                # (the reference may have subscribed a moment later: compare the overlap)
                tail = [q for q in seqs if q >= ref[key][0]]
                if tail:
                    i = ref[key].index(tail[0])
                    assert ref[key][i:i + len(tail)] == tail, (name, key)
        # killed after >= 1 s of flight: it kept at least that much (chunks of <= 0.5 s)
        assert kept["killed"] > 0
        assert_nothing_lost(main, agents=s.ids)
        _held(report_json(main, tmp_path / "report"))
        print(f"\nrecorders: SIGKILLed one kept {kept['killed']} messages, the full-disk one "
              f"{kept['full']}; the swarm flew on")
    finally:
        subprocess.run(["umount", "-l", str(full_dir)], check=False, capture_output=True)


def test_seq_runs_counts_the_mesh_settling_apart_from_losses() -> None:
    """Seqs missing right after a run's first recorded one (the peer mesh settling) are
    counted as settling, every later one as a gap; a restart starts a new run, with its
    own settling."""
    from _swarm import SETTLE_SEQS

    late = 46 + SETTLE_SEQS + 1
    r = seq_runs([46, 49, *range(50, late), late + 2, late + 3])
    assert (r.settling, r.gaps, r.missing, r.runs) == (2, 2, [late, late + 1], [(46, late + 3)])
    r = seq_runs([46, *range(47, late), 0, 3, 4, *range(5, late), late + 2])
    assert (r.settling, r.gaps, r.missing) == (2, 2, [late, late + 1])
    assert r.runs == [(46, late - 1), (0, late + 2)]
