"""Unit tests of swarm/plan.py: the one scenario -> agent derivation, used by the daemon,
the batch simulator and replay --verify; its errors (no fallback) and the gate sizing."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from swarm import control, fov, plan, sim
from swarm.config import Attraction, load_scenario, parse_scenario


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


def _forced_outside():
    """paper with uav2 9 m from uav1: outside uav1's 8 m sectors (loads only with force)."""
    text = load_scenario("paper").source_text.replace("start_m = [4.5, 1.0]",
                                                      "start_m = [-3.0, 8.5]")
    return parse_scenario(text, source="s.toml", force=True)


def test_plan_follows_the_scenario(paper):
    sectors = paper.edge_sectors().tolist()
    geoms = paper.sector_geoms()
    for i, agent in enumerate(paper.agents):
        p = plan.plan_for(paper, agent.id)
        rows = [k for k, (a, _) in enumerate(paper.edges) if a == i]
        assert (p.agent_id, p.index, p.role, p.yaw_rad) == (agent.id, i, agent.role, agent.yaw_rad)
        assert p.edge_indices == tuple(rows)
        assert p.out_targets == tuple(paper.agents[paper.edges[k][1]].id for k in rows)
        assert p.sectors == tuple(sectors[k] for k in rows)
        for e, k in zip(p.out_edges, rows, strict=True):
            g = geoms[i][sectors[k]]
            assert e.offsets_sector_m.tolist() == g.vp.offsets_m.tolist()
            assert e.radii_m.tolist() == g.vp.radii_m.tolist()
            assert (e.mount_rad, e.beta_rad) == (g.mount_rad, agent.sectors[sectors[k]].beta_rad)
        assert p.collision_ids == tuple(a.id for a in paper.agents if a.id != agent.id)
        assert p.params == paper.control_params()
        assert p.swarm == paper.swarm and p.stale_s == paper.safety.stale_s
    lead = plan.plan_for(paper, "uav4")
    assert lead.role == "leader" and lead.out_edges == ()
    assert lead.reference == control.Reference.cosine(1.0, 2.0 * math.pi / 30.0, (0.0, 1.0))
    assert plan.plan_for(paper, "uav1").reference is None
    # watchers: the in-neighbours (a chain: no cycle), empty with hold_with_watchers off
    assert [plan.plan_for(paper, a).watchers for a in paper.ids] == [
        (), ("uav1",), ("uav2",), ("uav3",)]
    off = paper.with_changes(safety=dataclasses.replace(paper.safety, hold_with_watchers=False))
    assert plan.plan_for(off, "uav2").watchers == ()
    with pytest.raises(KeyError, match="uav9"):
        plan.plan_for(paper, "uav9")


def test_plans_for_is_plan_for_of_every_agent(paper):
    att = paper.with_changes(attraction=(*paper.attraction, Attraction(0, 1, 0.4),
                                         Attraction(0, 2, 0.2)))
    for p, agent in zip(plan.plans_for(att), att.agents, strict=True):
        q = plan.plan_for(att, agent.id)
        for f in dataclasses.fields(plan.AgentPlan):
            a, b = getattr(p, f.name), getattr(q, f.name)
            if f.name == "out_edges":
                assert [e.target for e in a] == [e.target for e in b]
            else:
                assert a == b, f.name
    assert plan.plan_for(att, "uav1").attraction == (("uav2", 0.4), ("uav3", 0.2))
    assert plan.plan_for(att, "uav1").attraction_ids == ("uav2", "uav3")


def test_the_simulator_uses_the_plan(paper):
    """The simulator's per-edge arrays are the plans' out-edges (one derivation)."""
    setup = sim.setup_from_scenario(paper)
    for p in plan.plans_for(paper):
        for k, e in zip(p.edge_indices, p.out_edges, strict=True):
            assert setup.offsets_sector_m[k].tolist() == e.offsets_sector_m.tolist()
            assert setup.radii_m[k].tolist() == e.radii_m.tolist()
            assert (setup.mount_rad[k], setup.beta_rad[k]) == (e.mount_rad, e.beta_rad)
    assert setup.reference == plan.reference_for(paper.reference)


def test_controller_for_steps_like_the_sim_law(paper):
    """The plan's controller and the vectorised law agree on the paper's start (the same
    sectors, the same gains): one step with dt large enough that no limiter acts."""
    p = plan.plan_for(paper, "uav2")
    ctl = plan.controller_for(p)
    pos = paper.start_positions_m()
    nbrs = {a: pos[k] for k, a in enumerate(paper.ids)}
    ctl.step(t_ns=0, own_pos_m=pos[1], neighbours_m=nbrs)
    r = ctl.step(t_ns=10**9, own_pos_m=pos[1], neighbours_m=nbrs)
    setup = sim.setup_from_scenario(paper)
    th = setup.yaw_rad[setup.edges[:, 0]] + setup.mount_rad
    c, s = np.cos(th), np.sin(th)
    o = setup.offsets_sector_m
    off_w = np.stack([c[:, None] * o[..., 0] - s[:, None] * o[..., 1],
                      s[:, None] * o[..., 0] + c[:, None] * o[..., 1]], axis=-1)
    u = control.swarm_command(pos, setup.edges, off_w, setup.radii_m, p.params)
    want = control.saturate(u[1], np.zeros(2), 1.0, p.params)
    np.testing.assert_allclose(r.cmd_mps, want, rtol=1e-12, atol=1e-15)


def test_edge_outside_every_sector_is_an_error_naming_it_everywhere():
    sc = _forced_outside()
    with pytest.raises(plan.PlanError, match=r"graph\.edges\[0\] uav1>uav2") as ei:
        plan.plan_for(sc, "uav1")
    assert "uav2 starts inside none of uav1's sectors" in str(ei.value)
    assert isinstance(ei.value, ValueError)
    # no fallback: the simulator refuses it the same way (and so does the agent, below)
    for call in (lambda: sim.setup_from_scenario(sc), lambda: plan.plans_for(sc),
                 lambda: plan.plan_for(sc, "uav3")):
        with pytest.raises(plan.PlanError, match=r"uav1>uav2"):
            call()


def test_simulate_force_asks_for_the_nearest_sector(tmp_path, capsys):
    """Only the batch simulator's what-if (`swarm simulate --force`) takes the sector with
    the nearest axis for a bad start, and then reports the link broken from t = 0."""
    import json

    from swarm.tools import simulate_main

    sc = _forced_outside()
    plans = plan.plans_for(sc, allow_bad_start=True)
    table = fov.sector_table(sc.start_positions_m(), sc.yaws_rad(), sc.sector_geoms(),
                             sc.edges_array())
    nearest = int(np.argmin(np.where(table.present[0], table.axis_error_rad[0], np.inf)))
    assert table.choice()[0] == -1 and plans[0].sectors == (nearest,)
    assert plans[1].sectors == tuple(plan.plans_for(load_scenario("paper"))[1].sectors)
    path = tmp_path / "bad.toml"
    path.write_text(sc.source_text, encoding="utf-8")
    assert simulate_main([str(path), "--duration", "1"]) == 2  # refused without --force
    capsys.readouterr()
    assert simulate_main([str(path), "--force", "--duration", "1", "--json"]) == 1
    verdict = json.loads(capsys.readouterr().out)
    assert verdict["links"]["uav1>uav2"]["held"] is False


def test_unknown_reference_kind_is_an_error_naming_it(paper):
    bad = paper.with_changes(reference=dataclasses.replace(paper.reference, kind="spiral"))
    with pytest.raises(plan.PlanError, match="'spiral'"):
        plan.plan_for(bad, "uav4")  # the leader
    with pytest.raises(plan.PlanError, match="'spiral'"):
        sim.simulate(bad, duration_s=0.1)
    assert plan.plan_for(bad, "uav1").reference is None  # a follower needs none


def test_gate_sizing(paper):
    spec = plan.gate_spec(paper)
    lim = paper.limits
    assert spec.speed_mps == max(lim.v_max_mps, lim.leader_v_max_mps or 0.0) + 1.0
    size = spec.sizing(paper.safety.stale_s)
    age = 0.6 * paper.safety.stale_s
    enter = paper.collision.r_c_m + 2.0 * spec.speed_mps * (age + 0.1) + 1.0
    assert size == (enter, enter + 1.0, round(age * 1e9))
    # a launcher at 4x speed passes stale_s / 4: the closing distance scales with 4
    fast = spec.sizing(paper.safety.stale_s / 4)
    assert fast.enter_m == pytest.approx(
        paper.collision.r_c_m + 2.0 * spec.speed_mps * 4 * (age / 4 + 0.1) + 1.0)


def test_the_agent_builds_from_the_plan(paper):
    """The agent daemon's construction functions are the plan's, errors included."""
    from agents.agent import derive as daemon

    for agent in paper.ids:
        p = plan.plan_for(paper, agent)
        cfg = daemon.core_config(paper, agent)
        assert (cfg.out_targets, cfg.sectors, cfg.collision_ids, cfg.watchers,
                cfg.attraction_ids) == (p.out_targets, p.sectors, p.collision_ids, p.watchers,
                                        p.attraction_ids)
        assert daemon.watchers_of(paper, agent) == plan.watchers_of(paper, agent)
        ctl = daemon.build_controller(paper, agent)
        assert [e.target for e in ctl.out_edges] == list(p.out_targets)
        assert ctl.reference == p.reference and ctl.attraction == dict(p.attraction)
    size = plan.gate_spec(paper).sizing(paper.safety.stale_s)
    gate = daemon.gate_for(paper, ["uav1"], paper.safety.stale_s)
    assert (gate.enter_m, gate.leave_m, gate.max_age_ns) == tuple(size)
    for call in (lambda: daemon.build_controller(_forced_outside(), "uav3"),
                 lambda: daemon.core_config(_forced_outside(), "uav3")):
        with pytest.raises(plan.PlanError, match=r"uav1>uav2"):
            call()
    bad = paper.with_changes(reference=dataclasses.replace(paper.reference, kind="spiral"))
    with pytest.raises(plan.PlanError, match="'spiral'"):
        daemon.build_controller(bad, "uav4")
