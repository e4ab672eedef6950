"""agents.agent.CollisionGate: which collision candidates' poses an agent needs."""

from __future__ import annotations

import pytest

from agents.agent import CollisionGate, gate_for
from swarm.config import load_scenario

MS = 1_000_000


def _gate() -> CollisionGate:
    return CollisionGate(["b", "c"], enter_m=5.0, leave_m=6.0, max_age_ns=300 * MS)


def test_without_data_every_candidate_is_needed() -> None:
    g = _gate()
    assert g.needed(0) == {"b", "c"}
    g.on_state("b", (50.0, 0.0, 5.0), 0)  # no own position yet
    assert g.needed(0) == {"b", "c"}


def test_far_candidates_are_dropped_and_come_back_with_hysteresis() -> None:
    g = _gate()
    g.on_own((0.0, 0.0, 5.0))
    g.on_state("b", (5.5, 0.0, 5.0), 0)  # first judgement: beyond enter -> far
    g.on_state("c", (4.0, 0.0, 5.0), 0)
    assert g.needed(10 * MS) == {"c"}
    g.on_state("b", (4.9, 0.0, 5.0), 20 * MS)  # within enter: needed at once
    assert g.needed(30 * MS) == {"b", "c"}
    g.on_state("b", (5.9, 0.0, 5.0), 40 * MS)  # between enter and leave: still needed
    assert g.needed(50 * MS) == {"b", "c"}
    g.on_state("b", (6.1, 0.0, 5.0), 60 * MS)  # beyond leave: far again
    assert g.needed(70 * MS) == {"c"}


def test_stale_or_positionless_state_makes_a_candidate_needed() -> None:
    g = _gate()
    g.on_own((0.0, 0.0, 5.0))
    g.on_state("b", (30.0, 0.0, 5.0), 0)
    g.on_state("c", (30.0, 0.0, 5.0), 0)
    assert g.needed(100 * MS) == frozenset()
    assert g.needed(301 * MS) == {"b", "c"}  # no fresh state: cannot tell
    g.on_state("b", (30.0, 0.0, 5.0), 400 * MS)
    g.on_state("c", None, 400 * MS)  # a state without a scenario position
    assert g.needed(410 * MS) == {"c"}
    g.on_state("c", (float("nan"), 0.0, 5.0), 420 * MS)
    assert "c" in g.needed(430 * MS)
    g.on_state("zz", (0.0, 0.0, 5.0), 430 * MS)  # not a candidate: ignored
    assert "zz" not in g.needed(440 * MS)


def test_bad_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="enter_m"):
        CollisionGate(["b"], enter_m=6.0, leave_m=5.0, max_age_ns=1)


@pytest.mark.parametrize("speed", [1.0, 2.0, 4.0])
def test_gate_is_wide_enough_that_a_far_candidate_cannot_reach_r_c_in_time(
        speed: float) -> None:
    sc = load_scenario("paper")
    stale_s = sc.safety.stale_s / speed  # as the launcher passes --stale at --speed
    g = gate_for(sc, ["uav1"], stale_s)
    v_mps = max(sc.limits.v_max_mps, sc.limits.leader_v_max_mps or 0.0) + 1.0
    # seen just outside enter on a state max_age old, both closing at v (simulated m/s,
    # i.e. v*speed per wall second), until the first pose 0.1 s after subscribing
    worst_s = g.max_age_ns / 1e9 + 0.1
    closest_m = g.enter_m - 2.0 * v_mps * speed * worst_s
    assert closest_m >= sc.collision.r_c_m + 1.0 - 1e-9
    assert g.leave_m > g.enter_m
