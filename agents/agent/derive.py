"""What an agent is, derived from the scenario: its controller, its core's configuration,
the agents whose holds it follows and its collision gate.

``swarm replay --verify`` builds the controller with :func:`build_controller` too, so that
it re-runs exactly the law the agent ran.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from agents.agent.core import CoreConfig
from agents.agent.gate import CollisionGate

__all__ = ["build_controller", "core_config", "gate_for", "watchers_of"]


def build_controller(scenario: Any, agent_id: str) -> Any:
    """The :class:`swarm.control.AgentController` of ``agent_id`` in ``scenario``.

    Out-edges in the scenario's edge order with the sector assigned at t₀
    (``scenario.edge_sectors()``), the leader's reference from ``scenario.reference``
    (cosine: ω = 2π/period_s), attraction gains by target id. The daemon and
    ``swarm replay --verify`` must build it the same way: use this function.
    """
    from swarm import control

    i = scenario.agent_index(agent_id)
    agent = scenario.agents[i]
    geoms = scenario.sector_geoms()
    sectors = scenario.edge_sectors()
    out_edges = []
    for k, (a, j) in enumerate(scenario.edges):
        if a != i:
            continue
        sec = int(sectors[k])
        g = geoms[i][sec]
        out_edges.append(
            control.OutEdge(
                target=scenario.agents[j].id,
                offsets_sector_m=g.vp.offsets_m,
                radii_m=g.vp.radii_m,
                mount_rad=g.mount_rad,
                beta_rad=agent.sectors[sec].beta_rad,
            )
        )
    reference = None
    if agent.role == "leader":
        ref = scenario.reference
        if ref.kind == "cosine":
            reference = control.Reference.cosine(
                ref.amplitude_mps, 2.0 * math.pi / ref.period_s, tuple(ref.axis)
            )
        elif ref.kind == "constant":
            reference = control.Reference.constant(tuple(ref.vel_mps))
        else:
            reference = control.Reference.waypoints(ref.waypoints_m, ref.speed_mps)
    attraction = {
        scenario.agents[att.target].id: att.k for att in scenario.attraction if att.source == i
    }
    return control.AgentController(
        agent_id=agent_id,
        out_edges=out_edges,
        params=scenario.control_params(),
        role=agent.role,
        reference=reference,
        filter_tau_s=scenario.filter_tau_s,
        attraction=attraction,
        yaw_rad=agent.yaw_rad,
    )


def core_config(
    scenario: Any,
    agent_id: str,
    *,
    position_source: str = "uwb",
    stale_s: float | None = None,
    status_hz: float = 5.0,
) -> CoreConfig:
    """The :class:`CoreConfig` of ``agent_id`` in ``scenario`` (stale_s None: the scenario's)."""
    i = scenario.agent_index(agent_id)
    agent = scenario.agents[i]
    sectors = scenario.edge_sectors()
    out = [
        (scenario.agents[j].id, int(sectors[k]))
        for k, (a, j) in enumerate(scenario.edges)
        if a == i
    ]
    others = tuple(a.id for a in scenario.agents if a.id != agent_id)
    return CoreConfig(
        agent_id=agent_id,
        swarm=scenario.swarm,
        out_targets=tuple(t for t, _ in out),
        sectors=tuple(s for _, s in out),
        collision_ids=others if scenario.collision.enabled else (),
        scenario_yaw_rad=agent.yaw_rad,
        attraction_ids=tuple(
            scenario.agents[att.target].id for att in scenario.attraction if att.source == i
        ),
        yaw_tolerance_rad=scenario.safety.yaw_tolerance_rad,
        stale_s=scenario.safety.stale_s if stale_s is None else stale_s,
        position_source=position_source,
        status_hz=status_hz,
        altitude_m=scenario.altitude_m,
        watchers=watchers_of(scenario, agent_id) if scenario.safety.hold_with_watchers else (),
    )


def watchers_of(scenario: Any, agent_id: str) -> tuple[str, ...]:
    """Agents with an edge to ``agent_id`` whose holds it follows, in edge order.

    An edge w -> me on a directed cycle (me reaches w along the edges) is left out: there
    two agents could hold each other forever after the first cause has gone. Forests (the
    paper's stable graphs) have no cycles, so there every in-neighbour counts.
    """
    me = scenario.agent_index(agent_id)
    succ: dict[int, list[int]] = {}
    for a, b in scenario.edges:
        succ.setdefault(a, []).append(b)

    def reaches(src: int, dst: int) -> bool:
        seen, todo = {src}, [src]
        while todo:
            for n in succ.get(todo.pop(), ()):
                if n == dst:
                    return True
                if n not in seen:
                    seen.add(n)
                    todo.append(n)
        return False

    out = dict.fromkeys(scenario.agents[a].id for a, b in scenario.edges
                        if b == me and a != me and not reaches(me, a))
    return tuple(out)


def gate_for(scenario: Any, candidates: Sequence[str], stale_s: float) -> CollisionGate:
    """The :class:`CollisionGate` of ``scenario`` for the given candidates.

    States count for gating while at most ``0.6 * stale_s`` old (wall s: the launcher
    scales ``stale_s`` by 1/speed). Within that time plus 0.1 s to subscribe and get a
    first pose, two agents close in by at most 2·v·t with v = the larger of the
    followers' and the leader's speed limits plus 1 m/s (wind, overshoot), scaled to wall
    time through the same factor as stale_s; 1 m more covers the UWB/GPS difference and
    the state's own age. enter = R_c + that; leave = enter + 1 m.
    """
    lim = scenario.limits
    v_mps = max(lim.v_max_mps, lim.leader_v_max_mps or 0.0) + 1.0
    # wall -> simulated time factor (never below 1: a longer --stale must not shrink it)
    speed = max(1.0, scenario.safety.stale_s / stale_s)
    age_s = 0.6 * stale_s
    enter = scenario.collision.r_c_m + 2.0 * v_mps * speed * (age_s + 0.1) + 1.0
    return CollisionGate(candidates, enter_m=enter, leave_m=enter + 1.0,
                         max_age_ns=round(age_s * 1e9))
