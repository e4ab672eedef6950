"""The zenoh adapter with real sessions on 127.0.0.1 (multicast off, a free port per test)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import selectors
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import msgspec
import pytest

from swarm import keys
from swarm.bus import (
    OTHER_KEYS,
    READY_PREFIX,
    Bus,
    BusError,
    BusOptions,
    add_bus_arguments,
    options_from_args,
    reliable_for_key,
    router_main,
)
from swarm.messages import (
    AgentStatus,
    Control,
    LinkStatus,
    Pose,
    Uwb,
    VehicleState,
    VelocityCmd,
    encode,
)

pytestmark = pytest.mark.integration

SWARM = "t"
WAIT_S = 5.0


def _pose(seq: int = 0, agent: str = "uav1") -> Pose:
    return Pose(agent=agent, t_ns=1_700_000_000_000_000_000 + seq, seq=seq,
                pos_m=(1.0, 2.0, 3.0), vel_mps=(0.1, 0.0, -0.1), src_t_ns=1)


@pytest.fixture
def pair(zenoh_endpoint: str) -> Iterator[tuple[Bus, Bus]]:
    """Two peers: one listening on the test's port, one connecting to it."""
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as a, \
            Bus.open(BusOptions(connect=(zenoh_endpoint,))) as b:
        yield a, b


SYNC_KEY = "fovswarm_test/sync"


def _sync(sender: Bus, receiver: Bus) -> None:
    """Return once ``sender``'s puts reach ``receiver``, bounded by WAIT_S.

    Call after ``receiver`` has declared its subscriptions: declarations travel in order,
    so once a probe on SYNC_KEY arrives, the subscriptions declared before it are known to
    the sender. (zenoh's matching status alone is not enough in peer mode: it can say
    "matched" before the remote declaration is routed, and that first put is then lost.)
    """
    arrived = threading.Event()
    sub = receiver.subscribe_raw(SYNC_KEY, lambda _k, _p: arrived.set())
    try:
        deadline = time.monotonic() + WAIT_S
        while not arrived.is_set():
            assert time.monotonic() < deadline, "sessions did not connect"
            sender.put_raw(SYNC_KEY, b"sync")
            arrived.wait(0.02)
    finally:
        sub.undeclare()


def _collector() -> tuple[queue.Queue[tuple[str, object]], object]:
    inbox: queue.Queue[tuple[str, object]] = queue.Queue()
    return inbox, lambda key, msg: inbox.put((key, msg))


def test_typed_messages_cross_between_sessions(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    inbox, callback = _collector()
    b.subscribe(keys.swarm_glob(SWARM), None, callback)  # type taken from each key
    link = LinkStatus(target="uav2", sector=1, margins_m=(0.1, 0.2, 0.3, 0.4), inside_sector=True,
                      inside_approx=True, in_collision=False, energy=0.5)
    sent = {
        keys.agent_key(SWARM, "uav1", "uwb"): Uwb(agent="uav1", t_ns=5, seq=0,
                                                  pos_m=(1.0, 2.0, 0.5), err_m=0.1),
        keys.agent_key(SWARM, "uav1", "pose"): _pose(),
        keys.agent_key(SWARM, "uav1", "cmd"): VelocityCmd(
            agent="uav1", t_ns=6, seq=0, vel_mps=(0.5, 0.0, 0.0), yaw_rate_radps=0.0,
            mode="track", reason="", src_t_ns=5, nbr_seq={"uav2": 3}),
        keys.agent_key(SWARM, "uav1", "state"): VehicleState(
            agent="uav1", t_ns=7, seq=0, autopilot="px4", mode="OFFBOARD", armed=True,
            local_pos_m=None, local_vel_mps=None, yaw_rad=None, lat_deg=None, lon_deg=None,
            alt_m=None, scenario_pos_m=None, heartbeat_age_s=0.2, battery_v=None,
            battery_pct=None, link_lost=0, link_received=3, rejected_signing=0, malformed=0,
            watchdog="ok"),
        keys.agent_key(SWARM, "uav1", "status"): AgentStatus(
            agent="uav1", t_ns=8, seq=0, mode="track", hold_reason="", links=(link,),
            loop_hz=50.0, invalid={}, yaw_rad=0.0, yaw_mismatch=False),
        keys.ctl_key(SWARM): Control(issuer="ground", t_ns=9, seq=0, action="start"),
    }
    _sync(a, b)
    for key, msg in sent.items():
        pub = a.publisher(key)
        assert pub.reliable == reliable_for_key(key)
        assert pub.congestion == ("block" if pub.reliable else "drop")
        assert pub.wait_for_subscribers(WAIT_S), key
        pub.put(msg)
        got_key, got = inbox.get(timeout=WAIT_S)
        assert got_key == key
        assert got == msg
        assert type(got) is type(msg)
    assert b.invalid_counts() == {}


def test_congestion_policy_per_kind() -> None:
    assert {k: reliable_for_key(keys.agent_key("s", "a", k)) for k in keys.KINDS} == {
        "uwb": True, "pose": True, "cmd": True, "state": False, "status": False}
    assert reliable_for_key(keys.ctl_key("s")) is True
    assert reliable_for_key("some/other/key") is True


def test_publisher_refuses_wrong_type_and_invalid_message(pair: tuple[Bus, Bus]) -> None:
    a, _ = pair
    pub = a.publisher(keys.agent_key(SWARM, "uav1", "cmd"))
    with pytest.raises(TypeError, match=r"swarm/t/uav1/cmd carries VelocityCmd, got Pose"):
        pub.put(_pose())
    with pytest.raises(ValueError, match=r"^Pose\.pos_m\[0\]: expected a finite number"):
        a.put(keys.agent_key(SWARM, "uav1", "pose"),
              msgspec.structs.replace(_pose(), pos_m=(float("nan"), 0.0, 0.0)))


def test_bad_payloads_counted_logged_dropped(pair: tuple[Bus, Bus],
                                            caplog: pytest.LogCaptureFixture) -> None:
    a, b = pair
    caplog.set_level(logging.WARNING, logger="swarm.bus")
    pose_key = keys.agent_key(SWARM, "uav1", "pose")
    cmd_key = keys.agent_key(SWARM, "uav1", "cmd")
    inbox, callback = _collector()
    b.subscribe(keys.swarm_glob(SWARM), None, callback)
    _sync(a, b)

    started = time.monotonic()
    nan_pose = encode(_pose()).replace(b'"pos_m":[1.0', b'"pos_m":[NaN')
    garbage = [
        os.urandom(64),                                        # random bytes
        b'{"hello": [1, 2, 3]}',                               # JSON of the wrong shape
        encode(Uwb(agent="uav1", t_ns=1, seq=0, pos_m=(0.0, 0.0, 0.0), err_m=0.0)),  # wrong schema
        nan_pose,                                              # non-finite number
        b"[" * 70_000,                                         # oversize
    ] * 4
    for payload in garbage:
        a.put_raw(pose_key, payload)
    a.put_raw(cmd_key, b"not json")
    a.put_raw(f"swarm/{SWARM}/uav1/bogus", encode(_pose()))   # key outside the layout
    a.put_raw(pose_key, encode(_pose(seq=7)))                 # the good one, sent last
    key, msg = inbox.get(timeout=WAIT_S)
    elapsed_s = time.monotonic() - started

    assert (key, msg) == (pose_key, _pose(seq=7))
    assert inbox.empty()
    counts = b.invalid_counts()
    assert counts == {pose_key: len(garbage), cmd_key: 1, f"swarm/{SWARM}/uav1/bogus": 1}
    pose_logs = [r for r in caplog.records if pose_key in r.getMessage()]
    assert 1 <= len(pose_logs) <= 1 + int(elapsed_s)  # at most once a second per key
    assert "Pose" in pose_logs[0].getMessage()
    assert any(cmd_key in r.getMessage() for r in caplog.records)


def test_invalid_counts_bounded_under_random_keys(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    inbox, callback = _collector()
    b.subscribe(keys.kind_glob(SWARM, "pose"), None, callback)
    probe = a.publisher(keys.agent_key(SWARM, "last", "pose"))
    _sync(a, b)
    long_key = f"swarm/{SWARM}/{'x' * 300}/pose"  # matches the glob, outside the id rule
    a.put_raw(long_key, encode(_pose()))
    for i in range(300):
        a.put_raw(keys.agent_key(SWARM, f"junk{i}", "pose"), b"x")
    probe.put(_pose(agent="last"))
    assert inbox.get(timeout=WAIT_S)[1] == _pose(agent="last")
    counts = b.invalid_counts()
    assert len(counts) == 257
    assert counts[long_key[:197] + "..."] == 1  # long keys are shortened, not dropped
    assert counts[OTHER_KEYS] == 301 - 256
    assert sum(counts.values()) == 301
    assert max(len(k) for k in counts) == 200


def test_callback_exception_does_not_stop_subscriber(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    received: queue.Queue[Pose] = queue.Queue()

    def flaky(_key: str, msg: Pose) -> None:
        if msg.seq == 0:
            raise RuntimeError("bug in user code")
        received.put(msg)

    key = keys.agent_key(SWARM, "uav1", "pose")
    b.subscribe(key, Pose, flaky)
    pub = a.publisher(key)
    _sync(a, b)
    pub.put(_pose(seq=0))
    pub.put(_pose(seq=1))
    assert received.get(timeout=WAIT_S).seq == 1
    assert b.callback_error_counts() == {key: 1}
    assert b.invalid_counts() == {}


def test_raw_subscriber_gets_bytes_as_sent(pair: tuple[Bus, Bus]) -> None:
    a, b = pair
    inbox: queue.Queue[tuple[str, bytes, int | None]] = queue.Queue()
    b.subscribe_raw(keys.swarm_glob(SWARM), lambda k, p, ts: inbox.put((k, p, ts)),
                    with_timestamp=True)
    key = keys.agent_key(SWARM, "uav2", "status")
    pub = a.publisher(key)
    _sync(a, b)
    pub.put_bytes(b"\x00arbitrary\xff")
    got_key, payload, ts_ns = inbox.get(timeout=WAIT_S)
    assert (got_key, payload) == (key, b"\x00arbitrary\xff")
    assert ts_ns is None or ts_ns > 0


def test_liveliness_appear_and_disappear(zenoh_endpoint: str) -> None:
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as watcher:
        watcher.subscribe_liveliness(keys.alive_glob(SWARM), lambda k, al: events.put((k, al)))
        agent = Bus.open(BusOptions(connect=(zenoh_endpoint,)))
        try:
            k1, k2 = keys.alive_key(SWARM, "uav1"), keys.alive_key(SWARM, "uav2")
            token = agent.liveliness_token(k1)
            agent.liveliness_token(k2)
            seen = {events.get(timeout=WAIT_S), events.get(timeout=WAIT_S)}
            assert seen == {(k1, True), (k2, True)}
            assert watcher.alive_keys(keys.alive_glob(SWARM), timeout_s=WAIT_S) == {k1, k2}
            token.undeclare()
            assert events.get(timeout=WAIT_S) == (k1, False)
            assert watcher.alive_keys(keys.alive_glob(SWARM), timeout_s=WAIT_S) == {k2}
        finally:
            agent.close()  # the session going away withdraws its remaining token
        assert events.get(timeout=WAIT_S) == (k2, False)
        assert watcher.alive_keys(keys.alive_glob(SWARM), timeout_s=WAIT_S) == set()
        # A late subscriber is told about tokens alive before it (history).
        late: queue.Queue[tuple[str, bool]] = queue.Queue()
        watcher.liveliness_token(k1)
        watcher.subscribe_liveliness(keys.alive_glob(SWARM), lambda k, al: late.put((k, al)))
        assert late.get(timeout=WAIT_S) == (k1, True)


def test_close_is_idempotent_and_final(zenoh_endpoint: str) -> None:
    bus = Bus.open(BusOptions(listen=(zenoh_endpoint,)))
    pub = bus.publisher(keys.agent_key(SWARM, "uav1", "pose"))
    bus.subscribe(keys.swarm_glob(SWARM), None, lambda k, m: None)
    bus.liveliness_token(keys.alive_key(SWARM, "uav1"))
    bus.close()
    bus.close()
    assert bus.closed
    with pytest.raises(BusError, match="closed"):
        bus.publisher(keys.agent_key(SWARM, "uav1", "cmd"))
    with pytest.raises(BusError, match="closed"):
        bus.put_raw(keys.agent_key(SWARM, "uav1", "cmd"), b"{}")
    with pytest.raises(BusError):
        pub.put(_pose())
    # The port is free again: a new session can listen on it.
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))):
        pass


def test_open_errors_carry_the_reason(zenoh_endpoint: str, tmp_path: Path) -> None:
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))), \
            pytest.raises(BusError, match="Address already in use"):
        Bus.open(BusOptions(listen=(zenoh_endpoint,)))
    with pytest.raises(BusError, match=r"invalid zenoh option no/such/key=1: .*unknown key"):
        Bus.open(BusOptions(overrides=("no/such/key:1",)))
    with pytest.raises(BusError, match="cannot read zenoh config file"):
        Bus.open(BusOptions(config_file=tmp_path / "missing.json5"))
    with pytest.raises(BusError, match=r"cannot open zenoh session \(client\)"):
        Bus.open(BusOptions(mode="client", connect=(zenoh_endpoint,)))
    with pytest.raises(ValueError, match="bus mode 'server'"):
        BusOptions(mode="server")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"bus connect endpoint '127\.0\.0\.1:7447'"):
        BusOptions(connect=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="expected KEY:VALUE"):
        BusOptions(overrides=("transport/unicast/max_links",))


def test_config_file_and_overrides_applied(zenoh_endpoint: str, tmp_path: Path) -> None:
    """A JSON5 file is the base (here: where to listen); --cfg overrides win over flags."""
    conf = tmp_path / "zenoh.json5"
    conf.write_text(f'{{ // JSON5 comments allowed\n listen: {{ endpoints: ["{zenoh_endpoint}"] }},'
                    "\n scouting: { multicast: { enabled: false } } }\n")
    inbox, callback = _collector()
    with Bus.open(BusOptions(config_file=conf)) as a, \
            Bus.open(BusOptions(overrides=(("connect/endpoints", f'["{zenoh_endpoint}"]'),))) as b:
        key = keys.agent_key(SWARM, "uav1", "pose")
        b.subscribe(key, Pose, callback)
        pub = a.publisher(key)
        _sync(a, b)
        pub.put(_pose())
        assert inbox.get(timeout=WAIT_S) == (key, _pose())


def test_a_lost_connect_endpoint_is_retried_within_a_second(zenoh_endpoint: str) -> None:
    """The session on the far side of a ``--connect`` (a router) goes and, 3.3 s later,
    comes back on the same endpoint: the connecting session is back within 2 s of that.
    zenoh's own retry (after 1, 2, 4, 4... s) would try next at about 7 s, 3.7 s after;
    a restarted router was so re-joined too late in CI once (0 of 11 sessions in 5 s)."""
    from swarm.bus import CONNECT_RETRY

    assert CONNECT_RETRY["period_max_ms"] <= 1000
    key = keys.agent_key(SWARM, "uav1", "pose")
    with Bus.open(BusOptions(connect=(zenoh_endpoint,))) as b:
        pub = b.publisher(key)
        with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as a:
            inbox, callback = _collector()
            a.subscribe(key, Pose, callback)
            _sync(b, a)
        time.sleep(3.3)
        with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as a:
            t_back = time.monotonic()
            inbox, callback = _collector()
            a.subscribe(key, Pose, callback)
            seq, got = 0, None
            while got is None and time.monotonic() - t_back < 2.0:
                seq += 1
                pub.put(_pose(seq))
                with contextlib.suppress(queue.Empty):
                    got = inbox.get(timeout=0.05)
            assert got is not None, "no sample 2 s after the far side came back"
            back_s = time.monotonic() - t_back
    print(f"\nre-joined {back_s:.2f} s after the far side came back")


def test_shared_arguments_round_trip() -> None:
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    ns = parser.parse_args(["--mode", "client", "--connect", "tcp/10.0.0.1:7447", "--connect",
                            "tcp/10.0.0.2:7447", "--listen", "tcp/0.0.0.0:0", "--multicast",
                            "--zenoh-config", "z.json5", "--cfg", "transport/unicast/max_links:2"])
    assert options_from_args(ns) == BusOptions(
        mode="client", listen=("tcp/0.0.0.0:0",),
        connect=("tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"), multicast=True,
        config_file="z.json5", overrides=(("transport/unicast/max_links", "2"),))
    defaults = options_from_args(parser.parse_args([]))
    assert defaults == BusOptions()
    assert defaults.multicast is False and defaults.mode == "peer"


# ---- swarm router as a subprocess ----
def _read_line(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        if not sel.select(timeout_s):
            raise TimeoutError(f"no line from {proc.args} within {timeout_s} s")
    return proc.stdout.readline()


def _stop(proc: subprocess.Popen[str]) -> None:
    """SIGTERM the process group, then SIGKILL it if it has not gone within 5 s."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()


def test_router_relays_between_clients_and_stops_on_sigint(zenoh_endpoint: str) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "swarm.cli", "router", "--listen", zenoh_endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )
    try:
        line = _read_line(proc, 20.0)
        assert line.startswith(f"{READY_PREFIX} listen={zenoh_endpoint} zid="), line
        client = BusOptions(mode="client", connect=(zenoh_endpoint,))
        inbox, callback = _collector()
        with Bus.open(client) as a, Bus.open(client) as b:
            assert a.routers() and a.peers() == []
            key = keys.ctl_key(SWARM)
            b.subscribe(key, Control, callback)
            pub = a.publisher(key)
            _sync(a, b)
            for seq in range(3):
                pub.put(Control(issuer="ground", t_ns=seq, seq=seq, action="hold"))
            assert [inbox.get(timeout=WAIT_S)[1].seq for _ in range(3)] == [0, 1, 2]
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=10) == 0
        assert proc.stdout is not None and proc.stdout.read() == ""  # one line only
    finally:
        _stop(proc)


def test_router_reports_busy_port(zenoh_endpoint: str, capsys: pytest.CaptureFixture[str]) -> None:
    # a known SIGINT handler first: a pytest started in the background by a shell without
    # job control inherits SIGINT ignored (and failed here on SIG_IGN, not on the router)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with Bus.open(BusOptions(listen=(zenoh_endpoint,))):
            assert router_main(["--listen", zenoh_endpoint]) == 1
        restored = signal.getsignal(signal.SIGINT)
    finally:
        signal.signal(signal.SIGINT, before)
    err = capsys.readouterr().err
    assert err.startswith("swarm router: cannot open zenoh session (router)")
    assert "Address already in use" in err
    assert threading.current_thread() is threading.main_thread()
    assert restored is signal.default_int_handler  # handlers restored


def test_wait_settled_returns_once_gossip_has_connected_a_joiner_to_the_mesh(
        zenoh_endpoint: str) -> None:
    """c connects only to a; gossip then links it to b directly. After wait_settled, c
    sees both and a sample from c reaches b (the restart-gap scenario of issue 7)."""
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as a, \
            Bus.open(BusOptions(connect=(zenoh_endpoint,))) as b:
        inbox, callback = _collector()
        key = keys.agent_key(SWARM, "uav1", "pose")
        b.subscribe(key, Pose, callback)
        with Bus.open(BusOptions(connect=(zenoh_endpoint,))) as c:
            t0 = time.monotonic()
            assert c.wait_settled(quiet_s=0.3, timeout_s=5.0)
            assert time.monotonic() - t0 >= 0.3  # it did wait a quiet period
            assert set(c.peers()) == {a.zid, b.zid}, (c.peers(), a.zid, b.zid)
            pub = c.publisher(key, reliable=True)
            pub.put(_pose(0))
            assert inbox.get(timeout=WAIT_S)[1].seq == 0
        with pytest.raises(BusError, match="closed"):
            c.wait_settled()


def test_demux_one_subscription_for_many_handlers(pair: tuple[Bus, Bus]) -> None:
    """An agent host's demux: one zenoh subscription per key, each sample decoded once
    and handed to every handler (the same message object), a failing handler counted
    without starving the others, the subscription gone with its last handler."""
    a, b = pair
    demux = b.demux
    assert b.demux is demux
    key = keys.agent_key(SWARM, "uav1", "pose")
    got: dict[str, queue.Queue[object]] = {n: queue.Queue() for n in ("x", "y", "raw")}

    def broken(_key: str, _msg: Pose) -> None:
        raise RuntimeError("bug in one agent")

    hx = demux.subscribe(key, Pose, lambda _k, m: got["x"].put(m))
    demux.subscribe(key, Pose, broken)
    hy = demux.subscribe(key, Pose, lambda _k, m: got["y"].put(m))
    hraw = demux.subscribe_raw(key, lambda _k, p: got["raw"].put(p))
    assert demux.subscription_count() == 2  # the typed one and the raw one
    pub = a.publisher(key)
    _sync(a, b)
    pub.put(_pose(seq=1))
    mx, my = got["x"].get(timeout=WAIT_S), got["y"].get(timeout=WAIT_S)
    assert mx == _pose(seq=1) and my is mx  # decoded once for both
    assert got["raw"].get(timeout=WAIT_S) == encode(_pose(seq=1))
    assert b.callback_error_counts() == {key: 1}
    hx.undeclare()
    hx.undeclare()  # idempotent
    pub.put(_pose(seq=2))
    assert got["y"].get(timeout=WAIT_S).seq == 2
    assert got["raw"].get(timeout=WAIT_S) == encode(_pose(seq=2))
    assert got["x"].empty()
    hraw.undeclare()
    assert demux.subscription_count() == 1
    hy.undeclare()
    assert demux.subscription_count() == 1  # ``broken`` still holds the typed one
