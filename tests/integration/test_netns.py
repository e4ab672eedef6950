"""Several hosts on one machine: every UAV in its own network namespace, the ground station
in another, the simulated vehicles (the UAVs' autopilots) in a third kind, all joined by
veth pairs to a Linux bridge in a switch namespace. Zenoh traffic goes only through the
router: every process is a zenoh *client* of ``swarm router`` on the ground's address.

Addresses: one 10.x.y.0/24 subnet, only inside the test's own namespaces (the root
namespace gets no address and no route; nothing leaves the machine). Names are unique per
run and every namespace is deleted in a finally (deleting a namespace deletes its veths).

Impairment (issue 7: 5 % loss and 20 ms delay on every UAV link, both directions):

- with ``tc netem`` (where the kernel has it): ``netem loss 5% delay 20ms`` on every UAV's
  and the ground's and the vehicles' eth0 (all of their traffic, MAVLink included);
- without netem (CONFIG_NET_SCH_NETEM unset, as on this project's machines): the loss on
  the wire with nftables, ``numgen random mod 100 < 5 drop`` on each UAV's eth0 for the
  packets to and from the ground station (both directions), and the delay in userspace: a
  delaying TCP relay (``_delay_relay.py``) in the ground namespace that every UAV process
  (agent, bridge) connects to instead of the router, and that hands each byte to the
  router, or back, 20 ms after it read it. The UAV <-> vehicles MAVLink datagrams are not
  impaired there: bridge and autopilot sit on the same airframe (a serial or on-board
  Ethernet link); they cross a veth only because one process simulates every vehicle.

The impaired test prints which of the two it used. Skipped, with the reason, where
namespaces cannot be made (not root, no ``ip``, no CAP_SYS_ADMIN), or where neither netem
nor nft is there. The relay itself is tested on loopback below.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from _delay_relay import DelayRelay
from _swarm import Netns, assert_nothing_lost, monitor_snapshot, report_json, start_monitor, swarm

from agents.launch.supervisor import Child, stop_all

pytestmark = [pytest.mark.integration]

IDS = ("uav1", "uav2", "uav3", "uav4")
LOSS_PCT = 5
DELAY_MS = 20.0
#: The delaying relay's port on the ground's address (the router has 7447).
RELAY_PORT = 7448
RELAY = Path(__file__).resolve().with_name("_delay_relay.py")


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    done = subprocess.run(list(argv), capture_output=True, text=True, timeout=20, check=False)
    if check and done.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)}: {done.stderr.strip() or done.stdout.strip()}")
    return done


def _can_netns() -> str | None:
    """None if network namespaces can be made here, else why not."""
    if shutil.which("ip") is None:
        return "no `ip` command (apt-get install iproute2)"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"fvp{os.getpid() % 100000}"
    done = _run("ip", "netns", "add", probe, check=False)
    if done.returncode != 0:
        return f"`ip netns add` not permitted: {done.stderr.strip()}"
    _run("ip", "netns", "del", probe, check=False)
    return None


@contextlib.contextmanager
def _topology() -> Iterator[Netns]:
    """Namespaces, veths, the bridge; all deleted on exit."""
    why = _can_netns()
    if why is not None:
        pytest.skip(why)
    tag = f"fv{os.getpid() % 1000}{random.randrange(100):02d}"  # short: interface names <= 15
    net = f"10.{random.randrange(64, 250)}.{random.randrange(1, 250)}"
    names = {"ground": f"{tag}g", "sim": f"{tag}s", "switch": f"{tag}w",
             **{a: f"{tag}u{k + 1}" for k, a in enumerate(IDS)}}
    hosts = {"ground": 1, "sim": 2, **{a: 11 + k for k, a in enumerate(IDS)}}
    made: list[str] = []
    try:
        for ns in names.values():
            _run("ip", "netns", "add", ns)
            made.append(ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        sw = names["switch"]
        _run("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        _run("ip", "-n", sw, "link", "set", "br0", "up")
        for role, host in hosts.items():
            ns = names[role]
            port = f"p{host}"
            _run("ip", "link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port,
                 "netns", sw)
            _run("ip", "-n", ns, "addr", "add", f"{net}.{host}/24", "dev", "eth0")
            _run("ip", "-n", ns, "link", "set", "eth0", "up")
            _run("ip", "-n", sw, "link", "set", port, "master", "br0")
            _run("ip", "-n", sw, "link", "set", port, "up")
        yield Netns(ground=names["ground"], sim=names["sim"],
                    uav={a: names[a] for a in IDS}, router_ip=f"{net}.1", sim_ip=f"{net}.2")
    finally:
        for ns in made:
            _run("ip", "netns", "del", ns, check=False)
        left = _run("ip", "netns", "list", check=False).stdout
        assert tag not in left, f"namespaces left behind: {left}"


@dataclass
class Impairment:
    """What ``_impair`` set up: ``how`` for the printed line; ``relay``: the delay still
    has to come from the userspace relay (no netem)."""

    how: str
    relay: bool


def _impair(n: Netns) -> Impairment:
    """5 % loss + 20 ms delay on each UAV's link, both directions (see the module doc)."""
    uavs = list(n.uav.values())
    netem_args = ("netem", "loss", f"{LOSS_PCT}%", "delay", f"{DELAY_MS:g}ms")
    netem = _run("ip", "netns", "exec", uavs[0], "tc", "qdisc", "add", "dev", "eth0", "root",
                 *netem_args, check=False)
    if netem.returncode == 0:
        for ns in uavs[1:]:
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                 *netem_args)
        # the other direction: the same qdisc on the ground's and the vehicles' links
        for ns in (n.ground, n.sim):
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                 *netem_args)
        return Impairment(f"tc netem loss {LOSS_PCT}% delay {DELAY_MS:g}ms on every link", False)
    if shutil.which("nft") is None:
        pytest.skip(f"no netem ({netem.stderr.strip()}) and no nft for random loss "
                    "(apt-get install nftables)")
    g = n.router_ip  # the ground station: router (and relay) address
    rules = ("add table inet fvimp\n"
             "add chain inet fvimp o { type filter hook output priority 0 ; }\n"
             "add chain inet fvimp i { type filter hook input priority 0 ; }\n"
             f'add rule inet fvimp o oifname "eth0" ip daddr {g} '
             f"numgen random mod 100 < {LOSS_PCT} drop\n"
             f'add rule inet fvimp i iifname "eth0" ip saddr {g} '
             f"numgen random mod 100 < {LOSS_PCT} drop\n")
    for ns in uavs:
        done = subprocess.run(["ip", "netns", "exec", ns, "nft", "-f", "-"], input=rules,
                              capture_output=True, text=True, timeout=20, check=False)
        if done.returncode != 0:
            pytest.skip(f"no netem ({netem.stderr.strip()}) and nft refused: {done.stderr}")
    why = netem.stderr.strip() or "no netem"
    return Impairment(
        f"no netem ({why}): nftables random {LOSS_PCT}% loss each way on the UAV <-> ground "
        f"packets + userspace TCP relay delaying each direction {DELAY_MS:g} ms; "
        "MAVLink (on board) unimpaired", True)


@contextlib.contextmanager
def _relay(n: Netns, logs: Path) -> Iterator[Child]:
    """The delaying relay in the ground namespace, ``n.uav_connect`` pointing at it."""
    child = Child("relay", [*n.prefix(n.ground), sys.executable, str(RELAY), "--listen",
                            f"{n.router_ip}:{RELAY_PORT}", "--to", f"{n.router_ip}:7447",
                            "--delay-ms", repr(DELAY_MS)], logs / "relay.log")
    try:
        child.start()
        child.wait_line(lambda line: line.startswith("ready "), 20.0)
        n.uav_connect = f"tcp/{n.router_ip}:{RELAY_PORT}"
        yield child
    finally:
        n.uav_connect = None
        stop_all([child], timeout_s=8.0)


def _relay_stats(child: Child) -> dict[str, object]:
    for line in child.log_text().splitlines():
        if line.startswith('{"relay"'):
            return dict(json.loads(line)["relay"])
    return {}


def _zenoh_peers(n: Netns, ns: str) -> set[str]:
    """Remote ends of the established TCP connections in ``ns`` (ss, iproute2)."""
    out = _run("ip", "netns", "exec", ns, "ss", "-Htn", "state", "established").stdout
    return {line.split()[-1] for line in out.splitlines() if line.strip()}


def _fly(tmp_path: Path, impaired: bool) -> None:
    mcap = tmp_path / "ground.mcap"
    with _topology() as n:
        imp = _impair(n) if impaired else Impairment("none", False)
        relay_child: Child | None = None
        with contextlib.ExitStack() as stack:
            if imp.relay:
                relay_child = stack.enter_context(_relay(n, tmp_path / "logs"))
            s = stack.enter_context(swarm(tmp_path, recorders={"recorder": mcap}, router=True,
                                          mode="client", netns=n))
            s.up()
            # Only through the router (via the relay, if any): every UAV's TCP
            # connections end there.
            hub = f"{n.router_ip}:{RELAY_PORT if imp.relay else 7447}"
            for agent, ns in n.uav.items():
                peers = _zenoh_peers(n, ns)
                assert peers and peers <= {hub}, (agent, peers)
            obs = s.obs
            assert obs is not None
            if impaired:  # links may HOLD now and then: do not insist on all tracking
                obs.send("start")
            else:
                s.start_flying()
            t0 = time.monotonic_ns()
            s.fly_for(6.0)
            if relay_child is not None and not relay_child.running():
                raise relay_child.failure("exited during the flight")
            snap = monitor_snapshot(s, start_monitor(s, wait_s=1.5))
            assert {a["agent"] for a in snap["agents"] if a["alive"]} == set(IDS), snap
            holds = {a: [st for st in obs.since(a, "status", t0) if st.mode == "hold"]
                     for a in IDS}
            s.land()
        verdict = report_json(mcap, tmp_path / "report")
        reasons = sorted({st.hold_reason.split(" (")[0] for h in holds.values() for st in h})
        relay = ""
        if relay_child is not None:
            st = _relay_stats(relay_child)
            relay = (f", relay {st.get('connections')} connections, "
                     f"{st.get('bytes_up')} B up / {st.get('bytes_down')} B down, "
                     f"worst lateness past the 20 ms {st.get('late_ms_max', float('nan')):.1f} ms")
            # every UAV process (agent + bridge) went through it
            assert int(st.get("connections", 0)) >= 2 * len(IDS), st  # type: ignore[call-overload]
        print(f"\nnetns ({imp.how}): links_held={verdict['links_held']} "
              f"min margin {verdict['min_margin_m']:.3f} m, hold statuses "
              f"{ {a: len(h) for a, h in holds.items()} } {reasons}, "
              f"pipeline latency ms {verdict['latency_ms'].get('pipeline')}{relay}")
        # Nothing lost: zenoh over TCP retransmits what the link drops.
        assert_nothing_lost(mcap, agents=IDS)
        if verdict["links_held"] is not True:
            # Allowed only as a safe HOLD that says why: every hold status gives a reason,
            # and nobody came within the hard collision radius.
            assert all(st.hold_reason for h in holds.values() for st in h), holds
            assert any(holds.values()), verdict
            assert verdict["min_distance_m"] > s.sc.collision.r_h_m, verdict


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_swarm_across_namespaces_only_through_the_router(tmp_path: Path) -> None:
    _fly(tmp_path, impaired=False)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_swarm_across_namespaces_with_loss_and_delay_holds_or_holds_safely(
        tmp_path: Path) -> None:
    _fly(tmp_path, impaired=True)


# --------------------------------------------------------------------------- the relay


class _Recorder:
    """A TCP server on loopback that stamps each read (monotonic ns, bytes so far) and
    echoes it at once; the other end of the relay in the test below."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(10.0)
        self.arrivals: list[tuple[int, int]] = []
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        try:
            conn, _ = self.sock.accept()
            with conn:
                conn.settimeout(10.0)
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                total = 0
                while data := conn.recv(65536):
                    total += len(data)
                    self.arrivals.append((time.monotonic_ns(), total))
                    conn.sendall(data)
        except BaseException as err:  # the test asserts there was none
            self.error = err
        finally:
            self.sock.close()


def _arrival_ns(arrivals: list[tuple[int, int]], offset: int) -> int:
    """When the stream had delivered ``offset`` bytes."""
    return next(t for t, total in arrivals if total >= offset)


@pytest.mark.timeout(30)
def test_delay_relay_delays_each_direction_in_order_without_throttling() -> None:
    delay_s = DELAY_MS / 1e3
    server = _Recorder()
    n_chunks, gap_s = 60, 0.002
    rng = random.Random(7)
    chunks = [rng.randbytes(rng.randrange(1, 4096)) for _ in range(n_chunks)]
    ends = [sum(len(c) for c in chunks[: k + 1]) for k in range(n_chunks)]
    with DelayRelay(("127.0.0.1", 0), server.sock.getsockname()[:2], delay_s) as relay:
        assert relay.address is not None
        cli = socket.create_connection(relay.address, timeout=10.0)
        cli.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        back: list[tuple[int, int]] = []
        received = bytearray()

        def read_back() -> None:
            while data := cli.recv(65536):
                received.extend(data)
                back.append((time.monotonic_ns(), len(received)))

        reader = threading.Thread(target=read_back, daemon=True)
        reader.start()
        sent_ns = []
        t0 = time.monotonic()
        for c in chunks:  # paced: a stream of small writes, as zenoh's frames are
            sent_ns.append(time.monotonic_ns())
            cli.sendall(c)
            time.sleep(gap_s)  # pacing the writes, not a synchronisation
        cli.shutdown(socket.SHUT_WR)  # half-close: the relay forwards the EOF, the server
        reader.join(10.0)  # closes, and that EOF comes back through the relay
        elapsed_s = time.monotonic() - t0
        cli.close()
        assert not reader.is_alive(), "the relay did not forward the end of the stream"
        stats = relay.stats
    server.thread.join(10.0)
    assert server.error is None, server.error
    assert bytes(received) == b"".join(chunks)  # intact, in order, both ways
    up_ms = [(_arrival_ns(server.arrivals, e) - t) / 1e6
             for e, t in zip(ends, sent_ns, strict=True)]
    down_ms = [(_arrival_ns(back, e) - _arrival_ns(server.arrivals, e)) / 1e6 for e in ends]
    med = sorted(up_ms)[n_chunks // 2], sorted(down_ms)[n_chunks // 2]
    print(f"\nrelay {DELAY_MS:g} ms: up min/median/max {min(up_ms):.1f}/{med[0]:.1f}/"
          f"{max(up_ms):.1f} ms, down {min(down_ms):.1f}/{med[1]:.1f}/{max(down_ms):.1f} ms, "
          f"{n_chunks} chunks in {elapsed_s * 1e3:.0f} ms, worst lateness "
          f"{stats.late_ms_max:.2f} ms")
    # each direction delayed by at least the delay (0.1 ms: float rounding of the clocks)
    assert min(up_ms) >= DELAY_MS - 0.1 and min(down_ms) >= DELAY_MS - 0.1, (up_ms, down_ms)
    # ... and not much more (a shared 2-core machine: slack for the scheduler)
    assert med[0] < DELAY_MS + 10 and med[1] < DELAY_MS + 10, (up_ms, down_ms)
    assert max(up_ms) < DELAY_MS + 150 and max(down_ms) < DELAY_MS + 150, (up_ms, down_ms)
    # pipelined, not 20 ms per chunk in series (that would take >= 2 x 60 x 20 ms = 2.4 s)
    assert elapsed_s < n_chunks * gap_s + 1.0, elapsed_s
    assert stats.connections == 1 and stats.bytes_up == stats.bytes_down == ends[-1], stats


@pytest.mark.timeout(30)
def test_delay_relay_closes_a_client_when_the_target_refuses() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        dead = probe.getsockname()[:2]  # closed below: nothing listens there any more
    with DelayRelay(("127.0.0.1", 0), dead, DELAY_MS / 1e3) as relay:
        assert relay.address is not None
        with socket.create_connection(relay.address, timeout=10.0) as cli:
            cli.settimeout(10.0)
            assert cli.recv(1) == b""  # closed, not hung
        assert relay.stats.refused == 1 and relay.stats.connections == 0
