"""Bad input on the scenario TOML parser: swarm.config.parse_scenario.

Contract (issue 7, item 2): any text gives either ConfigError, whose message starts with
the source name, or a Scenario the rest of the system can use: every number finite, a
seed numpy accepts, a controller for every agent (agents.agent.derive.build_controller, as the
daemon and ``swarm replay --verify`` build it) and a few simulation steps that run.
TOML itself allows ``nan`` and ``inf``, so they are among the mutations.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import warnings
from importlib import resources
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm.config import ConfigError, Scenario, parse_scenario

FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])
SOURCE = "fuzz-scenario.toml"
PAPER = resources.files("swarm.scenarios").joinpath("paper.toml").read_text(encoding="utf-8")
PAPER_DATA = tomllib.loads(PAPER)


# ------------------------------------------------------------------ a minimal TOML writer
def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string (lone surrogates aside)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of ``data``: scalars first, then [tables] and [[arrays of tables]]."""
    lines = [f"{json.dumps(k)} = {_value(v)}" for k, v in data.items()
             if not isinstance(v, dict) and not _is_aot(v)]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += _table([k], v)
        elif _is_aot(v):
            for item in v:
                lines.append(f"[[{json.dumps(k)}]]")
                lines += [f"{json.dumps(a)} = {_value(b)}" for a, b in item.items()]
    return "\n".join(lines) + "\n"


def _is_aot(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(path: list[str], t: dict[str, Any]) -> list[str]:
    lines = ["[" + ".".join(json.dumps(p) for p in path) + "]"]
    lines += [f"{json.dumps(k)} = {_value(v)}" for k, v in t.items() if not isinstance(v, dict)]
    for k, v in t.items():
        if isinstance(v, dict):
            lines += _table([*path, k], v)
    return lines


def test_writer_round_trips_paper() -> None:
    assert tomllib.loads(to_toml(PAPER_DATA)) == PAPER_DATA
    assert parse_scenario(to_toml(PAPER_DATA), source=SOURCE).agents == parse_scenario(
        PAPER, source=SOURCE).agents


# ------------------------------------------------------------------ the oracle
def _floats(obj: Any, path: str = "") -> list[tuple[str, float]]:
    """Every float inside a (nested) dataclass/tuple value, with its path."""
    out: list[tuple[str, float]] = []
    if isinstance(obj, float):
        out.append((path, obj))
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            out += _floats(getattr(obj, f.name), f"{path}.{f.name}")
    elif isinstance(obj, tuple | list):
        for i, x in enumerate(obj):
            out += _floats(x, f"{path}[{i}]")
    return out


def check_usable(sc: Scenario) -> None:
    """What 'a valid Scenario' means to the processes that receive one."""
    from agents.agent import build_controller
    from swarm.sim import simulate

    bad = [(p, v) for p, v in _floats(sc) if not math.isfinite(v)]
    assert not bad, f"non-finite values in a loaded scenario: {bad}"
    np.random.default_rng(sc.seed)  # the seed every process derives its streams from
    for agent_id in sc.ids:
        build_controller(sc, agent_id)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        simulate(sc, duration_s=3.0 / sc.control_rate_hz)


def parse_checked(text: str) -> Scenario | None:
    try:
        sc = parse_scenario(text, source=SOURCE)
    except ConfigError as err:
        assert str(err).startswith(f"{SOURCE}: "), str(err)
        assert err.source == SOURCE and err.reason
        return None
    check_usable(sc)
    return sc


# ------------------------------------------------------------------ arbitrary text
@FUZZ
@given(text=st.text(max_size=300))
def test_arbitrary_text(text: str) -> None:
    parse_checked(text)


@FUZZ
@given(data=st.data())
def test_paper_with_a_line_replaced_or_cut(data: st.DataObject) -> None:
    lines = PAPER.splitlines()
    k = data.draw(st.integers(0, len(lines) - 1))
    how = data.draw(st.sampled_from(["drop", "cut", "garbage", "dup"]))
    if how == "drop":
        del lines[k]
    elif how == "cut":
        lines[k] = lines[k][: data.draw(st.integers(0, len(lines[k])))]
    elif how == "garbage":
        lines[k] = data.draw(st.text(max_size=30))
    else:
        lines.insert(k, lines[k])
    parse_checked("\n".join(lines))


# ------------------------------------------------------------------ structured mutations
toml_scalar = (st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats()
               | st.text(max_size=12) | st.sampled_from([0, -1, 0.0, -0.0, 1e308, 5e-324,
                                                          math.nan, math.inf, -math.inf,
                                                          "uäv1", "uav 1", "", "*"]))
toml_value = st.recursive(toml_scalar, lambda kids: st.lists(kids, max_size=4)
                          | st.dictionaries(st.text(min_size=1, max_size=6), kids, max_size=3),
                          max_leaves=8)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix] if prefix else []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*prefix, i))
    return out


def _at(obj: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        obj = obj[p]
    return obj


@st.composite
def mutated_paper(draw: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(PAPER_DATA))  # deep copy
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        path = draw(st.sampled_from(paths))
        parent, key = _at(data, path[:-1]), path[-1]
        how = draw(st.sampled_from(["delete", "value", "number", "huge_array", "insert"]))
        if how == "delete":
            del parent[key]
        elif how == "value":
            parent[key] = draw(toml_value)
        elif how == "number":
            parent[key] = draw(st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308,
                                                5e-324, 0.0, -1.0, 2**63 - 1, -(2**63)]))
        elif how == "huge_array":
            parent[key] = [draw(toml_scalar)] * draw(st.sampled_from([3, 1000, 20_000]))
        elif isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(toml_value)
        else:
            parent.insert(key, draw(toml_value))
    return data


@FUZZ
@given(data=mutated_paper())
def test_mutated_paper(data: dict[str, Any]) -> None:
    try:
        text = to_toml(data)
        tomllib.loads(text)
    except (TypeError, tomllib.TOMLDecodeError, UnicodeEncodeError):
        text = json.dumps(data)  # not writable as TOML: still a string to parse
    parse_checked(text)


@FUZZ
@given(key=st.sampled_from([("scenario", "duration_s"), ("scenario", "control_rate_hz"),
                            ("fov", "kappa"), ("fov", "eps_frac"), ("limits", "v_max_mps"),
                            ("noise", "dropout"), ("wind", "rejection"), ("safety", "stale_s"),
                            ("origin", "lat_deg"), ("collision", "r_c_m")]),
       token=st.sampled_from(["nan", "+nan", "-nan", "inf", "+inf", "-inf"]))
def test_toml_nan_and_inf_refused_with_the_key(key: tuple[str, str], token: str) -> None:
    table, name = key
    data = json.loads(json.dumps(PAPER_DATA))
    data[table][name] = 0.5
    text = to_toml(data).replace(f'"{name}" = 0.5', f'"{name}" = {token}')
    with pytest.raises(ConfigError) as info:
        parse_scenario(text, source=SOURCE)
    assert str(info.value).startswith(f"{SOURCE}: {table}.{name}: "), str(info.value)


# ------------------------------------------------------------------ findings, one by one
def test_deep_nesting_is_a_config_error() -> None:
    """FINDING (swarm/config.py, parse_scenario: ``except tomllib.TOMLDecodeError``):
    tomllib recurses per nesting level, so a deeply nested array or inline table raises
    RecursionError, which leaks out of parse_scenario (and load_scenario)."""
    for text in ("x = " + "[" * 5000 + "]" * 5000, "x = " + "{a=" * 5000 + "1" + "}" * 5000):
        with pytest.raises(ConfigError, match=rf"^{SOURCE}: "):
            parse_scenario(text, source=SOURCE)


@pytest.mark.parametrize("waypoints", ["[[nan, 0.0]]", "[[inf, 1.0]]", "[[0.0, -inf]]"])
def test_non_finite_waypoint_refused(waypoints: str) -> None:
    """FINDING (swarm/config.py, parse_scenario, the ``waypoints_m`` loop): waypoint
    coordinates are type-checked but not checked for finiteness, so NaN/inf waypoints load
    into the leader's reference."""
    text = PAPER.replace('kind = "cosine"', f'kind = "waypoints"\nwaypoints_m = {waypoints}')
    with pytest.raises(ConfigError, match=rf"^{SOURCE}: reference\.waypoints_m\[0\]"):
        parse_scenario(text, source=SOURCE)


def test_negative_seed_refused() -> None:
    """FINDING (swarm/config.py, ``seed = sc.integer("seed", 0)``): a negative seed loads,
    then numpy.random.default_rng refuses it in every process ("expected non-negative
    integer"), far from the file."""
    with pytest.raises(ConfigError, match=rf"^{SOURCE}: scenario\.seed: "):
        parse_scenario(PAPER.replace("seed = 1", "seed = -1"), source=SOURCE)


@pytest.mark.parametrize("axis", ["[5e-324, 0.0]", "[1e308, 1e308]"])
def test_degenerate_reference_axis_refused(axis: str) -> None:
    """FINDING (swarm/config.py, ``if math.hypot(*axis) == 0``): an axis of subnormal or
    overflowing length passes the config check, then swarm.control refuses it
    (ControlError "must be a finite non-zero direction") when the leader's controller is
    built."""
    with pytest.raises(ConfigError, match=rf"^{SOURCE}: reference\.axis: "):
        parse_scenario(PAPER.replace("axis = [0.0, 1.0]", f"axis = {axis}"), source=SOURCE)


@pytest.mark.parametrize("rate", ["1e-300", "1e300"])
def test_absurd_control_rate_refused(rate: str) -> None:
    """FINDING (swarm/config.py, ``control_rate_hz`` only checked > 0): 1e300 Hz makes
    swarm.sim.simulate divide by zero (dt rounds to 0 ns), 1e-300 Hz overflows
    (OverflowError: cannot convert float infinity to integer)."""
    text = PAPER.replace("control_rate_hz = 50.0", f"control_rate_hz = {rate}")
    with pytest.raises(ConfigError, match=rf"^{SOURCE}: scenario\.control_rate_hz: "):
        parse_scenario(text, source=SOURCE)
