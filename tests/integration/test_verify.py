"""``swarm replay --verify`` on a live recording: the offline re-run of every agent's
control law reproduces the commands the agent daemons sent, to 1e-9 m/s.

One real ``swarm up paper`` run (simulated vehicles over loopback MAVLink, one bridge and
one agent process per UAV, the recorder, zenoh on 127.0.0.1) is recorded; the recording
is read back with the logs package's MCAP reader to count what there is to verify, then
``swarm replay FILE --verify --json`` is run on it. A tampered copy (one command nudged by
1e-6 m/s, one neighbour pose moved) must fail, so the check is known to be able to fail.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import msgspec
import pytest

from logs._mcapio import McapWriter, open_recording
from swarm import keys, messages
from swarm.messages import Pose, VelocityCmd

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: Track-mode control steps each follower must have sent for the check to mean something.
MIN_TRACK_STEPS = 100
TOLERANCE_MPS = 1e-9
#: The nudge given to one recorded command in the tampered copy, m/s.
NUDGE_MPS = 1e-6


def _swarm(*words: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *words]


def _run(argv: list[str], timeout_s: float) -> subprocess.CompletedProcess[str]:
    """Run a child in its own process group; on timeout SIGINT, then SIGKILL the group."""
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            out, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate(timeout=5)
        pytest.fail(f"{argv[3:5]} did not finish in {timeout_s} s; stderr tail: {err[-2000:]}")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    return subprocess.CompletedProcess(argv, proc.returncode, out, err)


def _last_json(text: str) -> dict[str, Any]:
    lines = [ln for ln in text.strip().splitlines() if ln.startswith("{")]
    assert lines, f"no JSON line in output: {text[-2000:]}"
    return json.loads(lines[-1])


@pytest.fixture(scope="module")
def live_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("verify") / "run"
    r = _run(_swarm("up", "paper", "--duration", "15", "--speed", "2", "--out", str(out),
                    "--json"), timeout_s=150)
    assert r.returncode == 0, f"swarm up failed ({r.returncode}): {r.stderr[-3000:]}"
    verdict = _last_json(r.stdout)
    files = sorted(out.rglob("*.mcap"))
    assert len(files) == 1, files
    assert verdict["mcap"] == str(files[0])
    return files[0]


def _cmds(path: Path) -> dict[str, list[VelocityCmd]]:
    """Recorded commands per agent, in log order (read back through the MCAP index)."""
    with open_recording(path) as rec:
        chans = {cid: keys.parse_key(ch.topic).agent for cid, ch in rec.channels.items()
                 if not ch.topic.startswith("/") and ch.topic.endswith("/cmd")}
        out: dict[str, list[VelocityCmd]] = {}
        for cid, _seq, _log, _pub, data in rec.messages(channel_ids=chans):
            out.setdefault(str(chans[cid]), []).append(messages.decode(VelocityCmd, data))
    return out


def _verify(path: Path) -> tuple[int, dict[str, Any]]:
    r = _run(_swarm("replay", str(path), "--verify", "--json"), timeout_s=120)
    assert "Traceback" not in r.stderr, r.stderr
    return r.returncode, _last_json(r.stdout)


def test_verify_reproduces_a_live_run_to_1e9(live_mcap: Path) -> None:
    cmds = _cmds(live_mcap)
    assert set(cmds) == {"uav1", "uav2", "uav3", "uav4"}
    steps = {a: [c for c in cs if c.src_t_ns != 0] for a, cs in cmds.items()}
    for follower in ("uav1", "uav2", "uav3"):
        track = [c for c in steps[follower] if c.mode == "track"]
        # enough real control steps, and not all zero: a zero deviation must mean something
        assert len(track) > MIN_TRACK_STEPS, (follower, len(track))
        assert max(abs(c.vel_mps[0]) + abs(c.vel_mps[1]) for c in track) > 1e-3, follower
        # the steps used neighbour poses (collision is on: the other agents' poses too)
        assert all(c.nbr_seq for c in track), follower
    # uav3 follows the leader closely: commands of a real size (uav1, at the tail, moves less)
    assert max(abs(c.vel_mps[1]) for c in steps["uav3"] if c.mode == "track") > 0.1

    rc, rep = _verify(live_mcap)
    assert rc == 0, rep
    assert rep["ok"] is True
    assert rep["max_deviation_mps"] <= TOLERANCE_MPS, rep
    # the CLI's JSON lists an agent's first 20 problems: check all of them in-process
    from logs.replay import load_recorded_scenario, verify

    with open_recording(live_mcap) as rec:
        full = verify(rec, load_recorded_scenario(rec))
    for agent, cli_res in rep["agents"].items():
        res = {**cli_res, "problems": full.agents[agent].problems}
        assert res["skipped"] == full.agents[agent].skipped, (agent, res["skipped"])
        # every recorded control step (not the timer holds) was re-run, but for steps
        # before the start (idle, checked below) that read a neighbour pose put before
        # zenoh had routed its publisher to the recorder's fresh subscription (the peer
        # mesh settling). Usually 0-3 steps; once in CI uav2's first 23 steps, all on
        # uav4's pose seq 1 (uav4's agent published its second pose 0.4 s later).
        assert res["steps"] > MIN_TRACK_STEPS, f"{agent}: {res}"
        mode_of = {c.seq: c.mode for c in steps[agent]}
        for problem in res["problems"]:
            # Only missing inputs: a pose or the own sample of a start-up step (idle: put
            # before zenoh had routed it to the fresh recorder), or a yaw state (state is
            # latest-wins by design and may drop under congestion).
            m = re.match(r"cmd seq (\d+): (.*)$", problem)
            assert m is not None, (agent, problem)
            if "no state seq" in m.group(2):
                continue
            assert any(w in m.group(2) for w in ("not recorded", "no own sample")), (
                agent, problem, res["problems"])
            assert mode_of.get(int(m.group(1))) == "idle", (agent, problem, res["problems"])
        assert res["steps"] + res["skipped"] == len(steps[agent]), (
            agent, res["steps"], res["skipped"], len(steps[agent]))
        assert res["max_deviation_mps"] <= TOLERANCE_MPS, (agent, res)


def _tampered_copy(src: Path, dst: Path) -> tuple[int, int]:
    """Copy ``src`` with uav1's 300th track cmd nudged by NUDGE_MPS in x and the uav4 pose
    used by uav3's 300th track cmd moved 0.5 m in x. Returns (uav1 cmd seq, uav3 cmd seq)."""
    cmds = _cmds(src)
    c1 = [c for c in cmds["uav1"] if c.mode == "track" and c.src_t_ns][300]
    c3 = [c for c in cmds["uav3"] if c.mode == "track" and c.src_t_ns][300]
    pose_seq = c3.nbr_seq["uav4"]
    with open_recording(src) as rec, dst.open("wb") as f:
        w = McapWriter(f)
        w.start()
        schema_ids: dict[int, int] = {}
        chan_ids: dict[int, int] = {}
        topics: dict[int, str] = {}
        for cid, ch in sorted(rec.channels.items()):
            if ch.schema_id and ch.schema_id not in schema_ids:
                schema_ids[ch.schema_id] = w.add_schema(ch.schema_name, ch.schema_encoding,
                                                        ch.schema_data)
            chan_ids[cid] = w.add_channel(ch.topic, ch.message_encoding,
                                          schema_ids.get(ch.schema_id, 0), ch.metadata)
            topics[cid] = ch.topic
        for name, media, data in rec.attachments:
            w.add_attachment(name, media, data, log_time_ns=rec.start_ns)
        done = 0
        for cid, seq, log_ns, pub_ns, original in rec.messages():
            data = original
            topic = topics[cid]
            if topic == keys.agent_key("paper", "uav1", "cmd"):
                m = messages.decode(VelocityCmd, data)
                if m.seq == c1.seq:
                    vx, vy, vz = m.vel_mps
                    data = messages.encode(msgspec.structs.replace(
                        m, vel_mps=(vx + NUDGE_MPS, vy, vz)))
                    done += 1
            elif topic == keys.agent_key("paper", "uav4", "pose"):
                p = messages.decode(Pose, data)
                if p.seq == pose_seq:
                    x, y, z = p.pos_m
                    data = messages.encode(msgspec.structs.replace(p, pos_m=(x + 0.5, y, z)))
                    done += 1
            w.add_message(chan_ids[cid], log_ns, pub_ns, seq, data)
        w.finish()
    assert done == 2
    return c1.seq, c3.seq


def test_verify_fails_on_a_tampered_recording(live_mcap: Path, tmp_path: Path) -> None:
    seq1, seq3 = _tampered_copy(live_mcap, tmp_path / "tampered.mcap")
    rc, rep = _verify(tmp_path / "tampered.mcap")
    assert rc == 1 and rep["ok"] is False, rep
    a1, a3 = rep["agents"]["uav1"], rep["agents"]["uav3"]
    # the nudged command is found, at its size, and nowhere else in uav1
    assert a1["worst_seq"] == seq1 and abs(a1["max_deviation_mps"] - NUDGE_MPS) < 1e-9, a1
    # a moved neighbour pose changes the re-run command of the agent that used it
    assert a3["worst_seq"] >= seq3 and a3["max_deviation_mps"] > 1e-6, a3
    assert rep["agents"]["uav2"]["max_deviation_mps"] <= TOLERANCE_MPS
