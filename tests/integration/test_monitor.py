"""``swarm monitor`` against a real running swarm (``swarm up`` in the background):
``--once --json`` for scripts, and the live view in a 100x30 terminal driven under tmux."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
IDS = ["uav1", "uav2", "uav3", "uav4"]


def _swarm(*words: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *words]


class _Run:
    def __init__(self, proc: subprocess.Popen[str], endpoint: str, log: Path) -> None:
        self.proc, self.endpoint, self.log = proc, endpoint, log


@pytest.fixture(scope="module")
def flying_swarm(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Run]:
    """The paper swarm flying (started, 60 s of scenario), stopped with SIGINT at the end."""
    out_dir = tmp_path_factory.mktemp("monitor-run")
    log = out_dir / "up.log"
    with open(log, "w") as log_file:
        proc = subprocess.Popen(
            _swarm("up", "--duration", "60", "--no-record", "--out", str(out_dir / "run")),
            cwd=ROOT, stdout=log_file, stderr=subprocess.STDOUT, text=True,
            start_new_session=True)
    try:
        deadline = time.monotonic() + 90
        endpoint = None
        while True:
            text = log.read_text()
            if endpoint is None and (m := re.search(r"bus (tcp/127\.0\.0\.1:\d+)", text)):
                endpoint = m.group(1)
            if "sent start" in text and endpoint is not None:
                break
            if proc.poll() is not None:
                pytest.fail(f"swarm up exited ({proc.returncode}) before flying:\n{text}")
            if time.monotonic() > deadline:
                pytest.fail(f"swarm up not flying within 90 s:\n{text}")
            time.sleep(0.1)  # polling a log file for a condition, bounded above
        yield _Run(proc, endpoint, log)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)


@pytest.mark.timeout(120)
def test_once_json_shows_four_agents_and_three_links_with_margins(flying_swarm: _Run) -> None:
    done = subprocess.run(
        _swarm("monitor", "--scenario", "paper", "--once", "--json", "--wait", "2",
               "--connect", flying_swarm.endpoint),
        cwd=ROOT, check=False, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    snap = json.loads(done.stdout.strip().splitlines()[-1])
    assert [a["agent"] for a in snap["agents"]] == IDS
    for agent in snap["agents"]:
        assert agent["mode"] == "track", agent
        assert agent["armed"] is True
        assert agent["rates_hz"]["pose"] > 10  # 50 Hz UWB -> one pose per sample
        assert agent["alive"] is True
    links = [(lk["source"], lk["target"]) for lk in snap["links"]]
    assert links == [("uav1", "uav2"), ("uav2", "uav3"), ("uav3", "uav4")]
    for lk in snap["links"]:
        assert lk["reported"] and len(lk["margins_m"]) == 4
        assert lk["inside_sector"] is True and lk["min_margin_m"] > 0
    assert snap["min_margin_m"] == min(lk["min_margin_m"] for lk in snap["links"])


def _tmux(sock: str, *args: str) -> str:
    done = subprocess.run(["tmux", "-L", sock, *args], check=False, capture_output=True, text=True,
                          timeout=10)
    if done.returncode != 0:
        raise AssertionError(f"tmux {' '.join(args)}: {done.stderr}")
    return done.stdout


def _wait_screen(sock: str, predicate: object, what: str, timeout_s: float = 15.0) -> str:
    deadline = time.monotonic() + timeout_s
    screen = ""
    while time.monotonic() < deadline:
        screen = _tmux(sock, "capture-pane", "-p", "-t", "mon")
        if predicate(screen):  # type: ignore[operator]
            return screen
        time.sleep(0.1)  # polling the pane for a condition, bounded above
    raise AssertionError(f"screen never showed {what}:\n{screen}")


@pytest.mark.timeout(120)
def test_live_view_renders_in_100x30_under_tmux_and_keys_publish_controls(
        flying_swarm: _Run) -> None:
    if shutil.which("tmux") is None:
        pytest.skip("tmux is not installed (apt-get install -y tmux) - cannot drive the live view")
    sock = f"fovswarm-test-{os.getpid()}"
    cmd = " ".join(_swarm("monitor", "--scenario", "paper", "--connect", flying_swarm.endpoint))
    _tmux(sock, "new-session", "-d", "-s", "mon", "-x", "100", "-y", "30", cmd)
    try:
        size = _tmux(sock, "display-message", "-p", "-t", "mon", "#{pane_width}x#{pane_height}")
        assert size.strip() == "100x30"
        screen = _wait_screen(
            sock, lambda s: all(a in s for a in IDS) and "uav3>uav4" in s and "track" in s,
            "four tracking agents and the links")
        lines = screen.rstrip("\n").split("\n")
        assert len(lines) <= 30 and max(len(line) for line in lines) <= 100
        assert "links 3/3 inside" in screen and "keys: h hold" in screen
        # h: hold all -> the agents report hold (ctl hold) on the same screen.
        _tmux(sock, "send-keys", "-t", "mon", "h")
        _wait_screen(sock, lambda s: "sent hold" in s and s.count("ctl hold") >= 4,
                     "every agent holding after 'h'")
        _tmux(sock, "send-keys", "-t", "mon", "r")
        _wait_screen(sock, lambda s: "sent resume" in s and s.count("track") >= 4,
                     "every agent tracking again after 'r'")
        # e asks first; n cancels and nothing is sent.
        _tmux(sock, "send-keys", "-t", "mon", "e")
        _wait_screen(sock, lambda s: "EMERGENCY STOP all agents? y/n" in s, "the e-stop prompt")
        _tmux(sock, "send-keys", "-t", "mon", "n")
        screen = _wait_screen(sock, lambda s: "emergency stop cancelled" in s, "the cancel")
        assert "estop" not in screen
        _tmux(sock, "send-keys", "-t", "mon", "q")
        deadline = time.monotonic() + 10
        while "mon" in subprocess.run(["tmux", "-L", sock, "ls"], check=False, capture_output=True,
                                      text=True).stdout:
            assert time.monotonic() < deadline, "monitor did not quit on 'q'"
            time.sleep(0.1)
    finally:
        subprocess.run(["tmux", "-L", sock, "kill-server"], check=False, capture_output=True,
                       timeout=10)
