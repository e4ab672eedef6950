"""Opt-in: ``swarm up --autopilot arducopter-sitl`` on four real ArduCopter SITL copters
(skipped unless SWARM_SITL_ARDUCOPTER names the ``arducopter`` SITL binary).

Each flight boots four SITL instances (~45 s until their EKF lets them arm), so each test
flies only a few seconds after ``start``. Run them one at a time: four SITL and the
swarm's 13 processes fill two cores. What is checked is the back-end (homes, instances,
take-off, landing, shutdown), not whether the links hold.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _procs import live_processes

BIN = os.environ.get("SWARM_SITL_ARDUCOPTER", "")
pytestmark = [
    pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow, pytest.mark.timeout(900),
    pytest.mark.skipif(not BIN or (not shutil.which(BIN) and not Path(BIN).is_file()),
                       reason="set SWARM_SITL_ARDUCOPTER to an ArduCopter SITL binary"),
]
#: bound for a whole run: boot and EKF (~45 s), take-off, the flight, landing, report
RUN_TIMEOUT_S = 420.0


def _run_processes(run_dir: Path) -> list[tuple[int, str]]:
    """(pid, command line) of every live process whose command line names ``run_dir``:
    the SITL (their --defaults file is in it), the agents, bridges, tags and recorder."""
    needle = str(run_dir)
    return [(p.pid, p.cmdline) for p in live_processes() if needle in p.cmdline]


@contextlib.contextmanager
def _launcher(run_dir: Path, *args: str):
    """``swarm up`` as a child in its own session; on the way out (also on a failed
    assertion) it and whatever it left of this run are stopped."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    out = open(run_dir.parent / f"{run_dir.name}.out", "wb")  # noqa: SIM115
    err = open(run_dir.parent / f"{run_dir.name}.err", "wb")  # noqa: SIM115
    argv = [sys.executable, "-m", "swarm.cli", "up", *args, "--autopilot", "arducopter-sitl",
            "--sitl-binary", BIN, "--json", "--out", str(run_dir)]
    proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for pid, _cmd in _run_processes(run_dir):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        out.close()
        err.close()


def _verdict(run_dir: Path) -> dict:
    lines = (run_dir.parent / f"{run_dir.name}.out").read_text().splitlines()
    return json.loads(lines[-1])


def _wait_text(path: Path, text: str, proc: subprocess.Popen, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while text not in path.read_text(errors="replace"):
        assert proc.poll() is None, f"swarm up exited ({proc.returncode}) before {text!r}"
        assert time.monotonic() < deadline, f"no {text!r} in {path} within {timeout_s:.0f} s"
        time.sleep(0.2)


def _states(mcap_path: Path) -> dict[str, list[dict]]:
    from mcap.reader import make_reader

    out: dict[str, list[dict]] = {}
    with open(mcap_path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if channel.topic.endswith("/state"):
                state = json.loads(message.data)
                out.setdefault(state["agent"], []).append(state)
    return out


def _no_process_left(run_dir: Path) -> None:
    # children are reaped by the launcher before it exits: nothing may be left at all
    left = _run_processes(run_dir)
    assert not left, f"processes of the run left behind: {left}"


def test_four_sitl_copters_take_off_and_land(tmp_path: Path) -> None:
    from swarm.config import load_scenario

    run = tmp_path / "up"
    with _launcher(run, "paper", "--duration", "5") as proc:
        rc = proc.wait(RUN_TIMEOUT_S)
    verdict = _verdict(run)
    assert verdict["failures"] == [], verdict["failures"]
    assert rc in (0, 1) and verdict["exit_code"] == rc and not verdict["interrupted"]
    _no_process_left(run)
    sc = load_scenario("paper")
    states = _states(run / "run.mcap")
    assert sorted(states) == list(sc.ids)
    for agent in sc.agents:
        seq = states[agent.id]
        # armed on the ground: the EKF has its position (before its GPS fix the bridge
        # maps GLOBAL_POSITION_INT's 0, 0 through the origin)
        first = next(s for s in seq if s["armed"] and s["scenario_pos_m"] is not None
                     and s["yaw_rad"] is not None)
        # home at the UAV's start position, facing its scenario yaw (east: compass 90)
        assert math.dist(first["scenario_pos_m"][:2], agent.start_pos_m) < 1.0, first
        assert abs(first["yaw_rad"] - agent.yaw_rad) < math.radians(5), first
        assert max(s["local_pos_m"][2] for s in seq if s["local_pos_m"]) > 0.8 * sc.altitude_m
        last = seq[-1]
        assert not last["armed"] or last["local_pos_m"][2] < 0.3, last  # landed
        workdir = run / "sitl" / agent.id
        assert (workdir / "swarm.parm").read_text().count("SIM_WIND_") == 5
        assert (workdir / "eeprom.bin").is_file() and list((workdir / "logs").glob("*.BIN"))


def test_ctrl_c_mid_flight_lands_and_leaves_no_process(tmp_path: Path) -> None:
    run = tmp_path / "up"
    with _launcher(run, "paper", "--duration", "60", "--sitl-heading", "0") as proc:
        _wait_text(run.parent / "up.err", "sent start", proc, RUN_TIMEOUT_S)
        time.sleep(2.0)  # mid-flight: tracking, not just started
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(180)
    assert rc == 130
    verdict = _verdict(run)
    assert verdict["interrupted"] is True
    _no_process_left(run)
    states = _states(run / "run.mcap")  # a valid recording, to the end
    for seq in states.values():
        first = next(s for s in seq if s["armed"] and s["yaw_rad"] is not None)
        # --sitl-heading 0: every copter booted facing north (ENU yaw +90 deg)
        assert abs(first["yaw_rad"] - math.pi / 2) < math.radians(5), first


def test_a_failed_start_up_leaves_no_process(tmp_path: Path) -> None:
    run = tmp_path / "up"
    # the SITL are started and listening; the agents cannot be up within 0.1 s
    with _launcher(run, "paper", "--start-timeout", "0.1") as proc:
        rc = proc.wait(120)
    assert rc == 1
    verdict = _verdict(run)
    assert any("within 0 s" in f for f in verdict["failures"]), verdict["failures"]
    assert len(list((run / "sitl").iterdir())) == 4
    assert all(p.read_text().count("Waiting for connection") == 1
               for p in (run / "logs").glob("sitl-uav*.log"))
    _no_process_left(run)
