"""The one derivation from a scenario to what one agent runs: :func:`plan_for`.

An :class:`AgentPlan` holds everything the agent daemon, the batch simulator and
``swarm replay --verify`` derive from a :class:`swarm.config.Scenario` for one agent:
its out-edges with the sector assigned to each at t₀ (MATH.md §2), the leader's
reference, the attraction gains, the collision candidates, the watchers whose holds it
follows, and the sizing of its collision gate. :func:`controller_for` builds the
agent's :class:`swarm.control.AgentController` from it; :func:`plans_for` derives every
agent's plan with one sector assignment (the simulator).

Where a scenario does not give a usable plan the derivation raises :class:`PlanError`
naming what is wrong, never a fallback:

- an edge whose target starts in no s̃ of the sensing agent's sectors (possible only in
  a scenario loaded with ``force``): the error names the edge (``uav1>uav2``, its index
  in ``graph.edges``) and the smallest margin of the best sector. Only the batch
  simulator's what-if (``swarm simulate --force``, a bad start on purpose) asks
  :func:`plans_for` for the sector with the nearest axis instead (``allow_bad_start``;
  the link is then reported broken from t = 0); an agent never gets one;
- a reference kind other than cosine, constant and waypoints (possible only in a
  scenario built by hand, the parser refuses it): the error names the kind; the daemon
  used to take any unknown kind as waypoints, the simulator raised.

Frames and units: ENU metres, radians, seconds (see :mod:`swarm.config`). Pure: numpy,
the standard library and the core modules only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from swarm import control, fov
from swarm.errors import SwarmError

if TYPE_CHECKING:  # swarm.config imports swarm.sim, which imports this module
    from swarm.config import ReferenceConfig, Scenario

__all__ = [
    "AgentPlan",
    "GateSizing",
    "GateSpec",
    "PlanError",
    "controller_for",
    "gate_spec",
    "plan_for",
    "plans_for",
    "reference_for",
    "watchers_of",
]

#: Margin added to the speed limits when sizing the collision gate (wind, overshoot), m/s.
GATE_SPEED_MARGIN_MPS = 1.0


class PlanError(SwarmError, ValueError):
    """A scenario from which an agent's plan cannot be derived; the message names the
    scenario and the edge or the reference kind at fault."""


class GateSizing(NamedTuple):
    """The collision gate's radii (m) and how old a state may be to count (ns)."""

    enter_m: float
    leave_m: float
    max_age_ns: int


@dataclass(frozen=True)
class GateSpec:
    """What sizes an agent's collision gate (see ``agents.agent.gate.CollisionGate``).

    speed_mps: the larger of the followers' and the leader's speed limits plus
    ``GATE_SPEED_MARGIN_MPS``; r_c_m: the collision radius R_c; nominal_stale_s: the
    scenario's ``safety.stale_s`` (the launcher passes ``stale_s`` scaled to wall time by
    1/speed, and the ratio tells the gate the time factor).
    """

    speed_mps: float
    r_c_m: float
    nominal_stale_s: float

    def sizing(self, stale_s: float) -> GateSizing:
        """Gate radii for the agent's ``stale_s`` (wall s).

        States count for gating while at most ``0.6 * stale_s`` old. Within that time
        plus 0.1 s to subscribe and get a first pose two agents close in by at most
        2·v·t (v = speed_mps), scaled to wall time by the same factor as stale_s; 1 m
        more covers the UWB/GPS difference and the state's own age. enter = R_c + that;
        leave = enter + 1 m.
        """
        # wall -> simulated time factor (never below 1: a longer --stale must not shrink it)
        speed = max(1.0, self.nominal_stale_s / stale_s)
        age_s = 0.6 * stale_s
        enter = self.r_c_m + 2.0 * self.speed_mps * speed * (age_s + 0.1) + 1.0
        return GateSizing(enter, enter + 1.0, round(age_s * 1e9))


@dataclass(frozen=True)
class AgentPlan:
    """Everything one agent runs with, derived from a scenario by :func:`plan_for`.

    out_edges: its sensing edges in the scenario's edge order, each with the sector
    assigned at t₀ (sector frame offsets, radii, mount, β); sectors: that sector's index
    in the agent's sector list, per out-edge; edge_indices: the out-edge's row in
    ``scenario.edges``. reference: the leader's velocity reference (None for a
    follower). attraction: (target id, gain k) pairs of the optional attraction term, in
    the scenario's order. collision_ids: every other agent when collision avoidance is
    on, else empty. watchers: the agents that sense this one and whose holds it follows
    (``safety.hold_with_watchers``; empty when that is off; see :func:`watchers_of`).
    yaw_rad: the scenario's yaw (rad, ENU from east); stale_s: ``safety.stale_s``;
    own_wait_s: ``safety.own_wait_s``;
    altitude_m: the flight altitude; gate: the collision gate's sizing.
    """

    agent_id: str
    index: int
    swarm: str
    role: str
    yaw_rad: float
    out_edges: tuple[control.OutEdge, ...]
    sectors: tuple[int, ...]
    edge_indices: tuple[int, ...]
    reference: control.Reference | None
    attraction: tuple[tuple[str, float], ...]
    collision_ids: tuple[str, ...]
    watchers: tuple[str, ...]
    params: control.ControlParams
    filter_tau_s: float
    yaw_tolerance_rad: float
    stale_s: float
    own_wait_s: float
    altitude_m: float
    gate: GateSpec

    @property
    def out_targets(self) -> tuple[str, ...]:
        """The out-neighbours' ids, in out-edge order."""
        return tuple(e.target for e in self.out_edges)

    @property
    def attraction_ids(self) -> tuple[str, ...]:
        """The attraction targets' ids (their pose is needed too)."""
        return tuple(t for t, _ in self.attraction)


def reference_for(ref: ReferenceConfig) -> control.Reference:
    """The :class:`swarm.control.Reference` of a scenario's ``[reference]`` (cosine:
    ω = 2π/period_s); PlanError naming an unknown kind."""
    kind = ref.kind
    if kind == "cosine":
        return control.Reference.cosine(
            amplitude_mps=float(ref.amplitude_mps),
            omega_radps=2.0 * math.pi / float(ref.period_s),
            axis=(float(ref.axis[0]), float(ref.axis[1])),
        )
    if kind == "constant":
        return control.Reference.constant((float(ref.vel_mps[0]), float(ref.vel_mps[1])))
    if kind == "waypoints":
        return control.Reference.waypoints(ref.waypoints_m, speed_mps=float(ref.speed_mps))
    raise PlanError(f"reference.kind {kind!r} is not one of cosine, constant, waypoints")


def watchers_of(scenario: Scenario, agent_id: str) -> tuple[str, ...]:
    """Agents with an edge to ``agent_id`` whose holds it follows, in edge order.

    An edge w -> me on a directed cycle (me reaches w along the edges) is left out: there
    two agents could hold each other forever after the first cause has gone. Forests (the
    paper's stable graphs) have no cycles, so there every in-neighbour counts.
    """
    me = scenario.agent_index(agent_id)
    succ: dict[int, list[int]] = {}
    for a, b in scenario.edges:
        succ.setdefault(a, []).append(b)
    out = dict.fromkeys(scenario.agents[a].id for a, b in scenario.edges
                        if b == me and a != me and not _reaches(succ, me, a))
    return tuple(out)


def _reaches(succ: dict[int, list[int]], src: int, dst: int) -> bool:
    """Whether ``dst`` is reachable from ``src`` along the edges ``succ``."""
    seen, todo = {src}, [src]
    while todo:
        for n in succ.get(todo.pop(), ()):
            if n == dst:
                return True
            if n not in seen:
                seen.add(n)
                todo.append(n)
    return False


def gate_spec(scenario: Scenario) -> GateSpec:
    """The collision gate's sizing inputs of ``scenario`` (the same for every agent)."""
    lim = scenario.limits
    v_mps = max(lim.v_max_mps, lim.leader_v_max_mps or 0.0) + GATE_SPEED_MARGIN_MPS
    return GateSpec(v_mps, scenario.collision.r_c_m, scenario.safety.stale_s)


def _assigned_sectors(
    scenario: Scenario, geoms: Sequence[Sequence[fov.SectorGeom]], allow_bad_start: bool = False
) -> list[int]:
    """The sector index per scenario edge at t₀; PlanError naming an edge whose target
    starts in no s̃ of the sensing agent's sectors (``allow_bad_start``: the sector with
    the nearest axis for it)."""
    if allow_bad_start:
        table = fov.sector_table(
            scenario.start_positions_m(), scenario.yaws_rad(), geoms, scenario.edges_array()
        )
        k = table.choice()
        nearest = np.argmin(np.where(table.present, table.axis_error_rad, np.inf), axis=1)
        return [int(v) for v in np.where(k < 0, nearest, k)]
    try:
        k = fov.assign_sectors(
            scenario.start_positions_m(), scenario.yaws_rad(), geoms, scenario.edges_array()
        )
    except fov.SectorAssignmentError as exc:
        a, b = (scenario.agents[i].id for i in exc.edge)
        raise PlanError(
            f"scenario {scenario.name!r}: graph.edges[{exc.index}] {a}>{b}: {b} starts "
            f"inside none of {a}'s sectors (s̃), so the edge has no sector: {exc}"
        ) from exc
    return [int(v) for v in k]


def plans_for(scenario: Scenario, *, allow_bad_start: bool = False) -> tuple[AgentPlan, ...]:
    """Every agent's plan, in ``scenario.agents`` order (one sector assignment).

    ``allow_bad_start`` (the batch simulator's ``--force`` what-if only): an edge whose
    target starts in no s̃ gets the sector with the nearest axis instead of a PlanError.
    """
    geoms = scenario.sector_geoms()
    sectors = _assigned_sectors(scenario, geoms, allow_bad_start)
    return tuple(_plan(scenario, i, geoms, sectors) for i in range(scenario.n))


def plan_for(scenario: Scenario, agent_id: str) -> AgentPlan:
    """The plan of ``agent_id`` in ``scenario`` (KeyError naming the known ids for an
    unknown one; PlanError, see the module docstring)."""
    i = scenario.agent_index(agent_id)
    geoms = scenario.sector_geoms()
    return _plan(scenario, i, geoms, _assigned_sectors(scenario, geoms))


def _plan(
    scenario: Scenario,
    i: int,
    geoms: Sequence[Sequence[fov.SectorGeom]],
    sectors: Sequence[int],
) -> AgentPlan:
    agent = scenario.agents[i]
    out_edges, secs, rows = [], [], []
    for k, (a, j) in enumerate(scenario.edges):
        if a != i:
            continue
        g = geoms[i][sectors[k]]
        out_edges.append(control.OutEdge(
            target=scenario.agents[j].id,
            offsets_sector_m=g.vp.offsets_m,
            radii_m=g.vp.radii_m,
            mount_rad=g.mount_rad,
            beta_rad=g.vp.beta_rad,
        ))
        secs.append(sectors[k])
        rows.append(k)
    safety = scenario.safety
    return AgentPlan(
        agent_id=agent.id,
        index=i,
        swarm=scenario.swarm,
        role=agent.role,
        yaw_rad=agent.yaw_rad,
        out_edges=tuple(out_edges),
        sectors=tuple(secs),
        edge_indices=tuple(rows),
        reference=reference_for(scenario.reference) if agent.role == "leader" else None,
        attraction=tuple((scenario.agents[att.target].id, att.k)
                         for att in scenario.attraction if att.source == i),
        collision_ids=(tuple(a.id for a in scenario.agents if a.id != agent.id)
                       if scenario.collision.enabled else ()),
        watchers=watchers_of(scenario, agent.id) if safety.hold_with_watchers else (),
        params=scenario.control_params(),
        filter_tau_s=scenario.filter_tau_s,
        yaw_tolerance_rad=safety.yaw_tolerance_rad,
        stale_s=safety.stale_s,
        own_wait_s=safety.own_wait_s,
        altitude_m=scenario.altitude_m,
        gate=gate_spec(scenario),
    )


def controller_for(plan: AgentPlan) -> control.AgentController:
    """The agent's :class:`swarm.control.AgentController`, from its plan: the daemon
    and ``swarm replay --verify`` both build it this way."""
    return control.AgentController(
        agent_id=plan.agent_id,
        out_edges=plan.out_edges,
        params=plan.params,
        role=plan.role,
        reference=plan.reference,
        filter_tau_s=plan.filter_tau_s,
        attraction=dict(plan.attraction),
        yaw_rad=plan.yaw_rad,
    )
