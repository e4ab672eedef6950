"""The wire schemas of fovswarm, once: typed frozen structs, a validating JSON codec, JSON Schema.

Every process that talks on the bus (agents, bridges, recorder, monitor, replay) imports
these types and never redefines a field. Payloads are JSON (zenoh encoding
``application/json``) so the recorder copies bytes straight into MCAP with a JSON Schema
channel (:func:`json_schema`) and Foxglove opens the file as it is.

Conventions
-----------
- Frames: positions and velocities are in the scenario's local ENU frame (x east, y north,
  z up), metres and metres per second, unless a field name says otherwise.
- Time: ``t_ns`` is the *sender's* clock, integer nanoseconds since the Unix epoch. Clocks
  of different UAVs disagree, so receivers use it for tracing, latency figures and ordering
  within one sender only; ages are measured on the receiver's monotonic clock.
- ``seq`` is a per-sender, per-key counter starting at 0.
- Ids (``agent``, ``issuer``, ``target``) follow :data:`ID_PATTERN` (the zenoh-safe id
  pattern that :mod:`swarm.keys` enforces): letters, digits, ``_`` and ``-``, 1..64 chars.

Codec
-----
:func:`encode` validates before it sends (finite floats, ids, ranges, tuple lengths, the
64 KiB limit) and :func:`decode` validates what it receives; both raise
:class:`MessageError` (a ``ValueError``) whose message starts with the field path, e.g.
``"Pose.pos_m[1]: expected a finite number, got nan"``. One msgspec encoder and one decoder
per type are built at import, so a decode costs about a microsecond.

JSON has no NaN or infinity; msgspec's JSON parser refuses the ``NaN``/``Infinity`` tokens
that some encoders emit and any literal outside the float64 range (``1e999``), so every
decoded float is finite. On encode, msgspec would write a non-finite float as ``null``
(silently turning an Optional field into "absent"), which is why :func:`encode` checks
every float, nested ones included, first.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from typing import Annotated, Any, Final, Literal, TypeVar

import msgspec

from swarm.errors import SwarmError

__all__ = [
    "ID_PATTERN",
    "MAX_PAYLOAD",
    "MESSAGE_TYPES",
    "SCHEMA_VERSION",
    "AgentStatus",
    "Control",
    "ControlAction",
    "LinkStatus",
    "Message",
    "MessageError",
    "Pose",
    "Uwb",
    "VehicleState",
    "VelocityCmd",
    "decode",
    "encode",
    "json_schema",
]

#: Version of the wire schemas; bump on any incompatible change of a field.
SCHEMA_VERSION: Final[int] = 1

#: Largest payload (bytes) that :func:`encode` produces and :func:`decode` accepts.
MAX_PAYLOAD: Final[int] = 64 * 1024

#: Zenoh-safe id: letters, digits, ``_`` and ``-``; 1 to 64 characters (see swarm.keys).
#: The ``(?!\n)`` stops Python's ``$`` from accepting a trailing newline; ECMA-262 regexes
#: (JSON Schema validators, Foxglove) read the same pattern the same way.
ID_PATTERN: Final[str] = r"^[A-Za-z0-9_-]{1,64}$(?!\n)"
_ID_RE: Final = re.compile(ID_PATTERN)

_INT64_MAX: Final[int] = 2**63 - 1

# ---- constrained field types (the constraints also appear in the JSON Schema) ----
Id = Annotated[str, msgspec.Meta(pattern=ID_PATTERN, description="zenoh-safe id")]
TargetId = Annotated[
    str,
    msgspec.Meta(
        pattern=r"^(\*|[A-Za-z0-9_-]{1,64})$(?!\n)", description="an agent id, or * for all"
    ),
]
TimeNs = Annotated[
    int, msgspec.Meta(ge=0, le=_INT64_MAX, description="sender clock, ns since the Unix epoch")
]
Seq = Annotated[int, msgspec.Meta(ge=0, le=_INT64_MAX, description="per-sender counter")]
Count = Annotated[int, msgspec.Meta(ge=0, le=_INT64_MAX)]
NonNeg = Annotated[float, msgspec.Meta(ge=0.0)]
Vec3 = tuple[float, float, float]
Vec4 = tuple[float, float, float, float]
Text = Annotated[str, msgspec.Meta(max_length=1024)]

ControlAction = Literal["start", "hold", "resume", "land", "emergency_stop"]


class MessageError(SwarmError, ValueError):
    """A message failed validation on encode or decode.

    ``str(err)`` starts with the field path (``"AgentStatus.links[0].energy: ..."``);
    the parts are also kept as attributes: ``type_name``, ``path`` (the part after the type
    name, e.g. ``".pos_m[1]"``, empty when the whole payload is at fault) and ``reason``.
    """

    def __init__(self, type_name: str, path: str, reason: str) -> None:
        self.type_name = type_name
        self.path = path
        self.reason = reason
        super().__init__(f"{type_name}{path}: {reason}")


class _Base(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Common struct options: immutable, unknown fields rejected, keyword-only."""


class Uwb(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Raw UWB position measurement of one tag (Pozyx bridge or simulated vehicle).

    pos_m: (3,) ENU, m, already mapped from the anchor frame. err_m: the source's 1-sigma
    error estimate, m (>= 0).
    """

    agent: Id
    t_ns: TimeNs
    seq: Seq
    pos_m: Vec3
    err_m: NonNeg


class Pose(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """An agent's filtered position and velocity estimate, published by its agent daemon.

    pos_m: (3,) ENU, m. vel_mps: (3,) ENU, m/s. src_t_ns: ``t_ns`` of the position sample
    (``Uwb`` or ``VehicleState``) this estimate was computed from, for latency tracing.
    t_ns: when that sample was sent, on the publishing agent's epoch clock (its publish
    time less the sample's age there), so that an age a receiver counts from it includes
    every wait upstream.
    """

    agent: Id
    t_ns: TimeNs
    seq: Seq
    pos_m: Vec3
    vel_mps: Vec3
    src_t_ns: TimeNs


class VelocityCmd(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Velocity setpoint from an agent to its MAVLink bridge.

    vel_mps: (3,) ENU, m/s. yaw_rate_radps: rad/s, positive counter-clockwise seen from
    above (ENU). mode: ``track`` (control law output), ``hold`` (zero velocity, ``reason``
    says why) or ``idle`` (not started; zero velocity). src_t_ns: ``t_ns`` of the own
    position sample the step used. nbr_seq: ``seq`` of each neighbour ``Pose`` used in the
    step (id -> seq) and state_seq the ``seq`` of the own ``VehicleState`` whose yaw turned
    the sectors (None: the scenario's yaw), so ``swarm replay --verify`` can rebuild the
    exact inputs.
    ref_t0_ns: origin of the leader reference on the own samples' clock (``t_ref = (src_t_ns
    - ref_t0_ns) / 1e9``), set on every control step after ``start``; it survives a restart
    of the agent (the daemon's state file), so replay need not guess it.
    own_vel: the own velocity the step's look-ahead used: ``filter`` (the position
    filter's) or ``autopilot`` (``VehicleState.local_vel_mps`` of the state whose position
    the step used: ``swarm agent --velocity-source autopilot``).
    """

    agent: Id
    t_ns: TimeNs
    seq: Seq
    vel_mps: Vec3
    yaw_rate_radps: float
    mode: Literal["track", "hold", "idle"]
    reason: Text
    src_t_ns: TimeNs
    nbr_seq: dict[Id, Seq] = {}
    ref_t0_ns: TimeNs | None = None
    state_seq: Seq | None = None
    own_vel: Literal["filter", "autopilot"] = "filter"


class VehicleState(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """Autopilot telemetry, published by the MAVLink bridge (``None`` = not reported yet).

    local_pos_m / local_vel_mps: (3,) ENU, m and m/s, relative to the vehicle's *own* EKF
    origin (local frames of different vehicles do not line up). yaw_rad: heading in ENU,
    rad, counter-clockwise from east. lat_deg / lon_deg / alt_m: WGS84 global position
    (alt_m above mean sea level). scenario_pos_m: (3,) position in the scenario's ENU frame,
    from the global position and the scenario's geodetic origin. heartbeat_age_s: seconds
    since the last autopilot HEARTBEAT on the bridge's monotonic clock. battery_pct: 0..100.
    link_lost / link_received: MAVLink packets lost / received (sequence gaps).
    rejected_signing / malformed: packets dropped for a bad signature / a parse error.
    watchdog: the bridge's command-watchdog state (e.g. ``ok``, ``zero``, ``failsafe``).
    pos_t_ns: when the autopilot measured the global position (its own clock mapped to
    the bridge's wall clock, ns since the epoch; None with no position): an agent flying
    on ``scenario_pos_m`` steps once per new ``pos_t_ns`` and stamps its step with it.
    ekf_ok: the autopilot's estimator health (ArduPilot EKF_STATUS_REPORT / PX4
    ESTIMATOR_STATUS flags: attitude, horizontal velocity and absolute horizontal position,
    no constant-position mode; None: not reported).
    """

    agent: Id
    t_ns: TimeNs
    seq: Seq
    autopilot: Literal["ardupilot", "px4", "unknown"]
    mode: Text
    armed: bool
    local_pos_m: Vec3 | None
    local_vel_mps: Vec3 | None
    yaw_rad: float | None
    lat_deg: Annotated[float, msgspec.Meta(ge=-90.0, le=90.0)] | None
    lon_deg: Annotated[float, msgspec.Meta(ge=-180.0, le=180.0)] | None
    alt_m: float | None
    scenario_pos_m: Vec3 | None
    heartbeat_age_s: NonNeg
    battery_v: NonNeg | None
    battery_pct: Annotated[float, msgspec.Meta(ge=0.0, le=100.0)] | None
    link_lost: Count
    link_received: Count
    rejected_signing: Count
    malformed: Count
    watchdog: Text
    pos_t_ns: TimeNs | None = None
    ekf_ok: bool | None = None


class LinkStatus(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """State of one out-link i -> target (inside :class:`AgentStatus`).

    sector: index of the sensing agent's sector assigned to the link. margins_m: (4,)
    margins of the virtual points q1..q4, m, positive on the safe side (swarm.fov
    ``margins_m``). inside_sector: target inside the true sector; inside_approx: inside
    the approximation s~; in_collision: target within the collision radius. energy: the
    link's barrier energy V (finite; the sender clamps it).
    """

    target: Id
    sector: Annotated[int, msgspec.Meta(ge=0)]
    margins_m: Vec4
    inside_sector: bool
    inside_approx: bool
    in_collision: bool
    energy: float


class AgentStatus(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """An agent daemon's status at ~5 Hz.

    mode: ``idle`` (not started), ``track``, ``hold`` (``hold_reason`` says why) or
    ``estop`` (latched emergency stop). links: one entry per out-link. loop_hz: control
    steps per second, measured. invalid: count of dropped invalid payloads per zenoh key.
    yaw_rad: ENU yaw the sectors are turned with, rad; yaw_mismatch: that yaw differs from
    the scenario's by more than the configured tolerance.
    """

    agent: Id
    t_ns: TimeNs
    seq: Seq
    mode: Literal["idle", "track", "hold", "estop"]
    hold_reason: Text
    links: tuple[LinkStatus, ...]
    loop_hz: NonNeg
    invalid: dict[Annotated[str, msgspec.Meta(max_length=512)], Count]
    yaw_rad: float
    yaw_mismatch: bool


class Control(_Base, frozen=True, forbid_unknown_fields=True, kw_only=True):
    """A ground command on ``swarm/<swarm>/ctl``.

    issuer: id of the sender (e.g. ``ground``). action: start, hold, resume, land or
    emergency_stop (latches until ``resume``). target: an agent id, or ``*`` for all.
    """

    issuer: Id
    t_ns: TimeNs
    seq: Seq
    action: ControlAction
    target: TargetId = "*"


Message = Uwb | Pose | VelocityCmd | VehicleState | AgentStatus | Control

#: Top-level message types by type name (LinkStatus is nested only, so not listed).
MESSAGE_TYPES: Final[Mapping[str, type[msgspec.Struct]]] = {
    cls.__name__: cls for cls in (Uwb, Pose, VelocityCmd, VehicleState, AgentStatus, Control)
}

_ALL_TYPES: Final = (*MESSAGE_TYPES.values(), LinkStatus)


def _enc_hook(obj: Any) -> Any:
    # numpy scalars and arrays (duck-typed, no numpy import): callers may pass the
    # control law's output directly; tolist() yields Python floats/ints/lists.
    tolist = getattr(obj, "tolist", None)
    if tolist is None:
        raise TypeError(f"cannot encode objects of type {type(obj).__name__}")
    return tolist()


_ENCODER: Final = msgspec.json.Encoder(enc_hook=_enc_hook)
_DECODERS: Final[dict[type, msgspec.json.Decoder[Any]]] = {
    cls: msgspec.json.Decoder(cls) for cls in _ALL_TYPES
}
_M = TypeVar("_M", bound=msgspec.Struct)


def _none_fields(msg: msgspec.Struct) -> int:
    """How many of ``msg``'s own fields are None (each one a legitimate ``null``); 0 for
    a struct that omits defaults, whose None fields may not be in the JSON at all."""
    if msg.__struct_config__.omit_defaults:
        return 0
    return sum(1 for name in msg.__struct_fields__ if getattr(msg, name) is None)


def _first_non_finite(value: Any, path: str) -> tuple[str, Any] | None:
    """Path and value of the first non-finite float in ``value`` (nested), else None."""
    if not isinstance(value, (float, int, str, bool, msgspec.Struct, tuple, list, dict)):
        tolist = getattr(value, "tolist", None)  # numpy scalar or array
        if tolist is not None:
            value = tolist()
    if type(value) is float:
        return None if math.isfinite(value) else (path, value)
    if isinstance(value, msgspec.Struct):
        for name in value.__struct_fields__:
            found = _first_non_finite(getattr(value, name), f"{path}.{name}")
            if found is not None:
                return found
    elif isinstance(value, (tuple, list)):
        for i, item in enumerate(value):
            if type(item) is float and math.isfinite(item):
                continue  # fast path for position tuples
            found = _first_non_finite(item, f"{path}[{i}]")
            if found is not None:
                return found
    elif isinstance(value, dict):
        for key, item in value.items():
            found = _first_non_finite(item, f"{path}.{key}")
            if found is not None:
                return found
    elif isinstance(value, float):  # float subclasses (numpy.float64)
        return None if math.isfinite(value) else (path, value)
    return None


_MSGSPEC_AT = re.compile(
    r"^(?P<reason>.*?)(?: - at `(?P<where>[^`]*)`(?: in `(?P<outer>[^`]*)`)?)?$"
)
# greedy names: a field name may itself contain backticks
_UNKNOWN = re.compile(r"^Object contains unknown field `(?P<name>.*)`$", re.DOTALL)
_MISSING = re.compile(r"^Object missing required field `(?P<name>.*)`$", re.DOTALL)
#: longest reason kept in an error: msgspec quotes the refused value, which may be huge
_MAX_REASON = 200


def _translate(type_name: str, err: msgspec.MsgspecError) -> MessageError:
    """Turn a msgspec error (``... - at `$.a[1]```) into a MessageError naming the field."""
    text = str(err)
    match = _MSGSPEC_AT.match(text)
    reason, path, prefix = text, "", ""
    if match is not None:
        reason = match["reason"]
        where, outer = match["where"], match["outer"]
        if outer is not None:  # "at `key` in `$.invalid`": a dict key is wrong
            path, prefix = outer[1:], "key: "
        elif where is not None:
            path = where[1:]
    if (m := _UNKNOWN.match(reason)) is not None:
        path, reason = f"{path}.{m['name']}", "unknown field"
    elif (m := _MISSING.match(reason)) is not None:
        path, reason = f"{path}.{m['name']}", "missing required field"
    elif "matching regex" in reason:
        star = "'*' or " if "\\*" in reason else ""
        reason = (
            f"expected {star}a zenoh-safe id (letters, digits, '_' and '-'; 1..64 characters)"
        )
    elif reason == "Number out of range":
        reason = "expected a finite number, got a number outside the float64 range"
    if len(reason) > _MAX_REASON:
        reason = reason[: _MAX_REASON - 1] + "…"
    if len(path) > _MAX_REASON:
        path = path[: _MAX_REASON - 1] + "…"
    return MessageError(type_name, path, prefix + reason[:1].lower() + reason[1:])


def _constant_hook(token: str) -> float:
    return float(token)  # json.loads hands NaN/Infinity/-Infinity here


def _explain_malformed(type_name: str, data: bytes | bytearray | memoryview | str,
                       err: msgspec.DecodeError) -> MessageError:
    """Explain a payload msgspec refused to parse: find a NaN/Infinity token if there is one."""
    try:
        loose = json.loads(data, parse_constant=_constant_hook)
    except (ValueError, TypeError, RecursionError):
        return MessageError(type_name, "", f"payload is not valid JSON ({err})")
    found = _first_non_finite(loose, "")
    if found is not None:
        path, value = found
        return MessageError(type_name, path, f"expected a finite number, got {_name_float(value)}")
    return MessageError(type_name, "", f"payload is not valid JSON ({err})")


def _name_float(value: float) -> str:
    return "NaN" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def encode(msg: msgspec.Struct) -> bytes:
    """Validate ``msg`` and encode it as compact JSON (UTF-8 bytes).

    Checks what msgspec's constructor does not: every float (nested too) is finite, field
    types, ids, ranges, tuple lengths, and the size limit :data:`MAX_PAYLOAD`.

    Raises:
        MessageError: naming the first offending field (``"Pose.pos_m[1]: ..."``).
        TypeError: ``msg`` is not one of this module's message types.
    """
    cls = type(msg)
    decoder = _DECODERS.get(cls)
    if decoder is None:
        raise TypeError(f"not a fovswarm message type: {cls.__name__}")
    try:
        data = _ENCODER.encode(msg)
    except (TypeError, ValueError, OverflowError) as err:
        raise MessageError(cls.__name__, "", f"cannot encode: {err}") from err
    # msgspec writes NaN/inf as null: only when there are more nulls than the top-level
    # fields that are None look for the offending float (the walk costs more than the
    # encode), so the usual message, optional fields unset or not, pays nothing for it.
    if b"null" in data and data.count(b"null") > _none_fields(msg):
        found = _first_non_finite(msg, "")
        if found is not None:
            path, value = found
            reason = f"expected a finite number, got {_name_float(value)}"
            raise MessageError(cls.__name__, path, reason)
    if len(data) > MAX_PAYLOAD:
        reason = f"encoded payload is {len(data)} bytes, over the {MAX_PAYLOAD}-byte limit"
        raise MessageError(cls.__name__, "", reason)
    # Decoding our own output validates types and constraints (ids, ranges, lengths) with
    # the same rules receivers apply, for ~1 us; a message we would refuse is never sent.
    try:
        decoder.decode(data)
    except msgspec.ValidationError as err:
        raise _translate(cls.__name__, err) from None
    return data


def decode(cls: type[_M], data: bytes | bytearray | memoryview | str) -> _M:
    """Decode and validate one JSON payload as message type ``cls``.

    Refuses non-finite numbers, wrong types, missing or unknown fields, ids outside
    :data:`ID_PATTERN`, negative ``seq``/``t_ns``, wrong tuple lengths, trailing bytes,
    non-JSON bytes and payloads over :data:`MAX_PAYLOAD`.

    Raises:
        MessageError: naming the field (``"Pose.vel_mps[0]: expected `float`, got `str`"``).
        TypeError: ``cls`` is not one of this module's message types.
    """
    decoder = _DECODERS.get(cls)
    if decoder is None:
        raise TypeError(f"not a fovswarm message type: {getattr(cls, '__name__', cls)!r}")
    if len(data) > MAX_PAYLOAD:
        raise MessageError(
            cls.__name__, "", f"payload is {len(data)} bytes, over the {MAX_PAYLOAD}-byte limit"
        )
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as err:
        raise _translate(cls.__name__, err) from None
    except msgspec.DecodeError as err:
        raise _explain_malformed(cls.__name__, data, err) from None


def _build_schema(cls: type[msgspec.Struct]) -> dict[str, Any]:
    raw = msgspec.json.schema(cls)
    defs: dict[str, Any] = dict(raw.get("$defs", {}))
    root = defs.pop(cls.__name__)
    schema: dict[str, Any] = {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"urn:fovswarm:schema:{SCHEMA_VERSION}:{cls.__name__}",
        "$comment": f"fovswarm wire schema version {SCHEMA_VERSION}",
        **root,
        "title": cls.__name__,
    }
    if defs:  # nested structs (LinkStatus) stay in this schema, so it stands alone
        schema["$defs"] = defs
    return schema


_SCHEMAS: Final[dict[type, str]] = {cls: json.dumps(_build_schema(cls)) for cls in _ALL_TYPES}


def json_schema(cls: type[msgspec.Struct]) -> dict[str, Any]:
    """Self-contained JSON Schema (draft 2020-12) of message type ``cls``; title = type name.

    Nested types are in the schema's own ``$defs``; a fresh dict is returned on each call.

    Raises:
        TypeError: ``cls`` is not one of this module's message types.
    """
    text = _SCHEMAS.get(cls)
    if text is None:
        raise TypeError(f"not a fovswarm message type: {getattr(cls, '__name__', cls)!r}")
    result: dict[str, Any] = json.loads(text)
    return result
