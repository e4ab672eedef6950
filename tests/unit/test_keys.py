"""Key layout: builders and parser agree, bad ids and malformed keys are refused by name."""

from __future__ import annotations

import json

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarm import keys, messages
from swarm.keys import (
    KINDS,
    InvalidIdError,
    KeyFormatError,
    KeyParts,
    agent_key,
    alive_glob,
    alive_key,
    ctl_key,
    kind_glob,
    message_type_for_key,
    parse_key,
    swarm_glob,
    validate_id,
)

ids = st.text(
    alphabet="abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-",
    min_size=1,
    max_size=64,
)


def test_layout_matches_design() -> None:
    assert agent_key("paper", "uav3", "uwb") == "swarm/paper/uav3/uwb"
    assert agent_key("paper", "uav3", "cmd") == "swarm/paper/uav3/cmd"
    assert alive_key("paper", "uav3") == "swarm/paper/uav3/alive"
    assert ctl_key("paper") == "swarm/paper/ctl"
    assert swarm_glob("paper") == "swarm/paper/**"
    assert kind_glob("paper", "pose") == "swarm/paper/*/pose"
    assert alive_glob("paper") == "swarm/paper/*/alive"
    assert keys.agent_glob("paper", "uav1") == "swarm/paper/uav1/*"
    assert keys.process_alive_key("paper", "uav3", "bridge") == "swarm/paper/uav3/alive/bridge"
    assert keys.all_alive_glob("paper") == "swarm/paper/*/alive/**"


def test_kinds_map_to_message_types() -> None:
    expected = {
        "uwb": messages.Uwb,
        "pose": messages.Pose,
        "cmd": messages.VelocityCmd,
        "state": messages.VehicleState,
        "status": messages.AgentStatus,
    }
    assert dict(KINDS) == expected
    assert message_type_for_key("swarm/s/a/state") is messages.VehicleState
    assert message_type_for_key("swarm/s/ctl") is messages.Control
    assert message_type_for_key("swarm/s/a/alive") is None


@given(ids, ids, st.sampled_from([*KINDS]))
def test_agent_key_round_trip(swarm: str, agent: str, kind: str) -> None:
    assert parse_key(agent_key(swarm, agent, kind)) == KeyParts(swarm, agent, kind)


@given(ids, ids)
def test_alive_and_ctl_round_trip(swarm: str, agent: str) -> None:
    assert parse_key(alive_key(swarm, agent)) == KeyParts(swarm, agent, "alive")
    assert parse_key(ctl_key(swarm)) == KeyParts(swarm, None, "ctl")
    assert parse_key(keys.process_alive_key(swarm, agent, "recorder")) == KeyParts(
        swarm, agent, "alive", "recorder")
    assert message_type_for_key(keys.process_alive_key(swarm, agent, "bridge")) is None


def test_process_alive_key_refuses_bad_parts() -> None:
    with pytest.raises(InvalidIdError, match="process role 'a b'"):
        keys.process_alive_key("paper", "uav1", "a b")
    with pytest.raises(InvalidIdError, match="process role in key"):
        parse_key("swarm/paper/uav1/alive/*")
    with pytest.raises(KeyFormatError, match="has 5 parts"):
        parse_key("swarm/paper/uav1/pose/bridge")


@pytest.mark.parametrize(
    ("value", "words"),
    [
        ("", "is empty"),
        ("u" * 65, "65 characters long"),
        ("uav 1", "contains ' '"),
        ("uav/1", "contains '/'"),
        ("uav*", "contains '*'"),
        ("$*", "contains"),
        ("uav1\n", "contains '\\n'"),
        ("uäv", "contains 'ä'"),
        ("a?b#c", "contains '#?'"),
    ],
)
def test_bad_ids_refused(value: str, words: str) -> None:
    with pytest.raises(InvalidIdError) as info:
        validate_id(value, "agent id")
    assert str(info.value).startswith(f"agent id {value!r} ")
    assert words in str(info.value)
    assert isinstance(info.value, ValueError)
    with pytest.raises(InvalidIdError, match="agent id"):
        agent_key("paper", value, "pose")
    with pytest.raises(InvalidIdError, match="swarm id"):
        ctl_key(value)


def test_non_string_id_refused() -> None:
    with pytest.raises(InvalidIdError, match="agent id must be a string, got int"):
        validate_id(3, "agent id")
    assert validate_id("u" * 64) == "u" * 64


def test_unknown_kind_refused() -> None:
    with pytest.raises(KeyFormatError, match="unknown kind 'velocity'"):
        agent_key("paper", "uav1", "velocity")
    with pytest.raises(KeyFormatError, match="unknown kind"):
        kind_glob("paper", "ctl")


@pytest.mark.parametrize(
    ("key", "words"),
    [
        ("fleet/paper/uav1/pose", "does not start with 'swarm/<swarm>/'"),
        ("swarm/paper", "does not start with"),
        ("swarm/paper/uav1", "expected 'swarm/<swarm>/ctl'"),
        ("swarm/paper/uav1/pose/extra", "has 5 parts"),
        ("swarm/paper/uav1/velocity", "unknown kind 'velocity'"),
        ("swarm/pa per/uav1/pose", "swarm id in key"),
        ("swarm/paper/*/pose", "agent id in key"),
        ("swarm/paper//pose", "agent id in key"),
    ],
)
def test_bad_keys_refused(key: str, words: str) -> None:
    with pytest.raises(KeyFormatError) as info:
        parse_key(key)
    assert words in str(info.value)
    assert keys.KeyError_ is KeyFormatError


def test_ids_agree_with_message_schema() -> None:
    """keys and messages share one id rule: what validate_id refuses, decode refuses."""
    for bad in ("uav 1", "", "u" * 65, "uav1\n"):
        with pytest.raises(InvalidIdError):
            validate_id(bad)
        with pytest.raises(messages.MessageError, match=r"^Control\.issuer"):
            messages.decode(
                messages.Control,
                f'{{"issuer":{json.dumps(bad)},"t_ns":0,"seq":0,"action":"start"}}'.encode(),
            )
