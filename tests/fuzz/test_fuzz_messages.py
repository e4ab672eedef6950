"""Bad input on the zenoh payload decoders: swarm.messages.decode and the bus subscriber path.

Contract (issue 7, item 2): whatever bytes arrive, ``decode`` raises nothing but
``MessageError``, whose text starts with the type name and names the field at fault (or
says the payload as a whole is malformed); whatever it accepts, ``encode`` accepts too
(the receiver is never looser than the sender). A subscriber counts every refused payload
per key and keeps delivering the good ones.
"""

from __future__ import annotations

import json
import math
import queue
import random
import re
import threading
import time
from collections.abc import Iterator
from typing import Any

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm import keys
from swarm.bus import Bus, BusOptions
from swarm.messages import (
    MAX_PAYLOAD,
    MESSAGE_TYPES,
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
)

FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
TYPES = list(MESSAGE_TYPES.values())

#: What a MessageError with an empty path (the payload as a whole) may say.
WHOLE_PAYLOAD = re.compile(
    r"payload is not valid JSON|over the \d+-byte limit|^expected `object`, got `\w+`$"
)


def check_error(cls: type, err: MessageError) -> None:
    """The error names the type, and a field or the whole payload's fault; it is short."""
    text = str(err)
    assert text.startswith(cls.__name__), text
    assert err.type_name == cls.__name__
    # bounded, except msgspec's echo of a refused enum value (test_error_text_bounded_...)
    assert len(text) < 1000 or "invalid enum value" in text, f"error text is {len(text)} chars"
    if err.path:
        assert err.path[0] in ".[", err.path  # ".pos_m[1]"; a wrong key's name may be anything
        assert text.startswith(f"{cls.__name__}{err.path}: ")
    else:
        assert WHOLE_PAYLOAD.search(err.reason), err.reason


def decode_checked(cls: type, data: bytes) -> Any:
    """decode(); a refusal must be a well-formed MessageError; an acceptance re-encodes."""
    try:
        msg = decode(cls, data)
    except MessageError as err:
        check_error(cls, err)
        return None
    assert type(msg) is cls
    again = encode(msg)  # what a receiver accepts, a sender could have sent
    assert decode(cls, again) == msg
    return msg


# ------------------------------------------------------------------ valid messages
ids = st.from_regex(r"\A[A-Za-z0-9_-]{1,12}\Z")
t_ns = st.integers(0, 2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
vec3 = st.tuples(finite, finite, finite)
non_neg = st.floats(0.0, 1e12, allow_nan=False)
text = st.text(max_size=40)

VALID: dict[type, st.SearchStrategy[Any]] = {
    Uwb: st.builds(Uwb, agent=ids, t_ns=t_ns, seq=t_ns, pos_m=vec3, err_m=non_neg),
    Pose: st.builds(Pose, agent=ids, t_ns=t_ns, seq=t_ns, pos_m=vec3, vel_mps=vec3,
                    src_t_ns=t_ns),
    VelocityCmd: st.builds(
        VelocityCmd, agent=ids, t_ns=t_ns, seq=t_ns, vel_mps=vec3, yaw_rate_radps=finite,
        mode=st.sampled_from(["track", "hold", "idle"]), reason=text, src_t_ns=t_ns,
        nbr_seq=st.dictionaries(ids, t_ns, max_size=3)),
    VehicleState: st.builds(
        VehicleState, agent=ids, t_ns=t_ns, seq=t_ns,
        autopilot=st.sampled_from(["ardupilot", "px4", "unknown"]), mode=text,
        armed=st.booleans(), local_pos_m=st.none() | vec3, local_vel_mps=st.none() | vec3,
        yaw_rad=st.none() | finite, lat_deg=st.none() | st.floats(-90, 90),
        lon_deg=st.none() | st.floats(-180, 180), alt_m=st.none() | finite,
        scenario_pos_m=st.none() | vec3, heartbeat_age_s=non_neg,
        battery_v=st.none() | non_neg, battery_pct=st.none() | st.floats(0, 100),
        link_lost=t_ns, link_received=t_ns, rejected_signing=t_ns, malformed=t_ns,
        watchdog=text),
    AgentStatus: st.builds(
        AgentStatus, agent=ids, t_ns=t_ns, seq=t_ns,
        mode=st.sampled_from(["idle", "track", "hold", "estop"]), hold_reason=text,
        links=st.lists(st.builds(
            LinkStatus, target=ids, sector=st.integers(0, 7),
            margins_m=st.tuples(finite, finite, finite, finite), inside_sector=st.booleans(),
            inside_approx=st.booleans(), in_collision=st.booleans(), energy=finite),
            max_size=3).map(tuple),
        loop_hz=non_neg, invalid=st.dictionaries(st.text(max_size=30), t_ns, max_size=3),
        yaw_rad=finite, yaw_mismatch=st.booleans()),
    Control: st.builds(
        Control, issuer=ids, t_ns=t_ns, seq=t_ns,
        action=st.sampled_from(["start", "hold", "resume", "land", "emergency_stop"]),
        target=st.just("*") | ids),
}
assert set(VALID) == set(TYPES)

SAMPLES: dict[type, Any] = {
    VelocityCmd: VelocityCmd(agent="uav1", t_ns=1, seq=0, vel_mps=(0.0, 0.0, 0.0),
                             yaw_rate_radps=0.0, mode="track", reason="", src_t_ns=1),
    Control: Control(issuer="ground", t_ns=1, seq=0, action="hold"),
    VehicleState: VehicleState(
        agent="uav1", t_ns=1, seq=0, autopilot="px4", mode="OFFBOARD", armed=True,
        local_pos_m=None, local_vel_mps=None, yaw_rad=None, lat_deg=None, lon_deg=None,
        alt_m=None, scenario_pos_m=None, heartbeat_age_s=0.1, battery_v=None,
        battery_pct=None, link_lost=0, link_received=0, rejected_signing=0, malformed=0,
        watchdog="ok"),
    Pose: Pose(agent="uav1", t_ns=1, seq=0, pos_m=(0.0, 0.0, 0.0), vel_mps=(0.0, 0.0, 0.0),
               src_t_ns=1),
}
any_valid = st.one_of(*VALID.values())

# JSON values, including the awkward ones: huge ints, floats at the edge of float64,
# long strings, nesting; NaN/Infinity tokens come from json.dumps(allow_nan=True).
json_leaf = (st.none() | st.booleans() | st.integers(-(2**70), 2**70)
             | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=20)
             | st.sampled_from([2**63, -1, 2**64, 1e308, -1e308, 5e-324, "", "*", "\u0000"]))
json_value = st.recursive(json_leaf, lambda kids: st.lists(kids, max_size=4)
                          | st.dictionaries(st.text(max_size=8), kids, max_size=4),
                          max_leaves=12)


# ------------------------------------------------------------------ decode: arbitrary bytes
@FUZZ
@given(cls=st.sampled_from(TYPES), data=st.binary(max_size=600))
def test_arbitrary_bytes_only_message_error(cls: type, data: bytes) -> None:
    decode_checked(cls, data)


@FUZZ
@given(cls=st.sampled_from(TYPES), value=json_value)
def test_arbitrary_json_only_message_error(cls: type, value: Any) -> None:
    decode_checked(cls, json.dumps(value).encode())


# ------------------------------------------------------------------ decode: mutated payloads
def _mutate(obj: dict[str, Any], draw: Any) -> tuple[dict[str, Any], str]:
    """One mutation of a decoded payload; returns it and the top-level field it touched."""
    names = list(obj)
    action = draw(st.sampled_from(["delete", "insert", "replace", "nested", "oversize"]))
    out = dict(obj)
    if action == "insert":
        # names with a backtick lose their path (test_unknown_field_with_backtick_named)
        name = draw(st.text(min_size=1, max_size=10).filter(
            lambda k: k not in obj and "`" not in k))
        out[name] = draw(json_value)
        return out, name
    name = draw(st.sampled_from(names))
    if action == "delete":
        del out[name]
    elif action == "replace":
        out[name] = draw(json_value)
    elif action == "oversize":
        out[name] = "x" * draw(st.sampled_from([1025, MAX_PAYLOAD]))
    else:  # change one element of a list/dict field, or wrap a scalar in deep nesting
        value = out[name]
        if isinstance(value, list) and value:
            value = list(value)
            value[draw(st.integers(0, len(value) - 1))] = draw(json_value)
        elif isinstance(value, dict) and value:
            value = dict(value)
            value[draw(st.sampled_from(list(value)))] = draw(json_value)
        else:  # json.dumps cannot write 5000 levels: splice the nesting in as text
            depth = draw(st.sampled_from([1, 2, 50, 5000]))
            value = _Deep("[" * depth + json.dumps(value) + "]" * depth)
        out[name] = value
    return out, name


class _Deep(str):
    """A JSON text to splice in for a field value (deep nesting)."""


def _dumps(obj: dict[str, Any]) -> bytes:
    deep = {k: v for k, v in obj.items() if isinstance(v, _Deep)}
    text = json.dumps({k: ("\x00deep:" + k if k in deep else v) for k, v in obj.items()})
    for k, v in deep.items():
        text = text.replace(json.dumps("\x00deep:" + k), v)
    return text.encode()


@st.composite
def mutated(draw: Any) -> tuple[type, bytes, str]:
    msg = draw(any_valid)
    obj = json.loads(encode(msg))
    obj, field = _mutate(obj, draw)
    return type(msg), _dumps(obj), field


@FUZZ
@given(case=mutated())
def test_mutated_payload_refused_at_the_mutated_field(case: tuple[type, bytes, str]) -> None:
    cls, data, field = case
    try:
        msg = decode(cls, data)
    except MessageError as err:
        check_error(cls, err)
        if len(data) <= MAX_PAYLOAD:  # one field changed: the error is about that field
            at = "." + field
            assert err.path == at or err.path.startswith((at + ".", at + "[")), (str(err), field)
        return
    # accepted: the mutation kept it valid (e.g. another finite number), and it re-encodes
    assert decode(cls, encode(msg)) == msg


@FUZZ
@given(msg=any_valid, token=st.sampled_from(["NaN", "Infinity", "-Infinity", "1e999", "-1e999"]))
def test_non_finite_number_named(msg: Any, token: str) -> None:
    """A NaN/Infinity token (some JSON encoders write them) or a float64 overflow in any
    numeric field is refused with that field's path."""
    cls = type(msg)
    obj = json.loads(encode(msg))
    floats = [k for k, v in obj.items() if isinstance(v, float)]
    if not floats:
        floats = [k for k, v in obj.items() if isinstance(v, int) and not isinstance(v, bool)]
    name = floats[0]
    text = json.dumps(obj).replace(f'"{name}":{json.dumps(obj[name])}', f'"{name}":{token}')
    text = text.replace(f'"{name}": {json.dumps(obj[name])}', f'"{name}": {token}')
    with pytest.raises(MessageError) as info:
        decode(cls, text.encode())
    check_error(cls, info.value)
    assert info.value.path == f".{name}", str(info.value)


@pytest.mark.parametrize("name", ["`", "a`b", "``"])
def test_unknown_field_with_backtick_named(name: str) -> None:
    """FINDING (swarm/messages.py, _UNKNOWN/_MISSING use `[^`]*`): an unknown field whose
    name holds a backtick comes out as "Uwb: object contains unknown field ```" with an
    empty path, instead of naming the field like every other unknown field."""
    obj = json.loads(encode(Uwb(agent="a", t_ns=0, seq=0, pos_m=(0.0, 0.0, 0.0), err_m=0.0)))
    obj[name] = 1
    with pytest.raises(MessageError) as info:
        decode(Uwb, json.dumps(obj).encode())
    assert info.value.path == f".{name}", str(info.value)
    assert info.value.reason == "unknown field"


@pytest.mark.parametrize(("cls", "field"), [(VelocityCmd, "mode"), (Control, "action"),
                                             (VehicleState, "autopilot"), (Pose, "agent")])
def test_error_text_bounded_for_a_huge_value(cls: type, field: str) -> None:
    """FINDING (swarm/messages.py, _translate keeps msgspec's reason whole): msgspec quotes
    the refused value in "invalid enum value '...'", so a 60 KiB string in an enum field
    gives a 60 KiB error, which the bus then logs (once a second per key, 256 keys)."""
    obj = json.loads(encode(SAMPLES[cls]))
    obj[field] = "x" * 60_000
    with pytest.raises(MessageError) as info:
        decode(cls, json.dumps(obj).encode())
    assert info.value.path == f".{field}"
    assert len(str(info.value)) < 1000, f"error text is {len(str(info.value))} chars"


def test_deep_nesting_and_oversize_are_refused_quickly() -> None:
    started = time.monotonic()
    for cls in TYPES:
        for payload in (b"[" * 60_000, b'{"agent":' + b"[" * 60_000, b"{" * 60_000,
                        b" " * (MAX_PAYLOAD + 1), b"\xff" * 100):
            with pytest.raises(MessageError) as info:
                decode(cls, payload)
            check_error(cls, info.value)
    assert time.monotonic() - started < 5.0


# ------------------------------------------------------------------ the bus subscriber path
def _burst(rng: random.Random, n: int) -> list[bytes]:
    """Fuzzed Pose payloads (a mix of valid, mutated and random), reproducible from rng."""
    base = encode(Pose(agent="uav1", t_ns=1_700_000_000_000_000_000, seq=0,
                       pos_m=(1.0, 2.0, 3.0), vel_mps=(0.0, 0.5, 0.0), src_t_ns=1))
    obj = json.loads(base)
    out: list[bytes] = []
    for i in range(n):
        kind = i % 6
        if kind == 0:
            out.append(bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 200))))
        elif kind == 1:  # bit flip
            d = bytearray(base)
            d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
            out.append(bytes(d))
        elif kind == 2:  # truncation
            out.append(base[: rng.randrange(len(base))])
        elif kind == 3:  # a field of another type / out of range
            o = dict(obj)
            o[rng.choice(list(o))] = rng.choice([None, "x", [1, 2], -1, 2**64, {"a": 1}, 1.5])
            out.append(json.dumps(o).encode())
        elif kind == 4:  # a valid one with another seq
            o = dict(obj, seq=i)
            out.append(json.dumps(o).encode())
        else:
            out.append(rng.choice([b"", b"null", b"[]", b"{}", b"[" * 5000, b'{"seq":NaN}']))
    return out


@pytest.mark.integration
def test_bus_counts_every_refused_payload_and_delivers_the_rest(zenoh_endpoint: str) -> None:
    rng = random.Random(7)
    payloads = _burst(rng, 240)
    expected_good: list[Pose] = []
    expected_bad = 0
    for p in payloads:
        try:
            expected_good.append(decode(Pose, p))
        except MessageError:
            expected_bad += 1
    assert expected_bad > 100 and expected_good  # the burst exercises both paths
    key = keys.agent_key("fz", "uav1", "pose")
    final = Pose(agent="uav1", t_ns=2, seq=99_999, pos_m=(0.0, 0.0, 0.0),
                 vel_mps=(0.0, 0.0, 0.0), src_t_ns=2)
    inbox: queue.Queue[Pose] = queue.Queue()
    with Bus.open(BusOptions(listen=(zenoh_endpoint,))) as a, \
            Bus.open(BusOptions(connect=(zenoh_endpoint,))) as b:
        b.subscribe(keys.swarm_glob("fz"), None, lambda _k, m: inbox.put(m))
        _sync(a, b)
        for p in payloads:
            a.put_raw(key, p)
        a.put_raw(key, encode(final))  # a good message still gets through afterwards
        got = list(_until(inbox, final))
        assert got == [*expected_good, final]
        assert b.invalid_counts() == {key: expected_bad}
        assert b.callback_error_counts() == {}


def _sync(sender: Bus, receiver: Bus) -> None:
    """Return once sender's puts reach receiver (its subscriptions are then known), <= 5 s."""
    arrived = threading.Event()
    sub = receiver.subscribe_raw("fovswarm_fuzz/sync", lambda _k, _p: arrived.set())
    try:
        deadline = time.monotonic() + 5.0
        while not arrived.is_set():
            assert time.monotonic() < deadline, "sessions did not connect"
            sender.put_raw("fovswarm_fuzz/sync", b"sync")
            arrived.wait(0.02)
    finally:
        sub.undeclare()


def _until(inbox: queue.Queue[Pose], last: Pose, timeout_s: float = 10.0) -> Iterator[Pose]:
    deadline = time.monotonic() + timeout_s
    while True:
        msg = inbox.get(timeout=max(0.01, deadline - time.monotonic()))
        yield msg
        if msg == last:
            return


def test_encode_refuses_what_decode_refuses() -> None:
    """Sanity of the oracle above: a non-finite float never leaves encode()."""
    bad = msgspec.structs.replace(
        Pose(agent="a", t_ns=0, seq=0, pos_m=(0.0, 0.0, 0.0), vel_mps=(0.0, 0.0, 0.0),
             src_t_ns=0), vel_mps=(0.0, math.inf, 0.0))
    with pytest.raises(MessageError, match=r"^Pose\.vel_mps\[1\]: expected a finite number"):
        encode(bad)
