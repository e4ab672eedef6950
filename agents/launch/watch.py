"""The launcher's own bus session: what it watches and the controls it sends.

It subscribes to liveliness (every process's token), ``state`` (heights, armed) and
``status`` (links, margins, modes) only, and publishes ``start``/``land`` on ``ctl``.
zenoh's callback threads only put into a queue; :meth:`SwarmWatch.pump`, called from
the launcher's one thread, applies the queue to a :class:`agents.monitor.MonitorModel`.
"""

from __future__ import annotations

import queue
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from agents.monitor import MonitorModel

if TYPE_CHECKING:
    from swarm.bus import Bus, BusOptions, Publisher
    from swarm.config import Scenario
    from swarm.messages import AgentStatus, VehicleState

__all__ = ["ISSUER", "RunStats", "SwarmWatch", "launcher_bus_options"]

#: Name the launcher signs its Control messages with.
ISSUER: Final[str] = "launcher"


@dataclass
class RunStats:
    """What the launcher saw while flying (used when there is no recording)."""

    started_mono_s: float | None = None
    links_seen: set[tuple[str, str]] = field(default_factory=set)
    broken: dict[tuple[str, str], float] = field(default_factory=dict)  # link -> first t_s
    min_margin_m: float | None = None
    status_msgs: int = 0


def launcher_bus_options(*, secure: bool, keys_dir: Path, listen: Sequence[str],
                         connect: Sequence[str]) -> BusOptions:
    """The launcher's session: a zenoh peer on loopback (a ground station with --secure)."""
    from swarm import bus as busmod

    if secure:
        from swarm import security

        return security.secure_bus_options(keys_dir, "ground", listen=listen, connect=connect)
    return busmod.BusOptions(mode="peer", listen=tuple(listen), connect=tuple(connect),
                             multicast=False)


class SwarmWatch:
    """The swarm as the launcher sees it, and its ``ctl`` publisher.

    ``alive``: liveliness keys now declared. ``flying``: between ``start`` and ``land``,
    when the statuses count into ``stats`` (link breaks, the lowest margin). ``speed``
    turns wall seconds since ``start`` into simulated ones for ``stats.broken``.
    """

    def __init__(self, scenario: Scenario, *, speed: float) -> None:
        self.scenario = scenario
        self.ids = scenario.ids
        self.speed = speed
        self.events: queue.SimpleQueue[tuple[str, str, Any, float]] = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.model = MonitorModel(
            swarm=scenario.swarm, expected_agents=self.ids,
            expected_links=[(self.ids[i], self.ids[j]) for i, j in scenario.edges],
            stale_s=scenario.safety.stale_s, collision_m=scenario.collision.r_c_m,
            hard_m=scenario.collision.r_h_m,
        )
        self.stats = RunStats()
        self.flying = False
        self.bus: Bus | None = None
        self.ctl: Publisher | None = None
        self.seq = 0

    # ---- the session ------------------------------------------------------------------
    def open(self, opts: BusOptions) -> None:
        from swarm import bus as busmod
        from swarm import keys

        swarm = self.scenario.swarm
        self.bus = busmod.Bus.open(opts)
        # Only what the launcher reads (heights from state; links, margins and modes
        # from status; the controls): not swarm/<s>/** -- at 16 UAVs the uwb, pose
        # and cmd streams are 2400 of the 2640 samples/s, decoded here for nothing.
        for expr in (keys.kind_glob(swarm, "state"), keys.kind_glob(swarm, "status"),
                     keys.ctl_key(swarm)):
            self.bus.subscribe_raw(expr, self._on_sample)
        self.bus.subscribe_liveliness(keys.all_alive_glob(swarm), self._on_alive)
        self.ctl = self.bus.publisher(keys.ctl_key(swarm), reliable=True)

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    def _on_sample(self, key: str, payload: bytes) -> None:
        self.events.put(("sample", key, payload, time.monotonic()))

    def _on_alive(self, key: str, alive: bool) -> None:
        self.events.put(("alive", key, alive, time.monotonic()))

    def send(self, action: str) -> bool:
        """Put a Control ``action`` to every agent; False when there is no session yet."""
        from swarm.messages import Control

        if self.ctl is None:
            return False
        self.ctl.put(Control(issuer=ISSUER, t_ns=time.time_ns(), seq=self.seq, action=action,
                             target="*"))
        self.seq += 1
        return True

    # ---- the events -------------------------------------------------------------------
    def pump(self, timeout_s: float = 0.0) -> None:
        """Apply queued bus events (waiting up to ``timeout_s`` for the first one)."""
        first = True
        while True:
            try:
                if first and timeout_s > 0:
                    what, key, value, t = self.events.get(timeout=timeout_s)
                else:
                    what, key, value, t = self.events.get_nowait()
            except queue.Empty:
                return
            first = False
            if what == "alive":
                (self.alive.add if value else self.alive.discard)(key)
                self.model.on_alive(key, bool(value))
                continue
            self.model.on_payload(key, value, t)
            if key.endswith("/status") and self.flying:
                status = self.status(key.split("/")[2])
                if status is not None:
                    self._account(status, t)

    def _account(self, status: AgentStatus, t_mono: float) -> None:
        self.stats.status_msgs += 1
        start = self.stats.started_mono_s or t_mono
        for link in status.links:
            name = (status.agent, link.target)
            self.stats.links_seen.add(name)
            low = min(link.margins_m)
            if self.stats.min_margin_m is None or low < self.stats.min_margin_m:
                self.stats.min_margin_m = low
            if not link.inside_sector and name not in self.stats.broken:
                self.stats.broken[name] = (t_mono - start) * self.speed

    # ---- views ------------------------------------------------------------------------
    def status(self, agent: str) -> AgentStatus | None:
        """The agent's latest AgentStatus, if any."""
        from swarm.messages import AgentStatus

        view = self.model._agents.get(agent)
        status = view.status if view is not None else None
        return status if isinstance(status, AgentStatus) else None

    def vehicle_state(self, agent: str) -> VehicleState | None:
        view = self.model._agents.get(agent)
        return view.state if view is not None else None

    def heights(self) -> dict[str, tuple[bool, float | None]]:
        """agent -> (armed, height m or None), for the agents with a state."""
        out: dict[str, tuple[bool, float | None]] = {}
        for agent in self.ids:
            state = self.vehicle_state(agent)
            if state is None:
                continue
            z = state.local_pos_m[2] if state.local_pos_m is not None else None
            out[agent] = (state.armed, z)
        return out

    def agent_modes(self) -> dict[str, str]:
        """agent -> its status's mode, for the agents with a status."""
        out: dict[str, str] = {}
        for agent in self.ids:
            status = self.status(agent)
            if status is not None:
                out[agent] = status.mode
        return out

    def links_held(self) -> tuple[int, int]:
        """(links inside their sector now, links known)."""
        snap = self.model.links()
        return sum(1 for _, lk in snap if lk.sector >= 0 and lk.inside_sector), len(snap)
