"""``swarm monitor``: the ground station's live view of one swarm.

It only listens to the bus (plus ``ctl`` when the operator presses a key), so it works
the same on a live swarm and on ``swarm replay``.

Three layers, so that the logic is testable without a terminal or a network:

- :class:`MonitorModel` (pure): state built from decoded messages and arrival times
  (receiver monotonic seconds, passed in), the alarms and a JSON-ready snapshot.
- :func:`render` (pure given the model): a rich renderable that fits a 100x30 terminal.
- :func:`main`: the zenoh subscription, the keyboard and ``rich.live.Live``.

Keys: ``h`` hold all, ``r`` resume, ``s`` start, ``l`` land, ``e`` emergency stop (asks
``y``/``n``), ``q`` quit. Each publishes a :class:`swarm.messages.Control` on
``keys.ctl_key(swarm)`` with target ``*``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import select
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

from swarm import keys, messages
from swarm.messages import AgentStatus, Control, LinkStatus, Pose, Uwb, VehicleState, VelocityCmd
from swarm.process import catch_stop_signals

__all__ = [
    "Alarm",
    "KeyCommands",
    "MonitorModel",
    "main",
    "render",
]

#: Kinds whose data age and rate the monitor tracks, in display order.
TRACKED_KINDS: Final[tuple[str, ...]] = ("uwb", "pose", "cmd", "state", "status")
#: Window over which receive rates are measured, s.
RATE_WINDOW_S: Final[float] = 2.0
#: Id the monitor signs its Control messages with.
ISSUER: Final[str] = "monitor"
#: key -> Control action ("e" only after confirmation).
KEY_ACTIONS: Final[Mapping[str, str]] = {
    "h": "hold",
    "r": "resume",
    "s": "start",
    "l": "land",
    "e": "emergency_stop",
}


@dataclass(frozen=True)
class Alarm:
    """One alarm: ``level`` "warn" or "crit"; ``kind`` one of stale, no_data, boundary,
    outside, collision, invalid, lost, hold, estop, yaw; ``agent`` the agent concerned
    (or the link's sensing agent); ``text`` a one-line explanation."""

    level: str
    kind: str
    agent: str
    text: str

    def as_dict(self) -> dict[str, str]:
        return {"level": self.level, "kind": self.kind, "agent": self.agent, "text": self.text}


@dataclass
class _AgentView:
    """Everything the monitor knows about one agent (mutable, owned by the model)."""

    agent: str
    expected: bool = False
    alive: bool | None = None  # None: no liveliness information (e.g. a replay)
    ever_alive: bool = False
    pose: Pose | None = None
    uwb: Uwb | None = None
    cmd: VelocityCmd | None = None
    state: VehicleState | None = None
    status: AgentStatus | None = None
    last_s: dict[str, float] = field(default_factory=dict)
    arrivals: dict[str, deque[float]] = field(default_factory=dict)
    invalid: int = 0
    processes: dict[str, bool] = field(default_factory=dict)  # role -> alive (bridge, uwb)


class MonitorModel:
    """State of a swarm as seen from the bus; pure (no clock: ``now_s`` is passed in).

    ``now_s`` is the receiver's monotonic clock, s (ages are measured from arrivals, never
    from sender ``t_ns``, because clocks of different UAVs disagree).

    Args:
        swarm: swarm id (used in the snapshot and to check keys).
        expected_agents: ids the swarm should have (from the scenario); missing ones alarm.
        expected_links: (sensing agent, target) pairs that should be reported.
        stale_s: data older than this is stale (the scenario's ``safety.stale_s``).
        near_m: a link whose smallest margin is below this is near its boundary, m.
        collision_m: two agents closer than this raise a collision alarm, m (the
            scenario's soft collision radius ``r_c_m``); ``hard_m`` (``r_h_m``) is critical.
    """

    def __init__(
        self,
        *,
        swarm: str,
        expected_agents: Sequence[str] = (),
        expected_links: Sequence[tuple[str, str]] = (),
        stale_s: float = 0.5,
        near_m: float = 0.5,
        collision_m: float = 2.0,
        hard_m: float = 0.6,
    ) -> None:
        keys.validate_id(swarm, "swarm id")
        if not (stale_s > 0 and near_m >= 0 and collision_m >= hard_m >= 0):
            raise ValueError(
                "monitor thresholds: need stale_s > 0, near_m >= 0, collision_m >= hard_m >= 0; "
                f"got stale_s={stale_s}, near_m={near_m}, collision_m={collision_m}, "
                f"hard_m={hard_m}"
            )
        self.swarm = swarm
        self.stale_s = float(stale_s)
        self.near_m = float(near_m)
        self.collision_m = float(collision_m)
        self.hard_m = float(hard_m)
        self.expected_links = tuple(expected_links)
        self._agents: dict[str, _AgentView] = {}
        for agent in expected_agents:
            self._view(agent).expected = True
        self.ground: dict[str, bool] = {}  # ground process role -> alive (recorder, vehicles...)
        self.invalid_by_key: dict[str, int] = {}
        self.last_invalid: str = ""
        self.controls: list[Control] = []  # Control messages seen on ctl (own and others')
        self.n_messages = 0

    # ---------------------------------------------------------------- input
    def _view(self, agent: str) -> _AgentView:
        view = self._agents.get(agent)
        if view is None:
            view = self._agents[agent] = _AgentView(agent=agent)
        return view

    def on_payload(self, key: str, payload: bytes, now_s: float) -> None:
        """Decode one raw sample received on ``key`` and apply it; invalid ones are counted.

        Never raises for bad input: a foreign key or an undecodable payload is counted as
        invalid (per key) and remembered as :attr:`last_invalid`.
        """
        try:
            msg_type = keys.message_type_for_key(key)
            if msg_type is None:
                return  # a liveliness key carries no payload
            msg = messages.decode(msg_type, payload)
        except ValueError as err:  # KeyFormatError and MessageError are ValueErrors
            self.on_invalid(key, str(err))
            return
        self.on_message(key, msg, now_s)

    def on_invalid(self, key: str, reason: str) -> None:
        """Count one invalid sample on ``key``."""
        self.invalid_by_key[key] = self.invalid_by_key.get(key, 0) + 1
        self.last_invalid = f"{key}: {reason}"[:200]
        with contextlib.suppress(ValueError):
            parts = keys.parse_key(key)
            if parts.agent is not None:
                self._view(parts.agent).invalid += 1

    def on_message(self, key: str, msg: Any, now_s: float) -> None:
        """Apply one decoded message that arrived on ``key`` at ``now_s``."""
        parts = keys.parse_key(key)
        self.n_messages += 1
        if parts.kind == keys.CTL:
            if isinstance(msg, Control):
                self.controls.append(msg)
                del self.controls[:-20]
            return
        if parts.agent is None:
            return
        view = self._view(parts.agent)
        kind = parts.kind
        if kind == "pose" and isinstance(msg, Pose):
            view.pose = msg
        elif kind == "uwb" and isinstance(msg, Uwb):
            view.uwb = msg
        elif kind == "cmd" and isinstance(msg, VelocityCmd):
            view.cmd = msg
        elif kind == "state" and isinstance(msg, VehicleState):
            view.state = msg
        elif kind == "status" and isinstance(msg, AgentStatus):
            view.status = msg
        else:
            return
        view.last_s[kind] = now_s
        arrivals = view.arrivals.setdefault(kind, deque())
        arrivals.append(now_s)
        while arrivals and arrivals[0] < now_s - RATE_WINDOW_S:
            arrivals.popleft()

    def on_alive(self, key: str, alive: bool) -> None:
        """Apply a liveliness change: agent tokens ``swarm/s/<agent>/alive`` and process
        tokens ``swarm/s/<name>/alive/<role>`` (name ``_ground`` for ground processes)."""
        parts = key.split("/")
        if len(parts) < 4 or parts[0] != keys.PREFIX or parts[3] != keys.ALIVE:
            return
        name = parts[2]
        if name.startswith("_"):  # _ground/alive/<role>, or e.g. the recorder's _recorder/alive
            self.ground[parts[4] if len(parts) > 4 else name[1:]] = alive
            return
        role = parts[4] if len(parts) > 4 else "agent"
        view = self._view(name)
        if role == "agent":
            view.alive = alive
            view.ever_alive = view.ever_alive or alive
        else:
            view.processes[role] = alive

    # ---------------------------------------------------------------- output
    @property
    def agent_ids(self) -> list[str]:
        """Known agents: expected ones in scenario order, then others sorted."""
        expected = [a for a, v in self._agents.items() if v.expected]
        others = sorted(a for a, v in self._agents.items() if not v.expected)
        return expected + others

    def _age(self, view: _AgentView, kind: str, now_s: float) -> float | None:
        last = view.last_s.get(kind)
        return None if last is None else max(0.0, now_s - last)

    def _rate(self, view: _AgentView, kind: str, now_s: float) -> float:
        arrivals = view.arrivals.get(kind)
        if not arrivals:
            return 0.0
        n = sum(1 for t in arrivals if t >= now_s - RATE_WINDOW_S)
        return n / RATE_WINDOW_S

    def position_m(self, agent: str) -> tuple[float, float, float] | None:
        """Best known ENU position of ``agent``, m: its pose, else the vehicle's scenario
        position, else its raw UWB fix."""
        view = self._agents.get(agent)
        if view is None:
            return None
        if view.pose is not None:
            return view.pose.pos_m
        if view.state is not None and view.state.scenario_pos_m is not None:
            return view.state.scenario_pos_m
        if view.uwb is not None:
            return view.uwb.pos_m
        return None

    def links(self) -> list[tuple[str, LinkStatus]]:
        """(sensing agent, LinkStatus) per link; an expected link nobody reported yet has
        ``sector == -1``."""
        out: list[tuple[str, LinkStatus]] = []
        seen: set[tuple[str, str]] = set()
        for agent in self.agent_ids:
            status = self._agents[agent].status
            if status is None:
                continue
            for link in status.links:
                out.append((agent, link))
                seen.add((agent, link.target))
        for src, dst in self.expected_links:
            if (src, dst) not in seen:
                out.append((src, _missing_link(dst)))
        return out

    def _agent_alarms(self, agent: str, now_s: float) -> list[Alarm]:
        """One agent's own alarms at ``now_s``: liveliness, data age, invalid inputs and
        what its status says (the link alarms are :meth:`alarms`')."""
        out: list[Alarm] = []
        view = self._agents[agent]
        if view.alive is False and view.ever_alive:
            out.append(Alarm("crit", "lost", agent, f"{agent} lost (liveliness token gone)"))
        elif view.expected and view.alive is not True and view.last_s:
            # Its UAV is heard (bridge state, its own old data) but no agent token is:
            # a monitor started after the agent died must say so too.
            out.append(Alarm("crit", "lost", agent,
                             f"{agent} lost (no liveliness token, its UAV is heard)"))
        for role, alive in sorted(view.processes.items()):
            if not alive:
                out.append(Alarm("crit", "lost", agent, f"{agent} {role} process lost"))
        if not view.last_s:
            if view.expected:
                out.append(Alarm("warn", "no_data", agent, f"no data from {agent} yet"))
            return out
        for kind in ("pose", "status", "state"):
            age = self._age(view, kind, now_s)
            if age is not None and age > self.stale_s:
                out.append(
                    Alarm("warn", "stale", agent, f"{agent} {kind} stale: {age:.1f} s old")
                )
        if view.invalid:
            out.append(
                Alarm("warn", "invalid", agent, f"{agent}: {view.invalid} invalid payload(s)")
            )
        status = view.status
        if status is not None:
            bad = sum(status.invalid.values())
            if bad:
                out.append(
                    Alarm("warn", "invalid", agent, f"{agent} dropped {bad} invalid input(s)")
                )
            if status.mode == "estop":
                out.append(Alarm("crit", "estop", agent, f"{agent} emergency stop latched"))
            elif status.mode == "hold":
                reason = status.hold_reason or "no reason given"
                out.append(Alarm("warn", "hold", agent, f"{agent} hold: {reason}"))
            if status.yaw_mismatch:
                out.append(Alarm("warn", "yaw", agent, f"{agent} yaw differs from scenario"))
        return out

    def alarms(self, now_s: float) -> list[Alarm]:
        """Every alarm that holds at ``now_s``, critical first."""
        out: list[Alarm] = []
        for agent in self.agent_ids:
            out.extend(self._agent_alarms(agent, now_s))
        for agent, link in self.links():
            if link.sector < 0:
                continue
            name = f"{agent}->{link.target}"
            low = min(link.margins_m)
            if not link.inside_sector:
                out.append(Alarm("crit", "outside", agent, f"{name} target outside its sector"))
            elif low < self.near_m:
                out.append(
                    Alarm("warn", "boundary", agent, f"{name} near boundary: margin {low:.2f} m")
                )
            if link.in_collision:
                out.append(Alarm("crit", "collision", agent, f"{name} within collision radius"))
        out.extend(self._pair_alarms())
        if self.invalid_by_key and not any(a.kind == "invalid" for a in out):
            total = sum(self.invalid_by_key.values())
            text = f"{total} invalid payload(s): {self.last_invalid}"
            out.append(Alarm("warn", "invalid", "-", text))
        for role, alive in sorted(self.ground.items()):
            if not alive:
                out.append(Alarm("warn", "lost", "_ground", f"{role} process lost"))
        out.sort(key=lambda a: 0 if a.level == "crit" else 1)
        return out

    def _pair_alarms(self) -> list[Alarm]:
        ids = [a for a in self.agent_ids if self.position_m(a) is not None]
        out: list[Alarm] = []
        for i, a in enumerate(ids):
            pa = self.position_m(a)
            for b in ids[i + 1 :]:
                pb = self.position_m(b)
                assert pa is not None and pb is not None
                d = math.hypot(pa[0] - pb[0], pa[1] - pb[1])
                if d < self.hard_m:
                    out.append(Alarm("crit", "collision", a, f"{a}-{b} {d:.2f} m apart (hard)"))
                elif d < self.collision_m:
                    out.append(Alarm("warn", "collision", a, f"{a}-{b} {d:.2f} m apart"))
        return out

    def min_margin_m(self) -> float | None:
        """Smallest margin over every reported link, m (None when none is reported)."""
        lows = [min(link.margins_m) for _, link in self.links() if link.sector >= 0]
        return min(lows) if lows else None

    def snapshot(self, now_s: float) -> dict[str, Any]:
        """A JSON-ready dict: swarm, agents (one dict each), links (with margins), alarms,
        min_margin_m and links_inside/links_total."""
        agents = []
        for agent in self.agent_ids:
            view = self._agents[agent]
            status, state, cmd = view.status, view.state, view.cmd
            agents.append(
                {
                    "agent": agent,
                    "expected": view.expected,
                    "alive": view.alive,
                    "processes": dict(view.processes),
                    "mode": status.mode if status else None,
                    "hold_reason": status.hold_reason if status else None,
                    "loop_hz": status.loop_hz if status else None,
                    "armed": state.armed if state else None,
                    "vehicle_mode": state.mode if state else None,
                    "watchdog": state.watchdog if state else None,
                    "pos_m": list(p) if (p := self.position_m(agent)) else None,
                    "vel_mps": list(view.pose.vel_mps) if view.pose else None,
                    "cmd_mps": list(cmd.vel_mps) if cmd else None,
                    "cmd_mode": cmd.mode if cmd else None,
                    "rates_hz": {k: self._rate(view, k, now_s) for k in TRACKED_KINDS},
                    "ages_s": {k: self._age(view, k, now_s) for k in TRACKED_KINDS},
                    "invalid": view.invalid,
                }
            )
        links = []
        for agent, link in self.links():
            reported = link.sector >= 0
            links.append(
                {
                    "source": agent,
                    "target": link.target,
                    "reported": reported,
                    "sector": link.sector if reported else None,
                    "margins_m": list(link.margins_m) if reported else None,
                    "min_margin_m": min(link.margins_m) if reported else None,
                    "inside_sector": link.inside_sector if reported else None,
                    "inside_approx": link.inside_approx if reported else None,
                    "in_collision": link.in_collision if reported else None,
                    "energy": link.energy if reported else None,
                }
            )
        return {
            "swarm": self.swarm,
            "agents": agents,
            "links": links,
            "links_inside": sum(1 for lk in links if lk["inside_sector"]),
            "links_total": len(links),
            "min_margin_m": self.min_margin_m(),
            "alarms": [a.as_dict() for a in self.alarms(now_s)],
            "ground": dict(self.ground),
            "invalid_by_key": dict(self.invalid_by_key),
            "messages": self.n_messages,
        }


def _missing_link(target: str) -> LinkStatus:
    # A placeholder row for an expected link nobody reported (sector -1 marks "unknown");
    # built without encode(), it never goes on the wire.
    return LinkStatus(
        target=target, sector=-1, margins_m=(0.0, 0.0, 0.0, 0.0), inside_sector=False,
        inside_approx=False, in_collision=False, energy=0.0,
    )


class KeyCommands:
    """Operator keys -> Control actions, with a y/n confirmation for emergency stop.

    :meth:`press` returns the action to publish (or None) and keeps :attr:`prompt`, the
    question to show while a confirmation is pending. Pure.
    """

    def __init__(self) -> None:
        self.pending: str | None = None
        self.prompt = ""
        self.note = ""  # what the last key did, for the footer
        self.quit = False

    def press(self, key: str) -> str | None:
        if self.pending is not None:
            action, self.pending, self.prompt = self.pending, None, ""
            if key in ("y", "Y"):
                return action
            self.note = "emergency stop cancelled"
            return None
        if key in ("q", "Q", "\x03"):
            self.quit = True
            return None
        action = KEY_ACTIONS.get(key.lower())
        if action == "emergency_stop":
            self.pending = action
            self.prompt = "EMERGENCY STOP all agents? y/n"
            return None
        return action


# --------------------------------------------------------------------------- rendering

_BAR_CHARS: Final[str] = " ▏▎▍▌▋▊▉█"


def margin_bar(margin_m: float, full_m: float, width: int = 5) -> str:
    """A ``width``-cell bar, full at ``margin_m >= full_m``, empty at or below zero."""
    frac = 0.0 if full_m <= 0 else min(1.0, max(0.0, margin_m / full_m))
    eighths = round(frac * width * 8)
    full, part = divmod(eighths, 8)
    text = "█" * full + (_BAR_CHARS[part] if part and full < width else "")
    return text.ljust(width)


def _fmt_vec(v: Sequence[float] | None, digits: int = 1) -> str:
    if v is None:
        return "-"
    return ",".join(f"{x:+.{digits}f}" for x in v[:2])


def _fmt_age(age: float | None) -> str:
    if age is None:
        return "-"
    return f"{age * 1e3:.0f}" if age < 10 else ">10s"


def render(
    model: MonitorModel,
    now_s: float,
    *,
    width: int = 100,
    height: int = 30,
    prompt: str = "",
    footer: str = "",
    bar_full_m: float = 2.0,
) -> Any:
    """A rich renderable of the model that fits ``width`` x ``height`` cells.

    Rows that do not fit (many agents, many alarms) are summarised as ``... +k more``.
    """
    from rich.console import Group
    from rich.text import Text

    snap = model.snapshot(now_s)
    agents, links, alarms = snap["agents"], snap["links"], snap["alarms"]
    # Height budget: header 1, two table headers 2, alarms title 1, footer 2 lines.
    fixed = 1 + 1 + 1 + 1 + 2
    room = max(3, height - fixed)
    n_alarm_rows = min(len(alarms), max(1, room // 4))
    room -= n_alarm_rows
    n_link_rows = min(len(links), max(1, room // 2))
    n_agent_rows = min(len(agents), max(1, room - n_link_rows))
    n_link_rows = min(len(links), max(1, room - n_agent_rows))

    keys_line = Text(no_wrap=True, overflow="ellipsis")
    if prompt:
        keys_line.append(prompt, style="bold reverse red")
    else:
        keys_line.append("keys: h hold  r resume  s start  l land  e e-stop  q quit", style="dim")
    foot = Text(footer, no_wrap=True, overflow="ellipsis", style="cyan")
    return Group(_header(model, snap), _agent_table(agents, n_agent_rows),
                 _link_table(links, n_link_rows, near_m=model.near_m, bar_full_m=bar_full_m),
                 *_alarm_lines(alarms, n_alarm_rows), keys_line, foot)


def _header(model: MonitorModel, snap: dict[str, Any]) -> Any:
    """The top line: swarm, agents alive, links inside, the lowest margin, messages."""
    from rich.text import Text

    agents, low = snap["agents"], snap["min_margin_m"]
    header = Text(no_wrap=True, overflow="ellipsis")
    header.append(f"swarm {model.swarm}", style="bold")
    alive = sum(1 for a in agents if a["alive"])
    header.append(f"  agents {len(agents)} ({alive} alive)")
    header.append(f"  links {snap['links_inside']}/{snap['links_total']} inside")
    header.append("  min margin ")
    header.append("-" if low is None else f"{low:.2f} m", style=_margin_style(low, model.near_m))
    header.append(f"  msgs {snap['messages']}")
    return header


def _agent_table(agents: list[dict[str, Any]], n_rows: int) -> Any:
    """One row per agent (at most ``n_rows``): mode, armed, position, command, rates, ages."""
    from rich.table import Table
    from rich.text import Text

    at = Table(box=None, pad_edge=False, expand=False, padding=(0, 1), header_style="bold")
    for name, w in (
        ("agent", 8), ("mode", 6), ("arm", 3), ("pos m", 12), ("cmd m/s", 11), ("Hz pose/cmd", 11),
        ("age ms p/s/st", 13), ("reason", 22),
    ):
        at.add_column(name, width=w, no_wrap=True, overflow="ellipsis")
    for a in _clip(agents, n_rows, at, 8):
        ages, rates = a["ages_s"], a["rates_hz"]
        mode = a["mode"] or "-"
        mode_style = {"track": "green", "hold": "yellow", "estop": "bold red"}.get(mode, "")
        arm = "-" if a["armed"] is None else ("yes" if a["armed"] else "no")
        name_style = "red" if a["alive"] is False else ""
        at.add_row(
            Text(a["agent"], style=name_style),
            Text(mode, style=mode_style),
            arm,
            _fmt_vec(a["pos_m"]),
            _fmt_vec(a["cmd_mps"], 2),
            f"{rates['pose']:.0f}/{rates['cmd']:.0f}",
            f"{_fmt_age(ages['pose'])}/{_fmt_age(ages['status'])}/{_fmt_age(ages['state'])}",
            a["hold_reason"] or (a["vehicle_mode"] or ""),
        )
    return at


def _link_table(links: list[dict[str, Any]], n_rows: int, *, near_m: float,
                bar_full_m: float) -> Any:
    """One row per link (at most ``n_rows``): sector, the four margins as bars, inside."""
    from rich.table import Table
    from rich.text import Text

    lt = Table(box=None, pad_edge=False, expand=False, padding=(0, 1), header_style="bold")
    for name, w in (("link", 14), ("sec", 3), ("q1", 5), ("q2", 5), ("q3", 5), ("q4", 5),
                    ("min m", 6), ("in", 3), ("energy", 8)):
        lt.add_column(name, width=w, no_wrap=True, overflow="ellipsis")
    for lk in _clip(links, n_rows, lt, 9):
        name = f"{lk['source']}>{lk['target']}"
        if not lk["reported"]:
            lt.add_row(name, "-", "", "", "", "", "-", Text("?", style="yellow"), "not reported")
            continue
        bars = [
            Text(margin_bar(m, bar_full_m), style=_margin_style(m, near_m))
            for m in lk["margins_m"]
        ]
        lt.add_row(
            name, str(lk["sector"]), *bars,
            Text(f"{lk['min_margin_m']:.2f}",
                 style=_margin_style(lk["min_margin_m"], near_m)),
            Text("yes", style="green") if lk["inside_sector"] else Text("NO", style="bold red"),
            f"{lk['energy']:.3g}",
        )
    return lt


def _alarm_lines(alarms: list[dict[str, Any]], n_rows: int) -> list[Any]:
    """The alarms' title and at most ``n_rows`` alarms (the rest counted)."""
    from rich.text import Text

    lines: list[Any] = [Text(f"alarms ({len(alarms)})", style="bold")]
    shown = alarms if len(alarms) <= n_rows else alarms[: max(0, n_rows - 1)]
    for al in shown:
        style = "bold red" if al["level"] == "crit" else "yellow"
        lines.append(Text(f" {al['level']:4} {al['text']}", style=style, no_wrap=True,
                          overflow="ellipsis"))
    if len(shown) < len(alarms):
        lines.append(Text(f" ... +{len(alarms) - len(shown)} more", style="dim"))
    if not alarms:
        lines.append(Text(" none", style="green"))
    return lines


def _clip(rows: list[dict[str, Any]], n: int, table: Any, ncols: int) -> Iterator[dict[str, Any]]:
    """Yield at most ``n`` rows; if some are left out, the last slot says how many."""
    if len(rows) <= n:
        yield from rows
        return
    yield from rows[: max(0, n - 1)]
    more = len(rows) - max(0, n - 1)
    table.add_row(f"+{more} more", *([""] * (ncols - 1)))


def _margin_style(margin_m: float | None, near_m: float) -> str:
    if margin_m is None:
        return "dim"
    if margin_m <= 0:
        return "bold red"
    if margin_m < near_m:
        return "yellow"
    return "green"


# --------------------------------------------------------------------------- the process


def _build_parser() -> argparse.ArgumentParser:
    from swarm import bus

    parser = argparse.ArgumentParser(
        prog="swarm monitor",
        description="Live view of a swarm from the bus (works the same on a replay).",
    )
    parser.add_argument("--swarm", help="swarm id (default: the scenario's, else 'paper')")
    parser.add_argument(
        "--scenario",
        help="scenario name or TOML path: gives the expected agents, links and thresholds",
    )
    parser.add_argument("--once", action="store_true", help="collect for --wait s, print, exit")
    parser.add_argument("--json", action="store_true", help="with --once: print JSON")
    parser.add_argument("--wait", type=float, default=2.0, help="collection time for --once, s")
    parser.add_argument("--near", type=float, default=0.5, help="near-boundary margin, m")
    parser.add_argument("--refresh", type=float, default=4.0, help="screen refreshes per second")
    parser.add_argument("--no-keys", action="store_true", help="read no keyboard input")
    from logs.foxglove_live import add_foxglove_arguments

    add_foxglove_arguments(parser, control=True)
    bus.add_bus_arguments(parser)
    return parser


def model_from_args(ns: argparse.Namespace) -> MonitorModel:
    """Build the model from parsed arguments (loads the scenario when one is given)."""
    if ns.scenario:
        from swarm.config import load_scenario

        sc = load_scenario(ns.scenario)
        ids = sc.ids
        return MonitorModel(
            swarm=ns.swarm or sc.swarm,
            expected_agents=ids,
            expected_links=[(ids[i], ids[j]) for i, j in sc.edges],
            stale_s=sc.safety.stale_s,
            near_m=ns.near,
            collision_m=sc.collision.r_c_m,
            hard_m=sc.collision.r_h_m,
        )
    return MonitorModel(swarm=ns.swarm or "paper", near_m=ns.near)


class _Feed:
    """Bus callbacks -> one queue, drained by the main thread (zenoh calls back on its own
    threads; the model lives in one thread)."""

    def __init__(self) -> None:
        self.q: queue.SimpleQueue[tuple[str, str, Any, float]] = queue.SimpleQueue()

    def on_sample(self, key: str, payload: Any) -> None:
        self.q.put(("sample", key, bytes(payload), time.monotonic()))

    def on_alive(self, key: str, alive: bool) -> None:
        self.q.put(("alive", key, alive, time.monotonic()))

    def drain(self, model: MonitorModel, timeout_s: float = 0.0) -> int:
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            try:
                if remaining > 0 and n == 0:
                    item = self.q.get(timeout=remaining)
                else:
                    item = self.q.get_nowait()
            except queue.Empty:
                return n
            what, key, value, t = item
            if what == "sample":
                model.on_payload(key, value, t)
            else:
                model.on_alive(key, bool(value))
            n += 1


def _alive_glob(swarm: str) -> str:
    # Both the agents' "<agent>/alive" and the processes' "<name>/alive/<role>".
    return keys.all_alive_glob(swarm)


@contextlib.contextmanager
def _cbreak() -> Iterator[bool]:
    """Put stdin in cbreak mode while the view runs (no echo, keys one at a time)."""
    if not sys.stdin.isatty():
        yield False
        return
    import termios
    import tty

    fd = sys.stdin.fileno()
    saved = termios.tcgetattr(fd)
    try:
        tty.setcbreak(fd)
        yield True
    finally:
        termios.tcsetattr(fd, termios.TCSADRAIN, saved)


def _read_key(timeout_s: float) -> str | None:
    ready, _, _ = select.select([sys.stdin], [], [], max(0.0, timeout_s))
    if not ready:
        return None
    data = os.read(sys.stdin.fileno(), 1)
    return data.decode(errors="replace") if data else None


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm monitor``; returns the exit code (0, or 2 for bad arguments)."""
    from swarm import bus as busmod

    parser = _build_parser()
    ns = parser.parse_args(argv)
    if ns.wait <= 0 or ns.refresh <= 0:
        parser.error("--wait and --refresh must be positive")
    try:
        model = model_from_args(ns)
        from logs import foxglove_live

        endpoint = foxglove_live.check_foxglove_arguments(ns)
    except ValueError as err:
        parser.error(str(err))
    opts = busmod.options_from_args(ns)
    feed = _Feed()
    stop = threading.Event()
    live = None
    try:
        with busmod.Bus.open(opts) as bus, contextlib.ExitStack() as served:
            bus.subscribe_raw(keys.swarm_glob(model.swarm), feed.on_sample)
            bus.subscribe_liveliness(_alive_glob(model.swarm), feed.on_alive)
            footer = ""
            if endpoint is not None:
                live, footer = _serve_foxglove(ns, model.swarm, endpoint, bus, served)
            if endpoint is not None and not ns.once and not sys.stdout.isatty():
                return _run_headless(model, feed, stop)
            if ns.once:
                deadline = time.monotonic() + ns.wait
                while time.monotonic() < deadline:
                    feed.drain(model, timeout_s=deadline - time.monotonic())
                snap = model.snapshot(time.monotonic())
                if ns.json:
                    print(json.dumps(snap), flush=True)
                else:
                    from rich.console import Console

                    Console().print(render(model, time.monotonic()))
                return 0
            token_key = _process_alive_key(model.swarm)
            token = bus.liveliness_token(token_key) if token_key else None
            ctl = bus.publisher(keys.ctl_key(model.swarm), reliable=True)
            try:
                _run_live(ns, model, feed, ctl, stop, footer=footer)
            except KeyboardInterrupt:
                pass
            finally:
                if token is not None:
                    with contextlib.suppress(Exception):
                        token.undeclare()
    finally:
        if live is not None:
            # a client that stopped reading would hold the exit for ~50 s
            foxglove_live.exit_process(0, live)
    return 0


def _process_alive_key(swarm: str) -> str | None:
    return keys.process_alive_key(swarm, "_ground", "monitor")


def _serve_foxglove(ns: argparse.Namespace, swarm: str, endpoint: tuple[str, int], bus: Any,
                    served: contextlib.ExitStack) -> tuple[Any, str]:
    """Start the Foxglove server on the monitor's bus (its feed stops with ``served``, the
    caller closes the server after the bus); the server and its line."""
    from logs import foxglove_live

    scenario = None
    if ns.scenario:
        from swarm.config import load_scenario

        scenario = load_scenario(ns.scenario)
    live, fox_feed = foxglove_live.open_live(bus, swarm=swarm, scenario=scenario,
                                             endpoint=endpoint, allow_control=ns.allow_control,
                                             backlog=ns.foxglove_backlog)
    served.callback(fox_feed.close)
    line = foxglove_live.ready_line(live, f"swarm {swarm}")
    if not sys.stdout.isatty():
        print(line, flush=True)
    return live, line


def _run_headless(model: MonitorModel, feed: _Feed, stop: threading.Event) -> int:
    """No terminal but a Foxglove view: keep the model fed until SIGINT/SIGTERM."""

    restore = catch_stop_signals(stop)
    try:
        while not stop.is_set():
            feed.drain(model, timeout_s=0.2)
    finally:
        restore()
    return 0


def _run_live(ns: argparse.Namespace, model: MonitorModel, feed: _Feed, ctl: Any,
              stop: threading.Event, *, footer: str = "") -> None:
    from rich.console import Console
    from rich.live import Live

    console = Console()
    commands = KeyCommands()
    seq = 0
    period_s = 1.0 / ns.refresh

    def view() -> Any:
        # The real terminal size, each frame: rich would believe a stale COLUMNS/LINES
        # from the environment (inherited by tmux, pytest) over the terminal.
        with contextlib.suppress(OSError):
            console.size = os.get_terminal_size(sys.stdout.fileno())
        size = console.size
        return render(model, time.monotonic(), width=size.width, height=size.height,
                      prompt=commands.prompt, footer=footer)

    live = Live(view(), console=console, screen=True, auto_refresh=False)
    with _cbreak() as keys_on, live:
        use_keys = keys_on and not ns.no_keys
        while not stop.is_set() and not commands.quit:
            next_frame = time.monotonic() + period_s
            while time.monotonic() < next_frame:
                if use_keys:
                    feed.drain(model)
                    key = _read_key(min(0.05, next_frame - time.monotonic()))
                    if key is None:
                        continue
                    action = commands.press(key)
                    if action is not None:
                        ctl.put(Control(issuer=ISSUER, t_ns=time.time_ns(), seq=seq,
                                        action=action, target="*"))
                        seq += 1
                        commands.note = f"sent {action} to all at {time.strftime('%H:%M:%S')}"
                    footer = commands.note
                    live.update(view(), refresh=True)
                else:
                    feed.drain(model, timeout_s=next_frame - time.monotonic())
            feed.drain(model)
            live.update(view(), refresh=True)


if __name__ == "__main__":
    raise SystemExit(main())
