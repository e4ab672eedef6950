"""What an agent is, derived from the scenario: its controller, its core's configuration,
the agents whose holds it follows and its collision gate.

Every one of them comes from :func:`swarm.plan.plan_for`, the one derivation that the
batch simulator and ``swarm replay --verify`` use too, so that they run exactly the law
the agent runs.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from agents.agent.core import CoreConfig
from agents.agent.gate import CollisionGate
from swarm import plan

if TYPE_CHECKING:
    from swarm.config import Scenario
    from swarm.control import AgentController

__all__ = ["build_controller", "core_config", "gate_for", "watchers_of"]


def build_controller(scenario: Scenario, agent_id: str) -> AgentController:
    """The :class:`swarm.control.AgentController` of ``agent_id`` in ``scenario``: that
    of its :func:`swarm.plan.plan_for`."""
    return plan.controller_for(plan.plan_for(scenario, agent_id))


def core_config(
    scenario: Scenario,
    agent_id: str,
    *,
    position_source: str = "uwb",
    stale_s: float | None = None,
    own_wait_s: float | None = None,
    own_clock_rate: float | None = None,
    status_hz: float = 5.0,
    velocity_source: str = "filter",
) -> CoreConfig:
    """The :class:`CoreConfig` of ``agent_id`` in ``scenario`` (stale_s, own_wait_s
    None: the scenario's; own_clock_rate None: fitted), from its :func:`swarm.plan.plan_for`."""
    p = plan.plan_for(scenario, agent_id)
    return CoreConfig(
        agent_id=p.agent_id,
        swarm=p.swarm,
        out_targets=p.out_targets,
        sectors=p.sectors,
        collision_ids=p.collision_ids,
        scenario_yaw_rad=p.yaw_rad,
        attraction_ids=p.attraction_ids,
        yaw_tolerance_rad=p.yaw_tolerance_rad,
        stale_s=p.stale_s if stale_s is None else stale_s,
        own_wait_s=p.own_wait_s if own_wait_s is None else own_wait_s,
        own_clock_rate=own_clock_rate,
        position_source=position_source,
        velocity_source=velocity_source,
        status_hz=status_hz,
        altitude_m=p.altitude_m,
        watchers=p.watchers,
    )


def watchers_of(scenario: Scenario, agent_id: str) -> tuple[str, ...]:
    """Agents with an edge to ``agent_id`` whose holds it follows, in edge order (edges on
    a directed cycle left out): :func:`swarm.plan.watchers_of`."""
    return plan.watchers_of(scenario, agent_id)


def gate_for(scenario: Scenario, candidates: Sequence[str], stale_s: float) -> CollisionGate:
    """The :class:`CollisionGate` of ``scenario`` for the given candidates, sized by
    :meth:`swarm.plan.GateSpec.sizing` (states count while at most ``0.6 * stale_s``
    old; enter = R_c + the distance two agents can close in that time; leave = enter +
    1 m)."""
    size = plan.gate_spec(scenario).sizing(stale_s)
    return CollisionGate(candidates, enter_m=size.enter_m, leave_m=size.leave_m,
                         max_age_ns=size.max_age_ns)
