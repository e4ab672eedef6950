"""The live Foxglove server end to end, with a real WebSocket client speaking the protocol.

In-process servers (port 0) fed from a real recording (a batch simulation written in the
recording layout), real zenoh sessions on 127.0.0.1 for the controls, and the real
``swarm monitor --foxglove`` and ``swarm replay FILE --foxglove`` processes.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import jsonschema
import pytest
from _foxglove_client import FoxgloveClient
from _procs import live_processes
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT202012

from logs import foxglove as fg
from logs._mcapio import open_recording
from logs.foxglove_live import CONTROL_SERVICE, SERVER_TOPIC, BusControl, FoxgloveLive
from logs.recorder import write_simulation
from swarm import keys
from swarm import messages as msgs
from swarm.bus import Bus, BusOptions
from swarm.config import load_scenario
from swarm.process import cpu_seconds
from swarm.sim import simulate

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
DATA = ROOT / "tests" / "data" / "foxglove"
T0 = 1_700_000_000_000_000_000
IDS = ("uav1", "uav2", "uav3", "uav4")
VENDORED = {fg.POSE_IN_FRAME: "PoseInFrame.json", fg.SCENE_UPDATE: "SceneUpdate.json",
            fg.LOG: "Log.json"}


def _foxglove_validator(schema_name: str) -> jsonschema.Draft202012Validator:
    """Foxglove's published JSON Schema (vendored in tests/data/foxglove) for a name."""
    resources = [(n, Resource.from_contents(json.loads((DATA / n).read_text()),
                                            default_specification=DRAFT202012))
                 for n in ("LineageInfo.json", "InputReference.json", "StateReference.json")]
    schema = json.loads((DATA / VENDORED[schema_name]).read_text())
    return jsonschema.Draft202012Validator(schema, registry=Registry().with_resources(resources))


def _sdk_frame_transforms(body: dict) -> None:
    import foxglove.messages as fm

    fm.FrameTransforms(transforms=[fm.FrameTransform(
        timestamp=fm.Timestamp(sec=t["timestamp"]["sec"], nsec=t["timestamp"]["nsec"]),
        parent_frame_id=t["parent_frame_id"], child_frame_id=t["child_frame_id"],
        translation=fm.Vector3(**t["translation"]), rotation=fm.Quaternion(**t["rotation"]))
        for t in body["transforms"]]).encode()


@pytest.fixture(scope="module")
def sim_mcap(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """6 s of the paper scenario, simulated and written in the recording layout."""
    sc = load_scenario("paper")
    path = tmp_path_factory.mktemp("fox") / "paper.mcap"
    write_simulation(simulate(sc, duration_s=6.0), sc, path, start_ns=T0)
    return path


def _raw(path: Path) -> tuple[list[tuple[str, bytes, int]], dict[str, list[bytes]]]:
    """The recording's raw samples (key, payload, log_ns) in order, and its derived
    channels' payloads per topic (the recorder's bytes)."""
    raw: list[tuple[str, bytes, int]] = []
    derived: dict[str, list[bytes]] = {}
    with open_recording(path) as rec:
        topics = {cid: ch for cid, ch in rec.channels.items()}
        for cid, _seq, log_ns, _pub, data in rec.messages():
            ch = topics[cid]
            if ch.metadata.get("fovswarm.derived"):
                derived.setdefault(ch.topic, []).append(bytes(data))
            else:
                raw.append((ch.topic, bytes(data), log_ns))
    return raw, derived


@pytest.fixture
def live_server() -> Iterator[FoxgloveLive]:
    live = FoxgloveLive(swarm="paper", scenario=load_scenario("paper"), port=0,
                        backlog=1_000_000)
    try:
        yield live
    finally:
        live.close()


def test_client_sees_raw_and_derived_channels_schemas_and_the_recorders_bytes(
        live_server: FoxgloveLive, sim_mcap: Path) -> None:
    live = live_server
    raw, recorded = _raw(sim_mcap)
    with FoxgloveClient.open(live.port) as client:
        want = {fg.SCENE_TOPIC, fg.TF_TOPIC, fg.LOG_TOPIC, fg.LINKS_TOPIC, fg.AGENTS_TOPIC,
                *(fg.pose_topic(a) for a in IDS),
                *(keys.agent_key("paper", a, k) for a in IDS for k in keys.KINDS)}
        client.wait(lambda c: want <= set(c.channels), 10, "advertised channels")
        info = client.server_info
        assert info["name"] == "fovswarm paper"
        assert "services" not in info["capabilities"] and not client.services
        # raw channels: the key's JSON Schema, named after the message type
        ch = client.channels["swarm/paper/uav1/pose"]
        assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
            "json", "Pose", "jsonschema")
        assert json.loads(ch["schema"]) == msgs.json_schema(msgs.Pose)
        assert client.channels[fg.SCENE_TOPIC]["schemaName"] == fg.SCENE_UPDATE
        assert client.channels[fg.pose_topic("uav3")]["schemaName"] == fg.POSE_IN_FRAME
        assert client.channels[fg.TF_TOPIC]["schemaName"] == fg.FRAME_TRANSFORMS
        assert client.channels[fg.LINKS_TOPIC]["schemaName"] == fg.LINK_MARGINS
        subs = client.subscribe(*sorted(client.channels))
        client.wait(lambda _c: sum(len(s) for s in live.counts.subscriptions.values())
                    == len(subs), 5, "subscriptions at the server")
        cut = len(raw) * 3 // 4
        for key, payload, log_ns in raw[:cut]:
            live.publish(key, payload, log_ns)
        n_expected = live.counts.published
        client.wait(lambda c: len(c.frames) >= n_expected, 30, "every published message")
        # the raw frames are the payloads as published, with their log times
        got_raw = [(f.topic, f.payload, f.log_time_ns) for f in client.frames
                   if f.topic.startswith("swarm/")]
        assert got_raw == raw[:cut]
        # every frame validates against its advertised schema; the Foxglove ones also
        # against Foxglove's published JSON Schemas (or the SDK's own classes for /tf)
        validators = {t: jsonschema.Draft202012Validator(json.loads(c["schema"]))
                      for t, c in client.channels.items()}
        foxglove_validators = {n: _foxglove_validator(n) for n in VENDORED}
        seen_names = set()
        for frame in client.frames:
            body = json.loads(frame.payload)
            validators[frame.topic].validate(body)
            name = client.channels[frame.topic]["schemaName"]
            seen_names.add(name)
            if name in foxglove_validators:
                foxglove_validators[name].validate(body)
            elif name == fg.FRAME_TRANSFORMS:
                _sdk_frame_transforms(body)
        assert {fg.POSE_IN_FRAME, fg.SCENE_UPDATE, fg.FRAME_TRANSFORMS, fg.LINK_MARGINS,
                fg.AGENT_MODES} <= seen_names
        # the derived frames are the recorder's bytes (one module makes them for both)
        for topic in (fg.SCENE_TOPIC, fg.TF_TOPIC, fg.LINKS_TOPIC, fg.AGENTS_TOPIC,
                      fg.pose_topic("uav2")):
            got = [f.payload for f in client.topic_frames(topic)]
            assert got and got == recorded[topic][:len(got)], topic
        # unsubscribe: no more frames on that channel, the others keep coming
        client.unsubscribe(subs[fg.pose_topic("uav1")])
        client.wait(lambda _c: fg.pose_topic("uav1") not in set().union(
            *live.counts.subscriptions.values()), 5, "the unsubscription at the server")
        before = len(client.topic_frames(fg.pose_topic("uav1")))
        mark = len(client.frames)
        for key, payload, log_ns in raw[cut:]:
            live.publish(key, payload, log_ns)
        client.wait(lambda c: any(f.topic == fg.pose_topic("uav2") for f in c.frames[mark:]),
                    10, "frames after the unsubscription")
        client.pump(0.3)
        assert len(client.topic_frames(fg.pose_topic("uav1"))) == before
        assert len(client.topic_frames(fg.pose_topic("uav2"))) > 0


def test_controls_refused_without_allow_control(live_server: FoxgloveLive) -> None:
    with FoxgloveClient.open(live_server.port) as client:
        client.pump(0.3)
        assert "services" not in client.server_info["capabilities"]
        assert CONTROL_SERVICE not in client.services
        client.call(1, b'{"action": "hold"}')
        client.wait(lambda c: c.failures or c.statuses, 5, "a refusal")
        assert not client.responses
        refusal = (client.failures or client.statuses)[0]
        assert "service" in json.dumps(refusal).lower()


def _bus_pair(endpoint: str) -> tuple[BusOptions, BusOptions]:
    return (BusOptions(mode="peer", listen=(endpoint,), connect=(), multicast=False),
            BusOptions(mode="peer", listen=(), connect=(endpoint,), multicast=False))


class _CtlWatch:
    """Control messages seen on swarm/paper/ctl (zenoh thread appends, test thread waits)."""

    def __init__(self) -> None:
        self.got: list[msgs.Control] = []
        self._cond = threading.Condition()

    def on_ctl(self, _key: str, msg: msgs.Control) -> None:
        with self._cond:
            self.got.append(msg)
            self._cond.notify_all()

    def wait(self, n: int, timeout_s: float = 5.0) -> list[msgs.Control]:
        with self._cond:
            assert self._cond.wait_for(lambda: len(self.got) >= n, timeout_s), (
                f"{len(self.got)} of {n} Control messages on ctl within {timeout_s} s")
            return list(self.got)


def test_allow_control_turns_a_call_into_a_control_on_ctl(zenoh_endpoint: str) -> None:
    server_opts, ground_opts = _bus_pair(zenoh_endpoint)
    watch = _CtlWatch()
    with Bus.open(server_opts) as server_bus, Bus.open(ground_opts) as ground:
        ground.subscribe(keys.ctl_key("paper"), msgs.Control, watch.on_ctl)
        server_bus.wait_settled()
        ground.wait_settled()
        with FoxgloveLive(swarm="paper", port=0,
                          control=BusControl(server_bus, "paper")) as live, \
                FoxgloveClient.open(live.port) as client:
            client.wait(lambda c: CONTROL_SERVICE in c.services, 5, "the control service")
            assert "services" in client.server_info["capabilities"]
            svc = client.services[CONTROL_SERVICE]
            assert svc["request"]["encoding"] == "json"
            call = client.call(svc["id"], b'{"action": "hold"}')
            client.wait(lambda c: call in c.responses, 5, "the service response")
            response = json.loads(client.responses[call])
            assert response["ok"] is True and response["issuer"].startswith("foxglove-")
            ctl = watch.wait(1)[0]
            assert (ctl.action, ctl.target, ctl.issuer) == ("hold", "*", response["issuer"])
            # a bad request is refused with a reason naming it, and sends nothing
            bad = client.call(svc["id"], b'{"action": "fly"}')
            client.wait(lambda c: any(f["callId"] == bad for f in c.failures), 5, "a failure")
            failure = next(f for f in client.failures if f["callId"] == bad)
            assert "'fly' is not one of" in failure["message"]
            targeted = client.call(svc["id"], b'{"action": "land", "target": "uav3"}')
            client.wait(lambda c: targeted in c.responses, 5, "the second response")
            got = watch.wait(2)
            assert [(c.action, c.target) for c in got] == [("hold", "*"), ("land", "uav3")]
            st = live.status()
            assert (st["controls_accepted"], st["controls_refused"]) == (2, 1)


def test_many_clients_a_stuck_one_and_a_vanished_one(live_server: FoxgloveLive,
                                                     sim_mcap: Path) -> None:
    """Ten clients read along while one is stuck (never reads) and one subscribes and
    vanishes: publishing never waits, the readers get the newest data, the stuck
    client's outbox drops its oldest messages and the status counts it."""
    live = FoxgloveLive(swarm="paper", scenario=load_scenario("paper"), port=0, backlog=32)
    raw, _ = _raw(sim_mcap)
    readers = [FoxgloveClient.open(live.port) for _ in range(10)]
    stuck = FoxgloveClient.open(live.port, max_queue=1)
    vanished = FoxgloveClient.open(live.port)
    stop = threading.Event()
    errors: list[BaseException] = []

    def read(client: FoxgloveClient) -> None:
        try:
            while not stop.is_set():
                client.pump(0.05)
        except BaseException as err:  # reported by the test thread
            errors.append(err)

    threads: list[threading.Thread] = []
    try:
        for c in [*readers, stuck, vanished]:
            c.wait(lambda cl: fg.SCENE_TOPIC in cl.channels, 5, "the scene channel")
            c.subscribe(*sorted(c.channels))
        # the stuck one never reads (its library stops reading the socket once one
        # message is queued); the vanished one is gone without a close handshake
        vanished.ws.socket.shutdown(socket.SHUT_RDWR)
        threads = [threading.Thread(target=read, args=(c,), daemon=True) for c in readers]
        for t in threads:
            t.start()
        t0 = time.perf_counter()
        rounds = 0
        while rounds < 20 or (not live.status()["outbox_full"] and rounds < 400):
            for key, payload, log_ns in raw:
                live.publish(key, payload, log_ns)
            rounds += 1
        publish_s = time.perf_counter() - t0
        n = live.counts.published
        print(f"\npublished {n} messages in {publish_s:.2f} s ({n / publish_s:.0f}/s, "
              f"{publish_s / n * 1e6:.1f} us each) with 10 readers, 1 stuck, 1 vanished")
        last_key, last_payload, _ = raw[-1]
        stop.set()
        for t in threads:
            t.join(2)
        for c in readers:
            c.wait(lambda cl: any(f.payload == last_payload and f.topic == last_key
                                  for f in cl.frames[-200:]), 30, "the newest message")
        live.tick(time.monotonic() + 10)
        st = live.status()
        print(f"status: {st}")
        assert st["outbox_full"], "the stuck client's dropped messages were not counted"
        assert not errors
    finally:
        stop.set()
        for t in threads:
            t.join(2)
        for c in [*readers, stuck]:
            c.close()
        live.close()


def _swarm(*words: str) -> list[str]:
    return [sys.executable, "-m", "swarm.cli", *words]


def _start(argv: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:
        return subprocess.Popen(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT,
                                start_new_session=True,
                                env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _wait_ready(proc: subprocess.Popen[bytes], log: Path, timeout_s: float = 30) -> int:
    """The port from the process's 'ready: foxglove ws://HOST:PORT' line."""
    import re

    deadline = time.monotonic() + timeout_s
    while True:
        text = log.read_text(errors="replace")
        m = re.search(r"ready: foxglove ws://[^:]+:(\d+)", text)
        if m:
            return int(m.group(1))
        if proc.poll() is not None:
            pytest.fail(f"exited ({proc.returncode}) before ready:\n{text}")
        if time.monotonic() > deadline:
            pytest.fail(f"not ready within {timeout_s} s:\n{text}")
        time.sleep(0.05)  # polling a log file, bounded above


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            return proc.wait(15)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
            pytest.fail("did not stop within 15 s of SIGINT")
    return proc.returncode


def test_swarm_monitor_foxglove_allow_control(tmp_path: Path, zenoh_endpoint: str) -> None:
    """``swarm monitor --foxglove 127.0.0.1:0 --allow-control`` serves the bus and turns a
    client's hold into a Control on swarm/<swarm>/ctl."""
    server_opts, _ = _bus_pair(zenoh_endpoint)
    watch = _CtlWatch()
    with Bus.open(server_opts) as ground:
        ground.subscribe(keys.ctl_key("paper"), msgs.Control, watch.on_ctl)
        log = tmp_path / "monitor.log"
        proc = _start(_swarm("monitor", "--scenario", "paper", "--no-keys",
                             "--foxglove", "127.0.0.1:0", "--allow-control",
                             "--connect", zenoh_endpoint, "--no-multicast"), log)
        try:
            port = _wait_ready(proc, log)
            with FoxgloveClient.open(port) as client:
                client.wait(lambda c: CONTROL_SERVICE in c.services, 10, "the service")
                # the bus side: a pose published on zenoh reaches the client, raw and derived
                subs = client.subscribe("swarm/paper/uav2/pose", fg.pose_topic("uav2"))
                pose = msgs.Pose(agent="uav2", t_ns=time.time_ns(), seq=1, pos_m=(1.0, 2.0, 5.0),
                                 vel_mps=(0.0, 0.0, 0.0), src_t_ns=time.time_ns())
                pub = ground.publisher(keys.agent_key("paper", "uav2", "pose"))
                deadline = time.monotonic() + 10
                while len({f.topic for f in client.frames}) < 2:
                    assert time.monotonic() < deadline, "no pose frames from the bus"
                    pub.put(pose)
                    client.pump(0.2)
                raw = next(f for f in client.frames if f.topic == "swarm/paper/uav2/pose")
                assert msgs.decode(msgs.Pose, raw.payload) == pose
                assert len(subs) == 2
                call = client.call(client.services[CONTROL_SERVICE]["id"],
                                   b'{"action": "hold"}')
                client.wait(lambda c: call in c.responses, 10, "the hold response")
                issuer = json.loads(client.responses[call])["issuer"]
                ctl = watch.wait(1)[0]
                assert (ctl.action, ctl.target, ctl.issuer) == ("hold", "*", issuer)
        finally:
            rc = _stop(proc)
        assert rc == 0, log.read_text()


def test_swarm_replay_foxglove_serves_the_recording_with_playback(tmp_path: Path,
                                                                  sim_mcap: Path) -> None:
    log = tmp_path / "replay.log"
    proc = _start(_swarm("replay", str(sim_mcap), "--foxglove", "127.0.0.1:0"), log)
    try:
        port = _wait_ready(proc, log)
        with FoxgloveClient.open(port) as client:
            want = {fg.SCENE_TOPIC, *(fg.pose_topic(a) for a in IDS)}
            client.wait(lambda c: want <= set(c.channels), 10, "scene and pose channels")
            caps = client.server_info["capabilities"]
            assert "playbackControl" in caps and "services" not in caps
            client.subscribe(*sorted(want))
            client.wait(lambda c: len(c.topic_frames(fg.SCENE_TOPIC)) >= 3, 15, "scenes")
            scene_v = _foxglove_validator(fg.SCENE_UPDATE)
            pose_v = _foxglove_validator(fg.POSE_IN_FRAME)
            for f in client.frames:
                (scene_v if f.topic == fg.SCENE_TOPIC else pose_v).validate(json.loads(f.payload))
                assert f.log_time_ns >= T0  # the recording's log times, not now
            # pause: the server answers with its state, then the frames stop (once what
            # was in flight has arrived); seek back to the start and play: they start over
            client.playback(play=False, request_id="pause-1")
            client.wait(lambda c: any(s["request_id"] == "pause-1"
                                      for s in c.playback_states), 5, "the paused state")
            paused = next(s for s in client.playback_states if s["request_id"] == "pause-1")
            assert paused["status"] == "paused"
            deadline = time.monotonic() + 10
            while client.pump(0.5):
                assert time.monotonic() < deadline, "frames kept coming while paused"
            n = len(client.frames)
            paused_at = max(f.log_time_ns for f in client.frames)
            client.playback(play=True, seek_ns=T0, request_id="seek-1")
            client.wait(lambda c: any(f.log_time_ns < paused_at for f in c.frames[n:]), 10,
                        "frames from before the pause point after seeking back")
            seek = next(s for s in client.playback_states if s["request_id"] == "seek-1")
            assert seek["did_seek"] and seek["status"] == "playing"
            assert seek["current_time_ns"] == T0
            assert client.times_ns and min(client.times_ns) >= T0  # the server's time
    finally:
        rc = _stop(proc)
    assert rc == 0, log.read_text()
    assert "messages replayed" in log.read_text()


def test_server_status_channel_reports_counters(live_server: FoxgloveLive) -> None:
    with FoxgloveClient.open(live_server.port) as client:
        client.wait(lambda c: SERVER_TOPIC in c.channels, 5, "the status channel")
        client.subscribe(SERVER_TOPIC)
        client.wait(lambda _c: live_server.counts.subscriptions, 5, "the subscription")
        live_server.publish("swarm/paper/uav1/pose", b'{"not": "a pose"}', T0)
        live_server.tick(time.monotonic() + 10)
        client.wait(lambda c: c.topic_frames(SERVER_TOPIC), 5, "a status message")
        body = json.loads(client.topic_frames(SERVER_TOPIC)[-1].payload)
        assert body["invalid"] == 1 and body["clients"] >= 1 and body["subscriptions"] == 1


def _serve_pid(port: int) -> int:
    for p in live_processes():
        if "serve" in p.argv and f"127.0.0.1:{port}" in p.argv:
            return p.pid
    raise AssertionError(f"no swarm foxglove serve process on port {port}")


def _cmd_latencies_ms(mcap: Path, stuck_windows_ns: list[tuple[int, int]],
                      flight_ns: tuple[int, int]) -> tuple[list[float], list[float]]:
    """Each control step's uwb-sample -> command latency (cmd.t_ns - cmd.src_t_ns, one host
    clock), ms, while tracking within ``flight_ns``: outside and inside the stuck windows."""
    without: list[float] = []
    with_stuck: list[float] = []
    with open_recording(mcap) as rec:
        cmds = {cid for cid, ch in rec.channels.items()
                if ch.topic.endswith("/cmd") and ch.schema_id != 0}
        for _cid, _seq, _log, _pub, data in rec.messages(channel_ids=cmds):
            cmd = msgs.decode(msgs.VelocityCmd, data)
            if cmd.src_t_ns == 0 or cmd.mode != "track" or not (
                    flight_ns[0] <= cmd.t_ns < flight_ns[1]):
                continue
            stuck = any(a <= cmd.t_ns < b for a, b in stuck_windows_ns)
            (with_stuck if stuck else without).append((cmd.t_ns - cmd.src_t_ns) / 1e6)
    return without, with_stuck


def _pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_swarm_up_serves_foxglove_and_a_stuck_client_does_not_slow_the_agents(
        tmp_path: Path) -> None:
    """``swarm up paper --duration 30 --foxglove 127.0.0.1:PORT``: a client sees the scene
    and every UAV's pose (valid against Foxglove's schemas) while it flies; in two windows
    a second client subscribes to everything, never reads, and vanishes. The agents'
    command latency with and without it (same run) is printed with the server's CPU."""
    from conftest import free_port

    port = free_port()
    out_dir = tmp_path / "run"
    log = tmp_path / "up.log"
    proc = _start(_swarm("up", "paper", "--duration", "30", "--foxglove", f"127.0.0.1:{port}",
                         "--out", str(out_dir), "--json"), log)
    stop = threading.Event()
    reader_errors: list[BaseException] = []
    good: FoxgloveClient | None = None
    stuck: FoxgloveClient | None = None
    thread: threading.Thread | None = None
    try:
        deadline = time.monotonic() + 90
        while good is None:
            try:
                good = FoxgloveClient.open(port, timeout_s=2)
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    pytest.fail(f"no Foxglove server on {port}:\n{log.read_text()}")
                time.sleep(0.2)  # polling for the child to listen, bounded above
        poses = [fg.pose_topic(a) for a in IDS]
        good.wait(lambda c: {fg.SCENE_TOPIC, *poses} <= set(c.channels), 30, "the channels")
        assert good.channels[fg.SCENE_TOPIC]["schemaName"] == fg.SCENE_UPDATE
        assert all(good.channels[p]["schemaName"] == fg.POSE_IN_FRAME for p in poses)
        good.subscribe(fg.SCENE_TOPIC, *poses)
        good.wait(lambda c: all(c.topic_frames(t) for t in (fg.SCENE_TOPIC, *poses)), 120,
                  "scene and pose frames of every UAV")
        scene_v, pose_v = _foxglove_validator(fg.SCENE_UPDATE), _foxglove_validator(
            fg.POSE_IN_FRAME)
        for f in good.frames[:400]:
            (scene_v if f.topic == fg.SCENE_TOPIC else pose_v).validate(json.loads(f.payload))

        def read() -> None:
            from websockets.exceptions import ConnectionClosedOK

            try:
                while not stop.is_set():
                    assert good is not None
                    good.pump(0.05)
                    del good.frames[:-1000]  # keep the newest only
            except ConnectionClosedOK:
                pass  # the run ended and its server with it
            except BaseException as err:
                reader_errors.append(err)

        thread = threading.Thread(target=read, daemon=True)
        thread.start()
        while "sent start" not in log.read_text():
            assert proc.poll() is None, log.read_text()
            time.sleep(0.2)  # polling a log file, bounded by the test timeout
        # 30 s of flight in five 5 s windows, a stuck client in the 2nd and 4th (interleaved,
        # so that the machine's own load drifts over both kinds of window alike)
        server_pid = _serve_pid(port)
        flight0 = time.time_ns()
        cpu0, wall0 = cpu_seconds(server_pid), time.monotonic()
        windows: list[tuple[int, int]] = []
        for k in range(5):
            if k % 2 == 0:
                time.sleep(5.0)  # a measurement window: one reading client only
                continue
            stuck = FoxgloveClient.open(port, max_queue=1)
            stuck.wait(lambda c: fg.SCENE_TOPIC in c.channels, 5, "channels")
            begin = time.time_ns()
            stuck.subscribe(*sorted(stuck.channels))
            time.sleep(5.0)  # a measurement window with the stuck client too
            windows.append((begin, time.time_ns()))
            stuck.ws.socket.shutdown(socket.SHUT_RDWR)  # and it vanishes
            stuck = None
        flight1 = time.time_ns()
        cpu1, wall1 = cpu_seconds(server_pid), time.monotonic()
        rc = proc.wait(150)
    finally:
        stop.set()
        if thread is not None:
            thread.join(2)
        for c in (good, stuck):
            if c is not None:
                c.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(60)
    text = log.read_text()
    assert rc == 0, text
    assert not reader_errors
    before, after = _cmd_latencies_ms(out_dir / "run.mcap", windows, (flight0, flight1))
    assert len(before) > 500 and len(after) > 500
    p50 = (_pct(before, 0.5), _pct(after, 0.5))
    p99 = (_pct(before, 0.99), _pct(after, 0.99))
    cpu_pct = 100 * (cpu1 - cpu0) / (wall1 - wall0)
    serve_log = (out_dir / "logs" / "foxglove.log").read_text(errors="replace")
    with open("/proc/loadavg") as f:
        load = f.read().split()[0]
    # figures, not a timed assertion: the ratio is the test's output (the house rule)
    print(f"\ncommand latency p50 {p50[0]:.2f} -> {p50[1]:.2f} ms (ratio {p50[1] / p50[0]:.2f}), "
          f"p99 {p99[0]:.2f} -> {p99[1]:.2f} ms (ratio {p99[1] / p99[0]:.2f}) "
          f"without -> with a stuck client; {len(before)}/{len(after)} steps; "
          f"foxglove server CPU {cpu_pct:.1f} % of a core (4 UAVs); load average {load}\n"
          f"{serve_log.strip().splitlines()[-1]}")
    assert "slow-client events" in serve_log  # it stopped and summed up (bounded stop)


def test_secure_bus_only_a_ground_certificate_controls(tmp_path: Path) -> None:
    """Under --secure the zenoh ACL decides: a server on an agent's certificate answers
    the call but its Control never reaches the swarm; on a ground certificate it does."""
    from conftest import free_port

    from swarm.security import init_keys, secure_bus_options

    ks = init_keys(tmp_path / "keys", swarm="paper", agents=IDS)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    watch = _CtlWatch()
    raw: list[tuple[str, bytes]] = []
    sentinel = threading.Event()

    def on_raw(key: str, payload: bytes) -> None:
        raw.append((key, bytes(payload)))
        if bytes(payload).startswith(b"sentinel"):
            sentinel.set()

    def opts(role: str, **kw: tuple[str, ...]) -> BusOptions:
        return secure_bus_options(ks.out_dir, role, **kw)

    own = keys.agent_key("paper", "uav1", "status")
    with Bus.open(opts("uav3", listen=(endpoint,))) as receiver:
        receiver.subscribe(keys.ctl_key("paper"), msgs.Control, watch.on_ctl)
        receiver.subscribe_raw(own, on_raw)
        with Bus.open(opts("uav1", connect=(endpoint,))) as agent_bus, FoxgloveLive(
                swarm="paper", port=0, control=BusControl(agent_bus, "paper")) as live, \
                FoxgloveClient.open(live.port) as client:
            deadline = time.monotonic() + 10
            while not raw:  # the route to the receiver is up
                assert time.monotonic() < deadline, "uav1's own key never arrived"
                agent_bus.put_raw(own, b"probe", reliable=True)
                time.sleep(0.1)  # between probes, bounded above
            client.wait(lambda c: CONTROL_SERVICE in c.services, 5, "the service")
            call = client.call(client.services[CONTROL_SERVICE]["id"], b'{"action": "hold"}')
            client.wait(lambda c: call in c.responses, 5, "the response")
            agent_bus.put_raw(own, b"sentinel", reliable=True)
            assert sentinel.wait(5), "the sentinel after the control never arrived"
            assert watch.got == [], "an agent's certificate put a Control on ctl"
        with Bus.open(opts("ground", connect=(endpoint,))) as ground_bus, FoxgloveLive(
                swarm="paper", port=0, control=BusControl(ground_bus, "paper")) as live, \
                FoxgloveClient.open(live.port) as client:
            client.wait(lambda c: CONTROL_SERVICE in c.services, 5, "the service")
            deadline = time.monotonic() + 10
            while not watch.got:  # a first put on a fresh route can be lost: repeat
                assert time.monotonic() < deadline, "the ground's Control never arrived"
                client.call(client.services[CONTROL_SERVICE]["id"], b'{"action": "hold"}')
                client.pump(0.3)
            assert watch.got[0].action == "hold" and watch.got[0].issuer.startswith("foxglove-")
