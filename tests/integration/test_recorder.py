"""`swarm record` on a live bus: read-back, schemas, counts, SIGKILL + recover, disk full."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from swarm import keys
from swarm.bus import Bus, BusOptions
from swarm.messages import AgentStatus, LinkStatus, Pose, Uwb, VelocityCmd

pytestmark = pytest.mark.integration

SWARM = "rec"
AGENTS = ("uav1", "uav2", "uav3", "uav4")


class Proc:
    """A `swarm` subprocess in its own process group; stdout lines in a queue."""

    def __init__(self, args: list[str], **kw: object) -> None:
        self.p = subprocess.Popen([sys.executable, "-m", "swarm.cli", *args],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  start_new_session=True, **kw)  # type: ignore[call-overload]
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, name="proc-stdout", daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line)

    def wait_line(self, prefix: str, timeout_s: float = 20.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                if self.p.poll() is not None:
                    break
                continue
            if line.startswith(prefix):
                return line
        err = self.p.stderr.read() if self.p.poll() is not None and self.p.stderr else ""
        raise AssertionError(f"no line starting {prefix!r} (rc={self.p.poll()}, stderr={err})")

    def signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.p.pid, sig)

    def finish(self, timeout_s: float = 15.0) -> tuple[int, str]:
        try:
            self.p.wait(timeout_s)
        finally:
            self.stop()
        assert self.p.stderr is not None
        return self.p.returncode, self.p.stderr.read()

    def stop(self) -> None:
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(5)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.p.wait(5)


@pytest.fixture
def recorder_factory(zenoh_endpoint: str, tmp_path: Path) -> Iterator[object]:
    procs: list[Proc] = []

    def start(out: Path, *extra: str, **kw: object) -> Proc:
        p = Proc(["record", "--out", str(out), "--swarm", SWARM, "--scenario", "paper",
                  "--listen", zenoh_endpoint, *extra], **kw)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.stop()


def _link(target: str) -> LinkStatus:
    return LinkStatus(target=target, sector=0, margins_m=(1.0, 2.0, 3.0, 0.1),
                      inside_sector=True, inside_approx=True, in_collision=False, energy=1.5)


def _publish_round(pubs: dict[tuple[str, str], object], k: int) -> None:
    now = time.time_ns()
    for i, a in enumerate(AGENTS):
        p = (float(i) * 4.5, 0.1 * k, 5.0)
        pubs[a, "uwb"].put(Uwb(agent=a, t_ns=now, seq=k, pos_m=p, err_m=0.07))
        pubs[a, "pose"].put(Pose(agent=a, t_ns=now, seq=k, pos_m=p, vel_mps=(0.0, 0.1, 0.0),
                                 src_t_ns=now))
        pubs[a, "cmd"].put(VelocityCmd(agent=a, t_ns=now, seq=k, vel_mps=(0.0, 0.1, 0.0),
                                       yaw_rate_radps=0.0, mode="track", reason="",
                                       src_t_ns=now - 1000, nbr_seq={}))
        if k % 10 == 0:
            links = (_link(AGENTS[i + 1]),) if i + 1 < len(AGENTS) else ()
            pubs[a, "status"].put(AgentStatus(
                agent=a, t_ns=now, seq=k // 10, mode="track", hold_reason="", links=links,
                loop_hz=50.0, invalid={}, yaw_rad=0.0, yaw_mismatch=False))


def _wait_recorded(path: Path, n: int, timeout_s: float = 20.0) -> None:
    """Poll the growing file until it holds n raw-channel messages (bounded)."""
    from logs._mcapio import scan

    deadline = time.monotonic() + timeout_s
    got = 0
    while time.monotonic() < deadline:
        res = scan(path)
        topics = {cid: c.topic for cid, c in res.channels.items()}
        got = sum(1 for m in res.messages if topics[m[0]].startswith("swarm/"))
        if got >= n:
            return
        time.sleep(0.1)
    raise AssertionError(f"{path}: {got} of {n} messages recorded within {timeout_s} s")


def _publishers(bus: Bus, *, kinds: tuple[str, ...] = ("uwb", "pose", "cmd", "status")
                ) -> dict[tuple[str, str], object]:
    # status is latest-wins (DROP) on the bus; here every sample must be counted, so reliable
    pubs = {(a, k): bus.publisher(keys.agent_key(SWARM, a, k), reliable=True)
            for a in AGENTS for k in kinds}
    for pub in pubs.values():
        assert pub.wait_for_subscribers(10.0)
    return pubs


def test_live_recording_reads_back_indexed_with_schemas_and_exact_counts(
        recorder_factory: object, zenoh_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "live.mcap"
    rec = recorder_factory(out)  # type: ignore[operator]
    rec.wait_line("ready")
    rounds = 200
    with Bus.open(BusOptions(connect=(zenoh_endpoint,))) as bus:
        pubs = _publishers(bus)
        for k in range(rounds):
            _publish_round(pubs, k)
        bus.put_raw(keys.agent_key(SWARM, "uav1", "pose"), b'{"agent": "uav1"}')  # invalid
        bus.put_raw(f"swarm/{SWARM}/uav1/bogus", b"\x00\x01binary")  # unknown key
        # wait until everything sent is on disk (chunks close every 0.5 s): then SIGINT
        _wait_recorded(out, rounds * 3 * len(AGENTS) + rounds // 10 * len(AGENTS) + 2)
    rec.signal(signal.SIGINT)
    rc, err = rec.finish()
    assert rc == 0, err
    summary_line = [ln for ln in list(rec.lines.queue) if ln.startswith("swarm record:")]
    assert summary_line and "1 invalid" in summary_line[0]
    assert "1 on unknown keys" in summary_line[0]

    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.chunk_indexes and all(c.compression == "zstd"
                                             for c in summary.chunk_indexes)
        counts: dict[tuple[str, int], int] = {}
        for cid, n in summary.statistics.channel_message_counts.items():
            ch = summary.channels[cid]
            counts[ch.topic, ch.schema_id] = counts.get((ch.topic, ch.schema_id), 0) + n
        for a in AGENTS:
            for kind, expected in (("uwb", rounds), ("pose", rounds), ("cmd", rounds),
                                   ("status", rounds // 10)):
                key = keys.agent_key(SWARM, a, kind)
                typed = [n for (t, s), n in counts.items() if t == key and s != 0]
                assert typed == [expected], (key, counts)
        assert counts[keys.agent_key(SWARM, "uav1", "pose"), 0] == 1
        assert counts[f"swarm/{SWARM}/uav1/bogus", 0] == 1
        validators = {sid: jsonschema.Draft202012Validator(json.loads(s.data))
                      for sid, s in summary.schemas.items()}
        last_seq: dict[str, int] = {}
        n_checked = 0
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            if schema is None:
                continue
            body = json.loads(message.data)
            validators[schema.id].validate(body)
            n_checked += 1
            if not channel.topic.startswith("/"):
                assert message.publish_time == body["t_ns"]
                assert message.sequence == body["seq"]
                assert last_seq.get(channel.topic, -1) < body["seq"]
                last_seq[channel.topic] = body["seq"]
        assert n_checked > rounds * 12
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["fovswarm"]["swarm"] == SWARM and meta["fovswarm"]["scenario"] == "paper"
        assert [a.name for a in reader.iter_attachments()] == ["scenario.toml"]


def test_sigkill_then_recover_keeps_all_but_the_last_second(
        recorder_factory: object, zenoh_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    rec = recorder_factory(out)  # type: ignore[operator]
    rec.wait_line("ready")
    sent: list[int] = []
    with Bus.open(BusOptions(connect=(zenoh_endpoint,))) as bus:
        pubs = _publishers(bus, kinds=("uwb",))
        t_end = time.monotonic() + 2.5
        k = 0
        while time.monotonic() < t_end:
            now = time.time_ns()
            for a in AGENTS:
                pubs[a, "uwb"].put(Uwb(agent=a, t_ns=now, seq=k, pos_m=(0.0, 0.0, 5.0),
                                       err_m=0.1))
            sent.append(now)
            k += 1
            time.sleep(0.005)  # a 200 Hz source, like a fast UWB tag
        kill_ns = time.time_ns()
        rec.signal(signal.SIGKILL)
        rec.p.wait(5)
    fixed = tmp_path / "fixed.mcap"
    r = subprocess.run([sys.executable, "-m", "swarm.cli", "log", "recover", str(out), "-o",
                        str(fixed)], capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 0, r.stderr
    assert "kept" in r.stdout
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        kept_t = sorted(m.publish_time for _, c, m in reader.iter_messages()
                        if c.topic.endswith("/uwb"))
    must_have = [t for t in sent if t < kill_ns - 1_000_000_000]
    assert must_have, "publishing ran too short"
    assert len(kept_t) >= len(must_have) * len(AGENTS)
    assert kept_t[: len(must_have) * len(AGENTS)] == sorted(t for t in must_have
                                                           for _ in AGENTS)
    assert summary is not None
    kept_total = summary.statistics.message_count - len(AGENTS)  # minus derived none: uwb only
    assert kept_total >= 0 and f"kept {len(kept_t)} messages" in r.stdout


def _limit_file_size() -> None:
    # the recorder's file may grow to 256 KiB: then write() fails with EFBIG, like ENOSPC
    resource.setrlimit(resource.RLIMIT_FSIZE, (256 * 1024, 256 * 1024))


def test_disk_full_is_reported_and_the_recorder_exits_without_blocking_publishers(
        recorder_factory: object, zenoh_endpoint: str, tmp_path: Path) -> None:
    out = tmp_path / "full.mcap"
    rec = recorder_factory(out, "--no-foxglove", "--chunk-size", "32768",  # type: ignore[operator]
                           preexec_fn=_limit_file_size)
    rec.wait_line("ready")
    with Bus.open(BusOptions(connect=(zenoh_endpoint,))) as bus:
        pubs = _publishers(bus, kinds=("uwb",))
        t0 = time.monotonic()
        k = 0
        while rec.p.poll() is None and time.monotonic() - t0 < 20:
            for a in AGENTS:
                pubs[a, "uwb"].put(Uwb(agent=a, t_ns=time.time_ns(), seq=k,
                                       pos_m=(1.0, 2.0, 5.0), err_m=0.1))
            k += 1
        # publishing goes on after the recorder is gone: nothing blocks
        t1 = time.monotonic()
        for j in range(2000):
            pubs["uav1", "uwb"].put(Uwb(agent="uav1", t_ns=time.time_ns(), seq=k + j,
                                        pos_m=(1.0, 2.0, 5.0), err_m=0.1))
        assert time.monotonic() - t1 < 5.0
    rc, err = rec.finish()
    assert rc == 1
    assert "failed" in err and "swarm log recover" in err and "Traceback" not in err
    fixed = tmp_path / "full-fixed.mcap"
    from logs.recorder import recover

    res = recover(out, fixed)
    assert res.messages > 0
