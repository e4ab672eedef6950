"""Faults on real ArduCopter firmware (issue "ArduCopter SITL", point 4).

- A MAVLink bridge SIGKILLed mid-flight: ArduCopter's own GUID_TIMEOUT stops the copter
  (its true position, from the SITL's ground truth, comes to rest), its agent holds with
  the reason ``own bridge gone`` and the agents that sense it hold with it; no link
  breaks, and ``swarm up`` reports the dead bridge.
- MAVLink 2 signing: a SITL provisioned with the key (SETUP_SIGNING) takes off for the
  signed bridge and refuses an unsigned command on another of its links.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _procs import pid_of
from _sitl import (
    BIN,
    SITL_MARKS,
    Observer,
    child_argv,
    free_instances,
    no_process_left,
    stop_group,
    swarm_argv,
    wait_for,
    wait_for_start,
)

pytestmark = SITL_MARKS


def test_bridge_killed_mid_flight_the_copter_stops_and_the_swarm_holds(tmp_path: Path) -> None:
    run = tmp_path / "run"
    console = tmp_path / "console.log"
    argv = swarm_argv("up", "paper", "--autopilot", "arducopter-sitl", "--sitl-binary", BIN,
                      "--position-source", "uwb", "--duration", "40", "--json", "--out", str(run))
    with open(console, "wb") as err:
        up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, start_new_session=True)
    obs = None
    try:
        wait_for_start(up, console, 400)
        bridge = child_argv(run, "bridge-uav2")
        assert bridge is not None
        endpoint = bridge[bridge.index("--connect") + 1]
        obs = Observer(endpoint, "paper")
        wait_for("every agent tracking", lambda: len(obs.status) == 4 and all(
            s.mode == "track" for s in obs.status.values()), 30)
        time.sleep(8.0)  # the leader well under way
        pid = pid_of(bridge)
        assert pid is not None
        t_kill_ns = time.time_ns()
        os.kill(pid, signal.SIGKILL)
        st = wait_for("uav2 holding for its bridge", lambda: (
            obs.status.get("uav2") if obs.status.get("uav2") is not None
            and obs.status["uav2"].hold_reason == "own bridge gone" else None), 10)
        assert st.mode == "hold"
        # the agents that sense uav2 hold with it; the hold travels up to the leader
        for agent in ("uav3", "uav4"):
            wait_for(f"{agent} holding", lambda a=agent: obs.status[a].mode == "hold", 10)
        out, _ = up.communicate(timeout=300)
    finally:
        if obs is not None:
            obs.close()
        stop_group(up)
    import json

    verdict = json.loads([ln for ln in out.decode().splitlines() if ln.strip()][-1])
    assert verdict["exit_code"] == 1
    assert any(f.startswith("bridge-uav2 exited in flight") for f in verdict["failures"])
    assert verdict["links_held"] is True, verdict["min_margin_m"]  # holding broke nothing
    # ArduCopter's GUID_TIMEOUT (3 s) stopped it: its true position (the simulated tag
    # from SITL's ground truth) at rest from 5 s after the kill until the land control
    from logs._mcapio import open_recording
    from logs.report import load_flight

    with open_recording(verdict["mcap"]) as rec:
        fd = load_flight(rec)
    poses = fd.poses["uav2"]  # its agent lives on: its filtered tag positions, recorder clock
    sel = (poses.t_ns >= t_kill_ns + 5_000_000_000) & (poses.t_ns <= t_kill_ns + 12_000_000_000)
    p = poses.values[sel]
    assert len(p) > 100, len(p)
    drift_m = float(np.hypot(*(p[-1] - p[0])))
    assert drift_m < 0.5, drift_m
    no_process_left(run)


def test_signing_provisioned_sitl_flies_the_signed_bridge_and_refuses_unsigned(
        tmp_path: Path) -> None:
    from pymavlink import mavutil

    key = os.urandom(32)
    key_file = tmp_path / "signing.key"
    key_file.write_bytes(key)
    inst = free_instances(1, 60)[0]
    home = tmp_path / "sitl"
    home.mkdir()
    defaults = Path(BIN).with_name("copter.parm")
    sitl_argv = [BIN, "--model", "+", "--speedup", "1", "-I", str(inst), "--sysid", "1",
                 "--home", "37.2296,-80.4139,600,90", "--wipe"]
    if defaults.is_file():
        sitl_argv += ["--defaults", str(defaults)]
    with open(home / "sitl.log", "wb") as log:
        sitl = subprocess.Popen(sitl_argv, cwd=home, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
    procs: list[subprocess.Popen[bytes]] = [sitl]
    try:
        # the signed bridge on SERIAL0 (SITL opens SERIAL1/2 once SERIAL0 has a client); it
        # arms and takes off once the EKF has settled (~45 s)
        bridge_log = tmp_path / "bridge.log"
        with open(bridge_log, "wb") as log:
            bridge = subprocess.Popen(
                [sys.executable, "-m", "swarm.cli", "bridge", "mavlink", "--id", "uav1",
                 "--mavlink", f"tcp:127.0.0.1:{5760 + 10 * inst}", "--arm", "--takeoff", "3",
                 "--signing-key", str(key_file), "--no-multicast", "-v",
                 # no agent here: keep the bridge's own LAND failsafe out of the check
                 "--failsafe-timeout", "600"],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(bridge)
        # provision the key over SERIAL1 (as a GCS does once); from then on SITL signs what it
        # sends and refuses unsigned commands
        gcs = wait_for("SERIAL1",
                       lambda: _try_connect(mavutil, f"tcp:127.0.0.1:{5762 + 10 * inst}"),
                       60, 0.5)
        gcs.wait_heartbeat(timeout=30)
        gcs.mav.setup_signing_send(gcs.target_system, gcs.target_component, key,
                                   int((time.time() - 1420070400) * 1e5))
        time.sleep(1.0)
        # a signed observer on SERIAL2 (a signed link's requests are obeyed)
        serial2 = f"tcp:127.0.0.1:{5763 + 10 * inst}"
        watch = wait_for("SERIAL2", lambda: _try_connect(mavutil, serial2),
                      30, 0.5)
        watch.setup_signing(key, sign_outgoing=True)
        watch.wait_heartbeat(timeout=30)
        watch.mav.command_long_send(watch.target_system, 1,
                                    mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                    mavutil.mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2e5,
                                    0, 0, 0, 0, 0)

        def relative_alt_m() -> float | None:
            m = watch.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=1)
            return None if m is None else m.relative_alt / 1000.0

        def airborne() -> bool:
            alt = relative_alt_m()
            return alt is not None and alt > 2.5

        wait_for("the signed bridge's take-off", airborne, 180, 0.0)
        # an unsigned LAND (mode 9) on SERIAL1: no COMMAND_ACK, the copter stays up
        for _ in range(3):
            gcs.mav.command_long_send(gcs.target_system, 1, mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                                      0, 1, 9, 0, 0, 0, 0, 0)
        end = time.monotonic() + 4.0
        while time.monotonic() < end:
            m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
            assert m is None or m.command != mavutil.mavlink.MAV_CMD_DO_SET_MODE, "unsigned ACKed"
            hb = watch.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.get_srcComponent() == 1:
                assert hb.custom_mode != 9, "an unsigned LAND was obeyed"
        alt = relative_alt_m()
        assert alt is not None and alt > 2.5 and not math.isnan(alt)
        watch.close()
        gcs.close()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM if p is sitl else signal.SIGINT)
        for p in procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    out = bridge_log.read_text(errors="replace")
    assert "Traceback" not in out, out[-3000:]


def _try_connect(mavutil, url: str):
    try:
        return mavutil.mavlink_connection(url, source_system=250, autoreconnect=False)
    except OSError:
        return None


def test_agent_killed_and_restarted_mid_flight_the_swarm_holds(tmp_path: Path) -> None:
    """SIGKILL uav2's agent in flight and start it again with the same command line: its
    bridge zeroes the velocity at once (and lands the copter if no agent speaks for its
    failsafe time), the agents that sense uav2 hold naming it, the restarted agent comes
    back idle (a new process waits for a start) and its watchers keep holding; no link
    breaks."""
    run = tmp_path / "run"
    console = tmp_path / "console.log"
    argv = swarm_argv("up", "paper", "--autopilot", "arducopter-sitl", "--sitl-binary", BIN,
                      "--position-source", "mavlink", "--duration", "40", "--json",
                      "--out", str(run))
    with open(console, "wb") as err:
        up = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err, start_new_session=True)
    obs = None
    again: subprocess.Popen[bytes] | None = None
    try:
        wait_for_start(up, console, 400)
        agent = child_argv(run, "agent-uav2")
        assert agent is not None
        obs = Observer(agent[agent.index("--connect") + 1], "paper")
        wait_for("every agent tracking", lambda: len(obs.status) == 4 and all(
            s.mode == "track" for s in obs.status.values()), 30)
        time.sleep(6.0)
        pid = pid_of(agent)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        # uav3 is sensed by uav2: it holds while uav2 is silent, and uav4 holds with it
        for who in ("uav3", "uav4"):
            wait_for(f"{who} holding", lambda w=who: obs.status[w].mode == "hold", 10)
        assert "uav2" in obs.status["uav3"].hold_reason
        with open(tmp_path / "agent-uav2.again.log", "wb") as log:
            again = subprocess.Popen(agent, stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True)
        t_again_ns = time.time_ns()
        wait_for("the restarted uav2 reporting", lambda: obs.status["uav2"].t_ns > t_again_ns, 30)
        wait_for("the restarted uav2 idle", lambda: obs.status["uav2"].mode == "idle", 10)
        time.sleep(2.0)
        assert obs.status["uav3"].mode == "hold" and "uav2" in obs.status["uav3"].hold_reason
        out, _ = up.communicate(timeout=300)
    finally:
        if obs is not None:
            obs.close()
        if again is not None:
            stop_group(again, timeout_s=15.0)
        stop_group(up)
    import json

    verdict = json.loads([ln for ln in out.decode().splitlines() if ln.strip()][-1])
    assert verdict["links_held"] is True, verdict["min_margin_m"]  # holding broke nothing
    assert any("agent-uav2" in f for f in verdict["failures"]), verdict["failures"]
    no_process_left(run)
