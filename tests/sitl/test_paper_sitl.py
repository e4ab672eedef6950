"""The paper's experiment on real ArduCopter firmware (issue "ArduCopter SITL"): four SITL
copters, 90 s, the verdict from the report of the recording.

- ``swarm up paper --autopilot arducopter-sitl`` with UWB positions (simulated Pozyx tags
  from SITL's ground truth) and with the autopilots' own GPS/EKF positions;
- ``paper-outdoor``: 10 mph wind with turbulence, GPS/EKF positions;
- four SITL instances started by hand with their homes facing north (heading 0°, the
  scenario's yaw 0 is east) and flown as external vehicles (``--mavlink``): the start
  gate waits for the turn, then every link holds.
"""

from __future__ import annotations

import math
import subprocess
from pathlib import Path

from _sitl import (
    BIN,
    SITL_MARKS,
    assert_flight_ok,
    free_instances,
    no_process_left,
    run_up,
    yaw_errors_in_flight_deg,
)

from bridges._mav import enu_to_geodetic
from swarm.config import load_scenario

pytestmark = SITL_MARKS


def _sitl_up(tmp_path: Path, scenario: str, *extra: str) -> None:
    run = tmp_path / "run"
    code, verdict = run_up(run, scenario, "--autopilot", "arducopter-sitl", "--sitl-binary", BIN,
                           "--duration", "90", *extra)
    try:
        assert_flight_ok(code, verdict, load_scenario(scenario).collision.r_h_m)
        tol = math.degrees(load_scenario(scenario).safety.yaw_tolerance_rad)
        errs = yaw_errors_in_flight_deg(Path(verdict["mcap"]))
        assert errs and max(errs) <= tol, max(errs, default=None)
    finally:
        no_process_left(run)


def test_paper_on_sitl_with_uwb_positions_holds_every_link(tmp_path: Path) -> None:
    _sitl_up(tmp_path, "paper", "--position-source", "uwb")


def test_paper_on_sitl_with_autopilot_positions_holds_every_link(tmp_path: Path) -> None:
    _sitl_up(tmp_path, "paper", "--position-source", "mavlink")


def test_paper_outdoor_on_sitl_in_10_mph_wind_holds_every_link(tmp_path: Path) -> None:
    _sitl_up(tmp_path, "paper-outdoor")


def test_external_sitl_facing_north_waits_for_the_turn_then_holds(tmp_path: Path) -> None:
    """The issue's first flight: homes at the start positions, heading 0 (north)."""
    sc = load_scenario("paper")
    origin = (sc.origin.lat_deg, sc.origin.lon_deg, sc.origin.alt_m)
    defaults = Path(BIN).with_name("copter.parm")
    procs: list[subprocess.Popen[bytes]] = []
    urls = []
    try:
        for k, (agent, inst) in enumerate(zip(sc.agents, free_instances(sc.n, 30), strict=True)):
            lat, lon, alt = enu_to_geodetic((*agent.start_pos_m, 0.0), origin)
            home = tmp_path / "sitl" / agent.id
            home.mkdir(parents=True)
            argv = [BIN, "--model", "+", "--speedup", "1", "-I", str(inst), "--sysid",
                    str(k + 1), "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0", "--wipe"]
            if defaults.is_file():
                argv += ["--defaults", str(defaults)]
            log = open(home / "sitl.log", "wb")  # noqa: SIM115 - closed with the process
            procs.append(subprocess.Popen(argv, cwd=home, stdout=log, stderr=subprocess.STDOUT,
                                          start_new_session=True))
            log.close()
            urls += ["--mavlink", f"{agent.id}=tcp:127.0.0.1:{5760 + 10 * inst}"]
        run = tmp_path / "run"
        code, verdict = run_up(run, "paper", *urls, "--position-source", "mavlink",
                               "--duration", "60")
        console = (tmp_path / "run.console.log").read_text(errors="replace")
        assert "waiting before start for" in console and "start gate open after" in console
        assert_flight_ok(code, verdict, sc.collision.r_h_m)
        no_process_left(run)
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    assert all(p.poll() is not None for p in procs)
