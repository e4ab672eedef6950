"""The per-UAV agent (``swarm agent --id ID --scenario S``), one process per UAV.

It turns its own position samples and its neighbours' poses into velocity commands with
the FOV control law (:class:`swarm.control.AgentController`), and keeps itself safe when
data goes missing.

- :mod:`agents.agent.core`: :class:`AgentCore`, the whole state machine, pure (its
  docstring states the rules);
- :mod:`agents.agent.derive`: the agent derived from a scenario (controller, config,
  watchers, collision gate);
- :mod:`agents.agent.gate`: :class:`CollisionGate`; :mod:`agents.agent.resume`: the
  crash-resume file;
- :mod:`agents.agent.runtime`: :class:`~agents.agent.runtime.AgentRuntime`, the zenoh
  shell (threads, lock, inboxes);
- :mod:`agents.agent.cli`: ``swarm agent``.

This package imports only the pure parts (no zenoh); import the runtime and the CLI
from their modules.
"""

from agents.agent.core import (
    REASON_CTL_HOLD,
    REASON_CTL_LAND,
    REASON_ESTOP,
    REASON_SHUTDOWN,
    AgentCore,
    CoreConfig,
    StepOutput,
)
from agents.agent.derive import build_controller, core_config, gate_for, watchers_of
from agents.agent.gate import CollisionGate
from agents.agent.resume import RESUME_WINDOW_S, ResumeFile, default_state_dir

__all__ = [
    "REASON_CTL_HOLD",
    "REASON_CTL_LAND",
    "REASON_ESTOP",
    "REASON_SHUTDOWN",
    "RESUME_WINDOW_S",
    "AgentCore",
    "CollisionGate",
    "CoreConfig",
    "ResumeFile",
    "StepOutput",
    "build_controller",
    "core_config",
    "default_state_dir",
    "gate_for",
    "watchers_of",
]
