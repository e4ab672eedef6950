"""The zenoh key layout of fovswarm, once (DESIGN.md "Zenoh keys").

::

    swarm/<swarm>/<agent>/uwb       tag -> agent     Uwb
    swarm/<swarm>/<agent>/pose      agent -> all     Pose
    swarm/<swarm>/<agent>/cmd       agent -> bridge  VelocityCmd
    swarm/<swarm>/<agent>/state     bridge -> all    VehicleState
    swarm/<swarm>/<agent>/status    agent -> all     AgentStatus
    swarm/<swarm>/<agent>/alive     liveliness token of the agent (no payload)
    swarm/<swarm>/<name>/alive/<role>  liveliness token of another process (bridge,
                                    recorder, monitor, ...): one chunk below the agents'
                                    tokens, so ``swarm/<s>/*/alive`` still means agents
    swarm/<swarm>/ctl               ground -> all    Control

One prefix per swarm, so several swarms can share a network. Swarm and agent ids are
zenoh-safe (:data:`swarm.messages.ID_PATTERN`: letters, digits, ``_`` and ``-``, 1..64
characters), so a key never contains wildcards (``*``, ``$*``), separators or ``?#``.
Nobody else writes a key string by hand: build them here, parse them with
:func:`parse_key`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final

import msgspec

from swarm.errors import SwarmError
from swarm.messages import ID_PATTERN, AgentStatus, Control, Pose, Uwb, VehicleState, VelocityCmd

__all__ = [
    "ALIVE",
    "CTL",
    "ID_MAX_LEN",
    "KINDS",
    "PREFIX",
    "InvalidIdError",
    "KeyError_",
    "KeyFormatError",
    "KeyParts",
    "agent_glob",
    "agent_key",
    "alive_glob",
    "alive_key",
    "all_alive_glob",
    "ctl_key",
    "kind_glob",
    "message_type_for_key",
    "parse_key",
    "process_alive_key",
    "swarm_glob",
    "validate_id",
]

PREFIX: Final[str] = "swarm"
ALIVE: Final[str] = "alive"
CTL: Final[str] = "ctl"
ID_MAX_LEN: Final[int] = 64

#: Per-agent data kinds and the message type each key carries.
KINDS: Final[Mapping[str, type[msgspec.Struct]]] = {
    "uwb": Uwb,
    "pose": Pose,
    "cmd": VelocityCmd,
    "state": VehicleState,
    "status": AgentStatus,
}

_ID_RE: Final = re.compile(ID_PATTERN)


class KeyFormatError(SwarmError, ValueError):
    """A key (or a part of one) does not follow the fovswarm key layout."""


class InvalidIdError(KeyFormatError):
    """A swarm or agent id is not zenoh-safe."""


#: Alias kept for API.md, which names the key error ``KeyError_``.
KeyError_ = KeyFormatError


@dataclass(frozen=True, slots=True)
class KeyParts:
    """A parsed key: ``agent`` is None for ``ctl``; ``kind`` is a KINDS key, "alive" or "ctl".

    ``role`` is set for a process token ``swarm/<s>/<name>/alive/<role>`` (``agent`` is then
    the process name), None otherwise.
    """

    swarm: str
    agent: str | None
    kind: str
    role: str | None = None


def validate_id(value: object, what: str = "id") -> str:
    """Return ``value`` if it is a zenoh-safe id, else raise InvalidIdError naming ``what``.

    Allowed: letters, digits, ``_`` and ``-``; 1 to 64 characters.
    """
    if not isinstance(value, str):
        raise InvalidIdError(f"{what} must be a string, got {type(value).__name__}")
    if _ID_RE.match(value) is None:
        if not value:
            reason = "is empty"
        elif len(value) > ID_MAX_LEN:
            reason = f"is {len(value)} characters long (at most {ID_MAX_LEN})"
        else:
            bad = sorted({c for c in value if not (c.isascii() and (c.isalnum() or c in "_-"))})
            reason = f"contains {''.join(bad)!r}"
        raise InvalidIdError(
            f"{what} {value!r} {reason}: use letters, digits, '_' and '-' (1..{ID_MAX_LEN} chars)"
        )
    return value


def _kind(kind: str) -> str:
    if kind not in KINDS:
        raise KeyFormatError(f"unknown kind {kind!r}: expected one of {', '.join(KINDS)}")
    return kind


def agent_key(swarm: str, agent: str, kind: str) -> str:
    """``swarm/<swarm>/<agent>/<kind>`` for a kind in :data:`KINDS`."""
    swarm, agent = validate_id(swarm, "swarm id"), validate_id(agent, "agent id")
    return f"{PREFIX}/{swarm}/{agent}/{_kind(kind)}"


def alive_key(swarm: str, agent: str) -> str:
    """``swarm/<swarm>/<agent>/alive``: the agent's liveliness token."""
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/{validate_id(agent, 'agent id')}/{ALIVE}"


def process_alive_key(swarm: str, name: str, role: str) -> str:
    """``swarm/<swarm>/<name>/alive/<role>``: liveliness token of a non-agent process.

    E.g. ``process_alive_key("paper", "uav1", "bridge")`` for uav1's MAVLink bridge, or
    ``("paper", "_ground", "recorder")``. Below the agent's own token, so
    :func:`alive_glob` (agents) does not match it; :func:`all_alive_glob` matches both.
    """
    swarm, name = validate_id(swarm, "swarm id"), validate_id(name, "process name")
    return f"{PREFIX}/{swarm}/{name}/{ALIVE}/{validate_id(role, 'process role')}"


def ctl_key(swarm: str) -> str:
    """``swarm/<swarm>/ctl``: ground commands (Control)."""
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/{CTL}"


def swarm_glob(swarm: str) -> str:
    """``swarm/<swarm>/**``: every key of one swarm (recorder, monitor)."""
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/**"


def kind_glob(swarm: str, kind: str) -> str:
    """``swarm/<swarm>/*/<kind>``: one kind from every agent (a KINDS key or "alive")."""
    if kind != ALIVE:
        _kind(kind)
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/*/{kind}"


def alive_glob(swarm: str) -> str:
    """``swarm/<swarm>/*/alive``: every agent's liveliness token."""
    return kind_glob(swarm, ALIVE)


def all_alive_glob(swarm: str) -> str:
    """``swarm/<swarm>/*/alive/**``: agents' and other processes' liveliness tokens."""
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/*/{ALIVE}/**"


def agent_glob(swarm: str, agent: str) -> str:
    """``swarm/<swarm>/<agent>/*``: every key of one agent."""
    return f"{PREFIX}/{validate_id(swarm, 'swarm id')}/{validate_id(agent, 'agent id')}/*"


def parse_key(key: str) -> KeyParts:
    """Split a concrete fovswarm key into swarm, agent and kind.

    ``swarm/s/a/<kind>`` -> KeyParts(s, a, kind) for kind in KINDS or "alive";
    ``swarm/s/name/alive/role`` -> KeyParts(s, name, "alive", role);
    ``swarm/s/ctl`` -> KeyParts(s, None, "ctl").

    Raises:
        KeyFormatError: the key does not follow the layout (named in the message).
        InvalidIdError: a swarm or agent id in it is not zenoh-safe.
    """
    if not isinstance(key, str):
        raise KeyFormatError(f"key must be a string, got {type(key).__name__}")
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise KeyFormatError(f"key {key!r} does not start with '{PREFIX}/<swarm>/'")
    swarm = validate_id(parts[1], f"swarm id in key {key!r}")
    if len(parts) == 3:
        if parts[2] != CTL:
            raise KeyFormatError(f"key {key!r}: expected '{PREFIX}/<swarm>/{CTL}'")
        return KeyParts(swarm, None, CTL)
    if len(parts) == 5 and parts[3] == ALIVE:
        name = validate_id(parts[2], f"process name in key {key!r}")
        return KeyParts(swarm, name, ALIVE, validate_id(parts[4], f"process role in key {key!r}"))
    if len(parts) != 4:
        raise KeyFormatError(
            f"key {key!r} has {len(parts)} parts: expected '{PREFIX}/<swarm>/<agent>/<kind>'"
        )
    agent = validate_id(parts[2], f"agent id in key {key!r}")
    kind = parts[3]
    if kind not in KINDS and kind != ALIVE:
        raise KeyFormatError(
            f"key {key!r}: unknown kind {kind!r} (expected one of {', '.join(KINDS)}, {ALIVE})"
        )
    return KeyParts(swarm, agent, kind)


def message_type_for_key(key: str) -> type[msgspec.Struct] | None:
    """The message type a key carries (Control for ctl), None for liveliness keys.

    Raises KeyFormatError as :func:`parse_key` does.
    """
    parts = parse_key(key)
    if parts.kind == CTL:
        return Control
    return KINDS.get(parts.kind)
