"""tests/_procs.py, the /proc walk behind the integration and SITL tests' leftover
checks: real child processes (a ``sleep``), stopped by the test."""

from __future__ import annotations

import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from _procs import live_processes, logged_argvs, pid_of, run_endpoints, wait_none_left


def _sleeper(cwd: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(["sleep", "30"], cwd=cwd)


def test_a_live_child_is_found_with_its_argv_and_cwd_and_a_zombie_is_not(tmp_path: Path):
    proc = _sleeper(tmp_path)
    try:
        found = [p for p in live_processes() if p.pid == proc.pid]
        assert found and found[0].argv == ("sleep", "30") and found[0].cwd == str(tmp_path)
        assert found[0].cmdline == "sleep 30"
        assert pid_of(["sleep", "30"]) is not None
        os.kill(proc.pid, signal.SIGKILL)
        deadline = time.monotonic() + 5.0
        while any(p.pid == proc.pid for p in live_processes()):  # dead, not yet reaped
            assert time.monotonic() < deadline, "a killed child still counts as live"
            time.sleep(0.05)
        assert Path(f"/proc/{proc.pid}").exists()  # it is a zombie until the wait below
    finally:
        proc.kill()
        proc.wait(timeout=5)


def test_wait_none_left_fails_naming_what_is_left_and_returns_once_it_is_gone(tmp_path):
    proc = _sleeper(tmp_path)
    try:
        def left() -> list[int]:
            return [p.pid for p in live_processes() if p.cwd == str(tmp_path)]

        with pytest.raises(pytest.fail.Exception, match=rf"sleepers left behind: \[{proc.pid}\]"):
            wait_none_left(left, "sleepers", timeout_s=0.3)
        proc.terminate()
        proc.wait(timeout=5)
        wait_none_left(left, "sleepers", timeout_s=5.0)
    finally:
        proc.kill()
        proc.wait(timeout=5)


def test_endpoints_come_from_the_argv_line_each_log_starts_with(tmp_path: Path):
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "agent-uav1.log").write_text(
        "$ python -m swarm.cli agent --id uav1 --connect tcp/127.0.0.1:4100 --no-multicast\nhi\n")
    (logs / "recorder.log").write_text("$ python -m swarm.cli record --connect\n")  # no value
    (logs / "odd.log").write_text("no argv line here\n--connect tcp/127.0.0.1:9\n")
    assert len(logged_argvs(tmp_path)) == 2
    assert run_endpoints(tmp_path) == {"tcp/127.0.0.1:4100"}
