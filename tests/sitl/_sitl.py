"""Shared pieces of the SITL tests: the binary, ``swarm up`` runs and their checks.

The SITL tests fly the real ArduCopter firmware (``SWARM_SITL_ARDUCOPTER`` names the
binary; ``.ci/run`` points it at ``../shared/sitl/arducopter/arducopter``) and PX4 with
SIH (``SWARM_SITL_PX4``: the unpacked archive of ``../shared/sitl/px4/``). Every process
a test starts is stopped by it; :func:`no_process_left` checks, through /proc, that no
``arducopter`` or ``swarm`` process of the run is left (their cwd or argv name the run
directory).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from _procs import live_processes, run_endpoints, wait_none_left

BIN = os.environ.get("SWARM_SITL_ARDUCOPTER", "")
needs_sitl = pytest.mark.skipif(
    not (BIN and os.access(BIN, os.X_OK)),
    reason="set SWARM_SITL_ARDUCOPTER to an ArduCopter SITL binary (ArduPilot's "
           "./waf configure --board sitl && ./waf copter)")
SITL_MARKS = [pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow, needs_sitl,
              pytest.mark.timeout(900)]  # boot, EKF, take-off, 90 s, landing, report
#: PX4 v1.15.2 SITL with SIH, unpacked (bin/px4 and etc/): .ci/run unpacks the archive of
#: ../shared/sitl/px4/ into a temporary directory and sets the variable
PX4_DIR = os.environ.get("SWARM_SITL_PX4", "")
needs_px4 = pytest.mark.skipif(
    not (PX4_DIR and os.access(os.path.join(PX4_DIR, "bin", "px4"), os.X_OK)),
    reason="set SWARM_SITL_PX4 to an unpacked PX4 SITL SIH build (bin/px4 and etc/: "
           "tar xzf ../shared/sitl/px4/px4_sitl_sih-v1.15.2-linux-x86_64.tar.gz -C DIR)")
PX4_MARKS = [pytest.mark.sitl, pytest.mark.integration, pytest.mark.slow, needs_px4,
             pytest.mark.timeout(900)]
#: keys whose messages may not be lost (reliable, blocking congestion control)
MUST_NOT_LOSE = ("cmd", "pose", "uwb", "ctl")


def swarm_argv(*words: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *words]


def run_up(out_dir: Path, *args: str, timeout_s: float = 600.0) -> tuple[int, dict[str, Any]]:
    """``swarm up ... --json --out out_dir``: exit code and the JSON verdict line."""
    argv = swarm_argv("up", *args, "--json", "--out", str(out_dir))
    log = out_dir.parent / f"{out_dir.name}.console.log"
    with open(log, "wb") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=err,
                                start_new_session=True)
        try:
            out, _ = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 2)
            try:
                out, _ = proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, 9)
                out, _ = proc.communicate()
            pytest.fail(f"swarm up did not finish within {timeout_s:.0f} s; {log}:\n"
                        + log.read_text(errors="replace")[-3000:])
    lines = [ln for ln in out.decode(errors="replace").splitlines() if ln.strip()]
    try:
        verdict = json.loads(lines[-1])
    except (IndexError, ValueError):
        pytest.fail(f"swarm up printed no JSON verdict (exit {proc.returncode}); {log}:\n"
                    + log.read_text(errors="replace")[-3000:])
    return proc.returncode, verdict


def no_process_left(run_dir: Path, timeout_s: float = 10.0) -> None:
    """No arducopter, px4 or swarm process of the run (``run_dir`` in its cwd or argv, or
    the run's bus endpoint in its argv) is left (bounded wait)."""
    run = str(run_dir)
    marks = run_endpoints(run_dir)

    def left() -> list[tuple[int, str]]:
        return [(p.pid, p.cmdline) for p in live_processes()
                if any(word in p.cmdline for word in ("arducopter", "bin/px4", "swarm.cli"))
                and (run in p.cwd or run in p.cmdline or marks.intersection(p.argv))]

    wait_none_left(left, f"processes of {run}", timeout_s=timeout_s, poll_s=0.2)


def assert_flight_ok(code: int, verdict: dict[str, Any], scenario_r_h_m: float = 0.6) -> None:
    """Exit 0, links held, min distance >= r_h, nothing lost on the must-not-lose keys."""
    report = verdict.get("verdict") or {}
    summary = {k: verdict.get(k) for k in ("exit_code", "links_held", "min_margin_m",
                                           "failures")}
    assert code == 0 and verdict["links_held"] is True, summary
    assert report["min_distance_m"] >= scenario_r_h_m, report["min_distance_m"]
    lost = {k: v["lost"] for k, v in report["loss"].items()
            if k.rsplit("/", 1)[-1] in MUST_NOT_LOSE and v["lost"]}
    assert not lost, lost


def yaw_errors_in_flight_deg(mcap: Path) -> list[float]:
    """|yaw − the scenario's| (deg) of every yaw sample in each agent's flight window
    (``FlightData.yaw``: the vehicle's state, else the agent's status)."""
    import math

    from logs._mcapio import open_recording
    from logs.report import load_flight

    with open_recording(mcap) as rec:
        fd = load_flight(rec)
    out = []
    for agent in fd.ids:
        want = fd.scenario.agents[fd.scenario.agent_index(agent)].yaw_rad
        lo, hi = fd.flight_window_ns(agent)
        t, yaw = fd.yaw[agent]
        for tt, y in zip(t.tolist(), yaw.tolist(), strict=True):
            if lo <= tt <= hi:
                out.append(abs(math.degrees(math.remainder(y - want, math.tau))))
    return out


def free_instances(n: int, first: int) -> list[int]:
    """n SITL instance numbers >= first whose TCP ports (5760/5762/5763 + 10 N) and
    simulator port (5501 + 10 N) are free now."""
    out: list[int] = []
    for inst in range(first, first + 200):
        ok = True
        for port in (5760 + 10 * inst, 5762 + 10 * inst, 5763 + 10 * inst, 5501 + 10 * inst):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    ok = False
        if ok:
            out.append(inst)
            if len(out) == n:
                return out
    raise AssertionError(f"no {n} free SITL instance numbers from {first}")


def stop_group(proc: subprocess.Popen[bytes], *, sig: int = signal.SIGINT,
               timeout_s: float = 200.0) -> None:
    """Stop a process started with start_new_session: ``sig`` to its group, SIGKILL after
    ``timeout_s``; its output pipes are drained."""
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, sig)
    try:
        proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()


def wait_for(what: str, cond: Any, timeout_s: float, step_s: float = 0.2) -> Any:
    """Poll ``cond()`` every ``step_s`` until it is truthy (returned), failing the test
    after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = cond()
        if got:
            return got
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(step_s)


#: PX4 v1.15.2 SITL's own fault (CI, 2026-12-24, and here; README "Flying PX4 SITL", one
#: CPU per instance): every interval-scheduled work item (the simulated baro, compass,
#: GPS and battery among them) stopped the moment it armed, while its other work went
#: on, and PX4 failed safe on the ground. Not the swarm's doing.
PX4_SENSORS_STOPPED = "Preflight Fail: No valid data from Baro"


class SimulatorFault(Exception):
    """The simulated autopilot broke by itself (not the swarm): the flight may be flown
    again, once."""


def simulator_fault(run: Path) -> str | None:
    """Which SITL instance of the run in ``run`` shows a known fault of its own, or None."""
    for log in sorted((run / "logs").glob("sitl-*.log")):
        text = log.read_text(errors="replace")
        armed = text.find("Armed by external command")
        if armed >= 0 and PX4_SENSORS_STOPPED in text[armed:]:
            return f"{log}: PX4's simulated sensors stopped after it armed"
    return None


def wait_for_start(up: subprocess.Popen[bytes], console: Path, timeout_s: float,
                   run: Path | None = None) -> None:
    """Wait until the launcher ``up`` (its stderr in ``console``) has sent ``start``.

    Fails the test, quoting the console, at once when ``up`` exits first (a vehicle that
    did not take off ends the run long before ``timeout_s``), or after ``timeout_s``.
    SimulatorFault instead when ``up`` exited and a SITL instance of ``run`` shows a
    fault of its own (:func:`simulator_fault`)."""
    deadline = time.monotonic() + timeout_s
    while "sent start" not in (text := console.read_text(errors="replace")):
        why = (f"swarm up exited ({up.returncode})" if up.poll() is not None
               else f"timed out after {timeout_s:.0f} s" if time.monotonic() > deadline
               else None)
        if why is not None:
            fault = simulator_fault(run) if run is not None and up.poll() is not None else None
            if fault is not None:
                raise SimulatorFault(f"{fault} ({why} before it sent start)")
            pytest.fail(f"{why} before it sent start; {console}:\n{text[-3000:]}")
        time.sleep(1.0)


def child_argv(run: Path, name: str) -> list[str] | None:
    """The argv ``swarm up`` started child ``name`` with (its log's first line)."""
    log = run / "logs" / f"{name}.log"
    if not log.is_file():
        return None
    first = log.read_text(errors="replace").split("\n", 1)[0]
    return first[2:].split() if first.startswith("$ ") else None


class Observer:
    """A zenoh session of the test's own on the run's bus: the agents' statuses."""

    def __init__(self, endpoint: str, swarm: str) -> None:
        from swarm import keys
        from swarm.bus import Bus, BusOptions
        from swarm.messages import AgentStatus

        self.bus = Bus.open(BusOptions(mode="peer", connect=(endpoint,), multicast=False))
        self.status: dict[str, AgentStatus] = {}
        self.bus.subscribe(keys.kind_glob(swarm, "status"), AgentStatus,
                           lambda _k, m: self.status.__setitem__(m.agent, m))

    def close(self) -> None:
        self.bus.close()
