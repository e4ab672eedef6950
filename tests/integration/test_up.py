"""``swarm up`` end to end: real processes, real zenoh on 127.0.0.1, real MAVLink over
loopback UDP, a real MCAP read back.

The verdict is checked from the MCAP (through the report and through the MCAP reader),
never from what the launcher remembers; every process the run started must be gone.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from _procs import logged_argvs
from _swarm import no_children_left

pytestmark = [pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]


def _swarm(*words: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *words]


def _mcap_summary(path: Path) -> dict[str, object]:
    """Read the MCAP back with the logs package's reader: topics, counts, statuses."""
    from mcap.reader import make_reader

    from swarm import keys, messages
    from swarm.messages import AgentStatus

    topics: dict[str, int] = {}
    broken: set[tuple[str, str]] = set()
    low = float("inf")
    n_status = 0
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
            if schema is None:
                continue  # the recorder's raw channel for invalid samples
            try:
                parts = keys.parse_key(channel.topic)
            except ValueError:
                continue
            if parts.kind != "status":
                continue
            status = messages.decode(AgentStatus, message.data)
            if status.mode != "track":
                continue
            n_status += 1
            for link in status.links:
                low = min(low, *link.margins_m)
                if not link.inside_sector:
                    broken.add((status.agent, link.target))
    return {"topics": topics, "broken": broken, "min_margin_m": low, "track_status": n_status}


def _run_up(out_dir: Path, *args: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    proc = subprocess.Popen(_swarm("up", *args, "--out", str(out_dir), "--json"), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@pytest.mark.timeout(150)
def test_swarm_up_flies_the_paper_scenario_and_the_mcap_says_links_held(tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    done = _run_up(out_dir, "--duration", "20", "--speed", "2", timeout_s=130)
    try:
        assert done.returncode == 0, f"stdout:\n{done.stdout}\nstderr:\n{done.stderr[-4000:]}"
        last = json.loads(done.stdout.strip().splitlines()[-1])
        assert last["links_held"] is True and last["min_margin_m"] > 0
        mcap_path = out_dir / "run.mcap"
        assert Path(last["mcap"]) == mcap_path and mcap_path.is_file()
        # The verdict again, straight from the recording.
        summary = _mcap_summary(mcap_path)
        topics = summary["topics"]
        assert isinstance(topics, dict)
        for agent in ("uav1", "uav2", "uav3", "uav4"):
            for kind in ("uwb", "pose", "cmd", "state", "status"):
                assert topics.get(f"swarm/paper/{agent}/{kind}", 0) > 0, (agent, kind)
        assert topics.get("swarm/paper/ctl", 0) >= 2  # start and land
        assert summary["broken"] == set()
        assert summary["track_status"] >= 3 * 20 * 4 // 2  # ~5 Hz x 20 s x 3 followers, sim/2
        assert summary["min_margin_m"] == pytest.approx(last["min_margin_m"], abs=0.5)
        # One log file per process, the report's output next to the MCAP.
        logs = {p.stem for p in (out_dir / "logs").glob("*.log")}
        assert {"recorder", "vehicles", "agent-uav1", "bridge-uav4"} <= logs
        assert (out_dir / "report").is_dir() and any((out_dir / "report").iterdir())
    finally:
        no_children_left(out_dir)


@pytest.mark.timeout(150)
def test_sigint_mid_run_lands_stops_cleanly_and_leaves_a_valid_mcap(tmp_path: Path) -> None:
    out_dir = tmp_path / "run"
    proc = subprocess.Popen(_swarm("up", "--duration", "60", "--speed", "2", "--out",
                                   str(out_dir), "--json"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        # Wait (bounded) until the launcher has sent start (it is flying), then Ctrl-C it.
        deadline = time.monotonic() + 90
        seen = ""
        assert proc.stderr is not None
        while "sent start" not in seen:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                pytest.fail(f"swarm up exited early ({proc.returncode}):\n{seen}")
            seen += line
            assert time.monotonic() < deadline, f"never started:\n{seen}"
        mcap_path = out_dir / "run.mcap"
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    try:
        assert proc.returncode == 130, f"stdout:\n{out}\nstderr:\n{seen}{err[-4000:]}"
        last = json.loads(out.strip().splitlines()[-1])
        assert last["interrupted"] is True
        assert not any("not landed" in f for f in last["failures"]), last["failures"]
        summary = _mcap_summary(mcap_path)  # a valid MCAP: the reader gets through it
        topics = summary["topics"]
        assert isinstance(topics, dict) and topics.get("swarm/paper/ctl", 0) >= 2
        # The landing is in the recording: every vehicle's last state is disarmed or down.
        from mcap.reader import make_reader

        from swarm import messages
        from swarm.messages import VehicleState

        last_state: dict[str, VehicleState] = {}
        with open(mcap_path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                if schema is not None and channel.topic.endswith("/state"):
                    st = messages.decode(VehicleState, message.data)
                    last_state[st.agent] = st
        assert set(last_state) == {"uav1", "uav2", "uav3", "uav4"}
        for st in last_state.values():
            z = st.local_pos_m[2] if st.local_pos_m is not None else 0.0
            assert (not st.armed) or z < 0.3, st
    finally:
        no_children_left(out_dir)


@pytest.mark.timeout(150)
def test_swarm_up_pack_2_flies_two_agent_hosts_and_loses_nothing(tmp_path: Path) -> None:
    """``--pack 2``: the paper swarm's 4 agents in 2 ``swarm agent --ids`` hosts and its 4
    bridges in 2 ``swarm bridge mavlink --ids`` hosts (one zenoh session each, a MAVLink
    link per bridge); links held, nothing lost on the must-not-lose keys, every process
    gone."""
    out_dir = tmp_path / "run"
    done = _run_up(out_dir, "--duration", "20", "--speed", "2", "--pack", "2", timeout_s=130)
    try:
        assert done.returncode == 0, f"stdout:\n{done.stdout}\nstderr:\n{done.stderr[-4000:]}"
        last = json.loads(done.stdout.strip().splitlines()[-1])
        assert last["links_held"] is True and last["min_margin_m"] > 0
        loss = last["verdict"]["loss"]
        lost = {k: v["lost"] for k, v in loss.items() if not k.endswith("/status") and v["lost"]}
        assert lost == {}
        assert sum(v["received"] for k, v in loss.items() if k.endswith("/cmd")) > 0
        logs = {p.stem for p in (out_dir / "logs").glob("*.log")}
        assert {"agents-uav1", "agents-uav3", "bridges-uav1", "bridges-uav3"} <= logs
        assert not any(n.startswith(("agent-", "bridge-")) for n in logs)
        host_argvs = [a for a in logged_argvs(out_dir) if " agent --ids " in a]
        assert len(host_argvs) == 2 and any(" --ids uav1,uav2 " in a for a in host_argvs)
        # each host printed one ready line per agent
        host_log = (out_dir / "logs" / "agents-uav3.log").read_text()
        assert "ready agent uav3 swarm paper" in host_log
        assert "ready agent uav4 swarm paper" in host_log
        summary = _mcap_summary(out_dir / "run.mcap")
        assert summary["broken"] == set()
        topics = summary["topics"]
        assert isinstance(topics, dict)
        for agent in ("uav1", "uav2", "uav3", "uav4"):
            for kind in ("cmd", "state"):
                assert topics.get(f"swarm/paper/{agent}/{kind}", 0) > 0, (agent, kind)
    finally:
        no_children_left(out_dir)
