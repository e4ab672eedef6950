"""Four real ``swarm agent`` processes of the paper scenario over zenoh on 127.0.0.1.

The test process listens on a free port (multicast off), the agents connect to it. It
publishes each agent's ``uwb`` samples at 50 Hz from a batch-simulator trajectory
(``swarm.sim.simulate`` true positions plus seeded noise) and records every ``cmd``,
``pose`` and ``status``. Correctness is checked by recomputing every control step of every
agent with an independently built :class:`swarm.control.AgentController`, fed the
published sample named by the cmd's ``src_t_ns`` and the neighbour poses named by its
``nbr_seq``: outputs must agree within 1e-9.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
import pytest

from swarm import control, fov, keys
from swarm.bus import Bus, BusOptions
from swarm.config import load_scenario
from swarm.messages import AgentStatus, Control, Pose, Uwb, VehicleState, VelocityCmd, encode
from swarm.sim import simulate

pytestmark = pytest.mark.integration

SCENARIO = load_scenario("paper")
SW = SCENARIO.swarm
IDS = SCENARIO.ids
RATE_HZ = 50.0
PERIOD_S = 1.0 / RATE_HZ
STALE_S = SCENARIO.safety.stale_s
WAIT_S = 15.0
TRAJ = simulate(SCENARIO, duration_s=20.0)  # (T, n, 2) true positions at 50 Hz


# --------------------------------------------------------------------------- harness


class AgentProc:
    """One ``swarm agent`` process in its own process group (stopped by the test): one
    agent (``--id``), or an agent host of several (``--ids``), ready once every one of
    them printed its ready line."""

    def __init__(self, agent_ids: tuple[str, ...], endpoint: str) -> None:
        self.id = ",".join(agent_ids)
        who = ["--id", agent_ids[0]] if len(agent_ids) == 1 else ["--ids", self.id]
        self.err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - read on failure
        self.p = subprocess.Popen(
            [sys.executable, "-m", "swarm.cli", "agent", *who, "--scenario", "paper",
             "--connect", endpoint, "--log-level", "INFO"],
            stdout=subprocess.PIPE, stderr=self.err, text=True, start_new_session=True,
        )  # fmt: skip
        self.ready = threading.Event()
        self.ready_lines: list[str] = []
        self._expected = {f"ready agent {a} swarm {SW}" for a in agent_ids}
        threading.Thread(target=self._read, name=f"stdout-{self.id}", daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            if line.startswith("ready"):
                self.ready_lines.append(line.strip())
                if set(self.ready_lines) >= self._expected:
                    self.ready.set()

    def stderr(self) -> str:
        self.err.seek(0)
        return self.err.read()[-3000:]

    def signal(self, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.p.pid, sig)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.signal(signal.SIGTERM)
            try:
                self.p.wait(3.0)
            except subprocess.TimeoutExpired:
                self.signal(signal.SIGKILL)
                self.p.wait(3.0)
        self.err.close()


@dataclass
class Rx:
    """What the test received, by agent, with the test's monotonic receive time."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    cmds: dict[str, list[tuple[int, VelocityCmd]]] = field(default_factory=dict)
    poses: dict[str, dict[int, Pose]] = field(default_factory=dict)
    pose_rx: dict[str, list[int]] = field(default_factory=dict)
    status: dict[str, list[AgentStatus]] = field(default_factory=dict)
    alive: dict[str, bool] = field(default_factory=dict)

    def wait(self, what: str, pred: Callable[[], bool], timeout_s: float = WAIT_S) -> None:
        with self.cond:
            if not self.cond.wait_for(pred, timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@dataclass
class Feed:
    """Published uwb samples per agent: t_ns -> (pos_m, test mono publish time)."""

    samples: dict[str, dict[int, tuple[tuple[float, float, float], int]]]
    seq: dict[str, int]
    index: int = 0


class Swarm:
    """The test's bus plus the agents: four agent processes, or the ``hosts`` given (each
    a tuple of ids run by one ``swarm agent --ids`` process)."""

    def __init__(self, endpoint: str,
                 hosts: tuple[tuple[str, ...], ...] = tuple((a,) for a in IDS)) -> None:
        self.bus = Bus.open(BusOptions(listen=(endpoint,)))
        self.rx = Rx()
        rx = self.rx
        for a in IDS:
            rx.cmds[a], rx.poses[a], rx.pose_rx[a], rx.status[a] = [], {}, [], []

        def on_cmd(k: str, m: VelocityCmd) -> None:
            if m.agent != keys.parse_key(k).agent:
                return  # garbage of the flood test
            with rx.cond:
                rx.cmds[m.agent].append((time.monotonic_ns(), m))
                rx.cond.notify_all()

        def on_pose(k: str, m: Pose) -> None:
            if m.agent != keys.parse_key(k).agent:
                return  # garbage of the flood test
            with rx.cond:
                rx.poses[m.agent][m.seq] = m
                rx.pose_rx[m.agent].append(time.monotonic_ns())
                rx.cond.notify_all()

        def on_status(k: str, m: AgentStatus) -> None:
            if m.agent != keys.parse_key(k).agent:
                return
            with rx.cond:
                rx.status[m.agent].append(m)
                rx.cond.notify_all()

        def on_alive(key: str, alive: bool) -> None:
            with rx.cond:
                rx.alive[keys.parse_key(key).agent or "?"] = alive
                rx.cond.notify_all()

        self.bus.subscribe(keys.kind_glob(SW, "cmd"), VelocityCmd, on_cmd)
        self.bus.subscribe(keys.kind_glob(SW, "pose"), Pose, on_pose)
        self.bus.subscribe(keys.kind_glob(SW, "status"), AgentStatus, on_status)
        self.bus.subscribe_liveliness(keys.alive_glob(SW), on_alive)
        self.uwb = {a: self.bus.publisher(keys.agent_key(SW, a, "uwb"), reliable=True) for a in IDS}
        self.feed = Feed(samples={a: {} for a in IDS}, seq=dict.fromkeys(IDS, 0))
        self.yaw_by_state_seq: dict[str, dict[int, float]] = {a: {} for a in IDS}
        self.rng = np.random.default_rng(7)
        self.procs = [AgentProc(h, endpoint) for h in hosts]

    def start(self) -> None:
        for p in self.procs:
            if not p.ready.wait(WAIT_S):
                raise AssertionError(f"{p.id} not ready:\n{p.stderr()}")
        for a, pub in self.uwb.items():
            assert pub.wait_for_subscribers(WAIT_S), f"{a} did not subscribe its uwb"
        # The no-own-position timer commands prove each agent's cmd route reaches us.
        self.rx.wait("a first (timer) cmd from every agent", lambda: all(self.rx.cmds.values()))
        self.rx.wait("every agent alive", lambda: all(self.rx.alive.get(a) for a in IDS))

    def control(self, action: str, target: str = "*") -> None:
        self.bus.put(keys.ctl_key(SW), Control(issuer="test", t_ns=time.time_ns(), seq=0,
                                               action=action, target=target))

    def publish(self, seconds: float, agents: tuple[str, ...] = IDS,
                during: Callable[[], None] | None = None) -> None:
        """Publish uwb samples along TRAJ at 50 Hz (absolute schedule) for ``agents``."""
        n = round(seconds * RATE_HZ)
        t0 = time.monotonic_ns()
        for k in range(n):
            due = t0 + round(k * PERIOD_S * 1e9)
            delay = (due - time.monotonic_ns()) / 1e9
            if delay > 0:
                time.sleep(delay)
            row = TRAJ.pos_m[self.feed.index]
            self.feed.index += 1
            for a in agents:
                i = SCENARIO.agent_index(a)
                x, y = row[i] + self.rng.normal(0.0, 0.03, 2)
                pos = (float(x), float(y), SCENARIO.altitude_m)
                t_ns = time.time_ns()
                self.feed.samples[a][t_ns] = (pos, time.monotonic_ns())
                self.uwb[a].put(Uwb(agent=a, t_ns=t_ns, seq=self.feed.seq[a], pos_m=pos,
                                    err_m=0.03))
                self.feed.seq[a] += 1
            if during is not None:
                during()

    def report_yaw(self, a: str, yaw_rad: float) -> None:
        """Publish a VehicleState for ``a`` as its MAVLink bridge would, with a yaw."""
        seq = len(self.yaw_by_state_seq[a])
        self.yaw_by_state_seq[a][seq] = yaw_rad
        self.bus.put(keys.agent_key(SW, a, "state"), VehicleState(
            agent=a, t_ns=time.time_ns(), seq=seq, autopilot="ardupilot", mode="GUIDED",
            armed=True, local_pos_m=None, local_vel_mps=None, yaw_rad=yaw_rad, lat_deg=None,
            lon_deg=None, alt_m=None, scenario_pos_m=None, heartbeat_age_s=0.1, battery_v=None,
            battery_pct=None, link_lost=0, link_received=1, rejected_signing=0, malformed=0,
            watchdog="ok"), reliable=True)  # fmt: skip

    def steps(self, a: str) -> list[tuple[int, VelocityCmd]]:
        with self.rx.cond:
            return [(t, c) for t, c in self.rx.cmds[a] if c.src_t_ns != 0]

    def wait_all_stepped(self) -> None:
        def done() -> bool:
            return all(
                len([c for _, c in self.rx.cmds[a] if c.src_t_ns != 0]) >= len(self.feed.samples[a])
                and len(self.rx.poses[a]) >= len(self.feed.samples[a])
                for a in IDS
            )

        self.rx.wait("a cmd and a pose for every published sample", done)

    def close(self) -> None:
        try:
            for p in self.procs:
                p.kill()
        finally:
            self.bus.close()


@pytest.fixture
def swarm(zenoh_endpoint: str) -> Iterator[Swarm]:
    s = Swarm(zenoh_endpoint)
    try:
        s.start()
        yield s
    finally:
        s.close()


@pytest.fixture
def host_swarm(zenoh_endpoint: str) -> Iterator[Swarm]:
    """The four agents in ONE ``swarm agent --ids uav1,uav2,uav3,uav4`` host process."""
    s = Swarm(zenoh_endpoint, hosts=(IDS,))
    try:
        s.start()
        yield s
    finally:
        s.close()


# --------------------------------------------------------------------------- recompute


def independent_controller(agent_id: str) -> control.AgentController:
    """Built from the scenario with swarm.fov/control only (not the daemon's builder)."""
    i = SCENARIO.agent_index(agent_id)
    agent = SCENARIO.agents[i]
    yaws = np.array([a.yaw_rad for a in SCENARIO.agents])
    pos0 = np.array([a.start_pos_m for a in SCENARIO.agents])
    sectors = [
        [fov.SectorGeom(s.mount_rad, fov.virtual_points(s.beta_rad, s.radius_m)) for s in a.sectors]
        for a in SCENARIO.agents
    ]
    edges = np.array(SCENARIO.edges)
    assigned = fov.assign_sectors(pos0, yaws, sectors, edges)
    out = [
        control.OutEdge(target=IDS[j], offsets_sector_m=sectors[i][k].vp.offsets_m,
                        radii_m=sectors[i][k].vp.radii_m, mount_rad=sectors[i][k].mount_rad,
                        beta_rad=agent.sectors[k].beta_rad)
        for (src, j), k in zip(SCENARIO.edges, assigned, strict=True) if src == i
    ]  # fmt: skip
    ref = SCENARIO.reference
    reference = (
        control.Reference.cosine(ref.amplitude_mps, 2 * math.pi / ref.period_s, ref.axis)
        if agent.role == "leader"
        else None
    )
    return control.AgentController(
        agent_id=agent_id, out_edges=out, params=SCENARIO.control_params(), role=agent.role,
        reference=reference, filter_tau_s=SCENARIO.filter_tau_s, attraction={},
        yaw_rad=agent.yaw_rad,
    )  # fmt: skip


def verify_agent(s: Swarm, a: str) -> list[VelocityCmd]:
    """Recompute every step of agent ``a``; returns its step cmds in order."""
    with s.rx.cond:
        cmds = [c for _, c in s.rx.cmds[a]]
        poses = {j: dict(p) for j, p in s.rx.poses.items()}
    seqs = [c.seq for c in cmds]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{a}: cmd seq gap"
    steps = [c for c in cmds if c.src_t_ns != 0]
    published = s.feed.samples[a]
    assert [c.src_t_ns for c in steps] == sorted(published), f"{a}: not one step per sample"
    own_poses = {p.src_t_ns: p for p in poses[a].values()}
    ctrl = independent_controller(a)
    t0 = next((c.src_t_ns for c in steps if c.mode != "idle"), None)
    for c in steps:
        if c.ref_t0_ns is not None:
            t0 = c.ref_t0_ns  # the reference origin: the first step with the start gate open
        pos, _ = published[c.src_t_ns]
        assert a not in c.nbr_seq  # the own state's seq is cmd.state_seq
        nbrs = {j: poses[j][seq].pos_m[:2] for j, seq in c.nbr_seq.items()}
        vels = {j: poses[j][seq].vel_mps[:2] for j, seq in c.nbr_seq.items()}
        # state_seq names the VehicleState whose yaw turned the sectors
        yaw = s.yaw_by_state_seq[a][c.state_seq] if c.state_seq is not None else None
        started = c.mode != "idle"
        r = ctrl.step(
            t_ns=c.src_t_ns, own_pos_m=pos[:2], neighbours_m=nbrs, yaw_rad=yaw,
            started=started, hold_reason=c.reason if c.mode == "hold" else None,
            t_ref_s=(c.src_t_ns - t0) / 1e9 if started and t0 is not None else 0.0,
            neighbour_vel_mps=vels,
        )  # fmt: skip
        assert r.mode == c.mode, f"{a} cmd {c.seq}: mode {c.mode} != recomputed {r.mode}"
        err = np.abs(np.asarray(c.vel_mps[:2]) - r.cmd_mps).max()
        assert err <= 1e-9, f"{a} cmd {c.seq}: |Δu| = {err:.3g} m/s"
        assert c.vel_mps[2] == 0.0
        p = own_poses[c.src_t_ns]
        assert np.abs(np.asarray(p.pos_m[:2]) - r.filtered_pos_m).max() <= 1e-9
        assert np.abs(np.asarray(p.vel_mps[:2]) - r.vel_est_mps).max() <= 1e-9
    return steps


# --------------------------------------------------------------------------- tests


def test_cmds_equal_the_controller_for_the_same_inputs(swarm: Swarm) -> None:
    check_cmds_equal_the_controller(swarm)


def test_an_agent_host_of_four_steps_like_four_agent_processes(host_swarm: Swarm) -> None:
    assert host_swarm.procs[0].ready_lines == [f"ready agent {a} swarm {SW}" for a in IDS]
    check_cmds_equal_the_controller(host_swarm)


def test_an_agent_host_stops_all_its_agents_on_sigterm(host_swarm: Swarm) -> None:
    check_sigterm_sends_final_zero_cmds(host_swarm)


def check_cmds_equal_the_controller(swarm: Swarm) -> None:
    """Every step of every agent recomputed (the controller's outputs within 1e-9), the
    status at ~5 Hz with every link inside its sector."""
    swarm.publish(0.5)  # idle: filters run, poses flow, commands are zero
    swarm.control("start")
    swarm.publish(1.5)
    # uav1's bridge reports a yaw 17 deg off the scenario's: its sectors turn with it
    swarm.report_yaw("uav1", math.radians(17.0))
    swarm.publish(1.0)
    swarm.wait_all_stepped()
    turned = [c for _, c in swarm.steps("uav1") if c.state_seq is not None]
    # ~50 samples follow the report; the state and the own samples come on different
    # zenoh subscriber threads, so the yaw may land a sample or two early or late
    assert 30 <= len(turned) <= 53, len(turned)
    assert any(st.yaw_mismatch and st.yaw_rad == math.radians(17.0)
               for st in swarm.rx.status["uav1"])  # fmt: skip
    for a in IDS:
        steps = verify_agent(swarm, a)
        idle = [c for c in steps if c.mode == "idle"]
        assert idle and all(c.vel_mps == (0.0, 0.0, 0.0) for c in idle)
        assert all(c.reason.startswith("not started") for c in idle)
        started = steps[len(idle):]
        assert all(c.mode != "idle" for c in started), f"{a}: idle after start"
        # the first started steps may hold until every neighbour's first pose arrived;
        # after one stale period everyone tracks
        assert all(c.mode == "track" for c in started[round(STALE_S * RATE_HZ):]), a
        assert any(np.hypot(*c.vel_mps[:2]) > 1e-4 for c in started), f"{a}: all zero"
    leader = verify_agent(swarm, "uav4")[-1]
    assert leader.vel_mps[1] > 0.5  # the cosine reference, ~1 m/s north near t = 0
    assert set(leader.nbr_seq) == {"uav1", "uav2", "uav3"}  # collision candidates
    for a in IDS:
        st = swarm.rx.status[a][-2]  # the last one before the stream ended
        assert st.mode == "track" and st.hold_reason == "", st
        assert st.yaw_mismatch == (a == "uav1")
        assert 35.0 < st.loop_hz < 65.0, st
        # ~5 Hz, sent by the first step after it is due (the timer thread only fills in,
        # STATUS_GRACE_NS late, without steps)
        gaps_s = np.diff([m.t_ns for m in swarm.rx.status[a]]) / 1e9
        assert 0.18 < float(np.median(gaps_s)) < 0.235, gaps_s  # timer alone: 0.25 s
        targets = [SCENARIO.agents[j].id for i, j in SCENARIO.edges if IDS[i] == a]
        assert [lk.target for lk in st.links] == targets
        assert all(lk.inside_sector and lk.inside_approx for lk in st.links), st.links


def test_stale_neighbour_holds_within_one_sample_then_recovers(swarm: Swarm) -> None:
    swarm.control("start")
    swarm.publish(1.0)
    others = tuple(a for a in IDS if a != "uav3")
    swarm.publish(1.0, agents=others)  # uav3's tag goes quiet: its pose stops
    with swarm.rx.cond:
        last_uav3_pose_mono = swarm.rx.pose_rx["uav3"][-1]
    swarm.publish(1.0)  # uav3 back
    swarm.wait_all_stepped()
    for a in IDS:
        verify_agent(swarm, a)

    limit = last_uav3_pose_mono + round(STALE_S * 1e9)
    slack = round(0.010 * 1e9)  # arrival here vs in the agent: same machine, sub-ms apart
    pub = swarm.feed.samples["uav2"]
    quiet = [(pub[c.src_t_ns][1], c) for _, c in swarm.steps("uav2")]
    before = [c for t, c in quiet if last_uav3_pose_mono < t < limit - slack]
    after = [c for t, c in quiet if limit + slack < t < limit + round(0.4e9)]
    assert before and all(c.mode == "track" for c in before), "uav2 held before the age limit"
    # the first sample past the limit (+ one period) holds, and every one after it
    first_late = [c for t, c in quiet if limit + round(PERIOD_S * 1e9) + slack < t]
    assert first_late[0].mode == "hold" and "uav3 stale" in first_late[0].reason, first_late[0]
    assert all(c.mode == "hold" and c.vel_mps == (0.0, 0.0, 0.0) for c in after)
    # recovery: track again within a few samples of uav3's return
    resumed = [c for _, c in swarm.steps("uav2")][-25:]
    assert all(c.mode == "track" for c in resumed), [c.reason for c in resumed]
    # uav1 senses uav2 (still publishing its pose in hold): never held in the quiet phase
    assert all(c.mode == "track" for _, c in swarm.steps("uav1")[40:])
    # uav3's own stream stopped: its timer published zero HOLDs at ~10 Hz
    with swarm.rx.cond:
        timer = [c for _, c in swarm.rx.cmds["uav3"] if c.src_t_ns == 0 and c.mode == "hold"]
    assert 3 <= len(timer) <= 7, len(timer)
    assert all(c.reason.startswith("own position stale") and c.vel_mps == (0.0,) * 3
               for c in timer)  # fmt: skip
    assert any(st.mode == "hold" and "uav3" in st.hold_reason for st in swarm.rx.status["uav2"])


def _garbage(rng: random.Random) -> list[bytes]:
    # valid messages, but never valid where they land: the wrong schema on most keys and
    # a sender ("uav9") that does not match the key on the pose and uwb keys
    pose = encode(Pose(agent="uav9", t_ns=1, seq=1, pos_m=(1.0, 2.0, 3.0),
                       vel_mps=(0.0, 0.0, 0.0), src_t_ns=1))  # fmt: skip
    uwb = encode(Uwb(agent="uav9", t_ns=1, seq=1, pos_m=(1.0, 2.0, 3.0), err_m=0.1))
    return [
        bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 200))),
        b'{"agent": "uav1", "t_ns": 1}',
        b"[1, 2, 3]",
        b'"just a string"',
        b'{"agent":"uav1","t_ns":1,"seq":1,"pos_m":[NaN,0,0],"err_m":0.1}',
        b'{"agent":"uav1","t_ns":1,"seq":1,"pos_m":[1e999,0,0],"err_m":0.1}',
        json.dumps({"issuer": "x", "t_ns": 1, "seq": 0, "action": "explode"}).encode(),
        pose,
        uwb,
        b"{" * 70_000,  # over the payload limit
    ]


def test_garbage_flood_neither_stops_nor_slows_the_agents(swarm: Swarm) -> None:
    swarm.control("start")
    swarm.publish(1.0)
    flood_keys = [keys.agent_key(SW, a, k) for a in IDS for k in keys.KINDS] + [keys.ctl_key(SW)]
    rng = random.Random(11)
    bad = _garbage(rng)
    sent = [0]

    def burst() -> None:  # ~50 garbage payloads per 20 ms sample period, on every key
        for _ in range(50):
            swarm.bus.put_raw(rng.choice(flood_keys), rng.choice(bad), reliable=False)
            sent[0] += 1
        # a well-formed Uwb of another agent on uav1's key: valid schema, wrong sender
        swarm.bus.put_raw(keys.agent_key(SW, "uav1", "uwb"), encode(Uwb(
            agent="uav2", t_ns=time.time_ns(), seq=0, pos_m=(0.0, 0.0, 5.0), err_m=0.1)))

    swarm.wait_all_stepped()
    n_before = {a: len(swarm.steps(a)) for a in IDS}
    swarm.publish(2.0, during=burst)
    swarm.wait_all_stepped()
    assert sent[0] >= 3000
    for a in IDS:
        steps = verify_agent(swarm, a)  # state untouched by the garbage
        assert len(steps) - n_before[a] == 100
        calm = swarm.steps(a)[n_before[a] // 2 : n_before[a]]
        flood = swarm.steps(a)[n_before[a]:]

        def median_ms(rows: list[tuple[int, VelocityCmd]], a: str = a) -> float:
            return float(np.median([(t - swarm.feed.samples[a][c.src_t_ns][1]) / 1e6
                                    for t, c in rows]))  # fmt: skip

        # "not slowed": uwb -> cmd (as seen here, where the flood is also decoded) stays
        # within a few times the calm figure; generous, since the 2-core machine is shared
        calm_ms, flood_ms = median_ms(calm), median_ms(flood)
        assert flood_ms <= 3.0 * calm_ms + 10.0, f"{a}: median {calm_ms:.2f} -> {flood_ms:.2f} ms"
        assert all(c.mode == "track" for _, c in flood)
    swarm.rx.wait("status with invalid counts", lambda: all(
        sum(swarm.rx.status[a][-1].invalid.values()) > 50 for a in IDS if swarm.rx.status[a]
    ))
    for a in IDS:
        inv = swarm.rx.status[a][-1].invalid
        assert inv.get(keys.agent_key(SW, a, "uwb"), 0) > 0
        assert inv.get(keys.agent_key(SW, a, "state"), 0) > 0
        assert inv.get(keys.ctl_key(SW), 0) > 0
        assert all(inv.get(keys.agent_key(SW, j, "pose"), 0) > 0 for j in IDS if j != a)
        assert keys.agent_key(SW, a, "cmd") not in inv  # not subscribed: not counted
    assert swarm.rx.status["uav1"][-1].invalid[keys.agent_key(SW, "uav1", "uwb")] > 100
    assert all(p.p.poll() is None for p in swarm.procs)


def test_sigterm_sends_a_final_zero_cmd_and_exits_0(swarm: Swarm) -> None:
    check_sigterm_sends_final_zero_cmds(swarm)


def check_sigterm_sends_final_zero_cmds(swarm: Swarm) -> None:
    """SIGTERM to every agent process: exit 0 within 2 s, a final zero hold cmd and a
    shutdown status from every agent, every token gone."""
    swarm.control("start")
    swarm.publish(1.0)
    swarm.wait_all_stepped()
    assert all(swarm.steps(a)[-1][1].mode == "track" for a in IDS)
    t0 = time.monotonic()
    for p in swarm.procs:
        p.signal(signal.SIGTERM)
    for p in swarm.procs:
        rc = p.p.wait(timeout=max(0.1, 2.0 - (time.monotonic() - t0)))
        assert rc == 0, p.stderr()
    assert time.monotonic() - t0 < 2.0
    swarm.rx.wait("every final cmd", lambda: all(
        swarm.rx.cmds[a][-1][1].reason == "shutdown" for a in IDS
    ))  # fmt: skip
    swarm.rx.wait("every token gone", lambda: not any(swarm.rx.alive.values()))
    for a in IDS:
        last = swarm.rx.cmds[a][-1][1]
        assert (last.mode, last.vel_mps, last.src_t_ns) == ("hold", (0.0, 0.0, 0.0), 0)
        assert swarm.rx.status[a][-1].hold_reason == "shutdown"
