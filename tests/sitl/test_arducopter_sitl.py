"""Opt-in: the MAVLink bridge against a real ArduCopter SITL (skipped unless
SWARM_SITL_ARDUCOPTER names the ``arducopter`` SITL binary).

From ArduPilot's SITL documentation: ``arducopter --model + --speedup 1 --instance N
--home LAT,LON,ALT,HDG --defaults copter.parm``; instance N serves MAVLink on TCP
5760 + 10*N (one client per port). ``SWARM_SITL_DEFAULTS`` may name the defaults file
(``Tools/autotest/default_params/copter.parm`` in an ArduPilot checkout). The EKF needs
~45 s for a position estimate, so this test is slow.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

BIN = os.environ.get("SWARM_SITL_ARDUCOPTER", "")
pytestmark = [
    pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(900),
    pytest.mark.skipif(not BIN or (not shutil.which(BIN) and not Path(BIN).is_file()),
                       reason="set SWARM_SITL_ARDUCOPTER to an ArduCopter SITL binary"),
]


def test_sitl_takeoff_and_velocity_leg(tmp_path: Path, zenoh_endpoint: str) -> None:
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
    from _mavproc import Proc, StateWatch, procs

    from swarm.bus import Bus, BusOptions
    from swarm.config import load_scenario
    from swarm.keys import agent_key, alive_key
    from swarm.messages import VehicleState, VelocityCmd

    sc = load_scenario("paper")
    from _sitl import free_instances

    instance = free_instances(1, 20)[0]  # clear of swarm up's leased instances (0-19)
    home = f"{sc.origin.lat_deg},{sc.origin.lon_deg},{sc.origin.alt_m},0"
    args = [BIN, "--model", "+", "--speedup", "1", "--instance", str(instance), "--home", home]
    # ArduPilot's autotest defaults (copter.parm beside the binary, or SWARM_SITL_DEFAULTS):
    # without them the SITL refuses to arm ("Check frame class and type")
    from bridges.sitl import resolve_defaults

    defaults = resolve_defaults(Path(BIN), os.environ.get("SWARM_SITL_DEFAULTS"))
    if defaults is not None:
        args += ["--defaults", str(defaults)]
    log = open(tmp_path / "sitl.log", "wb")  # noqa: SIM115
    sitl = subprocess.Popen(args, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    watch = StateWatch()
    try:
        with procs() as ps, Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
            bus.subscribe(agent_key("paper", "uav1", "state"), VehicleState, watch)
            bus.liveliness_token(alive_key("paper", "uav1"))
            ps.append(Proc(tmp_path, "bridge", "bridges.mavlink", "--id", "uav1", "--mavlink",
                           f"tcp:127.0.0.1:{5760 + 10 * instance}", "--arm", "--takeoff", "5",
                           "--heartbeat-timeout", "60", "--ekf-timeout", "180",
                           "--connect", zenoh_endpoint))
            st = watch.wait(lambda m: m.armed and m.mode == "GUIDED" and m.local_pos_m
                            is not None and m.local_pos_m[2] > 4.5, 240, "SITL take-off")
            x0 = st.local_pos_m[0]
            pub = bus.publisher(agent_key("paper", "uav1", "cmd"), reliable=True)
            end = time.monotonic() + 5.0
            seq = 0
            while time.monotonic() < end:  # 1 m/s east for 5 s, at the agent's 20 Hz
                seq += 1
                pub.put(VelocityCmd(agent="uav1", t_ns=time.time_ns(), seq=seq,
                                    vel_mps=(1.0, 0.0, 0.0), yaw_rate_radps=0.0, mode="track",
                                    reason="", src_t_ns=time.time_ns()))
                time.sleep(0.05)
            st = watch.latest()
            assert st.local_pos_m[0] - x0 > 2.5
            assert st.yaw_rad is not None and abs(st.yaw_rad) < 0.2  # the held yaw
            watch.wait(lambda m: m.mode == "LAND", 10, "failsafe LAND")
    finally:
        sitl.terminate()
        try:
            sitl.wait(10)
        except subprocess.TimeoutExpired:
            sitl.kill()
            sitl.wait(5)
        log.close()
