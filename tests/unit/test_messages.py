"""Wire schemas: round trips, JSON Schema agreement, and refusal of bad payloads."""

from __future__ import annotations

import json
import math

import jsonschema
import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm import messages as m
from swarm.messages import (
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    AgentStatus,
    Control,
    LinkStatus,
    MessageError,
    Pose,
    Uwb,
    VehicleState,
    VelocityCmd,
    decode,
    encode,
    json_schema,
)

# ---- hypothesis strategies, one per struct ----
ids = st.text(
    alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-",
    min_size=1,
    max_size=64,
)
t_ns = st.integers(min_value=0, max_value=2**63 - 1)
seqs = st.integers(min_value=0, max_value=2**63 - 1)
floats = st.floats(allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(floats, floats, floats)
text = st.text(max_size=60)
counts = st.integers(min_value=0, max_value=2**40)

uwbs = st.builds(Uwb, agent=ids, t_ns=t_ns, seq=seqs, pos_m=vec3, err_m=nonneg)
poses = st.builds(Pose, agent=ids, t_ns=t_ns, seq=seqs, pos_m=vec3, vel_mps=vec3, src_t_ns=t_ns)
cmds = st.builds(
    VelocityCmd,
    agent=ids,
    t_ns=t_ns,
    seq=seqs,
    vel_mps=vec3,
    yaw_rate_radps=floats,
    mode=st.sampled_from(["track", "hold", "idle"]),
    reason=text,
    src_t_ns=t_ns,
    nbr_seq=st.dictionaries(ids, seqs, max_size=5),
)
states = st.builds(
    VehicleState,
    agent=ids,
    t_ns=t_ns,
    seq=seqs,
    autopilot=st.sampled_from(["ardupilot", "px4", "unknown"]),
    mode=text,
    armed=st.booleans(),
    local_pos_m=st.none() | vec3,
    local_vel_mps=st.none() | vec3,
    yaw_rad=st.none() | floats,
    lat_deg=st.none() | st.floats(min_value=-90, max_value=90),
    lon_deg=st.none() | st.floats(min_value=-180, max_value=180),
    alt_m=st.none() | floats,
    scenario_pos_m=st.none() | vec3,
    heartbeat_age_s=nonneg,
    battery_v=st.none() | nonneg,
    battery_pct=st.none() | st.floats(min_value=0, max_value=100),
    link_lost=counts,
    link_received=counts,
    rejected_signing=counts,
    malformed=counts,
    watchdog=text,
)
links = st.builds(
    LinkStatus,
    target=ids,
    sector=st.integers(min_value=0, max_value=16),
    margins_m=st.tuples(floats, floats, floats, floats),
    inside_sector=st.booleans(),
    inside_approx=st.booleans(),
    in_collision=st.booleans(),
    energy=floats,
)
statuses = st.builds(
    AgentStatus,
    agent=ids,
    t_ns=t_ns,
    seq=seqs,
    mode=st.sampled_from(["idle", "track", "hold", "estop"]),
    hold_reason=text,
    links=st.lists(links, max_size=6).map(tuple),
    loop_hz=nonneg,
    invalid=st.dictionaries(st.text(max_size=40), counts, max_size=4),
    yaw_rad=floats,
    yaw_mismatch=st.booleans(),
)
controls = st.builds(
    Control,
    issuer=ids,
    t_ns=t_ns,
    seq=seqs,
    action=st.sampled_from(["start", "hold", "resume", "land", "emergency_stop"]),
    target=st.just("*") | ids,
)
STRATEGIES = {
    Uwb: uwbs,
    Pose: poses,
    VelocityCmd: cmds,
    VehicleState: states,
    LinkStatus: links,
    AgentStatus: statuses,
    Control: controls,
}
any_message = st.one_of(*STRATEGIES.values())


def _pose(**changes: object) -> Pose:
    base = Pose(agent="uav1", t_ns=5, seq=3, pos_m=(1.0, 2.0, 3.0), vel_mps=(0.0, 0.5, 0.0),
                src_t_ns=4)
    return msgspec.structs.replace(base, **changes)


def _pose_json(**changes: object) -> bytes:
    obj = json.loads(encode(_pose()))
    for key, value in changes.items():
        if value is _DROP:
            del obj[key]
        else:
            obj[key] = value
    return json.dumps(obj).encode()


_DROP = object()


def test_message_types_listed() -> None:
    assert set(MESSAGE_TYPES) == {"Uwb", "Pose", "VelocityCmd", "VehicleState", "AgentStatus",
                                  "Control"}
    assert all(MESSAGE_TYPES[name].__name__ == name for name in MESSAGE_TYPES)
    assert isinstance(SCHEMA_VERSION, int) and SCHEMA_VERSION >= 1
    assert MAX_PAYLOAD == 65536


def test_api_fields_present() -> None:
    """The fields API.md promises, in any order (additions allowed, none missing)."""
    promised = {
        Uwb: {"agent", "t_ns", "seq", "pos_m", "err_m"},
        Pose: {"agent", "t_ns", "seq", "pos_m", "vel_mps", "src_t_ns"},
        VelocityCmd: {"agent", "t_ns", "seq", "vel_mps", "yaw_rate_radps", "mode", "reason",
                      "src_t_ns", "nbr_seq"},
        VehicleState: {"agent", "t_ns", "seq", "autopilot", "mode", "armed", "local_pos_m",
                       "local_vel_mps", "yaw_rad", "lat_deg", "lon_deg", "alt_m",
                       "scenario_pos_m", "heartbeat_age_s", "battery_v", "battery_pct",
                       "link_lost", "link_received", "rejected_signing", "malformed",
                       "watchdog"},
        LinkStatus: {"target", "sector", "margins_m", "inside_sector", "inside_approx",
                     "in_collision", "energy"},
        AgentStatus: {"agent", "t_ns", "seq", "mode", "hold_reason", "links", "loop_hz",
                      "invalid", "yaw_rad", "yaw_mismatch"},
        Control: {"issuer", "t_ns", "seq", "action", "target"},
    }
    for cls, fields in promised.items():
        assert fields <= set(cls.__struct_fields__), cls.__name__


def test_structs_frozen_and_keyword_only() -> None:
    pose = _pose()
    with pytest.raises(AttributeError):
        pose.seq = 4  # type: ignore[misc]
    with pytest.raises(TypeError):
        Pose("uav1", 5, 3, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), 4)  # type: ignore[misc]
    assert Control(issuer="ground", t_ns=1, seq=0, action="start").target == "*"


@settings(max_examples=150, deadline=None)
@given(any_message)
def test_round_trip(msg: msgspec.Struct) -> None:
    data = encode(msg)
    assert len(data) <= MAX_PAYLOAD
    assert decode(type(msg), data) == msg


@settings(max_examples=60, deadline=None)
@given(any_message)
def test_encoded_messages_validate_against_schema(msg: msgspec.Struct) -> None:
    schema = json_schema(type(msg))
    jsonschema.Draft202012Validator(schema).validate(json.loads(encode(msg)))


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_schema_matches_struct(cls: type[msgspec.Struct]) -> None:
    schema = json_schema(cls)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["title"] == cls.__name__
    assert schema["type"] == "object"
    assert schema["additionalProperties"] is False
    assert list(schema["properties"]) == list(cls.__struct_fields__)
    required = [f.name for f in msgspec.structs.fields(cls) if f.required]
    assert sorted(schema.get("required", [])) == sorted(required)
    # Standalone: every $ref points into this schema's own $defs.
    refs = [v for v in _walk_values(schema) if isinstance(v, str) and v.startswith("#/")]
    for ref in refs:
        name = ref.removeprefix("#/$defs/")
        assert name in schema.get("$defs", {}), ref
    assert json_schema(cls) is not json_schema(cls)  # callers may mutate their copy


def _walk_values(obj: object):  # type: ignore[no-untyped-def]
    if isinstance(obj, dict):
        for value in obj.values():
            yield value
            yield from _walk_values(value)
    elif isinstance(obj, list):
        for value in obj:
            yield from _walk_values(value)


def test_schema_rejects_what_decode_rejects() -> None:
    """The JSON Schema carries the constraints too, so Foxglove/recorder tools see them."""
    validator = jsonschema.Draft202012Validator(json_schema(Pose))
    good = json.loads(encode(_pose()))
    validator.validate(good)
    for bad in ({**good, "seq": -1}, {**good, "agent": "uav 1"}, {**good, "agent": "uav1\n"},
                {**good, "pos_m": [1.0, 2.0]}, {**good, "extra": 1}):
        assert not validator.is_valid(bad), bad


@pytest.mark.parametrize(
    ("payload", "path", "words"),
    [
        (b'{"agent":"uav1","t_ns":5,"seq":3,"pos_m":[1.0,NaN,3.0],"vel_mps":[0,0,0],'
         b'"src_t_ns":4}', ".pos_m[1]", "finite number, got NaN"),
        (b'{"agent":"uav1","t_ns":5,"seq":3,"pos_m":[1.0,2,3.0],"vel_mps":[0,Infinity,0],'
         b'"src_t_ns":4}', ".vel_mps[1]", "finite number, got inf"),
        (b'{"agent":"uav1","t_ns":5,"seq":3,"pos_m":[1.0,2,3.0],"vel_mps":[-Infinity,0,0],'
         b'"src_t_ns":4}', ".vel_mps[0]", "finite number, got -inf"),
        (b'{"agent":"uav1","t_ns":5,"seq":3,"pos_m":[1e999,2,3.0],"vel_mps":[0,0,0],'
         b'"src_t_ns":4}', ".pos_m[0]", "finite number"),
    ],
)
def test_non_finite_rejected(payload: bytes, path: str, words: str) -> None:
    with pytest.raises(MessageError) as info:
        decode(Pose, payload)
    assert info.value.path == path
    assert str(info.value).startswith(f"Pose{path}: ")
    assert words in str(info.value)


def test_non_finite_in_nested_struct_rejected() -> None:
    status = json.loads(encode(_status()))
    status["links"][1]["margins_m"][2] = "__NAN__"
    payload = json.dumps(status).replace('"__NAN__"', "NaN").encode()
    with pytest.raises(MessageError, match=r"^AgentStatus\.links\[1\]\.margins_m\[2\]: .*NaN"):
        decode(AgentStatus, payload)


@pytest.mark.parametrize(
    ("changes", "path", "words"),
    [
        ({"seq": "3"}, ".seq", "expected `int`, got `str`"),
        ({"pos_m": [1.0, "2", 3.0]}, ".pos_m[1]", "expected `float`, got `str`"),
        ({"t_ns": 1.5}, ".t_ns", "expected `int`, got `float`"),
        ({"seq": True}, ".seq", "got `bool`"),
        ({"src_t_ns": _DROP}, ".src_t_ns", "missing required field"),
        ({"colour": "red"}, ".colour", "unknown field"),
        ({"seq": -1}, ".seq", ">= 0"),
        ({"t_ns": -5}, ".t_ns", ">= 0"),
        ({"agent": "uav 1"}, ".agent", "zenoh-safe id"),
        ({"agent": ""}, ".agent", "zenoh-safe id"),
        ({"agent": "u" * 65}, ".agent", "zenoh-safe id"),
        ({"pos_m": [1.0, 2.0]}, ".pos_m", "length 3"),
        ({"vel_mps": [1.0, 2.0, 3.0, 4.0]}, ".vel_mps", "length 3"),
        ({"pos_m": None}, ".pos_m", "got `null`"),
    ],
)
def test_wrong_shapes_rejected(changes: dict[str, object], path: str, words: str) -> None:
    with pytest.raises(MessageError) as info:
        decode(Pose, _pose_json(**changes))
    assert info.value.path == path, str(info.value)
    assert info.value.type_name == "Pose"
    assert words in str(info.value)
    assert isinstance(info.value, ValueError)


def test_enum_and_nested_errors_named() -> None:
    with pytest.raises(MessageError, match=r"^Control\.action: .*'fly'"):
        decode(Control, b'{"issuer":"g","t_ns":0,"seq":0,"action":"fly"}')
    with pytest.raises(MessageError, match=r"^Control\.target: "):
        decode(Control, b'{"issuer":"g","t_ns":0,"seq":0,"action":"hold","target":"a/b"}')
    status = json.loads(encode(_status()))
    status["links"][0]["spin"] = 1
    with pytest.raises(MessageError, match=r"^AgentStatus\.links\[0\]\.spin: unknown field"):
        decode(AgentStatus, json.dumps(status).encode())
    status = json.loads(encode(_status()))
    status["invalid"] = {"swarm/p/uav1/pose": -2}
    with pytest.raises(MessageError, match=r"^AgentStatus\.invalid"):
        decode(AgentStatus, json.dumps(status).encode())
    cmd = json.loads(encode(_cmd()))
    cmd["nbr_seq"] = {"bad id": 1}
    with pytest.raises(MessageError, match=r"^VelocityCmd\.nbr_seq: key: .*zenoh-safe"):
        decode(VelocityCmd, json.dumps(cmd).encode())


@pytest.mark.parametrize(
    "payload",
    [b"\xff\xfe\x00garbage", b"", b"not json", b'{"agent":"uav1"', b"[1, 2, 3]", b"42",
     _pose_json() + b" trailing"],
)
def test_garbage_rejected(payload: bytes) -> None:
    with pytest.raises(MessageError) as info:
        decode(Pose, payload)
    assert str(info.value).startswith("Pose")


def test_oversize_rejected_before_parsing() -> None:
    payload = _pose_json()[:-1] + b"," + b" " * MAX_PAYLOAD + b"}"
    with pytest.raises(MessageError, match=r"^Pose: payload is \d+ bytes, over the 65536-byte"):
        decode(Pose, payload)
    # Just under the limit (whitespace padding) still decodes.
    ok = _pose_json()
    padded = ok[:-1] + b" " * (MAX_PAYLOAD - len(ok)) + b"}"
    assert len(padded) == MAX_PAYLOAD
    assert decode(Pose, padded) == _pose()


def test_encode_refuses_non_finite_with_path() -> None:
    with pytest.raises(MessageError, match=r"^Pose\.pos_m\[1\]: expected a finite number, got NaN"):
        encode(_pose(pos_m=(1.0, math.nan, 0.0)))
    with pytest.raises(MessageError, match=r"^VelocityCmd\.yaw_rate_radps: .*got inf"):
        encode(_cmd(yaw_rate_radps=math.inf))
    bad_link = msgspec.structs.replace(_status().links[1], energy=-math.inf)
    with pytest.raises(MessageError, match=r"^AgentStatus\.links\[1\]\.energy: .*-inf"):
        encode(msgspec.structs.replace(_status(), links=(_status().links[0], bad_link)))
    # An Optional float must not silently become null (= "not reported").
    with pytest.raises(MessageError, match=r"^VehicleState\.yaw_rad: .*NaN"):
        encode(msgspec.structs.replace(_state(), yaw_rad=math.nan))
    # Beside fields that are None (legitimate nulls), a NaN is still found: the walk runs
    # whenever there are more nulls than None fields.
    unset = _cmd(ref_t0_ns=None, state_seq=None, vel_mps=(0.0, math.nan, 0.0))
    with pytest.raises(MessageError, match=r"^VelocityCmd\.vel_mps\[1\]: .*NaN"):
        encode(unset)
    # ...and the None fields alone encode as nulls that decode back to None.
    fine = _cmd(ref_t0_ns=None, state_seq=None)
    assert decode(VelocityCmd, encode(fine)) == fine


def test_encode_refuses_what_receivers_would_refuse() -> None:
    with pytest.raises(MessageError, match=r"^Pose\.agent: "):
        encode(_pose(agent="uav 1"))
    with pytest.raises(MessageError, match=r"^Pose\.seq: .*>= 0"):
        encode(_pose(seq=-1))
    with pytest.raises(MessageError, match=r"^Pose\.pos_m: .*length 3"):
        encode(_pose(pos_m=(1.0, 2.0)))
    with pytest.raises(MessageError, match=r"^Pose\.vel_mps\[0\]: .*`str`"):
        encode(_pose(vel_mps=("1", 0.0, 0.0)))
    with pytest.raises(MessageError, match=r"^AgentStatus: encoded payload is \d+ bytes, over"):
        encode(msgspec.structs.replace(_status(), hold_reason="x" * 1000,
                                       invalid={f"swarm/p/k{i}/pose" * 5: i for i in range(900)}))
    with pytest.raises(TypeError, match="not a fovswarm message type"):
        encode(msgspec.Struct())  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="not a fovswarm message type"):
        decode(dict, b"{}")  # type: ignore[type-var]


def test_encode_accepts_numpy_values() -> None:
    np = pytest.importorskip("numpy")
    pose = _pose(pos_m=tuple(np.array([1.0, 2.0, 3.0])), vel_mps=np.array([0.5, 0.0, 0.0]),
                 t_ns=np.int64(7))
    assert decode(Pose, encode(pose)) == _pose(pos_m=(1.0, 2.0, 3.0), vel_mps=(0.5, 0.0, 0.0),
                                               t_ns=7)
    with pytest.raises(MessageError, match=r"^Pose\.pos_m\[2\]: .*NaN"):
        encode(_pose(pos_m=tuple(np.array([1.0, 2.0, np.nan]))))
    with pytest.raises(MessageError, match=r"^Pose\.vel_mps\[1\]: .*inf"):
        encode(_pose(vel_mps=np.array([1.0, np.inf, 0.0], dtype=np.float32)))


def test_encoding_is_compact_json() -> None:
    data = encode(_pose())
    assert b" " not in data and b"\n" not in data
    assert json.loads(data)["pos_m"] == [1.0, 2.0, 3.0]
    assert m.decode(Pose, data.decode()) == _pose()  # str payloads are accepted too


def _cmd(**changes: object) -> VelocityCmd:
    base = VelocityCmd(agent="uav2", t_ns=10, seq=1, vel_mps=(0.1, -0.2, 0.0), yaw_rate_radps=0.0,
                       mode="track", reason="", src_t_ns=9, nbr_seq={"uav1": 4, "uav3": 7})
    return msgspec.structs.replace(base, **changes)


def _status() -> AgentStatus:
    link = LinkStatus(target="uav1", sector=0, margins_m=(0.5, 1.0, 1.5, 2.0), inside_sector=True,
                      inside_approx=True, in_collision=False, energy=0.25)
    return AgentStatus(agent="uav2", t_ns=11, seq=2, mode="track", hold_reason="",
                       links=(link, msgspec.structs.replace(link, target="uav3", sector=1)),
                       loop_hz=50.0, invalid={"swarm/p/uav1/pose": 3}, yaw_rad=0.1,
                       yaw_mismatch=False)


def _state() -> VehicleState:
    return VehicleState(agent="uav2", t_ns=12, seq=0, autopilot="ardupilot", mode="GUIDED",
                        armed=True, local_pos_m=(0.0, 0.0, 1.0), local_vel_mps=None, yaw_rad=0.3,
                        lat_deg=47.0, lon_deg=8.0, alt_m=400.0, scenario_pos_m=None,
                        heartbeat_age_s=0.1, battery_v=12.3, battery_pct=None, link_lost=0,
                        link_received=10, rejected_signing=0, malformed=0, watchdog="ok")


def test_vehicle_state_nones_round_trip() -> None:
    state = _state()
    data = encode(state)
    assert json.loads(data)["local_vel_mps"] is None
    assert decode(VehicleState, data) == state
    with pytest.raises(MessageError, match=r"^VehicleState\.lat_deg: "):
        decode(VehicleState, data.replace(b'"lat_deg":47.0', b'"lat_deg":91.0'))
