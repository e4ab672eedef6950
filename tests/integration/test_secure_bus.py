"""Secure bus end to end: real zenoh sessions over TLS on 127.0.0.1 with the configs of
``swarm keys init`` (mutual TLS + access control), multicast off, a free port per test.

Two topologies (see swarm/security.py): a *mesh* where the sender is a peer connected
straight to each receiver (every receiver enforces the ACL), and a *star* where every
session is a client of a router-role node (the router enforces it).

"Nothing reaches" is shown without fixed sleeps: after the forged messages the sender
puts a *sentinel* on a key it owns, on the same session, with the same reliability and
priority. zenoh delivers one session's reliable samples in order over a transport, so once
the sentinel has arrived, every forged sample would have arrived before it had it not been
dropped.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import pytest
from conftest import free_port

from swarm import keys
from swarm.bus import Bus, BusError, BusOptions
from swarm.security import KeySet, init_keys, secure_bus_options

pytestmark = pytest.mark.integration

SWARM = "sec"
AGENTS = ("uav1", "uav2", "uav3")
WAIT_S = 5.0


class Inbox:
    """Every (key, payload) a raw subscriber got, with a bounded wait for a condition."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, payload: bytes) -> None:
        with self._cond:
            self.items.append((key, payload))
            self._cond.notify_all()

    def seen_keys(self) -> list[str]:
        with self._cond:
            return [key for key, _ in self.items]

    def wait_for(self, key: str, payload: bytes, timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while (key, payload) not in self.items:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


class AliveLog:
    """Liveliness events (key, alive) seen by a liveliness subscriber."""

    def __init__(self) -> None:
        self.events: list[tuple[str, bool]] = []
        self._cond = threading.Condition()

    def __call__(self, key: str, alive: bool) -> None:
        with self._cond:
            self.events.append((key, alive))
            self._cond.notify_all()

    def wait_for(self, key: str, timeout_s: float = WAIT_S) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while (key, True) not in self.events:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


@pytest.fixture(scope="module")
def keyset(tmp_path_factory: pytest.TempPathFactory) -> KeySet:
    return init_keys(
        tmp_path_factory.mktemp("keys") / SWARM, swarm=SWARM, agents=AGENTS, sims=("sim",)
    )


@pytest.fixture(scope="module")
def ed_keyset(tmp_path_factory: pytest.TempPathFactory) -> KeySet:
    return init_keys(
        tmp_path_factory.mktemp("edkeys") / SWARM, swarm=SWARM, agents=AGENTS, key_type="ed25519"
    )


@pytest.fixture(scope="module")
def rogue_keyset(tmp_path_factory: pytest.TempPathFactory) -> KeySet:
    """Same swarm and role names, another CA: what an outsider can make on their own."""
    return init_keys(tmp_path_factory.mktemp("rogue") / SWARM, swarm=SWARM, agents=AGENTS)


def _tls() -> str:
    return f"tls/127.0.0.1:{free_port()}"


class Net:
    """Receivers (a ground 'recorder' and an agent) and a way to attach senders.

    mesh: each receiver is a peer listening on its own port; a sender is a peer that
    connects to every receiver directly. star: a router-role node listens; receivers and
    senders are its clients.
    """

    def __init__(self, ks: KeySet, topology: str, stack: contextlib.ExitStack) -> None:
        self.ks = ks
        self.topology = topology
        self._stack = stack
        self.recorder = Inbox()  # a raw subscriber on swarm/<s>/**, as the recorder has
        self.agent = Inbox()  # uav3 as an agent: subscribes widely too
        if topology == "star":
            self.router_ep = _tls()
            self._open("router", listen=(self.router_ep,))
            ground = self._open("ground", connect=(self.router_ep,), client=True)
            uav3 = self._open("uav3", connect=(self.router_ep,), client=True)
            self.sender_connect: tuple[str, ...] = (self.router_ep,)
        else:
            ground_ep, uav3_ep = _tls(), _tls()
            ground = self._open("ground", listen=(ground_ep,))
            uav3 = self._open("uav3", listen=(uav3_ep,))
            self.sender_connect = (ground_ep, uav3_ep)
        self.ground = ground
        ground.subscribe_raw(keys.swarm_glob(SWARM), self.recorder)
        uav3.subscribe_raw(keys.swarm_glob(SWARM), self.agent)
        self.alive = AliveLog()
        ground.subscribe_liveliness(keys.swarm_glob(SWARM), self.alive, history=True)

    def _open(self, role: str, *, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (),
              client: bool = False) -> Bus:
        opts = secure_bus_options(self.ks.out_dir, role, listen=listen, connect=connect)
        if client:
            opts = replace(opts, mode="client")
        return self._stack.enter_context(Bus.open(opts))

    def sender(self, role: str) -> Bus:
        return self._open(role, connect=self.sender_connect, client=self.topology == "star")

    def receivers(self) -> tuple[Inbox, Inbox]:
        return self.recorder, self.agent


def _until_delivered(bus: Bus, key: str, inboxes: tuple[Inbox, ...]) -> None:
    """Put probes on ``key`` until every inbox got one (routes and ACL caches are set up)."""
    deadline = time.monotonic() + WAIT_S
    n = 0
    while True:
        payload = f"probe-{n}".encode()
        bus.put_raw(key, payload, reliable=True)
        if all(inbox.wait_for(key, payload, timeout_s=0.2) for inbox in inboxes):
            return
        n += 1
        assert time.monotonic() < deadline, f"{key} never reached the receivers"


@pytest.fixture(params=["mesh", "star"])
def net(request: pytest.FixtureRequest, keyset: KeySet) -> Iterator[Net]:
    with contextlib.ExitStack() as stack:
        yield Net(keyset, request.param, stack)


def _forge_then_sentinel(bus: Bus, forged: list[str], own_key: str, inboxes: tuple[Inbox, ...]):
    for i, key in enumerate(forged):
        bus.put_raw(key, f"forged-{i}".encode(), reliable=True)
    bus.put_raw(own_key, b"sentinel", reliable=True)
    for inbox in inboxes:
        assert inbox.wait_for(own_key, b"sentinel"), f"sentinel on {own_key} never arrived"


def test_agent_cannot_put_on_another_agents_keys_or_ctl(net: Net) -> None:
    inboxes = net.receivers()
    uav2 = net.sender("uav2")
    own = keys.agent_key(SWARM, "uav2", "pose")
    _until_delivered(uav2, own, inboxes)
    forged = [
        keys.agent_key(SWARM, "uav1", "pose"),
        keys.agent_key(SWARM, "uav1", "cmd"),
        keys.agent_key(SWARM, "uav3", "pose"),
        keys.ctl_key(SWARM),
        f"swarm/{SWARM}/_ground/alive/recorder",
    ]
    _forge_then_sentinel(uav2, forged, own, inboxes)
    for inbox in inboxes:
        leaked = [k for k, p in inbox.items if p.startswith(b"forged")]
        assert leaked == [], f"forged samples got through: {leaked}"

    # Positive control: the same receivers do get uav1's pose when uav1 sends it.
    uav1 = net.sender("uav1")
    _until_delivered(uav1, keys.agent_key(SWARM, "uav1", "pose"), inboxes)


def test_only_ground_may_put_ctl(net: Net) -> None:
    inboxes = net.receivers()
    uav1 = net.sender("uav1")
    own = keys.agent_key(SWARM, "uav1", "status")
    _until_delivered(uav1, own, inboxes)
    _forge_then_sentinel(uav1, [keys.ctl_key(SWARM)], own, inboxes)
    for inbox in inboxes:
        assert keys.ctl_key(SWARM) not in inbox.seen_keys()

    operator = net.sender("ground")  # a second ground session, as `swarm monitor` would be
    _until_delivered(operator, keys.ctl_key(SWARM), (net.agent,))


def test_liveliness_token_on_a_foreign_key_is_dropped(net: Net) -> None:
    uav2 = net.sender("uav2")
    _until_delivered(uav2, keys.agent_key(SWARM, "uav2", "pose"), net.receivers())
    forged = uav2.liveliness_token(keys.alive_key(SWARM, "uav1"))
    own = uav2.liveliness_token(keys.alive_key(SWARM, "uav2"))
    assert net.alive.wait_for(keys.alive_key(SWARM, "uav2"))
    assert (keys.alive_key(SWARM, "uav1"), True) not in net.alive.events
    forged.undeclare()
    own.undeclare()

    uav1 = net.sender("uav1")  # positive control: the owner's token is seen
    forged_ground = uav1.liveliness_token(f"swarm/{SWARM}/_recorder/alive")
    uav1.liveliness_token(f"swarm/{SWARM}/uav1/alive/bridge")
    assert net.alive.wait_for(f"swarm/{SWARM}/uav1/alive/bridge")
    assert (f"swarm/{SWARM}/_recorder/alive", True) not in net.alive.events
    forged_ground.undeclare()

    # Ground processes own the "_" slots: the recorder's and the monitor's tokens are seen.
    recorder = net.sender("ground")
    recorder.liveliness_token(f"swarm/{SWARM}/_recorder/alive")
    recorder.liveliness_token(f"swarm/{SWARM}/_ground/alive/monitor")
    assert net.alive.wait_for(f"swarm/{SWARM}/_recorder/alive")
    assert net.alive.wait_for(f"swarm/{SWARM}/_ground/alive/monitor")


def test_sim_role_may_put_every_uwb_and_nothing_else(keyset: KeySet) -> None:
    with contextlib.ExitStack() as stack:
        net = Net(keyset, "mesh", stack)
        sim = net.sender("sim")
        inboxes = net.receivers()
        _until_delivered(sim, keys.agent_key(SWARM, "uav1", "uwb"), inboxes)
        _forge_then_sentinel(
            sim,
            [keys.agent_key(SWARM, "uav1", "pose"), keys.ctl_key(SWARM)],
            keys.agent_key(SWARM, "uav2", "uwb"),
            inboxes,
        )
        for inbox in inboxes:
            assert not [k for k, p in inbox.items if p.startswith(b"forged")]


def test_ed25519_key_set_works_and_enforces(ed_keyset: KeySet) -> None:
    with contextlib.ExitStack() as stack:
        net = Net(ed_keyset, "mesh", stack)
        inboxes = net.receivers()
        uav2 = net.sender("uav2")
        own = keys.agent_key(SWARM, "uav2", "pose")
        _until_delivered(uav2, own, inboxes)
        _forge_then_sentinel(uav2, [keys.agent_key(SWARM, "uav1", "pose")], own, inboxes)
        for inbox in inboxes:
            assert keys.agent_key(SWARM, "uav1", "pose") not in inbox.seen_keys()


def _attacker_options(kind: str, endpoint: str, ks: KeySet, rogue: KeySet) -> BusOptions:
    """A client session that tries to join ``endpoint`` without a valid member certificate.

    Every TLS variant trusts *our* CA, so the only thing that can fail is the listener's
    check of the client's certificate (mutual TLS), not the client's check of the server.
    """
    tls_port = endpoint.removeprefix("tls/")
    base = [("connect/timeout_ms", "1500"), ("listen/endpoints", "[]")]
    ca = f'"{ks.ca_cert_path}"'
    if kind == "plain-tcp":
        return BusOptions(mode="client", connect=(f"tcp/{tls_port}",), overrides=tuple(base))
    if kind == "tls-no-cert":
        return BusOptions(
            mode="client", connect=(endpoint,),
            overrides=(*base, ("transport/link/tls/root_ca_certificate", ca)),
        )
    if kind == "cert-from-other-ca":
        # A well-formed uav1 certificate (CN, SAN, usages all right) signed by another CA.
        rogue_uav1 = rogue.role("uav1")
        return BusOptions(
            mode="client", connect=(endpoint,), config_file=rogue_uav1.config_path,
            overrides=(*base, ("transport/link/tls/root_ca_certificate", ca)),
        )
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["plain-tcp", "tls-no-cert", "cert-from-other-ca"])
@pytest.mark.parametrize("topology", ["mesh", "star"])
def test_session_without_a_member_certificate_is_refused(
    kind: str, topology: str, keyset: KeySet, rogue_keyset: KeySet
) -> None:
    endpoint = _tls()
    listener_role = "router" if topology == "star" else "ground"
    listener = secure_bus_options(keyset.out_dir, listener_role, listen=(endpoint,))
    recorder = Inbox()
    with Bus.open(listener) as node:
        node.subscribe_raw(keys.swarm_glob(SWARM), recorder)
        with pytest.raises(BusError, match=r"Unable to connect|Timeout"):
            intruder = Bus.open(_attacker_options(kind, endpoint, keyset, rogue_keyset))
            intruder.close()  # only reached if it wrongly got in
        # The handshake failed on the listener's side too: no transport was ever admitted.
        assert node.peers() == [] and node.routers() == []
        # And a member still gets in on the same endpoint (the refusal is not a dead port).
        member = secure_bus_options(keyset.out_dir, "uav1", connect=(endpoint,))
        with Bus.open(replace(member, mode="client")) as uav1:
            _until_delivered(uav1, keys.agent_key(SWARM, "uav1", "pose"), (recorder,))
        assert not [k for k, p in recorder.items if not p.startswith(b"probe")]


def test_secure_configs_refuse_plain_tcp_endpoints(keyset: KeySet) -> None:
    """The TLS-only whitelist: a tcp/ endpoint slipped in via --listen fails loudly."""
    opts = secure_bus_options(keyset.out_dir, "uav1")
    bad = replace(opts, listen=(f"tcp/127.0.0.1:{free_port()}",))
    with pytest.raises(BusError, match="tcp"):
        Bus.open(bad).close()


def test_peers_that_meet_through_one_node_mesh_and_still_enforce(keyset: KeySet) -> None:
    """`swarm up --secure` without a router: every process connects to the launcher's
    endpoint only; the role configs make each peer listen on an ephemeral loopback TLS
    port so gossip lets the peers connect to each other (zenoh peers do not relay between
    peers). Each receiving peer then checks the sender's certificate itself."""
    hub_ep = _tls()
    with contextlib.ExitStack() as stack:
        def peer(role: str, **kw: tuple[str, ...]) -> Bus:
            return stack.enter_context(Bus.open(secure_bus_options(keyset.out_dir, role, **kw)))

        hub = peer("ground", listen=(hub_ep,))
        uav3 = peer("uav3", connect=(hub_ep,))
        agent = Inbox()
        uav3.subscribe_raw(keys.swarm_glob(SWARM), agent)
        hub_inbox = Inbox()
        hub.subscribe_raw(keys.swarm_glob(SWARM), hub_inbox)
        uav1 = peer("uav1", connect=(hub_ep,))
        uav2 = peer("uav2", connect=(hub_ep,))
        _until_delivered(uav1, keys.agent_key(SWARM, "uav1", "pose"), (agent, hub_inbox))
        own = keys.agent_key(SWARM, "uav2", "pose")
        _until_delivered(uav2, own, (agent, hub_inbox))
        # uav3 heard uav1 and uav2 over direct transports, not through the hub.
        assert len(uav3.peers()) >= 3
        _forge_then_sentinel(uav2, [keys.agent_key(SWARM, "uav1", "pose")], own, (agent,))
        assert not [k for k, p in agent.items if p.startswith(b"forged")]
