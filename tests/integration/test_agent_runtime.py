"""Two :class:`agents.agent.runtime.AgentRuntime` (uav3 and uav4 of the paper scenario) in
ONE process, over real zenoh sessions on 127.0.0.1.

The test's own session listens on a free port (multicast off); each runtime opens its own
session connecting to it. The test publishes both agents' ``uwb`` at 50 Hz and records
their ``cmd``, ``pose``, ``status`` and liveliness. Checked: both step once per sample and
report status, each uses the other's pose (uav3 senses uav4; uav4 has uav3 as a collision
candidate), and closing uav4 sends its final command and withdraws its token while uav3
runs on, stepping and noticing that uav4 went quiet.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from agents.agent.runtime import AgentRuntime
from swarm import keys
from swarm.bus import Bus, BusError, BusOptions
from swarm.config import load_scenario
from swarm.messages import AgentStatus, Pose, Uwb, VelocityCmd

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("paper")
SW = SCENARIO.swarm
IDS = ("uav3", "uav4")
RATE_HZ = 50.0
WAIT_S = 15.0


@dataclass
class Seen:
    """What the test's session received, by agent."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    cmds: dict[str, list[VelocityCmd]] = field(default_factory=lambda: {a: [] for a in IDS})
    poses: dict[str, list[Pose]] = field(default_factory=lambda: {a: [] for a in IDS})
    status: dict[str, list[AgentStatus]] = field(default_factory=lambda: {a: [] for a in IDS})
    alive: dict[str, bool] = field(default_factory=dict)

    def add(self, table: dict[str, list[object]], agent: str, msg: object) -> None:
        with self.cond:
            if agent in table:
                table[agent].append(msg)
                self.cond.notify_all()

    def wait(self, what: str, pred: Callable[[], bool]) -> None:
        with self.cond:
            if not self.cond.wait_for(pred, WAIT_S):
                raise AssertionError(f"timed out after {WAIT_S} s waiting for {what}")

    def steps(self, agent: str) -> list[VelocityCmd]:
        with self.cond:
            return [c for c in self.cmds[agent] if c.src_t_ns != 0]


@pytest.fixture
def ground(zenoh_endpoint: str) -> Iterator[tuple[Bus, Seen]]:
    seen = Seen()
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as bus:
        bus.subscribe(keys.kind_glob(SW, "cmd"), VelocityCmd,
                      lambda k, m: seen.add(seen.cmds, m.agent, m))
        bus.subscribe(keys.kind_glob(SW, "pose"), Pose,
                      lambda k, m: seen.add(seen.poses, m.agent, m))
        bus.subscribe(keys.kind_glob(SW, "status"), AgentStatus,
                      lambda k, m: seen.add(seen.status, m.agent, m))

        def on_alive(key: str, alive: bool) -> None:
            with seen.cond:
                seen.alive[keys.parse_key(key).agent or "?"] = alive
                seen.cond.notify_all()

        bus.subscribe_liveliness(keys.alive_glob(SW), on_alive)
        yield bus, seen


def _publish(pubs: dict[str, Any], seconds: float, agents: tuple[str, ...],
             sent: dict[str, set[int]], rng: np.random.Generator) -> None:
    """Own uwb samples at the agents' start positions (+ 3 cm noise), 50 Hz, absolute
    schedule; their t_ns go into ``sent``."""
    n = round(seconds * RATE_HZ)
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k / RATE_HZ - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        for a in agents:
            start = SCENARIO.agents[SCENARIO.agent_index(a)].start_pos_m
            x, y = np.asarray(start) + rng.normal(0.0, 0.03, 2)
            t_ns = time.time_ns()
            sent[a].add(t_ns)
            pos = (float(x), float(y), SCENARIO.altitude_m)
            pubs[a].put(Uwb(agent=a, t_ns=t_ns, seq=len(sent[a]), pos_m=pos, err_m=0.03))


@pytest.mark.parametrize("shared", [False, True], ids=["own-sessions", "shared-session"])
def test_two_runtimes_in_one_process_and_closing_one_leaves_the_other(
        ground: tuple[Bus, Seen], zenoh_endpoint: str, shared: bool) -> None:
    """Each runtime on its own session, or both on one shared Bus (an agent host): then
    closing uav4 undeclares only uav4's entities and leaves the session open."""
    bus, seen = ground
    opts = BusOptions(connect=(zenoh_endpoint,))
    rng = np.random.default_rng(3)
    sent: dict[str, set[int]] = {a: set() for a in IDS}
    with contextlib.ExitStack() as stack:
        host = stack.enter_context(Bus.open(opts)) if shared else None
        rt = {a: stack.enter_context(AgentRuntime(SCENARIO, a, bus=host) if shared
                                     else AgentRuntime(SCENARIO, a, opts)) for a in IDS}
        n_entities = len(host._entities) if host is not None else 0
        pubs = {a: bus.publisher(keys.agent_key(SW, a, "uwb"), reliable=True) for a in IDS}
        for a, pub in pubs.items():
            assert pub.wait_for_subscribers(WAIT_S), f"{a} did not subscribe its uwb"
        seen.wait("both alive", lambda: all(seen.alive.get(a) for a in IDS))

        _publish(pubs, 1.5, IDS, sent, rng)
        seen.wait("a cmd and a pose per sample, and status, from both", lambda: all(
            len([c for c in seen.cmds[a] if c.src_t_ns]) >= len(sent[a])
            and len(seen.poses[a]) >= len(sent[a]) and len(seen.status[a]) >= 3 for a in IDS))
        for a in IDS:
            steps = seen.steps(a)
            assert sorted(c.src_t_ns for c in steps) == sorted(sent[a]), f"{a}: one step a sample"
            assert all(c.mode == "idle" and c.vel_mps == (0.0, 0.0, 0.0) for c in steps)
            assert [c.seq for c in seen.cmds[a]] == sorted(c.seq for c in seen.cmds[a])
        # each uses the other's pose, from the other runtime of this process
        assert "uav4" in seen.steps("uav3")[-1].nbr_seq  # its out-neighbour
        assert "uav3" in seen.steps("uav4")[-1].nbr_seq  # a collision candidate (gated)

        rt["uav4"].close()
        assert not rt["uav4"].running and rt["uav3"].running
        if host is not None:  # uav4's own publishers, subscriptions and token are gone
            assert not host.closed and 0 < len(host._entities) < n_entities
        # close() has put the final command; its delivery to the ground is still on the way
        seen.wait("uav4's final command", lambda: seen.cmds["uav4"][-1].reason == "shutdown")
        with seen.cond:
            final = seen.cmds["uav4"][-1]
            n_uav4 = len(seen.cmds["uav4"])
        assert (final.reason, final.src_t_ns, final.vel_mps) == ("shutdown", 0, (0.0, 0.0, 0.0))
        seen.wait("uav4's token gone", lambda: seen.alive.get("uav4") is False)

        with seen.cond:
            n_status = len(seen.status["uav3"])
        before = set(sent["uav3"])
        _publish(pubs, 1.5, ("uav3",), sent, rng)
        new = sent["uav3"] - before
        seen.wait("uav3 stepping on after uav4 closed", lambda: {
            c.src_t_ns for c in seen.cmds["uav3"]} >= new and len(seen.status["uav3"])
            >= n_status + 3)
        last = seen.steps("uav3")[-1]
        assert "uav4" not in last.nbr_seq and "neighbour uav4 stale" in last.reason, last
        assert seen.alive.get("uav3") is True and rt["uav3"].running
        with seen.cond:
            assert len(seen.cmds["uav4"]) == n_uav4  # nothing after the final command
        rt["uav3"].close()
        if host is not None:  # the host's session outlives its runtimes, empty
            assert not host.closed and host._entities == []
    assert not rt["uav3"].running
    assert host is None or host.closed


def test_a_runtime_takes_bus_options_or_a_shared_bus_not_both() -> None:
    with pytest.raises(ValueError, match="uav3: give bus_options or a shared bus, not neither"):
        AgentRuntime(SCENARIO, "uav3")
    with pytest.raises(ValueError, match="not both"):
        AgentRuntime(SCENARIO, "uav3", BusOptions(), bus=object())


def test_a_runtime_that_cannot_open_raises_bus_error_and_holds_nothing(
        zenoh_endpoint: str) -> None:
    """A client with no router to reach: BusError from open (``swarm agent`` exits 1), no
    worker left, and close stays harmless."""
    rt = AgentRuntime(SCENARIO, "uav3", BusOptions(mode="client", connect=(zenoh_endpoint,)))
    with pytest.raises(BusError, match="cannot open zenoh session"):
        rt.open()
    assert not rt.running
    rt.close()
    with pytest.raises(RuntimeError, match="run"):
        rt.run(threading.Event())
