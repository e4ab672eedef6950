"""`swarm replay` onto a live bus: same per-key counts and order; damaged files; --verify."""

from __future__ import annotations

import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest

from logs._mcapio import open_recording
from logs.recorder import write_simulation
from logs.replay import iter_replay
from swarm import keys
from swarm.bus import Bus, BusOptions
from swarm.config import load_scenario
from swarm.sim import simulate

pytestmark = pytest.mark.integration

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def short_sim(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sc = load_scenario("paper")
    path = tmp_path_factory.mktemp("replay") / "sim.mcap"
    write_simulation(simulate(sc, duration_s=3.0), sc, path, start_ns=T0)
    return path


def test_replay_seen_by_a_subscriber_has_the_recorded_counts_and_order(
        short_sim: Path, zenoh_endpoint: str) -> None:
    with open_recording(short_sim) as rec:
        topics = {cid: ch.topic for cid, ch in rec.channels.items()}
        expected = [(topics[cid], data) for cid, _s, _l, _p, data in iter_replay(rec)]
    inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        bus.subscribe_raw(keys.swarm_glob("paper"), lambda k, p: inbox.put((k, p)))
        proc = subprocess.Popen(
            [sys.executable, "-m", "swarm.cli", "replay", str(short_sim), "--speed", "4",
             "--connect", zenoh_endpoint, "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
        try:
            got: list[tuple[str, bytes]] = []
            deadline = time.monotonic() + 60
            while len(got) < len(expected) and time.monotonic() < deadline:
                try:
                    got.append(inbox.get(timeout=0.5))
                except queue.Empty:
                    if proc.poll() is not None and inbox.empty():
                        break
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(5)
    assert proc.returncode == 0, err
    stats = json.loads(out.strip().splitlines()[-1])
    assert stats["sent"] == len(expected)
    # per key: same count and the same payloads in the same order
    def per_key(items: list[tuple[str, bytes]]) -> dict[str, list[bytes]]:
        d: dict[str, list[bytes]] = {}
        for k, p in items:
            d.setdefault(k, []).append(p)
        return d

    assert {k: len(v) for k, v in per_key(got).items()} == \
        {k: len(v) for k, v in per_key(expected).items()}
    assert per_key(got) == per_key(expected)
    # paced: 3 s of recording at speed 4 takes about 0.75 s
    assert stats["duration_s"] >= 0.6


def test_topics_and_window_select_what_is_replayed(short_sim: Path) -> None:
    with open_recording(short_sim) as rec:
        topics = {cid: ch.topic for cid, ch in rec.channels.items()}
        sel = [topics[m[0]] for m in iter_replay(rec, globs=["swarm/*/uav1/*"], start_s=1.0,
                                                 end_s=2.0)]
        t = [m[2] for m in iter_replay(rec, start_s=1.0, end_s=2.0)]
    assert sel and all(k.startswith("swarm/paper/uav1/") for k in sel)
    assert min(t) >= T0 + 1_000_000_000 and max(t) <= T0 + 2_000_000_000


@pytest.mark.parametrize("what", ["truncated", "corrupt"])
def test_damaged_file_to_replay_is_a_clear_error(short_sim: Path, tmp_path: Path,
                                                 what: str) -> None:
    data = bytearray(short_sim.read_bytes())
    bad = tmp_path / f"{what}.mcap"
    if what == "truncated":
        bad.write_bytes(data[: len(data) * 2 // 3])
    else:
        data[200:4000] = bytes(3800)
        bad.write_bytes(data)
    for args in (["replay", str(bad), "--speed", "0"], ["replay", str(bad), "--verify"]):
        r = subprocess.run([sys.executable, "-m", "swarm.cli", *args], capture_output=True,
                           text=True, timeout=60, check=False)
        assert r.returncode == 1
        assert "Traceback" not in r.stderr and str(bad) in r.stderr, r.stderr
