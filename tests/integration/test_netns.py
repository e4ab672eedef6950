"""Several hosts on one machine: every UAV in its own network namespace, the ground station
in another, the simulated vehicles (the UAVs' autopilots) in a third kind, all joined by
veth pairs to a Linux bridge in a switch namespace. Zenoh traffic goes only through the
router: every process is a zenoh *client* of ``swarm router`` on the ground's address.

Addresses: one 10.x.y.0/24 subnet, only inside the test's own namespaces (the root
namespace gets no address and no route; nothing leaves the machine). Names are unique per
run and every namespace is deleted in a finally (deleting a namespace deletes its veths).

Impairment: ``tc netem`` 5 % loss and 20 ms delay on every UAV link, both directions. Where
the kernel has no netem (CONFIG_NET_SCH_NETEM unset, as on some CI kernels) the loss half is
made with nftables (``numgen random mod 100 < 5 drop``, both directions) and the delay is
not emulated; the test says which it used. Skipped, with the reason, where namespaces cannot
be made (not root, no ``ip``, no CAP_SYS_ADMIN).
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from _swarm import Netns, assert_nothing_lost, monitor_snapshot, report_json, start_monitor, swarm

pytestmark = [pytest.mark.integration, pytest.mark.slow]

IDS = ("uav1", "uav2", "uav3", "uav4")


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


@contextmanager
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


def _impair(n: Netns) -> str:
    """5 % loss + 20 ms delay on each UAV's link, both directions; returns what was used."""
    uavs = list(n.uav.values())
    netem = _run("ip", "netns", "exec", uavs[0], "tc", "qdisc", "add", "dev", "eth0", "root",
                 "netem", "loss", "5%", "delay", "20ms", check=False)
    if netem.returncode == 0:
        for ns in uavs[1:]:
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                 "netem", "loss", "5%", "delay", "20ms")
        # the other direction: the same qdisc on the ground's and the vehicles' links
        for ns in (n.ground, n.sim):
            _run("ip", "netns", "exec", ns, "tc", "qdisc", "add", "dev", "eth0", "root",
                 "netem", "loss", "5%", "delay", "20ms")
        return "tc netem loss 5% delay 20ms"
    if shutil.which("nft") is None:
        pytest.skip(f"no netem ({netem.stderr.strip()}) and no nft for random loss "
                    "(apt-get install nftables)")
    rules = ("add table inet fvimp\n"
             "add chain inet fvimp o { type filter hook output priority 0 ; }\n"
             "add chain inet fvimp i { type filter hook input priority 0 ; }\n"
             'add rule inet fvimp o oifname "eth0" numgen random mod 100 < 5 drop\n'
             'add rule inet fvimp i iifname "eth0" numgen random mod 100 < 5 drop\n')
    for ns in uavs:
        done = subprocess.run(["ip", "netns", "exec", ns, "nft", "-f", "-"], input=rules,
                              capture_output=True, text=True, timeout=20, check=False)
        if done.returncode != 0:
            pytest.skip(f"no netem ({netem.stderr.strip()}) and nft refused: {done.stderr}")
    return (f"nftables random 5% loss each way (no delay: {netem.stderr.strip() or 'no netem'}"
            f" - CONFIG_NET_SCH_NETEM unset?)")


def _zenoh_peers(n: Netns, ns: str) -> set[str]:
    """Remote ends of the established TCP connections in ``ns`` (ss, iproute2)."""
    out = _run("ip", "netns", "exec", ns, "ss", "-Htn", "state", "established").stdout
    return {line.split()[-1] for line in out.splitlines() if line.strip()}


def _fly(tmp_path: Path, impaired: bool) -> None:
    mcap = tmp_path / "ground.mcap"
    with _topology() as n:
        how = _impair(n) if impaired else "none"
        with swarm(tmp_path, recorders={"recorder": mcap}, router=True, mode="client",
                   netns=n) as s:
            s.up()
            # Only through the router: every UAV's TCP connections end at the router.
            router = f"{n.router_ip}:7447"
            for agent, ns in n.uav.items():
                peers = _zenoh_peers(n, ns)
                assert peers and peers <= {router}, (agent, peers)
            obs = s.obs
            assert obs is not None
            if impaired:  # links may HOLD now and then: do not insist on all tracking
                obs.send("start")
            else:
                s.start_flying()
            t0 = time.monotonic_ns()
            s.fly_for(6.0)
            snap = monitor_snapshot(s, start_monitor(s, wait_s=1.5))
            assert {a["agent"] for a in snap["agents"] if a["alive"]} == set(IDS), snap
            holds = {a: [st for st in obs.since(a, "status", t0) if st.mode == "hold"]
                     for a in IDS}
            s.land()
        verdict = report_json(mcap, tmp_path / "report")
        reasons = sorted({st.hold_reason.split(" (")[0] for h in holds.values() for st in h})
        print(f"\nnetns ({how}): links_held={verdict['links_held']} "
              f"min margin {verdict['min_margin_m']:.3f} m, hold statuses "
              f"{ {a: len(h) for a, h in holds.items()} } {reasons}, "
              f"pipeline latency ms {verdict['latency_ms'].get('pipeline')}")
        # Nothing lost: zenoh over TCP retransmits what the link drops.
        assert_nothing_lost(mcap, agents=IDS)
        if verdict["links_held"] is not True:
            # Allowed only as a safe HOLD that says why: every hold status gives a reason,
            # and nobody came within the hard collision radius.
            assert all(st.hold_reason for h in holds.values() for st in h), holds
            assert any(holds.values()), verdict
            assert verdict["min_distance_m"] > s.sc.collision.r_h_m, verdict


@pytest.mark.timeout(180)
def test_swarm_across_namespaces_only_through_the_router(tmp_path: Path) -> None:
    _fly(tmp_path, impaired=False)


@pytest.mark.timeout(180)
@pytest.mark.skipif(
    os.environ.get("CI") == "true" and os.environ.get("SWARM_NETNS_LOSS") != "1",
    reason="flaky on the shared 2-core CI machine: under 5 % loss one vehicle's take-off "
    "sometimes stalls below the airborne bound (2 of 5 CI runs; cause not found yet, "
    "see issue 7); run it with SWARM_NETNS_LOSS=1",
)
def test_swarm_across_namespaces_with_loss_and_delay_holds_or_holds_safely(
        tmp_path: Path) -> None:
    _fly(tmp_path, impaired=True)
