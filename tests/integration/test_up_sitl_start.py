"""``swarm up --autopilot arducopter-sitl`` when the SITL binary dies at boot: the start-up
fails naming the instance and its log, and nothing of the run is left running.

The "binary" here is a shell script that exits at once, standing in for a broken build
(no real SITL can be made to fail this way on purpose); tests/sitl/ flies the real one.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from _procs import live_processes

pytestmark = [pytest.mark.integration]


def test_a_sitl_that_dies_at_boot_fails_the_start_up(tmp_path: Path) -> None:
    broken = tmp_path / "arducopter"
    broken.write_text("#!/bin/sh\necho 'arducopter: cannot open eeprom.bin'\nexit 3\n")
    broken.chmod(0o755)
    run = tmp_path / "up"
    done = subprocess.run(
        [sys.executable, "-m", "swarm.cli", "up", "paper", "--autopilot", "arducopter-sitl",
         "--sitl-binary", str(broken), "--json", "--out", str(run)],
        capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 1, done.stderr[-2000:]
    verdict = json.loads(done.stdout.strip().splitlines()[-1])
    failure = next(f for f in verdict["failures"] if f.startswith("sitl-"))
    assert "did not listen on its SERIAL0 port before exiting (exited with code 3)" in failure
    assert "cannot open eeprom.bin" in failure  # the log's tail is quoted
    # each instance got its directory and parameter file before it was started
    assert sorted(p.name for p in (run / "sitl").iterdir()) == ["uav1", "uav2", "uav3", "uav4"]
    assert all((run / "sitl" / a / "swarm.parm").is_file() for a in ("uav1", "uav4"))
    left = [p.cmdline for p in live_processes() if str(run) in p.cmdline]
    assert not left, left
