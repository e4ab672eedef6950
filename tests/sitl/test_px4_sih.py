"""PX4 in the loop (issue "PX4 SITL"): the paper's indoor flight on four PX4 v1.15.2 SITL
copters with SIH physics in OFFBOARD, PX4's own offboard-loss failsafe, and the PX4
profile of the simulated vehicles against SIH.

Skipped unless SWARM_SITL_PX4 names the unpacked PX4 SITL directory (``.ci/run`` unpacks
../shared/sitl/px4/'s archive into a temporary one). Run them one at a time (four PX4
and the swarm's 13-14 processes fill two cores). Measured here (2 cores shared, load
8-11): the bridge kill 123-127 s, the profile 118 s: about 4 minutes in CI. The two 90 s
paper flights (178-208 s each) run only with SWARM_SITL_PX4_PAPER=1: with them the PX4
tests take over 10 minutes, and with the autopilot's positions the thinnest link's
margin on SIH is 0.1-0.2 m (one of five flights broke it by 0.13 m; README "Flying
PX4 SITL").
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from _procs import pid_of
from _sitl import (
    PX4_DIR,
    PX4_MARKS,
    Observer,
    SimulatorFault,
    assert_flight_ok,
    child_argv,
    no_process_left,
    run_up,
    stop_group,
    swarm_argv,
    wait_for,
    wait_for_start,
    yaw_errors_in_flight_deg,
)

from swarm.config import load_scenario

pytestmark = [*PX4_MARKS, pytest.mark.timeout(480)]
RUN_TIMEOUT_S = 420.0


def _px4_up(tmp_path: Path, source: str) -> None:
    run = tmp_path / "run"
    sc = load_scenario("paper")
    code, verdict = run_up(run, "paper", "--autopilot", "px4-sih", "--px4-dir", PX4_DIR,
                           "--position-source", source, "--duration", "90",
                           "--start-timeout", "120", timeout_s=RUN_TIMEOUT_S)
    try:
        assert_flight_ok(code, verdict, sc.collision.r_h_m)
        errs = yaw_errors_in_flight_deg(Path(verdict["mcap"]))
        assert errs and max(errs) <= math.degrees(sc.safety.yaw_tolerance_rad), max(errs)
        for agent in sc.ids:  # each PX4 ran in its own directory, its flight log kept
            assert list((run / "sitl" / agent / "log").glob("*/*.ulg")), agent
    finally:
        no_process_left(run)


#: the two 90 s paper flights: opt-in (module docstring)
needs_paper = pytest.mark.skipif(
    os.environ.get("SWARM_SITL_PX4_PAPER") != "1",
    reason="set SWARM_SITL_PX4_PAPER=1 for the two 90 s paper flights on PX4 SIH (3-3.5 "
           "minutes each; CI flies PX4 in the bridge-kill and profile tests)")


@needs_paper
def test_paper_on_px4_with_uwb_positions_holds_every_link(tmp_path: Path) -> None:
    _px4_up(tmp_path, "uwb")


@needs_paper
def test_paper_on_px4_with_autopilot_positions_holds_every_link(tmp_path: Path) -> None:
    _px4_up(tmp_path, "mavlink")


# ---------------------------------------------------------------- the bridge killed
def _modes_heard(port: int, stop: threading.Event, out: list[tuple[float, str, bool]]) -> None:
    """PX4's HEARTBEATs on the bridge's port (PX4 keeps sending there): what a restarted
    bridge would hear. The port is taken as soon as the killed bridge let it go (tried
    every 50 ms until ``stop``). (monotonic s, mode name, armed) per heartbeat."""
    from pymavlink import mavutil

    from bridges._mav import px4_mode_name

    conn = None
    while conn is None and not stop.is_set():
        try:
            conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250)
        except OSError:  # still the bridge's
            time.sleep(0.05)
    if conn is None:
        return
    try:
        while not stop.is_set():
            msg = conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if msg is not None and msg.get_srcComponent() == 1 and msg.autopilot == 12:
                out.append((time.monotonic(), px4_mode_name(msg.custom_mode),
                            bool(msg.base_mode & 128)))
    finally:
        conn.close()


def test_bridge_killed_mid_flight_px4_leaves_offboard_and_the_swarm_holds(
        tmp_path: Path) -> None:
    """SIGKILL uav2's bridge while tracking (UWB positions): PX4 loses its setpoint
    stream and leaves OFFBOARD for Hold by itself (COM_OF_LOSS_T, COM_OBL_RC_ACT), still
    armed, its true position at rest; uav2's agent holds with the reason, the agents
    sensing it hold too, no link breaks; swarm up lands the others, reports the dead
    bridge and leaves nothing running.

    Flown again, once, when a PX4 instance broke by itself before the start
    (:data:`_sitl.PX4_SENSORS_STOPPED`); a second fault fails the test."""
    try:
        _kill_the_bridge_in_flight(tmp_path / "try1")
    except SimulatorFault as fault:
        no_process_left(tmp_path / "try1" / "run")
        warnings.warn(f"flying again: {fault}", stacklevel=1)
        _kill_the_bridge_in_flight(tmp_path / "try2")


def _kill_the_bridge_in_flight(tmp: Path) -> None:
    from bridges.px4_sih import px4_ports

    tmp.mkdir()
    run = tmp / "run"
    console = tmp / "console.log"
    argv = swarm_argv("up", "paper", "--autopilot", "px4-sih", "--px4-dir", PX4_DIR,
                      "--position-source", "uwb", "--duration", "30", "--start-timeout",
                      "120", "--json", "--out", str(run))
    heard: list[tuple[float, str, bool]] = []
    stop = threading.Event()
    listener: threading.Thread | None = None
    obs = None
    with open(console, "wb") as err:
        up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, start_new_session=True)
    try:
        wait_for_start(up, console, RUN_TIMEOUT_S, run)
        bridge = child_argv(run, "bridge-uav2")
        assert bridge is not None
        obs = Observer(bridge[bridge.index("--connect") + 1], "paper")
        wait_for("every agent tracking", lambda: len(obs.status) == 4 and all(
            s.mode == "track" for s in obs.status.values()), 30)
        time.sleep(5.0)  # the leader under way
        instance = int(child_argv(run, "sitl-uav2")[2])  # px4 -i N -d ...
        pid = pid_of(bridge)
        assert pid is not None
        # listening before the kill: it takes the port the moment the bridge is gone
        listener = threading.Thread(target=_modes_heard, daemon=True,
                                    args=(px4_ports(instance)["bridge"], stop, heard))
        listener.start()
        time.sleep(1.0)  # pymavlink imported, the bind being retried
        t_kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        killed = time.monotonic()
        st = wait_for("uav2 holding for its bridge", lambda: (
            obs.status.get("uav2") if obs.status["uav2"].hold_reason == "own bridge gone"
            else None), 10)
        assert st.mode == "hold"
        for agent in ("uav3", "uav4"):  # they sense uav2: they hold with it
            wait_for(f"{agent} holding", lambda a=agent: obs.status[a].mode == "hold", 10)
        out, _ = up.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        stop.set()
        if listener is not None:
            listener.join(5)
        if obs is not None:
            obs.close()
        stop_group(up)
    try:
        verdict = json.loads([ln for ln in out.decode().splitlines() if ln.strip()][-1])
        assert verdict["exit_code"] == 1
        assert any(f.startswith("bridge-uav2 exited in flight") for f in verdict["failures"])
        assert verdict["links_held"] is True, verdict["min_margin_m"]  # holding broke nothing
        assert "uav2 was not landed" in console.read_text(errors="replace")
        # PX4 by itself: out of OFFBOARD into Hold within ~COM_OF_LOSS_T, still armed
        after = [(t - killed, mode, armed) for t, mode, armed in heard]
        held = [x for x in after if x[1] == "AUTO.LOITER" and x[2]]
        assert after and after[0][0] < 3.0, after[:10]  # the port was PX4's at once
        assert held and held[0][0] < 5.0, after[:10]
        assert "Failsafe activated" in (run / "logs" / "sitl-uav2.log").read_text()
        # and it holds there: its true position (the simulated tag from SIH's ground
        # truth) stays put from 4 s after the kill for 8 s. PX4's hold wanders with its
        # EKF's estimate: in a CI run (2026-12-24) 0.68 m end to end, 0.48 m from the
        # window's mean, and the copters that their agents held (zero velocity) wandered
        # 0.22-0.63 m too; a copter flying off on its own covers metres
        from logs._mcapio import open_recording
        from logs.report import load_flight

        with open_recording(verdict["mcap"]) as rec:
            fd = load_flight(rec)
        poses = fd.poses["uav2"]
        sel = ((poses.t_ns >= t_kill_ns + 4_000_000_000)
               & (poses.t_ns <= t_kill_ns + 12_000_000_000))
        pos = poses.values[sel]
        assert len(pos) > 100, len(pos)
        drift_m = float(np.hypot(*(pos[-1] - pos[0])))
        spread_m = float(np.hypot(*(pos - pos.mean(axis=0)).T).max())
        assert drift_m < 1.0 and spread_m < 1.0, (drift_m, spread_m)
    finally:
        no_process_left(run)


# ---------------------------------------------------------------- the PX4 profile
def _t50(t_s, vel, start_s: float, target: float) -> float:
    """Seconds from ``start_s`` until ``vel`` first reaches half of ``target``."""
    for t, v in zip(t_s, vel, strict=True):
        if t >= start_s and v >= 0.5 * target:
            return t - start_s
    return math.inf


def test_px4_profile_matches_sih(tmp_path: Path) -> None:
    """One PX4 (SIH, the instances' tuned velocity loop) flies steps of 0.5, 1 and 2 m/s
    and a ramp; swarm.sim.Px4SihProfile, fed the same setpoints, gives the same response
    within RMS 0.06 m/s, 0.35 m/s at worst and each step's half-rise time within 0.1 s."""
    from _px4fly import fly

    from bridges.px4_sih import Px4Sih
    from swarm.sim import Px4SihProfile, profile_response

    with Px4Sih().lease(1) as lease:
        got = fly(Path(PX4_DIR), tmp_path / "px4", instance=lease.instances[0])
    t, cmd, vel = (np.array(got[k]) for k in ("t_s", "cmd_mps", "vel_mps"))
    model = profile_response(Px4SihProfile(), t, cmd)
    err = model - vel
    rms = float(np.sqrt(np.mean(err ** 2)))
    first_order = profile_response(Px4SihProfile(delay_s=0.0), t, cmd) - vel
    summary = (f"rms {rms:.3f} max {np.abs(err).max():.3f} (first order without the dead "
               f"time: rms {np.sqrt(np.mean(first_order ** 2)):.3f})")
    assert rms <= 0.06 and np.abs(err).max() <= 0.35, summary
    for start, target in ((2.0, 0.5), (10.0, 1.0), (19.0, 2.0)):
        assert abs(_t50(t, model, start, target) - _t50(t, vel, start, target)) <= 0.1, (
            start, _t50(t, model, start, target), _t50(t, vel, start, target), summary)
