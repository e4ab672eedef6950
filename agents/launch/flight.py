"""``swarm up``'s flight script: take-off, the start gate, ``start``, the duration, ``land``.

Every wait here is bounded and polls the launcher's bus session
(:class:`agents.launch.watch.SwarmWatch`) at 20 Hz, checks the children (a bridge or an
agent that dies in flight is a failure, not the end of the flight: the swarm holds) and
breaks on Ctrl-C (:class:`agents.launch.supervisor.StopSignals`). A one-shot ``start`` or
``land`` can be lost on a fresh zenoh route, so each is repeated until its effect shows.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from agents.launch.console import LaunchConsole, airborne_text
from agents.launch.plan import SITL_AUTOPILOTS, LaunchError, UpConfig
from agents.launch.supervisor import StopSignals, Supervisor
from agents.launch.watch import SwarmWatch

if TYPE_CHECKING:
    from swarm.config import Scenario
    from swarm.messages import AgentStatus

__all__ = ["AIRBORNE_FRAC", "LANDED_M", "Flight", "FlightTimeouts", "start_gate_waiting"]

#: A vehicle counts as airborne above this fraction of the take-off altitude.
AIRBORNE_FRAC: Final[float] = 0.8
#: A vehicle counts as landed below this height (when it has not disarmed yet), m.
LANDED_M: Final[float] = 0.3
#: how often a start/land Control is repeated until its effect shows (status, state)
CONTROL_RESEND_S: Final[float] = 1.0
#: Bound from the bridges being up to all airborne on SITL (ArduCopter's EKF needs ~45 s
#: after boot before GUIDED and arming are allowed), s.
SITL_TAKEOFF_TIMEOUT_S: Final[float] = 180.0
#: Poll period of the waits, s.
_POLL_S: Final[float] = 0.05


@dataclass(frozen=True)
class FlightTimeouts:
    """Bounds of the run's waits, wall s: all processes up, all airborne, all landed."""

    start_s: float
    takeoff_s: float
    land_s: float

    @classmethod
    def of(cls, cfg: UpConfig, scenario: Scenario) -> FlightTimeouts:
        """``cfg``'s, or defaults for the swarm's size, altitude, speed and back-end."""
        n = len(scenario.ids)
        sitl, external = cfg.autopilot in SITL_AUTOPILOTS, bool(cfg.mavlink)
        alt = scenario.altitude_m
        return cls(
            start_s=cfg.start_timeout_s or (30.0 + 1.5 * (2 * n + 2)),
            takeoff_s=cfg.takeoff_timeout_s or (
                SITL_TAKEOFF_TIMEOUT_S if sitl else 120.0 if external else
                (20.0 + 2.0 * alt) / cfg.speed + 15.0),
            land_s=cfg.land_timeout_s or (
                120.0 if external or sitl else (10.0 + 3.0 * alt) / cfg.speed + 10.0),
        )


class Flight:
    """The flight of one run, from take-off to landing.

    ``failures`` is the run's list: a child that exits in flight or a landing that times
    out appends to it.
    """

    def __init__(self, scenario: Scenario, *, speed: float, duration_s: float,
                 watch: SwarmWatch, supervisor: Supervisor, console: LaunchConsole,
                 signals: StopSignals, failures: list[str]) -> None:
        self.scenario = scenario
        self.ids = scenario.ids
        self.speed = speed
        self.duration_s = duration_s
        self.watch = watch
        self.supervisor = supervisor
        self.console = console
        self.signals = signals
        self.failures = failures

    def send(self, action: str, *, repeat: bool = False) -> None:
        if self.watch.send(action) and not repeat:
            self.console.say(f"sent [bold]{action}[/] to all")

    def check_children(self) -> None:
        """Raise for a child that exited, except a bridge or agent in flight (noted)."""
        for name, failure in self.supervisor.check_children(flying=self.watch.flying):
            self.failures.append(failure)
            self.console.say(f"[bold red]{name} exited in flight[/]: the swarm holds")

    def _poll(self) -> None:
        self.watch.pump(_POLL_S)
        self.signals.check()
        self.check_children()

    # ---- take-off ---------------------------------------------------------------------
    def wait_airborne(self, timeout_s: float) -> None:
        """Wait until every vehicle is armed above AIRBORNE_FRAC of the altitude."""
        target = AIRBORNE_FRAC * self.scenario.altitude_m
        deadline = time.monotonic() + timeout_s
        while True:
            self._poll()
            heights = self.watch.heights()
            up = [a for a, (armed, z) in heights.items() if armed and z is not None and z >= target]
            if len(up) == len(self.ids):
                return
            if time.monotonic() > deadline:
                missing = [a for a in self.ids if a not in up]
                detail = ", ".join(
                    f"{a} ({'no state' if a not in heights else airborne_text(*heights[a])})"
                    for a in missing)
                bridge = self.supervisor.named(f"bridge-{missing[0]}")
                raise self.supervisor.failure(bridge, f"did not get {detail} airborne (>= "
                                                      f"{target:.1f} m) within {timeout_s:.0f} s")

    # ---- the start gate ---------------------------------------------------------------
    def start_gate(self) -> dict[str, str]:
        """Agents not yet ready to start tracking -> why (empty: all ready); see
        :func:`start_gate_waiting`."""
        return start_gate_waiting(self.scenario, self.ids,
                                  {a: self.watch.status(a) for a in self.ids})

    def wait_start_gate(self, timeout_s: float) -> None:
        """Wait (bounded) until every agent may start tracking, saying whom it waits for."""
        deadline = time.monotonic() + timeout_s
        next_say = time.monotonic() + 2.0
        t0 = time.monotonic()
        while True:
            self._poll()
            waiting = self.start_gate()
            if not waiting:
                if time.monotonic() - t0 > 0.5:
                    self.console.say(f"start gate open after {time.monotonic() - t0:.1f} s")
                return
            now = time.monotonic()
            text = "; ".join(f"{a}: {why}" for a, why in waiting.items())
            if now > deadline:
                raise LaunchError(f"not starting: after {timeout_s:.0f} s still waiting for "
                                  f"{text}")
            if now >= next_say:
                next_say = now + 5.0
                self.console.say(f"waiting before start for {text}")

    # ---- the flight -------------------------------------------------------------------
    def fly(self) -> None:
        """Send start, run the duration with a progress bar, return (landing is separate)."""
        wall_s = self.duration_s / self.speed
        stats = self.watch.stats
        started = stats.started_mono_s = time.monotonic()
        self.watch.flying = True
        self.send("start")
        start_resend = time.monotonic() + CONTROL_RESEND_S
        end = started + wall_s
        interactive = self.console.is_terminal
        next_line = time.monotonic() + 5.0
        with self.console.progress(wall_s) as (progress, task):
            next_check = 0.0
            while True:
                now = time.monotonic()
                if now >= end or self.signals.is_set():
                    break
                self.watch.pump(min(0.25, end - now, max(0.0, next_check - now)))
                now = time.monotonic()
                if now < next_check:
                    continue  # events come in all the time: the rest at 10 Hz, not per event
                next_check = now + 0.1
                self.check_children()
                start_resend = self._resend_start(now, start_resend)
                text = self._progress_text(now)
                progress.update(task, completed=min(wall_s, now - started), description=text)
                if not interactive and now >= next_line:
                    next_line = now + 5.0
                    self.console.say(text)
        self.watch.flying = False

    def _resend_start(self, now: float, due: float) -> float:
        """Repeat ``start`` (when ``due``) until every agent's status shows it left idle:
        a one-shot put can be lost while a zenoh route is still being set up. Returns the
        next due time (0: no more)."""
        if not due or now < due:
            return due
        modes = self.watch.agent_modes()
        if all(modes.get(a, "idle") != "idle" for a in self.ids):
            return 0.0
        self.send("start", repeat=True)
        return now + CONTROL_RESEND_S

    def _progress_text(self, now: float) -> str:
        stats = self.watch.stats
        t_sim = (now - (stats.started_mono_s or now)) * self.speed
        held, links = self.watch.links_held()
        return self.console.progress_text(t_sim, self.duration_s, held=held, links=links,
                                          broken=len(stats.broken), low_m=stats.min_margin_m)

    # ---- landing ----------------------------------------------------------------------
    def land(self, timeout_s: float) -> None:
        """Send ``land`` and wait (bounded) until all have landed, if any can be flying."""
        # only bridges that were started can have a vehicle in the air
        if self.watch.ctl is None or not self.supervisor.started("bridge"):
            return
        with contextlib.suppress(Exception):
            self.send("land")
            t_land = time.monotonic()
            if self.wait_landed(timeout_s):
                self.console.say(f"all landed in {time.monotonic() - t_land:.1f} s")

    def wait_landed(self, timeout_s: float) -> bool:
        """Wait until every vehicle with a live bridge is down (or disarmed); False (and
        a failure noted) on the timeout or a second Ctrl-C."""
        deadline = time.monotonic() + timeout_s
        resend = time.monotonic() + CONTROL_RESEND_S
        dead = self.supervisor.dead_in_flight
        while True:
            self.watch.pump(_POLL_S)
            heights = self.watch.heights()
            flying = [a for a in self.ids if a in heights and heights[a][0]
                      and (heights[a][1] is None or heights[a][1] > LANDED_M)
                      and f"bridge-{a}" not in dead]
            if not flying:
                for name in sorted(n for n in dead if n.startswith("bridge-")):
                    self.console.say(f"[bold red]{name.removeprefix('bridge-')} was not "
                                     "landed[/]: its bridge is gone; land it from the RC or a "
                                     "ground station")
                return True
            # a one-shot put can be lost on a fresh zenoh route: repeat until it shows
            if time.monotonic() >= resend:
                resend = time.monotonic() + CONTROL_RESEND_S
                self.send("land", repeat=True)
            if time.monotonic() > deadline or self.signals.count >= 2:
                self.failures.append(f"not landed within {timeout_s:.0f} s: {', '.join(flying)}")
                return False


def start_gate_waiting(scenario: Scenario, ids: Sequence[str],
                       statuses: Mapping[str, AgentStatus | None]) -> dict[str, str]:
    """Agents of ``ids`` not yet ready to start tracking -> why (empty: all ready).

    Ready: a status (the latest, ``statuses``) with its yaw within tolerance and every
    expected out-link inside s̃ (the agents' own start gate). A link with no margins is
    one the agent's last step had no fresh position for: then what the agent itself says
    is wrong (its idle hold reason, e.g. ``neighbour uav2 stale (0.93 s)`` on a machine
    that cannot carry the swarm) is quoted, so the message names the cause.
    """
    waiting: dict[str, str] = {}
    edges = [(ids[i], ids[j]) for i, j in scenario.edges]
    for agent in ids:
        status = statuses.get(agent)
        if status is None:
            waiting[agent] = "no status"
            continue
        why = []
        if status.yaw_mismatch:
            want = scenario.agents[scenario.agent_index(agent)].yaw_rad
            tol = scenario.safety.yaw_tolerance_rad
            why.append(f"yaw {math.degrees(status.yaw_rad):.0f} deg, the scenario's "
                       f"{math.degrees(want):.0f} +- {math.degrees(tol):.0f} deg")
        links = {link.target: link for link in status.links}
        said = _agent_says(status.hold_reason)
        for src, dst in edges:
            if src != agent:
                continue
            link = links.get(dst)
            if link is None:
                why.append(f"no margins for {dst}" + (f" ({agent} says: {said})" if said else ""))
            elif not link.inside_approx:
                why.append(f"{dst} outside s~ (margin {min(link.margins_m):.2f} m)")
        if why:
            waiting[agent] = ", ".join(why)
    return waiting


def _agent_says(hold_reason: str) -> str:
    """An idle agent's hold reason without its ``not started`` (what would hold it)."""
    parts = [p.strip() for p in hold_reason.split(";")]
    return "; ".join(p for p in parts if p and p != "not started")
