"""The agent daemon's pure state machine (agents.agent.core.AgentCore), without zenoh.

Times are injected: ``mono`` is the receiver's monotonic handling time, sample ``t_ns`` the
sender's clock (deliberately offset from ``mono`` so that a mix-up shows; a sample sent
promptly carries ``T_OFFSET + mono``, the core maps it back with its SenderClocks).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest

from agents.agent import (
    REASON_CTL_HOLD,
    REASON_CTL_LAND,
    REASON_ESTOP,
    AgentCore,
    build_controller,
    core_config,
)
from swarm import keys
from swarm.config import load_scenario
from swarm.messages import Control, Pose, Uwb, VehicleState, VelocityCmd, decode, encode

MS = 1_000_000
S = 1_000_000_000
T_OFFSET = 1_700_000_000 * S  # sender epoch clock; differs from the receiver's monotonic one
SW = "paper"


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper")


def make_core(scenario, agent_id, **kw):
    cfg = core_config(scenario, agent_id, **kw)
    return AgentCore(config=cfg, controller=build_controller(scenario, agent_id))


def uwb(agent, seq, t_ns, x, y):
    return Uwb(agent=agent, t_ns=t_ns, seq=seq, pos_m=(x, y, 5.0), err_m=0.05)


def pose(agent, seq, x, y, mono=0):
    """A neighbour's pose sent at ``mono`` (on the receiver's clock)."""
    return Pose(
        agent=agent, t_ns=T_OFFSET + mono, seq=seq, pos_m=(x, y, 5.0), vel_mps=(0.0, 0.0, 0.0),
        src_t_ns=1,
    )


def ctl(action, target="*", seq=0):
    return Control(issuer="ground", t_ns=T_OFFSET, seq=seq, action=action, target=target)


def key(agent, kind):
    return keys.agent_key(SW, agent, kind)


CTL = keys.ctl_key(SW)


def own(core, seq, mono, x, y, *, t_ns=None):
    """Feed an own uwb sample arriving at ``mono``; sender time T_OFFSET + mono by default."""
    t = T_OFFSET + mono if t_ns is None else t_ns
    a = core.config.agent_id
    return core.handle("uwb", key(a, "uwb"), uwb(a, seq, t, x, y), mono, T_OFFSET + mono + 7)


def watcher_cmd(agent, seq, mode="track", mono=0):
    """A watcher's cmd sent at ``mono`` (on the receiver's clock)."""
    return VelocityCmd(agent=agent, t_ns=T_OFFSET + mono, seq=seq, vel_mps=(0.0, 0.0, 0.0),
                       yaw_rate_radps=0.0, mode=mode, reason="", src_t_ns=1)


def nbr(core, agent, seq, mono, xy):
    """A neighbour's pose; from a watcher of ``core`` also a tracking cmd (it flies)."""
    core.handle("pose", key(agent, "pose"), pose(agent, seq, *xy, mono=mono), mono, 0)
    if agent in core.config.watchers:
        core.handle("watch", key(agent, "cmd"), watcher_cmd(agent, seq, mono=mono), mono, 0)


def feed_all_neighbours(core, scenario, mono, seq=0):
    for a in scenario.agents:
        if a.id != core.config.agent_id:
            nbr(core, a.id, seq, mono, a.start_pos_m)


def test_idle_before_start_filters_and_publishes_pose(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    out = own(core, 0, 10 * MS, 4.5, 1.0)
    assert out.cmd.mode == "idle" and out.cmd.vel_mps == (0.0, 0.0, 0.0)
    assert out.cmd.reason.startswith("not started")
    assert out.cmd.src_t_ns == T_OFFSET + 10 * MS and out.pose.src_t_ns == out.cmd.src_t_ns
    assert out.cmd.t_ns == T_OFFSET + 10 * MS + 7  # stamped with the wall clock given
    assert out.pose.pos_m == (4.5, 1.0, 5.0)  # first sample initialises the filter
    out2 = own(core, 1, 30 * MS, 4.6, 1.0)
    assert 4.5 < out2.pose.pos_m[0] < 4.6  # EMA runs while idle
    assert (out.cmd.seq, out2.cmd.seq, out2.pose.seq) == (0, 1, 1)
    encode(out2.cmd), encode(out2.pose)  # valid on the wire


def test_idle_reason_names_a_pending_hold(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    out = own(core, 0, 10 * MS, 4.5, 1.0)
    assert out.cmd.mode == "idle" and "neighbour uav3 missing" in out.cmd.reason


def test_track_output_equals_an_independent_controller(scenario):
    core = make_core(scenario, "uav2")
    ref = build_controller(scenario, "uav2")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 1 * MS, 0)
    rng = np.random.default_rng(3)
    for k in range(30):
        mono = (k + 1) * 20 * MS
        nb = {a.id: np.add(a.start_pos_m, rng.normal(0, 0.05, 2)) for a in scenario.agents}
        for a in scenario.agents:
            if a.id != "uav2":
                nbr(core, a.id, k, mono - 5 * MS, nb[a.id])
        p = np.add((4.5, 1.0), rng.normal(0, 0.05, 2))
        out = own(core, k, mono, *p)
        assert set(out.cmd.nbr_seq) == {"uav1", "uav3", "uav4"}
        assert all(v == k for v in out.cmd.nbr_seq.values())
        exp = ref.step(
            t_ns=T_OFFSET + mono,
            own_pos_m=p,
            neighbours_m={j: tuple(nb[j]) for j in out.cmd.nbr_seq},
            yaw_rad=0.0,
            started=True,
            hold_reason=None,
            t_ref_s=(mono - 20 * MS) / 1e9,
        )
        assert out.cmd.mode == "track" == exp.mode
        assert out.cmd.vel_mps[:2] == tuple(exp.cmd_mps)  # bit-exact: same inputs, same order
        assert out.pose.vel_mps[:2] == tuple(exp.vel_est_mps)
    assert any(v != 0.0 for v in out.cmd.vel_mps)


def test_stale_out_neighbour_holds_then_resumes(scenario):
    core = make_core(scenario, "uav2")  # uav2 senses uav3
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    feed_all_neighbours(core, scenario, 0)
    # age exactly stale_s is still fresh; one nanosecond more is stale
    assert own(core, 0, 500 * MS, 4.5, 1.0).cmd.mode == "track"
    for j in ("uav1", "uav4"):  # keep the collision candidates fresh
        nbr(core, j, 1, 500 * MS, scenario.agents[scenario.agent_index(j)].start_pos_m)
    out = own(core, 1, 500 * MS + 1, 4.5, 1.0)
    assert out.cmd.mode == "hold" and out.cmd.vel_mps == (0.0, 0.0, 0.0)
    assert "neighbour uav3 stale" in out.cmd.reason
    assert "uav3" not in out.cmd.nbr_seq  # a stale pose is not an input
    st = core.status(500 * MS + 2, 1)
    assert st.mode == "hold" and "uav3" in st.hold_reason
    nbr(core, "uav3", 1, 510 * MS, (9.0, -0.5))
    out = own(core, 2, 520 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.nbr_seq["uav3"] == 1


def _tracking_uav2(scenario, *, sender_offset_ns=0):
    """uav2 started and tracking at 0.1 s with every neighbour's pose sent promptly (each
    sender's stamps ``sender_offset_ns`` off the receiver's clock, past T_OFFSET)."""
    core = make_core(scenario, "uav2")  # uav2 senses uav3; uav1 watches uav2
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    for k in range(5):  # prompt deliveries: each sender's clock offset is learnt
        mono = k * 20 * MS
        for a in scenario.agents:
            if a.id != "uav2":
                p = pose(a.id, k, *a.start_pos_m, mono=mono + sender_offset_ns)
                core.handle("pose", key(a.id, "pose"), p, mono, 0)
                if a.id in core.config.watchers:
                    w = watcher_cmd(a.id, k, mono=mono + sender_offset_ns)
                    core.handle("watch", key(a.id, "cmd"), w, mono, 0)
        assert own(core, k, mono + 1, 4.5, 1.0).cmd.mode == "track"
    return core


def _deliver(core, scenario, seq, sent, handled, *, late=(), sender_offset_ns=0):
    """Every neighbour's pose (and watcher cmd) ``seq`` handled at ``handled``; those in
    ``late`` were sent at ``sent`` (they waited), the others at ``handled``."""
    for a in scenario.agents:
        if a.id == core.config.agent_id:
            continue
        t = (sent if a.id in late else handled) + sender_offset_ns
        core.handle("pose", key(a.id, "pose"), pose(a.id, seq, *a.start_pos_m, mono=t),
                    handled, 0)
        if a.id in core.config.watchers:
            core.handle("watch", key(a.id, "cmd"), watcher_cmd(a.id, seq, mono=t), handled, 0)


@pytest.mark.parametrize("sender_offset_ns", [0, 5 * 3600 * S, -7 * 3600 * S])
def test_neighbour_pose_that_waited_in_a_backlog_holds_naming_it(scenario, sender_offset_ns):
    # a pose sent at 1.0 s that reached the core only at 1.7 s (a starved callback thread)
    # is 0.7 s old at the step, though it was handled just before it; the senders' clocks
    # hours off ours change nothing (only the differences between stamps count)
    core = _tracking_uav2(scenario, sender_offset_ns=sender_offset_ns)
    _deliver(core, scenario, 10, 1000 * MS, 1700 * MS, late=("uav3",),
             sender_offset_ns=sender_offset_ns)
    out = own(core, 10, 1700 * MS + 1, 4.5, 1.0)
    assert out.cmd.mode == "hold" and out.cmd.vel_mps == (0.0, 0.0, 0.0)
    assert out.cmd.reason == "neighbour uav3 stale (0.70 s)"
    assert "uav3" not in out.cmd.nbr_seq
    # the same pose delivered promptly is fresh
    core = _tracking_uav2(scenario, sender_offset_ns=sender_offset_ns)
    _deliver(core, scenario, 10, 1700 * MS, 1700 * MS, sender_offset_ns=sender_offset_ns)
    out = own(core, 10, 1700 * MS + 1, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.nbr_seq["uav3"] == 10


def test_watcher_cmd_that_waited_counts_as_silent(scenario):
    core = _tracking_uav2(scenario)
    _deliver(core, scenario, 10, 1000 * MS, 1700 * MS, late=("uav1",))
    out = own(core, 10, 1700 * MS + 1, 4.5, 1.0)
    assert out.cmd.mode == "hold" and "in-neighbour uav1 silent (0.70 s)" in out.cmd.reason


def test_own_sample_that_waited_holds_and_prompt_delivery_resumes(scenario):
    core = _tracking_uav2(scenario)
    # the own sample taken at 1.0 s is handled at 1.62 s, the neighbours' poses are prompt
    _deliver(core, scenario, 10, 0, 1620 * MS)
    out = own(core, 10, 1620 * MS, 4.5, 1.0, t_ns=T_OFFSET + 1000 * MS)
    assert out.cmd.mode == "hold" and out.cmd.vel_mps == (0.0, 0.0, 0.0)
    assert out.cmd.reason == "own position 0.62 s old (waited)"
    assert out.cmd.src_t_ns == T_OFFSET + 1000 * MS  # a step (replay re-runs it as a hold)
    # the pose is stamped with when its sample was sent, so its receivers' ages include
    # the 0.62 s it waited here (the cmd with its publish time)
    assert out.pose.t_ns == T_OFFSET + 1620 * MS + 7 - 620 * MS
    assert out.cmd.t_ns == T_OFFSET + 1620 * MS + 7
    assert core.status(1620 * MS + 1, 1).hold_reason == "own position 0.62 s old (waited)"
    # the backlog drains: the next samples come promptly, and it tracks by itself
    for k in range(11, 14):
        mono = 1620 * MS + (k - 10) * 20 * MS
        _deliver(core, scenario, k, 0, mono)
        out = own(core, k, mono, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.reason == ""
    assert out.cmd.nbr_seq["uav3"] == 13


def _own_run(core, scenario, waits_ms, *, first_seq=10, first_sent_ms=1000):
    """Own samples every 20 ms of send time from ``first_sent_ms``, the k-th handled
    ``waits_ms[k]`` after it was sent (neighbours prompt); the cmd modes and reasons."""
    outs = []
    for k, wait_ms in enumerate(waits_ms):
        sent = (first_sent_ms + 20 * k) * MS
        handled = sent + wait_ms * MS
        _deliver(core, scenario, first_seq + k, 0, handled)
        out = own(core, first_seq + k, handled, 4.5, 1.0, t_ns=T_OFFSET + sent)
        outs.append((out.cmd.mode, out.cmd.reason))
    return outs


def test_a_single_late_own_sample_under_stale_tracks(scenario):
    # 0.16 s is over own_wait_s (0.15 s) but under stale_s (0.5 s): one such sample is
    # scheduling jitter, and holding on it would cost more margin than steering on it
    assert scenario.safety.own_wait_s == 0.15 and scenario.safety.stale_s == 0.5
    outs = _own_run(_tracking_uav2(scenario), scenario, [160, 5, 160, 2, 2])
    assert [m for m, _ in outs] == ["track"] * 5


def test_a_run_of_late_own_samples_holds_once_it_lasts_own_wait(scenario):
    # a starved agent: every own sample 0.1-0.4 s late (under stale_s). The run starts
    # at the first one over 0.15 s; samples at 0.1 s (over half of own_wait_s) do not
    # end it; from 0.15 s of send time into the run it holds, naming the wait
    waits = [160, 100, 250, 400, 100, 200, 300, 100, 200, 350]
    outs = _own_run(_tracking_uav2(scenario), scenario, waits)
    modes = [m for m, _ in outs]
    assert modes[:8] == ["track"] * 8  # sample 7 was sent 140 ms after the first late one
    assert modes[8:] == ["hold", "hold"]
    assert outs[8][1] == "own position 0.20 s old (waited)"
    assert outs[9][1] == "own position 0.35 s old (waited)"


def test_a_prompt_own_sample_ends_the_run_and_over_stale_holds_at_once(scenario):
    core = _tracking_uav2(scenario)
    # late samples for 0.14 s, then one back under 75 ms (half of own_wait_s): the run
    # ends, and the late ones after it start a new one, not yet own_wait_s long
    outs = _own_run(core, scenario, [200] * 8 + [70] + [200] * 7)
    assert {m for m, _ in outs} == {"track"}
    # over stale_s needs no run: it holds on the first such sample
    outs = _own_run(core, scenario, [2, 520], first_seq=40, first_sent_ms=2000)
    assert outs == [("track", ""), ("hold", "own position 0.52 s old (waited)")]


def test_own_wait_beyond_stale_is_refused_naming_the_key(tmp_path):
    from swarm.config import ConfigError, load_scenario

    text = (Path(__file__).parents[2] / "swarm/scenarios/paper.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("[safety]", "[safety]\nown_wait_s = 0.8", 1))
    with pytest.raises(ConfigError, match=r"safety\.own_wait_s.*<= stale_s"):
        load_scenario(bad)


def test_recovery_after_a_starved_stretch_without_help(scenario):
    # 2 s of a starved agent: every input handled 0.6-0.9 s after it was sent, then
    # prompt again; it holds throughout and tracks again with no command from outside
    core = _tracking_uav2(scenario)
    modes = []
    for k in range(10, 30):
        handled = 200 * MS + k * 100 * MS
        sent = handled - (600 + 15 * (k % 3)) * MS
        _deliver(core, scenario, k, sent, handled, late=("uav1", "uav3", "uav4"))
        out = own(core, k, handled, 4.5, 1.0, t_ns=T_OFFSET + sent)
        modes.append(out.cmd.mode)
        assert "old (waited)" in out.cmd.reason and "neighbour uav3 stale" in out.cmd.reason
    assert set(modes) == {"hold"}
    for k in range(30, 33):
        handled = 200 * MS + k * 100 * MS
        _deliver(core, scenario, k, 0, handled)
        out = own(core, k, handled, 4.5, 1.0)
    assert out.cmd.mode == "track"


def test_stale_collision_candidate_is_left_out_without_hold(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    nbr(core, "uav1", 0, 0, (0.0, 0.0))  # collision candidate, will go stale
    # ... whose commands (uav1 senses uav2: a watcher) are fresh
    core.handle("watch", key("uav1", "cmd"), watcher_cmd("uav1", 1, mono=550 * MS), 550 * MS, 0)
    nbr(core, "uav3", 0, 550 * MS, (9.0, -0.5))
    nbr(core, "uav4", 0, 550 * MS, (13.5, 0.0))
    out = own(core, 0, 600 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track"
    assert set(out.cmd.nbr_seq) == {"uav3", "uav4"}


def test_collision_disabled_subscribes_out_neighbours_only(scenario):
    import dataclasses

    sc = scenario.with_changes(collision=dataclasses.replace(scenario.collision, enabled=False))
    assert core_config(sc, "uav2").subscribed_ids == ("uav3",)
    assert core_config(sc, "uav4").subscribed_ids == ()
    assert set(core_config(scenario, "uav4").subscribed_ids) == {"uav1", "uav2", "uav3"}


def test_controls_latch_and_resume(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    assert own(core, 0, 10 * MS, 4.5, 1.0).cmd.mode == "track"
    core.handle("ctl", CTL, ctl("hold", target="uav3"), 11 * MS, 0)  # not for us
    assert own(core, 1, 20 * MS, 4.5, 1.0).cmd.mode == "track"
    t = 20 * MS
    for action, reason in (("hold", REASON_CTL_HOLD), ("land", REASON_CTL_LAND)):
        core.handle("ctl", CTL, ctl(action, target="uav2"), t + 1, 0)
        for _ in range(2):  # latched: fresh data does not resume
            t += 10 * MS
            out = own(core, 0, t, 4.5, 1.0)
            assert (out.cmd.mode, out.cmd.reason, out.cmd.vel_mps) == ("hold", reason, (0.0,) * 3)
        core.handle("ctl", CTL, ctl("resume"), t + 1, 0)
        t += 10 * MS
        assert own(core, 0, t, 4.5, 1.0).cmd.mode == "track"
    core.handle("ctl", CTL, ctl("emergency_stop"), t + 1, 0)
    core.handle("ctl", CTL, ctl("start"), t + 2, 0)  # start does not clear an estop
    out = own(core, 0, t + 10 * MS, 4.5, 1.0)
    assert (out.cmd.mode, out.cmd.reason) == ("hold", REASON_ESTOP)
    assert core.status(t + 11 * MS, 0).mode == "estop"
    core.handle("ctl", CTL, ctl("hold"), t + 12 * MS, 0)
    core.handle("ctl", CTL, ctl("resume", target="uav2"), t + 13 * MS, 0)  # clears both
    assert own(core, 0, t + 20 * MS, 4.5, 1.0).cmd.mode == "track"
    assert core.status(t + 21 * MS, 0).mode == "track"


def test_estop_before_start_stays_idle_but_reports_estop(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("ctl", CTL, ctl("emergency_stop"), 1 * MS, 0)
    out = own(core, 0, 10 * MS, 4.5, 1.0)
    assert out.cmd.mode == "idle" and REASON_ESTOP in out.cmd.reason
    assert core.status(11 * MS, 0).mode == "estop"
    core.handle("ctl", CTL, ctl("start"), 12 * MS, 0)
    assert own(core, 1, 20 * MS, 4.5, 1.0).cmd.mode == "hold"


def test_leader_reference_time_from_own_samples(scenario):
    core = make_core(scenario, "uav4")
    ref = build_controller(scenario, "uav4")
    core.boot(0)
    t_base = 123 * S  # the leader's clock, unrelated to mono
    outs = []
    for k in range(60):
        mono = k * 20 * MS
        if k == 10:
            core.handle("ctl", CTL, ctl("start"), mono - 1, 0)
        if k == 12:
            core.handle("ctl", CTL, ctl("start"), mono - 1, 0)  # a second start changes nothing
        t = t_base + k * 20 * MS
        p = (13.5, 0.0 + 0.01 * k)
        core.handle("watch", key("uav3", "cmd"), watcher_cmd("uav3", k, mono=mono - 1), mono - 1, 0)
        outs.append(own(core, k, mono, *p, t_ns=t))
        exp = ref.step(
            t_ns=t,
            own_pos_m=p,
            neighbours_m={},
            yaw_rad=0.0,
            started=k >= 10,
            hold_reason=None,
            t_ref_s=max(0, k - 10) * 0.02,
        )
        assert outs[-1].cmd.vel_mps[:2] == tuple(exp.cmd_mps)
    first = next(o.cmd for o in outs if o.cmd.mode != "idle" and o.cmd.src_t_ns != 0)
    assert first.src_t_ns == core.start_t0_ns == t_base + 10 * 20 * MS
    # the cosine reference (0, A cos ωt) dominates; +y at the start
    assert outs[-1].cmd.vel_mps[1] > 0.5


def test_own_position_stale_timer_publishes_zero_holds(scenario):
    core = make_core(scenario, "uav1")
    core.boot(0)
    assert core.next_deadline_ns(0) == 0  # first status is due at boot
    core.status(0, 0)
    assert core.next_deadline_ns(0) == 200 * MS  # next status before the stale deadline
    assert core.tick(499 * MS, 0) is None
    cmd = core.tick(500 * MS, 5)
    assert (cmd.mode, cmd.reason, cmd.src_t_ns, cmd.nbr_seq) == ("idle", "no own position", 0, {})
    assert core.tick(550 * MS, 0) is None  # 10 Hz, not every wake-up
    assert core.tick(600 * MS, 0) is not None
    core.handle("ctl", CTL, ctl("start"), 610 * MS, 0)
    feed_all_neighbours(core, scenario, 615 * MS)
    out = own(core, 0, 620 * MS, 0.0, 0.0)
    assert out.cmd.mode == "track"
    assert core.tick(700 * MS, 0) is None  # fresh: no timer commands
    assert core.next_deadline_ns(700 * MS) <= 620 * MS + 500 * MS + 1
    cmd = core.tick(620 * MS + 500 * MS + 1, 0)
    assert cmd.mode == "hold" and cmd.reason.startswith("own position stale")
    assert cmd.vel_mps == (0.0, 0.0, 0.0) and cmd.seq == out.cmd.seq + 1
    st = core.status(1200 * MS, 0)
    assert st.mode == "hold" and st.hold_reason.startswith("own position stale")
    assert st.links == ()  # no own position, no link diagnostics
    core.handle("ctl", CTL, ctl("emergency_stop"), 1201 * MS, 0)
    assert core.tick(1300 * MS, 0).reason == REASON_ESTOP


def test_invalid_events_are_counted_per_key(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    k_uwb = key("uav2", "uwb")
    assert core.handle("uwb", k_uwb, uwb("uav9", 0, T_OFFSET, 1.0, 1.0), 0, 0) is None
    assert own(core, 0, 10 * MS, 4.5, 1.0) is not None
    assert own(core, 1, 20 * MS, 4.5, 1.0, t_ns=T_OFFSET + 10 * MS) is None  # not newer
    assert own(core, 2, 30 * MS, 4.5e6, 1.0) is None  # implausible
    nbr(core, "uav3", 0, 0, (3e6, 0.0))  # implausible neighbour
    core.handle("pose", key("uav3", "pose"), pose("uav1", 0, 0.0, 0.0), 0, 0)  # wrong sender
    core.handle("state", key("uav2", "state"), state("uav3", 0, yaw=0.0), 0, 0)
    st = core.status(40 * MS, 0, {k_uwb: 5, "swarm/paper/ctl": 2})
    assert st.invalid == {
        k_uwb: 8,
        key("uav3", "pose"): 2,
        key("uav2", "state"): 1,
        "swarm/paper/ctl": 2,
    }
    assert decode(type(st), encode(st)) == st


def state(agent, seq, *, yaw=None, pos=None, armed=True, vel=None):
    return VehicleState(
        agent=agent, t_ns=T_OFFSET + seq, seq=seq, autopilot="ardupilot", mode="GUIDED",
        armed=armed, local_pos_m=None, local_vel_mps=vel, yaw_rad=yaw, lat_deg=None,
        lon_deg=None, alt_m=None, scenario_pos_m=pos, heartbeat_age_s=0.1, battery_v=None,
        battery_pct=None, link_lost=0, link_received=1, rejected_signing=0, malformed=0,
        watchdog="ok",
    )  # fmt: skip


def test_reported_yaw_turns_the_sectors_and_flags_mismatch(scenario):
    core = make_core(scenario, "uav2")
    ref = build_controller(scenario, "uav2")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    feed_all_neighbours(core, scenario, 0)
    yaw = math.radians(12.0)
    core.handle("state", key("uav2", "state"), state("uav2", 41, yaw=yaw), 1 * MS, 0)
    core.handle("state", key("uav2", "state"), state("uav2", 42), 2 * MS, 0)  # no yaw: keep
    out = own(core, 0, 10 * MS, 4.5, 1.0)
    assert out.cmd.state_seq == 41  # the VehicleState whose yaw was used
    assert "uav2" not in out.cmd.nbr_seq
    nb = {a.id: a.start_pos_m for a in scenario.agents if a.id != "uav2"}
    exp = ref.step(t_ns=T_OFFSET + 10 * MS, own_pos_m=(4.5, 1.0), neighbours_m=nb,
                   yaw_rad=yaw, started=True, hold_reason=None, t_ref_s=0.0)  # fmt: skip
    assert out.cmd.vel_mps[:2] == tuple(exp.cmd_mps)
    st = core.status(11 * MS, 0)
    assert st.yaw_rad == yaw and st.yaw_mismatch
    core.handle("state", key("uav2", "state"), state("uav2", 43, yaw=math.radians(-9.0)), 12, 0)
    assert not core.status(13 * MS, 0).yaw_mismatch
    core.handle("state", key("uav2", "state"), state("uav2", 44, yaw=2 * math.pi), 14, 0)
    assert not core.status(15 * MS, 0).yaw_mismatch  # angles wrap


def test_mavlink_position_source_steps_on_state(scenario):
    core = make_core(scenario, "uav2", position_source="mavlink")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    assert own(core, 0, 10 * MS, 4.5, 1.0) is None  # uwb is not the source
    assert core.handle("state", key("uav2", "state"), state("uav2", 1, yaw=0.0), 11 * MS, 0) is None
    st = state("uav2", 2, yaw=0.0, pos=(4.5, 1.0, 5.0))
    out = core.handle("state", key("uav2", "state"), st, 12 * MS, 0)
    assert out.cmd.src_t_ns == st.t_ns and out.cmd.state_seq == 2
    assert out.cmd.own_vel == "filter"


def test_velocity_source_autopilot_looks_ahead_with_the_states_velocity(scenario):
    """--velocity-source autopilot: the step's own velocity is the state's local_vel_mps
    (the autopilot's estimate with its position), published in the pose and named in the
    cmd; the same steps with the filter's velocity command otherwise."""
    nb = {a.id: a.start_pos_m for a in scenario.agents if a.id != "uav3"}
    outs = {}
    for source in ("filter", "autopilot"):
        core = make_core(scenario, "uav3", position_source="mavlink", velocity_source=source)
        ref = build_controller(scenario, "uav3")
        core.boot(0)
        core.handle("ctl", CTL, ctl("start"), 0, 0)
        for k in range(3):
            feed_all_neighbours(core, scenario, k * 20 * MS, seq=k)
            st = state("uav3", k + 1, yaw=0.0, pos=(9.0 + 0.01 * k, -0.5, 5.0),
                       vel=(0.4, -0.3, 0.1))
            out = core.handle("state", key("uav3", "state"), st, k * 20 * MS + 1, 0)
            exp = ref.step(t_ns=st.t_ns, own_pos_m=st.scenario_pos_m[:2], neighbours_m=nb,
                           yaw_rad=0.0, started=True, hold_reason=None, t_ref_s=0.0,
                           neighbour_vel_mps={j: (0.0, 0.0) for j in nb},
                           own_vel_mps=(0.4, -0.3) if source == "autopilot" else None)
            assert out.cmd.vel_mps[:2] == tuple(exp.cmd_mps)
        assert out.cmd.own_vel == source
        outs[source] = out
    assert outs["autopilot"].pose.vel_mps[:2] == (0.4, -0.3)
    assert outs["filter"].pose.vel_mps[:2] != (0.4, -0.3)
    assert outs["autopilot"].cmd.vel_mps != outs["filter"].cmd.vel_mps
    with pytest.raises(ValueError, match="velocity_source"):
        make_core(scenario, "uav3", position_source="uwb", velocity_source="autopilot")
    with pytest.raises(ValueError, match="velocity_source"):
        make_core(scenario, "uav3", position_source="mavlink", velocity_source="gps")


def test_status_links_and_loop_rate(scenario):
    core = make_core(scenario, "uav3")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    core.status(0, 0)
    for k in range(10):
        feed_all_neighbours(core, scenario, k * 20 * MS, seq=k)
        own(core, k, k * 20 * MS + 1, 9.0, -0.5)
    st = core.status(200 * MS, 0)
    assert st.loop_hz == pytest.approx(50.0)
    (link,) = st.links
    assert link.target == "uav4" and link.sector == 0
    assert link.inside_sector and link.inside_approx and not link.in_collision
    assert all(m > 0 for m in link.margins_m) and math.isfinite(link.energy)
    assert st.mode == "track" and st.hold_reason == ""
    assert core.status(400 * MS, 0).loop_hz == 0.0


def test_final_command_and_status_on_shutdown(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    last = own(core, 0, 10 * MS, 4.5, 1.0).cmd
    cmd, st = core.final(20 * MS, 99, {"k": 1})
    assert (cmd.mode, cmd.reason, cmd.vel_mps, cmd.src_t_ns) == ("hold", "shutdown", (0.0,) * 3, 0)
    assert cmd.seq == last.seq + 1 and cmd.t_ns == 99
    assert (st.mode, st.hold_reason, st.links, st.invalid) == ("hold", "shutdown", (), {"k": 1})
    idle = make_core(scenario, "uav1")
    idle.boot(0)
    assert idle.final(1, 1)[0].mode == "idle"


# ---- holds travel along the links (issue 7): an agent holds while one that senses it does


def test_watchers_are_the_in_neighbours_off_cycles(scenario):
    from agents.agent import watchers_of

    # paper: uav1 -> uav2 -> uav3 -> uav4
    assert [watchers_of(scenario, a) for a in scenario.ids] == [(), ("uav1",), ("uav2",),
                                                               ("uav3",)]
    assert core_config(scenario, "uav4").watchers == ("uav3",)
    # uav1 -> uav2, and the cycle uav2 -> uav3 -> uav4 -> uav2: only the edge off the cycle
    cyc = scenario.with_changes(edges=((0, 1), (1, 2), (2, 3), (3, 1)))
    assert [watchers_of(cyc, a) for a in cyc.ids] == [(), ("uav1",), (), ()]


def test_leader_holds_while_its_watcher_holds_is_idle_or_silent(scenario):
    core = make_core(scenario, "uav4")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    w = key("uav3", "cmd")
    assert own(core, 0, 10 * MS, 13.5, 0.0).cmd.reason == "in-neighbour uav3 missing"
    core.handle("watch", w, watcher_cmd("uav3", 0, mono=15 * MS), 15 * MS, 0)
    assert own(core, 1, 20 * MS, 13.5, 0.0).cmd.mode == "track"
    core.handle("watch", w, watcher_cmd("uav3", 1, "hold", mono=25 * MS), 25 * MS, 0)
    held = own(core, 2, 30 * MS, 13.5, 0.0).cmd
    assert (held.mode, held.reason, held.vel_mps) == ("hold", "in-neighbour uav3 holding",
                                                      (0.0, 0.0, 0.0))
    # restarted, not started
    core.handle("watch", w, watcher_cmd("uav3", 2, "idle", mono=35 * MS), 35 * MS, 0)
    assert own(core, 3, 40 * MS, 13.5, 0.0).cmd.reason == "in-neighbour uav3 idle"
    core.handle("watch", w, watcher_cmd("uav3", 3, mono=45 * MS), 45 * MS, 0)
    assert own(core, 4, 50 * MS, 13.5, 0.0).cmd.mode == "track"
    # stale_s (0.5 s) after its last cmd: silent (a dead process)
    out = own(core, 5, 546 * MS, 13.5, 0.0).cmd
    assert out.mode == "hold" and out.reason == "in-neighbour uav3 silent (0.50 s)"
    # a cmd on a watcher key from someone else is counted, not taken
    core.handle("watch", w, watcher_cmd("uav2", 9, mono=550 * MS), 550 * MS, 0)
    assert core.invalid == {w: 1}
    assert own(core, 6, 560 * MS, 13.5, 0.0).cmd.mode == "hold"


def test_hold_with_watchers_off_in_the_scenario(scenario):
    import dataclasses

    sc = scenario.with_changes(
        safety=dataclasses.replace(scenario.safety, hold_with_watchers=False))
    core = make_core(sc, "uav4")
    assert core.config.watchers == ()
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    assert own(core, 0, 10 * MS, 13.5, 0.0).cmd.mode == "track"


# ---- a restarted leader keeps its reference phase


def test_restarted_leader_keeps_the_reference_origin_when_its_vehicle_is_armed(scenario):
    t0 = 1_000 * S
    for armed, want in ((True, t0), (False, t0 + 30 * S), (None, t0 + 30 * S)):
        core = make_core(scenario, "uav4")
        core.resume_t0_ns = t0
        core.boot(0)
        if armed is not None:
            core.handle("state", key("uav4", "state"), state("uav4", 0, armed=armed), 1, 0)
        core.handle("ctl", CTL, ctl("start"), 2, 0)
        core.handle("watch", key("uav3", "cmd"), watcher_cmd("uav3", 0, mono=3), 3, 0)
        out = own(core, 0, 10 * MS, 13.5, 0.0, t_ns=t0 + 30 * S).cmd
        assert (core.start_t0_ns, out.ref_t0_ns) == (want, want), armed
        ref = build_controller(scenario, "uav4")
        exp = ref.step(t_ns=t0 + 30 * S, own_pos_m=(13.5, 0.0), neighbours_m={}, yaw_rad=0.0,
                       started=True, hold_reason=None, t_ref_s=(t0 + 30 * S - want) / 1e9)
        assert out.vel_mps[:2] == tuple(exp.cmd_mps)
    idle = own(make_core(scenario, "uav4"), 0, 10 * MS, 13.5, 0.0).cmd
    assert idle.ref_t0_ns is None  # not started: no origin yet


def test_resume_file_round_trip_window_and_bad_content(tmp_path):
    from agents.agent import RESUME_WINDOW_S, ResumeFile

    f = ResumeFile(tmp_path / "state", "paper", "uav4")
    assert f.load(10 * S) is None  # none yet
    f.save(123, 10 * S)
    assert f.load(10 * S + int(RESUME_WINDOW_S * S)) == 123
    assert f.load(11 * S + int(RESUME_WINDOW_S * S)) is None  # a previous flight's
    assert f.load(9 * S) is None  # from the future: clock stepped, not trusted
    assert ResumeFile(tmp_path / "state", "paper", "uav3").load(10 * S) is None
    other = ResumeFile(tmp_path / "state", "other", "uav4")
    other.path.write_text(f.path.read_text())  # a copy under the wrong name
    assert other.load(10 * S) is None
    for bad in ("{", '{"ref_t0_ns": "1", "updated_ns": 1, "swarm": "paper", "agent": "uav4"}',
                "[]"):
        f.path.write_text(bad)
        assert f.load(10 * S) is None, bad
    f.remove()
    f.remove()  # idempotent
    assert not f.path.exists()


def _state_at(agent, seq, *, yaw, pos=None, pos_t_ns=None):
    st = state(agent, seq, yaw=yaw, pos=pos)
    return VehicleState(**{**{f: getattr(st, f) for f in st.__struct_fields__},
                           "pos_t_ns": pos_t_ns})


def test_start_gate_holds_while_the_yaw_is_off_then_opens_once(scenario):
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("state", key("uav2", "state"), state("uav2", 1, yaw=math.radians(90.0)), 0, 0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    for k in range(3):
        out = own(core, k, (10 + k) * MS, 4.5, 1.0)
        assert out.cmd.mode == "hold" and out.cmd.reason.startswith("start gate: yaw +90 deg")
        assert out.cmd.vel_mps == (0.0, 0.0, 0.0) and out.cmd.ref_t0_ns is None
    core.handle("state", key("uav2", "state"), state("uav2", 2, yaw=math.radians(60.0)), 13 * MS, 0)
    out = own(core, 3, 14 * MS, 4.5, 1.0)
    assert out.cmd.mode == "hold" and out.cmd.reason == (
        "start gate: yaw +60 deg off the scenario's (tolerance 10 deg); "
        "uav3 outside s~ (margin -3.69 m)")
    core.handle("state", key("uav2", "state"), state("uav2", 3, yaw=math.radians(4.0)), 14 * MS, 0)
    out = own(core, 4, 15 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.ref_t0_ns == out.cmd.src_t_ns  # origin: gate open
    # once open it stays open: a yaw off in flight is the law's to live with, not a stop
    core.handle("state", key("uav2", "state"), state("uav2", 5, yaw=math.radians(40.0)), 16 * MS, 0)
    assert own(core, 5, 17 * MS, 4.5, 1.0).cmd.mode == "track"


def test_start_gate_holds_while_a_target_is_outside_s_tilde(scenario):
    core = make_core(scenario, "uav3")  # senses uav4 in its forward sector
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    nbr(core, "uav4", 1, 1 * MS, (9.0, 5.0))  # 5.5 m left of the sector's axis, 4.5 m ahead
    out = own(core, 1, 20 * MS, 9.0, -0.5)
    assert out.cmd.mode == "hold" and "start gate: uav4 outside s~ (margin -" in out.cmd.reason
    assert core.status(21 * MS, 0).mode == "hold"
    nbr(core, "uav4", 2, 22 * MS, (13.5, 0.0))
    assert own(core, 3, 40 * MS, 9.0, -0.5).cmd.mode == "track"


def test_mavlink_source_steps_once_per_autopilot_sample_time(scenario):
    core = make_core(scenario, "uav2", position_source="mavlink")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    t_pos = T_OFFSET + 5 * MS
    st = _state_at("uav2", 2, yaw=0.0, pos=(4.5, 1.0, 5.0), pos_t_ns=t_pos)
    out = core.handle("state", key("uav2", "state"), st, 12 * MS, 0)
    assert out.cmd.src_t_ns == t_pos  # the autopilot's measurement time, not the state's
    # the bridge's timer repeats the state with the same position: no new sample, no step
    again = _state_at("uav2", 3, yaw=0.0, pos=(4.5, 1.0, 5.0), pos_t_ns=t_pos)
    assert core.handle("state", key("uav2", "state"), again, 13 * MS, 0) is None
    assert core.invalid == {}
    newer = _state_at("uav2", 4, yaw=0.0, pos=(4.5, 1.0, 5.0), pos_t_ns=t_pos + 20 * MS)
    assert core.handle("state", key("uav2", "state"), newer, 14 * MS, 0).cmd.src_t_ns == (
        t_pos + 20 * MS)


def test_own_bridge_gone_holds_until_it_returns(scenario):
    bridge_key = keys.process_alive_key(SW, "uav2", "bridge")
    core = make_core(scenario, "uav2")
    core.boot(0)
    feed_all_neighbours(core, scenario, 0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    assert own(core, 0, 10 * MS, 4.5, 1.0).cmd.mode == "track"  # never had a bridge: flies
    core.handle("bridge", bridge_key, True, 11 * MS, 0)
    assert own(core, 1, 20 * MS, 4.5, 1.0).cmd.mode == "track"
    core.handle("bridge", bridge_key, False, 21 * MS, 0)
    out = own(core, 2, 30 * MS, 4.5, 1.0)
    assert (out.cmd.mode, out.cmd.reason, out.cmd.vel_mps) == ("hold", "own bridge gone",
                                                               (0.0, 0.0, 0.0))
    assert core.status(31 * MS, 0).hold_reason == "own bridge gone"
    core.handle("bridge", bridge_key, True, 32 * MS, 0)
    assert own(core, 3, 40 * MS, 4.5, 1.0).cmd.mode == "track"


def test_the_reference_stands_still_while_the_agent_holds(scenario):
    """The leader's t_ref (src_t_ns − ref_t0_ns) advances while it tracks, stands still
    from the first step after it began to hold (a hold Control here) until it tracks
    again, and advances by at most stale_s over a gap in its own samples: it resumes the
    trajectory where it stopped."""
    core = make_core(scenario, "uav1")
    stale_ns = round(core.config.stale_s * 1e9)
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    seq = 0

    def step(mono):
        nonlocal seq
        feed_all_neighbours(core, scenario, mono, seq=seq)
        out = own(core, seq, mono, *scenario.agents[0].start_pos_m[:2])
        seq += 1
        return out.cmd, (out.cmd.src_t_ns - out.cmd.ref_t0_ns) / S

    period = 20 * MS
    for k in range(50):
        cmd, t_ref = step(k * period)
        assert cmd.mode == "track", cmd.reason
        assert t_ref == pytest.approx(k * period / S)
    core.handle("ctl", CTL, ctl("hold", seq=1), 50 * period, 0)
    for k in range(50, 150):
        cmd, held_ref = step(k * period)
        assert cmd.mode == "hold"
        assert held_ref == pytest.approx(50 * period / S)  # one interval after the last track
    core.handle("ctl", CTL, ctl("resume", seq=2), 150 * period, 0)
    cmd, t_ref = step(150 * period)
    assert cmd.mode == "track" and t_ref == pytest.approx(50 * period / S)
    cmd, t_ref = step(151 * period)
    assert t_ref == pytest.approx(51 * period / S)
    # a gap of 3 x stale_s in the own samples, tracking on either side
    gap_mono = 151 * period + 3 * stale_ns
    cmd, t_ref = step(gap_mono)
    assert t_ref == pytest.approx((51 * period + stale_ns) / S)


def _record_px4_like_steps(scenario, path, own_vel_as=None):
    """uav3 on --velocity-source autopilot for 20 steps near its s~ edge (states with a
    velocity of their own, neighbours moving), everything it read and sent written to a
    real MCAP file; ``own_vel_as``: rewrite each cmd's own_vel so (a recording that lies
    about it)."""
    import msgspec

    from logs.recorder import RecordingWriter

    core = make_core(scenario, "uav3", position_source="mavlink", velocity_source="autopilot")
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    with open(path, "wb") as f:
        w = RecordingWriter(f, scenario=scenario, swarm=SW, start_ns=T_OFFSET)
        for k in range(20):
            mono = k * 400 * MS  # steps far enough apart for the accel limit to let them differ
            for a in scenario.agents:
                if a.id != "uav3":
                    p = msgspec.structs.replace(
                        pose(a.id, k, a.start_pos_m[0], a.start_pos_m[1] + 0.02 * k, mono=mono),
                        vel_mps=(0.0, 1.0, 0.0))
                    core.handle("pose", key(a.id, "pose"), p, mono, 0)
                    w.write_message(key(a.id, "pose"), p, T_OFFSET + mono)
                    if a.id in core.config.watchers:  # they fly: no hold for them
                        core.handle("watch", key(a.id, "cmd"), watcher_cmd(a.id, k, mono=mono),
                                    mono, 0)
            st = state("uav3", k + 1, yaw=0.0, pos=(10.0 + 0.01 * k, -1.6 + 0.01 * k, 5.0),
                       vel=(0.6, -0.4 + 0.02 * k, 0.0))
            st = msgspec.structs.replace(st, t_ns=T_OFFSET + mono)  # sent as measured
            out = core.handle("state", key("uav3", "state"), st, mono + 1, T_OFFSET + mono + 2)
            w.write_message(key("uav3", "state"), st, T_OFFSET + mono + 1)
            assert out.cmd.mode == "track", out.cmd.reason
            cmd = out.cmd if own_vel_as is None else msgspec.structs.replace(
                out.cmd, own_vel=own_vel_as)
            w.write_message(key("uav3", "cmd"), cmd, T_OFFSET + mono + 2)
            w.write_message(key("uav3", "pose"), out.pose, T_OFFSET + mono + 2)
        w.finish()


def test_replay_verify_feeds_back_the_autopilot_velocity(scenario, tmp_path):
    """swarm replay --verify re-runs a --velocity-source autopilot agent exactly (the
    state's local_vel_mps as the own velocity, as cmd.own_vel says); told "filter"
    instead, the re-run commands differ: the field is what the check rests on."""
    from logs._mcapio import open_recording
    from logs.replay import verify

    _record_px4_like_steps(scenario, tmp_path / "ok.mcap")
    _record_px4_like_steps(scenario, tmp_path / "lie.mcap", own_vel_as="filter")
    with open_recording(tmp_path / "ok.mcap") as rec:
        ok = verify(rec, scenario).agents["uav3"]
    with open_recording(tmp_path / "lie.mcap") as rec:
        lie = verify(rec, scenario).agents["uav3"]
    assert ok.steps == 20 and ok.skipped == 0 and not ok.problems, ok
    assert ok.max_deviation_mps <= 1e-12, ok
    assert lie.steps == 20 and lie.max_deviation_mps > 1e-4, lie


def test_a_straggler_pose_or_cmd_does_not_replace_a_newer_one(scenario):
    # uav3's pose 10 (sent 1.0 s) is kept; its pose 4, sent 0.9 s earlier, delivered
    # after it (another route, a late copy), would make uav3 look 0.9 s old: dropped
    core = _tracking_uav2(scenario)
    _deliver(core, scenario, 10, 0, 1000 * MS)
    k3, k1 = key("uav3", "pose"), key("uav1", "cmd")
    core.handle("pose", k3, pose("uav3", 4, 9.0, -0.5, mono=100 * MS), 1005 * MS, 0)
    core.handle("watch", k1, watcher_cmd("uav1", 4, "hold", mono=100 * MS), 1005 * MS, 0)
    out = own(core, 10, 1010 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.reason == ""
    assert out.cmd.nbr_seq["uav3"] == 10
    assert core.invalid[k3] == 1 and core.invalid[k1] == 1
    # one 2.5 s late would, mapped, pass for a clock step (a fresh start: age 0)
    _deliver(core, scenario, 11, 0, 3000 * MS)
    core.handle("pose", k3, pose("uav3", 5, 9.0, -0.5, mono=500 * MS), 3005 * MS, 0)
    out = own(core, 11, 3010 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.nbr_seq["uav3"] == 11
    assert core.invalid[k3] == 2
    # a restarted uav3 counts from seq 0 again, with newer stamps: taken
    core.handle("pose", k3, pose("uav3", 0, 9.0, -0.5, mono=3015 * MS), 3015 * MS, 0)
    out = own(core, 12, 3020 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.nbr_seq["uav3"] == 0
    assert core.invalid[k3] == 2
    # at seq 7, restarted again with its clock set back an hour (no time sync yet):
    # taken, the clock mapping starts afresh, and it is fresh
    core.handle("pose", k3, pose("uav3", 7, 9.0, -0.5, mono=3022 * MS), 3022 * MS, 0)
    core.handle("pose", k3, pose("uav3", 0, 9.0, -0.5, mono=3025 * MS - 3600 * S),
                3025 * MS, 0)
    out = own(core, 13, 3030 * MS, 4.5, 1.0)
    assert out.cmd.mode == "track" and out.cmd.nbr_seq["uav3"] == 0
    assert core.invalid[k3] == 2


def test_a_stale_out_neighbour_is_explained_in_the_log(scenario, caplog):
    # uav3's poses stop coming: the hold names it, and the log says that it was
    # handled long ago (not delivered old) and how its clock is mapped, once a stretch
    core = _tracking_uav2(scenario)
    _deliver(core, scenario, 10, 0, 1000 * MS)
    with caplog.at_level(logging.WARNING, logger="swarm.agent"):
        for k in range(11, 15):
            mono = 1000 * MS + (k - 10) * 200 * MS
            for a in ("uav1", "uav4"):
                nbr(core, a, k, mono, next(x.start_pos_m for x in scenario.agents if x.id == a))
            out = own(core, k, mono, 4.5, 1.0)
    assert out.cmd.mode == "hold" and out.cmd.reason == "neighbour uav3 stale (0.80 s)"
    lines = [r.getMessage() for r in caplog.records if "stale" in r.getMessage()]
    assert len(lines) == 1, lines  # once a stretch, not once a step
    assert lines[0].startswith("uav2: neighbour uav3 stale: last pose seq 10 sent 0.600 s "
                               "ago, handled 0.600 s ago (clock rate 1 known, offset ")
    assert lines[0].endswith(" s, 0 restarts, 0 refused fits)")


def test_a_neighbour_falling_behind_steadily_goes_stale_its_clock_rate_is_known(scenario):
    # uav3's poses reach uav2 10 % slower than they are sent (a receiver falling behind
    # for 8 s). A fitted clock rate takes that for a slower clock (0.91) and the ages for
    # fresh; another agent's clock runs at rate 1 (its epoch clock), so the age grows
    # with the wait: 0.5 s behind after 5 s, stale
    core = _tracking_uav2(scenario)
    k3 = key("uav3", "pose")
    modes = []
    for k in range(5, 5 + 400):
        sent = k * 20 * MS
        handled = 100 * MS + round((sent - 100 * MS) * 1.1)
        core.handle("pose", k3, pose("uav3", k, 9.0, -0.5, mono=sent), handled, 0)
        for a in ("uav1", "uav4"):
            nbr(core, a, k, handled, next(x.start_pos_m for x in scenario.agents if x.id == a))
        out = own(core, k, handled + 1, 4.5, 1.0)
        modes.append((out.cmd.mode, out.cmd.reason))
    assert core._clocks.rate(k3) == 1.0
    assert modes[100] == ("track", "")  # 2 s in: 0.2 s behind
    assert modes[-1][0] == "hold" and modes[-1][1].startswith("neighbour uav3 stale (0.8")


@pytest.mark.parametrize("own_clock_rate", [4.0, None])
def test_own_samples_at_a_known_clock_rate_count_a_growing_wait(scenario, own_clock_rate):
    # the simulated vehicles at swarm up --speed 4 stamp uav2's uwb on their clock, 4 s
    # per wall s, and uav2 handles them falling 10 % behind (a starved host) for 8 s. Told
    # the rate, the agent sees the wait grow and holds; fitting it, the agent reads the
    # lag as a slower clock (3.6 s per s) and keeps steering on old positions
    core = make_core(scenario, "uav2", own_clock_rate=own_clock_rate)
    core.boot(0)
    core.handle("ctl", CTL, ctl("start"), 0, 0)
    outs = []
    for k in range(400):
        sent = k * 20 * MS
        handled = sent if sent <= 100 * MS else 100 * MS + round((sent - 100 * MS) * 1.1)
        _deliver(core, scenario, k, 0, handled)
        out = own(core, k, handled + 1, 4.5, 1.0, t_ns=T_OFFSET + 4 * sent)
        outs.append((out.cmd.mode, out.cmd.reason))
    own_key = key("uav2", "uwb")
    assert outs[60] == ("track", "")  # 1.2 s in: 0.11 s behind
    if own_clock_rate is None:
        assert 3.3 < core._clocks.rate(own_key) < 3.9
        assert outs[-1] == ("track", "")
    else:
        assert core._clocks.rate(own_key) == 4.0
        assert outs[-1][0] == "hold" and outs[-1][1].startswith("own position 0.7")
        assert outs[-1][1].endswith(" s old (waited)")


def test_a_bad_own_clock_rate_is_refused_naming_it(scenario):
    for bad in (0.0, -1.0, math.nan, 1e3):
        with pytest.raises(ValueError, match="own_clock_rate must be a clock rate within"):
            make_core(scenario, "uav2", own_clock_rate=bad)
