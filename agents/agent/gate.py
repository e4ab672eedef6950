"""The collision gate: which collision candidates' ``pose`` an agent subscribes now.

Pure (times passed in, no zenoh); :class:`agents.agent.runtime.AgentRuntime` feeds it the
candidates' ``VehicleState`` positions and follows :meth:`CollisionGate.needed` with its
subscriptions. :func:`agents.agent.derive.gate_for` sizes it from a scenario.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["CollisionGate"]


class CollisionGate:
    """Which collision candidates' ``pose`` the agent needs now; pure (times passed in).

    The collision term is exactly zero for a candidate at d >= R_c, so leaving out the
    pose of one that cannot get within R_c changes no command (the controller skips
    those; replay rebuilds each step from ``nbr_seq``). The coarse positions that decide
    it come from the candidates' ``VehicleState.scenario_pos_m`` (their bridges publish
    it at 10 Hz, 5x fewer samples than the 50 Hz poses). A candidate is *far* when its
    latest state is at most ``max_age_ns`` old and, on it, the distance to this agent's
    own latest raw position exceeds ``enter_m``; it stays far until that distance falls
    to ``enter_m`` or below (then it is needed again at once), and once near it becomes
    far again only beyond ``leave_m`` (hysteresis, fewer re-subscriptions). Without a fresh state or
    a position (none yet, too old, ``scenario_pos_m`` None) a candidate is needed: the
    gate only ever removes candidates it knows to be far.

    :func:`agents.agent.derive.gate_for` sizes ``enter_m`` so that a candidate seen just
    outside it on a state ``max_age_ns`` old cannot reach R_c before its first pose
    arrives after subscribing.
    """

    def __init__(self, candidates: Sequence[str], *, enter_m: float, leave_m: float,
                 max_age_ns: int) -> None:
        if not (0 < enter_m <= leave_m) or max_age_ns <= 0:
            raise ValueError(f"CollisionGate: need 0 < enter_m <= leave_m and max_age_ns > 0, "
                             f"got {enter_m}, {leave_m}, {max_age_ns}")
        self.candidates = tuple(candidates)
        self.enter_m = float(enter_m)
        self.leave_m = float(leave_m)
        self.max_age_ns = int(max_age_ns)
        self._pos: dict[str, tuple[float, float, int]] = {}
        self._far: set[str] = set()
        self._near: set[str] = set()  # judged within enter_m, until beyond leave_m
        self._own: tuple[float, float] | None = None

    def on_own(self, pos_m: Sequence[float]) -> None:
        """This agent's latest raw position (x, y ENU m)."""
        self._own = (float(pos_m[0]), float(pos_m[1]))

    def on_state(self, agent: str, pos_m: Sequence[float] | None, mono_ns: int) -> None:
        """A candidate's ``VehicleState`` arrived at ``mono_ns`` (its scenario_pos_m)."""
        if agent not in self.candidates:
            return
        if pos_m is None or not (math.isfinite(pos_m[0]) and math.isfinite(pos_m[1])):
            self._pos.pop(agent, None)
            return
        self._pos[agent] = (float(pos_m[0]), float(pos_m[1]), int(mono_ns))

    def needed(self, mono_ns: int) -> frozenset[str]:
        """The candidates whose pose is needed at ``mono_ns`` (updates the far set)."""
        own = self._own
        for j in self.candidates:
            p = self._pos.get(j)
            if own is None or p is None or mono_ns - p[2] > self.max_age_ns:
                self._far.discard(j)  # unknown: needed, and judged afresh on new data
                self._near.discard(j)
                continue
            d = math.hypot(p[0] - own[0], p[1] - own[1])
            if d <= self.enter_m:
                self._far.discard(j)
                self._near.add(j)
            elif j not in self._near or d > self.leave_m:
                self._near.discard(j)
                self._far.add(j)
        return frozenset(j for j in self.candidates if j not in self._far)
