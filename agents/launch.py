"""``swarm up``: a whole swarm on this machine, flown, recorded and reported.

Processes (each in its own process group, its log in ``<out>/logs/<name>.log``):

- the simulated vehicles (``swarm vehicles``, one process; skipped with ``--mavlink``),
  or with ``--autopilot arducopter-sitl`` one ArduCopter SITL per UAV (the real firmware,
  ``bridges/sitl.py``: its own instance number, home at the UAV's start, directory
  ``<out>/sitl/<agent>/`` for its eeprom.bin and dataflash logs (its console in
  ``<out>/logs/sitl-<agent>.log``), the scenario's mean wind as SIM_WIND_* parameters), its gusts
  (``swarm sitl-wind``, one process, when the scenario has any) and, with
  ``--position-source uwb``, their simulated UWB tags (``swarm sitl-tags``, one process),
- one MAVLink bridge per UAV (``swarm bridge mavlink --arm --takeoff ALT``),
- one agent per UAV (``swarm agent``),
- the recorder (``swarm record``; skipped with ``--no-record``),
- with ``--router`` (the default from 8 UAVs on, unless ``--mesh``) a zenoh router
  (``swarm router``) that every process connects to as a client.

Bus topology: zenoh peers on 127.0.0.1 with multicast scouting off. Without a router the
launcher's own session listens on one free port and every child ``--connect``s to it;
zenoh's gossip then introduces the peers to each other. With a router (from 8 UAVs on)
the children are zenoh clients of it instead. The launcher's session also
watches liveliness, ``state`` and ``status`` and sends ``start``/``land`` on ``ctl``.

Sequence: start the SITL instances (if any) and wait until each listens; start the
recorder, the vehicles, the agents and the bridges; wait until each is
alive (its liveliness token or 'ready' line; bounded, else an error naming it with its log
tail); wait until every vehicle is armed and airborne; send ``start``; run the scenario
duration (simulated seconds; wall time = duration / speed) with a progress bar; send
``land``; wait until all have landed; stop everything (SIGINT, SIGKILL after a timeout),
recorder last; run the report on the MCAP and print the verdict. Ctrl-C at any moment
lands, stops cleanly and still leaves a valid MCAP; a second Ctrl-C skips the landing wait.

Exit code: 0 all links held and every process behaved; 1 a link broke or a process failed;
2 bad arguments; 130 interrupted.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import math
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

from agents._procs import Child, ChildError, stop_all, swarm_argv
from agents.monitor import MonitorModel
from swarm.errors import SwarmError

__all__ = ["LaunchError", "UpConfig", "main", "run_up"]

#: Name the launcher signs its Control messages with.
ISSUER: Final[str] = "launcher"
#: A vehicle counts as airborne above this fraction of the take-off altitude.
AIRBORNE_FRAC: Final[float] = 0.8
#: A vehicle counts as landed below this height (when it has not disarmed yet), m.
LANDED_M: Final[float] = 0.3
#: how often a start/land Control is repeated until its effect shows (status, state)
CONTROL_RESEND_S: Final[float] = 1.0
#: The MAVLink bridge's defaults (its --cmd-timeout, --failsafe-timeout, --rate), scaled
#: by --speed because the bridge measures them on the wall clock.
BRIDGE_CMD_TIMEOUT_S: Final[float] = 0.5
BRIDGE_FAILSAFE_TIMEOUT_S: Final[float] = 2.0
BRIDGE_RATE_HZ: Final[float] = 50.0  # as fast as the agents' commands (the UWB rate)
#: From ROUTER_MIN_UAVS on, the setpoint rate at speed 1 (the issue's floor): every
#: setpoint is a datagram the vehicles process parses in Python.
BRIDGE_RATE_LARGE_HZ: Final[float] = 10.0
#: The bridges' VehicleState rate (their --state-hz), and from ROUTER_MIN_UAVS on with
#: UWB positions: every agent's collision gate takes every state, so with 16 UAVs the
#: states were a third of all deliveries. 5 Hz still keeps a state younger than the
#: gate's 0.3 s limit. Scaled by --speed like the other rates, up to BRIDGE_STATE_MAX_HZ.
#: The bridges then also ask their autopilots for the position and attitude telemetry at
#: that rate (--telemetry-hz), not 10 Hz: 240 fewer datagrams/s at 16 UAVs to pack in
#: the simulated vehicles and to parse in the bridges.
BRIDGE_STATE_HZ: Final[float] = 10.0
BRIDGE_STATE_LARGE_HZ: Final[float] = 5.0
BRIDGE_STATE_MAX_HZ: Final[float] = 50.0
#: wall-clock cap on the scaled setpoint rate: at --speed 4 a 50 Hz cap is 12.5 Hz of
#: simulated time, and that hold-last-setpoint lag broke paper-noisy's links
BRIDGE_RATE_MAX_HZ: Final[float] = 200.0
#: The simulated vehicles' physics tick at speed 1 (their --tick-hz), Hz of wall time:
#: scaled by --speed so that a tick stays 10 ms of simulated time (at --speed 4 a 100 Hz
#: wall tick was 40 ms simulated, which also capped the 50 Hz UWB stream at 25 Hz and
#: broke paper-noisy's links), up to VEHICLE_TICK_MAX_HZ.
VEHICLE_TICK_HZ: Final[float] = 100.0
VEHICLE_TICK_MAX_HZ: Final[float] = 500.0
#: From this many UAVs on, ``swarm up`` puts a router in the middle by default (a star of
#: zenoh clients instead of a mesh of peers; see ``Launch._bus_args``).
ROUTER_MIN_UAVS: Final[int] = 8
#: How long children get to exit after SIGINT before SIGKILL, s.
STOP_TIMEOUT_S: Final[float] = 8.0
RECORDER_STOP_TIMEOUT_S: Final[float] = 30.0
#: Vehicle back-ends of ``--autopilot``: ``sim`` (``swarm vehicles``) and the real
#: ArduCopter firmware in SITL (room is left for PX4's SIH).
AUTOPILOTS: Final[tuple[str, ...]] = ("sim", "arducopter-sitl")
#: Bounds for SITL: until an instance listens on SERIAL0 (it starts in well under a
#: second; allow for a loaded machine), and from the bridges being up to all airborne
#: (ArduCopter's EKF needs ~45 s after boot before GUIDED and arming are allowed).
SITL_LISTEN_TIMEOUT_S: Final[float] = 30.0
SITL_TAKEOFF_TIMEOUT_S: Final[float] = 180.0
MCAP_MAGIC: Final[bytes] = b"\x89MCAP0\r\n"


def vehicle_tick_hz(speed: float) -> float:
    """The simulated vehicles' --tick-hz for ``--speed``: 10 ms of simulated time per tick."""
    return min(VEHICLE_TICK_MAX_HZ, VEHICLE_TICK_HZ * speed)


class LaunchError(SwarmError, RuntimeError):
    """The swarm could not be brought up or flown; the message says which process/step."""


@dataclass(frozen=True)
class UpConfig:
    """What ``swarm up`` runs (validated by :func:`config_from_args`).

    duration_s: scenario time to fly after ``start``, simulated s (None: the scenario's).
    speed: simulated time / wall time. mavlink: agent id -> MAVLink URL of an external
    vehicle (all UAVs or none). position_source: ``uwb`` or ``mavlink`` (None: ``uwb`` in
    simulation, ``mavlink`` for external vehicles and SITL). autopilot: one of
    :data:`AUTOPILOTS`; for ``arducopter-sitl`` the resolved binary, the defaults file
    (None: SITL's own) and the home heading of every UAV (compass deg; None: each UAV's
    scenario yaw).
    """

    scenario: str = "paper"
    duration_s: float | None = None
    speed: float = 1.0
    out_dir: Path | None = None
    record: bool = True
    router: bool = False
    mesh: bool = False
    mavlink: dict[str, str] = field(default_factory=dict)
    position_source: str | None = None
    autopilot: str = "sim"
    sitl_binary: Path | None = None
    sitl_defaults: Path | None = None
    sitl_heading_deg: float | None = None
    secure: bool = False
    json: bool = False
    start_timeout_s: float | None = None
    takeoff_timeout_s: float | None = None
    land_timeout_s: float | None = None
    #: bound on waiting after take-off for every agent's yaw and targets (start gate), s
    start_gate_timeout_s: float = 60.0
    foxglove: str | None = None  # [HOST:]PORT of a live Foxglove server (swarm foxglove serve)
    allow_control: bool = False
    foxglove_backlog: int = 1024


# ------------------------------------------------------------------------------ helpers


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def free_udp_base(n: int, *, spacing: int = 10, tries: int = 200) -> int:
    """A base port P such that UDP P + spacing*k (k < n) are all free on 127.0.0.1 now."""
    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000 - spacing * n)
        socks: list[socket.socket] = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + spacing * k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise LaunchError(f"no free block of {n} UDP ports (spacing {spacing}) on 127.0.0.1")


def _parse_mavlink(items: Sequence[str], ids: Sequence[str]) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in items:
        agent, sep, url = item.partition("=")
        if not sep or not agent or not url:
            raise ValueError(
                f"--mavlink {item!r}: expected ID=URL, e.g. uav1=udpout:127.0.0.1:14550")
        if agent not in ids:
            raise ValueError(f"--mavlink {item!r}: no agent {agent!r} in the scenario "
                             f"(agents: {', '.join(ids)})")
        if agent in out:
            raise ValueError(f"--mavlink: agent {agent!r} given twice")
        out[agent] = url
    if out and set(out) != set(ids):
        missing = [a for a in ids if a not in out]
        raise ValueError("--mavlink must name every UAV to fly external vehicles "
                         f"(missing: {', '.join(missing)})")
    return out


def _fmt_m(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} m"


@dataclass
class _Proc:
    """A child plus how to tell that it is up."""

    child: Child
    group: str  # "router" | "recorder" | "vehicles" | "sitl" | "agent" | "bridge"
    token: str | None = None  # liveliness key it declares, if any
    ready: Callable[[str], bool] | None = None  # 'ready' log-line predicate, if any


@dataclass
class RunStats:
    """What the launcher saw while flying (used when there is no recording)."""

    started_mono_s: float | None = None
    links_seen: set[tuple[str, str]] = field(default_factory=set)
    broken: dict[tuple[str, str], float] = field(default_factory=dict)  # link -> first t_s
    min_margin_m: float | None = None
    status_msgs: int = 0


# ------------------------------------------------------------------------------ the run


class Launch:
    """One ``swarm up`` run; :meth:`run` returns the exit code."""

    def __init__(self, cfg: UpConfig, *, out: Any = None, err: Any = None) -> None:
        from rich.console import Console

        from swarm.config import load_scenario

        self.cfg = cfg
        self.scenario = load_scenario(cfg.scenario)
        self.ids = self.scenario.ids
        self.swarm = self.scenario.swarm
        self.duration_s = float(cfg.duration_s if cfg.duration_s is not None
                                else self.scenario.duration_s)
        self.external = bool(cfg.mavlink)
        self.sitl = cfg.autopilot == "arducopter-sitl"
        self.position_source = cfg.position_source or (
            "mavlink" if self.external or self.sitl else "uwb")
        self.sitl_lease: Any = None  # bridges.sitl.InstanceLease while SITL runs
        self.sitl_specs: list[Any] = []
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        self.out_dir = Path(cfg.out_dir) if cfg.out_dir is not None else Path("runs") / stamp
        self.logs_dir = self.out_dir / "logs"
        self.mcap_path = self.out_dir / "run.mcap"
        self.report_dir = self.out_dir / "report"
        # Human output goes to stderr when stdout must end with the JSON verdict.
        self.console = Console(file=err if cfg.json else out, stderr=cfg.json and err is None,
                               soft_wrap=True)
        self.stdout = out if out is not None else sys.stdout
        self.procs: list[_Proc] = []
        self.interrupts = 0
        self.interrupted = threading.Event()
        self.events: queue.SimpleQueue[tuple[str, str, Any, float]] = queue.SimpleQueue()
        self.alive: set[str] = set()
        self.model = MonitorModel(
            swarm=self.swarm, expected_agents=self.ids,
            expected_links=[(self.ids[i], self.ids[j]) for i, j in self.scenario.edges],
            stale_s=self.scenario.safety.stale_s, collision_m=self.scenario.collision.r_c_m,
            hard_m=self.scenario.collision.r_h_m,
        )
        self.stats = RunStats()
        self.dead_in_flight: set[str] = set()  # bridges and agents that exited in flight
        self.flying = False  # between 'start' and 'land': link breaks count
        self.failures: list[str] = []
        self.bus: Any = None
        self.ctl: Any = None
        self.seq = 0
        self.keys_dir = self.out_dir / "keys"
        self._raise_on_signal = False  # True while a Ctrl-C should break the current wait

    # ---- bus side ------------------------------------------------------------------
    def _on_sample(self, key: str, payload: bytes) -> None:
        self.events.put(("sample", key, payload, time.monotonic()))

    def _on_alive(self, key: str, alive: bool) -> None:
        self.events.put(("alive", key, alive, time.monotonic()))

    def pump(self, timeout_s: float = 0.0) -> None:
        """Apply queued bus events (waiting up to ``timeout_s`` for the first one)."""
        from swarm.messages import AgentStatus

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
                view = self.model._agents.get(key.split("/")[2])
                status = view.status if view is not None else None
                if isinstance(status, AgentStatus):
                    self._account(status, t)

    def _account(self, status: Any, t_mono: float) -> None:
        self.stats.status_msgs += 1
        start = self.stats.started_mono_s or t_mono
        for link in status.links:
            name = (status.agent, link.target)
            self.stats.links_seen.add(name)
            low = min(link.margins_m)
            if self.stats.min_margin_m is None or low < self.stats.min_margin_m:
                self.stats.min_margin_m = low
            if not link.inside_sector and name not in self.stats.broken:
                self.stats.broken[name] = (t_mono - start) * self.cfg.speed

    def send(self, action: str, *, repeat: bool = False) -> None:
        from swarm.messages import Control

        if self.ctl is None:
            return
        self.ctl.put(Control(issuer=ISSUER, t_ns=time.time_ns(), seq=self.seq, action=action,
                             target="*"))
        self.seq += 1
        if not repeat:
            self.say(f"sent [bold]{action}[/] to all")

    def say(self, text: str) -> None:
        self.console.print(f"[dim]{time.strftime('%H:%M:%S')}[/] {text}")

    # ---- processes -----------------------------------------------------------------
    def _bus_args(self, endpoint: str, role: str) -> list[str]:
        args = ["--connect", endpoint, "--no-multicast"]
        if self.cfg.router and not self.cfg.secure:
            # A star: each child is a client of the router, which fans the samples out.
            # As peers they would also mesh with each other (34 processes at 16 UAVs:
            # every put written once per subscribing process, by Python). Measured at 16
            # UAVs, 30 s: agent CPU 7 % -> 5 % each, command latency p99 2.1 s -> 81 ms.
            # (--secure keeps its per-role peer configurations.)
            args += ["--mode", "client"]
        if self.cfg.secure:
            from swarm import security

            args += ["--zenoh-config", str(security.role_config_path(self.keys_dir, role))]
        return args

    def _add(self, name: str, group: str, argv: list[str], *, token: str | None = None,
             ready: Callable[[str], bool] | None = None, cwd: Path | None = None) -> _Proc:
        proc = _Proc(Child(name, argv, self.logs_dir / f"{name}.log", cwd=cwd), group, token,
                     ready)
        self.procs.append(proc)
        return proc

    def plan(self, endpoint: str) -> None:
        """Build the process list (not started yet)."""
        from swarm import keys

        sc = self.cfg.scenario
        speed = ["--speed", repr(self.cfg.speed)] if self.cfg.speed != 1.0 else []
        if self.cfg.record:
            self._add("recorder", "recorder",
                      swarm_argv("record", "--out", str(self.mcap_path), "--swarm", self.swarm,
                                 "--scenario", sc, *self._bus_args(endpoint, "ground")),
                      # its token is swarm/<s>/_recorder/alive, not the API's
                      # process_alive_key form: wait on its 'ready' line only
                      token=None, ready=_ready_word)
        if self.cfg.foxglove is not None:
            from logs.foxglove_live import parse_endpoint

            self._add("foxglove", "foxglove",
                      swarm_argv("foxglove", "serve", "--foxglove", self.cfg.foxglove,
                                 "--swarm", self.swarm, "--scenario", sc,
                                 "--foxglove-backlog", str(self.cfg.foxglove_backlog),
                                 *(["--allow-control"] if self.cfg.allow_control else []),
                                 *self._bus_args(endpoint, "ground")),
                      token=None, ready=_ready_word)
            host, port = parse_endpoint(self.cfg.foxglove)
            self.say(f"Foxglove: open ws://{host}:{port}"
                     f"{' (controls allowed)' if self.cfg.allow_control else ''}")
        urls = dict(self.cfg.mavlink)
        if self.sitl:
            urls = self._plan_sitl(endpoint)
        elif not self.external:
            base = free_udp_base(len(self.ids))
            self._add("vehicles", "vehicles",
                      swarm_argv("vehicles", "--scenario", sc, "--base-port", str(base),
                                 *speed, "--tick-hz", repr(vehicle_tick_hz(self.cfg.speed)),
                                 *self._bus_args(endpoint, "sim")),
                      token=None, ready=lambda line: line.startswith('{"vehicles"'))
            urls = {a: f"udpout:127.0.0.1:{base + 10 * k}" for k, a in enumerate(self.ids)}
        # The agents and bridges have no --speed: their limits are wall-clock seconds, so
        # scale them to keep their meaning in simulated time (x speed faster data).
        x = self.cfg.speed
        agent_speed = ["--stale", repr(self.scenario.safety.stale_s / x)] if x != 1.0 else []
        rate_hz = BRIDGE_RATE_LARGE_HZ if len(self.ids) >= ROUTER_MIN_UAVS else BRIDGE_RATE_HZ
        bridge_speed = [
            "--cmd-timeout", repr(BRIDGE_CMD_TIMEOUT_S / x),
            "--failsafe-timeout", repr(BRIDGE_FAILSAFE_TIMEOUT_S / x),
        ] if x != 1.0 else []
        bridge_speed += ["--rate", repr(min(BRIDGE_RATE_MAX_HZ, rate_hz * x))]
        large = len(self.ids) >= ROUTER_MIN_UAVS and self.position_source == "uwb"
        state_hz = BRIDGE_STATE_LARGE_HZ if large else BRIDGE_STATE_HZ
        bridge_speed += ["--state-hz", repr(min(BRIDGE_STATE_MAX_HZ, state_hz * x))]
        if self.position_source == "mavlink":
            # the agents step on the autopilot's positions: ask for them at the control
            # rate (a 10 Hz position, up to 100 ms old when stepped, was one of the lags
            # that broke links on ArduCopter SITL)
            bridge_speed += ["--telemetry-hz", repr(self.scenario.control_rate_hz)]
        elif large:  # telemetry no faster than the states made of it (simulated-time Hz)
            bridge_speed += ["--telemetry-hz", repr(state_hz)]
        for agent in self.ids:
            self._add(f"agent-{agent}", "agent",
                      swarm_argv("agent", "--id", agent, "--scenario", sc,
                                 "--position-source", self.position_source, *agent_speed,
                                 "--state-dir", str(self.out_dir / "state"),
                                 *self._bus_args(endpoint, agent)),
                      token=keys.alive_key(self.swarm, agent), ready=_ready_word)
        alt = self.scenario.altitude_m
        for agent in self.ids:
            self._add(f"bridge-{agent}", "bridge",
                      swarm_argv("bridge", "mavlink", "--id", agent, "--mavlink", urls[agent],
                                 "--arm", "--takeoff", repr(alt), "--scenario", sc,
                                 *bridge_speed, *self._bus_args(endpoint, agent)),
                      token=_bridge_key(self.swarm, agent))

    def _plan_sitl(self, endpoint: str) -> dict[str, str]:
        """One ArduCopter SITL per UAV, the gusts' driver if the scenario has gusts, the
        tags with UWB positions; returns the bridges' URLs.

        The instance numbers are leased (``bridges.sitl.lease_instances``) until
        :meth:`_stop_everything` gives them back."""
        from bridges import sitl

        assert self.cfg.sitl_binary is not None  # config_from_args resolved it
        self.sitl_lease = sitl.lease_instances(len(self.ids))
        self.sitl_specs = sitl.plan_instances(
            self.scenario, binary=Path(self.cfg.sitl_binary), defaults=self.cfg.sitl_defaults,
            instances=self.sitl_lease.instances, run_dir=self.out_dir,
            heading_deg=self.cfg.sitl_heading_deg)
        for spec in self.sitl_specs:
            spec.write_parm()
            self._add(f"sitl-{spec.agent}", "sitl", spec.argv(), ready=sitl.ready_line,
                      cwd=spec.workdir)
        instances = ["--scenario", self.cfg.scenario, "--instances",
                     ",".join(str(s.instance) for s in self.sitl_specs)]
        if sitl.has_gusts(self.scenario.wind):
            self._add("sitl-wind", "vehicles", swarm_argv("sitl-wind", *instances),
                      token=None, ready=_ready_word)
        if self.position_source == "uwb":
            self._add("sitl-tags", "vehicles",
                      swarm_argv("sitl-tags", *instances, *self._bus_args(endpoint, "sim")),
                      token=None, ready=_ready_word)
        return {spec.agent: spec.bridge_url for spec in self.sitl_specs}

    def start_all(self) -> None:
        # SITL first: each blocks on SERIAL0 until its bridge connects, so it must
        # listen before the bridges start (bounded; Ctrl-C breaks the wait)
        sitls = [p for p in self.procs if p.group == "sitl"]
        for proc in sitls:
            proc.child.start()
        deadline = time.monotonic() + SITL_LISTEN_TIMEOUT_S
        for proc in sitls:
            assert proc.ready is not None
            proc.child.wait_line(proc.ready, max(0.1, deadline - time.monotonic()),
                                 what="did not listen on its SERIAL0 port")
            if self.interrupted.is_set():
                raise KeyboardInterrupt
        for proc in self.procs:
            if proc.group in ("router", "sitl"):
                continue
            proc.child.start()

    def wait_up(self, timeout_s: float) -> None:
        """Wait until every process is alive (token and/or 'ready' line), bounded."""
        deadline = time.monotonic() + timeout_s
        pending = [p for p in self.procs if p.group != "router"]
        while pending:
            self.pump(0.05)
            if self.interrupted.is_set():
                raise KeyboardInterrupt
            still = []
            for p in pending:
                if not p.child.running():
                    raise p.child.failure("exited during start-up")
                ok = (p.token is None or p.token in self.alive) and (
                    p.ready is None or p.child.has_line(p.ready))
                if not ok:
                    still.append(p)
            pending = still
            if pending and time.monotonic() > deadline:
                p = pending[0]
                what = (f"declared no liveliness token {p.token}" if p.token and
                        p.token not in self.alive else "printed no 'ready' line")
                others = ", ".join(q.child.name for q in pending[1:])
                extra = f" (also not up: {others})" if others else ""
                raise p.child.failure(f"{what} within {timeout_s:.0f} s{extra}")

    def check_children(self) -> None:
        """Raise for a child that exited, except a bridge in flight (see below)."""
        for p in self.procs:
            if p.child.proc is None or p.child.running():
                continue
            if p.group in ("bridge", "agent") and self.flying:
                # The swarm stays safe in the air without it, so the flight is not cut
                # short: a dead bridge's autopilot stops by itself (GUID_TIMEOUT, PX4's
                # offboard loss) and its agent holds ("own bridge gone"); a dead agent's
                # bridge zeroes the velocity, then takes its failsafe action; either way
                # the agents sensing that UAV hold with it (an operator may restart it).
                name = p.child.name
                if name not in self.dead_in_flight:
                    self.dead_in_flight.add(name)
                    what = ("its agent holds, its autopilot holds position on its own timeout"
                            if p.group == "bridge" else
                            "its bridge holds, then lands it; the agents sensing it hold")
                    self.failures.append(f"{name} exited in flight (code "
                                         f"{p.child.proc.returncode}); {what}")
                    self.say(f"[bold red]{name} exited in flight[/]: the swarm holds")
                continue
            raise p.child.failure("exited unexpectedly")

    def _heights(self) -> dict[str, tuple[bool, float | None]]:
        out: dict[str, tuple[bool, float | None]] = {}
        for agent in self.ids:
            view = self.model._agents.get(agent)
            state = view.state if view is not None else None
            if state is None:
                continue
            z = state.local_pos_m[2] if state.local_pos_m is not None else None
            out[agent] = (state.armed, z)
        return out

    def wait_airborne(self, timeout_s: float) -> None:
        target = AIRBORNE_FRAC * self.scenario.altitude_m
        deadline = time.monotonic() + timeout_s
        while True:
            self.pump(0.05)
            if self.interrupted.is_set():
                raise KeyboardInterrupt
            self.check_children()
            heights = self._heights()
            up = [a for a, (armed, z) in heights.items() if armed and z is not None and z >= target]
            if len(up) == len(self.ids):
                return
            if time.monotonic() > deadline:
                missing = [a for a in self.ids if a not in up]
                detail = ", ".join(
                    f"{a} ({'no state' if a not in heights else _airborne_text(*heights[a])})"
                    for a in missing)
                bridge = next(p for p in self.procs if p.child.name == f"bridge-{missing[0]}")
                raise bridge.child.failure(
                    f"did not get {detail} airborne (>= {target:.1f} m) within {timeout_s:.0f} s")

    def _agent_modes(self) -> dict[str, str]:
        from swarm.messages import AgentStatus

        out: dict[str, str] = {}
        for agent in self.ids:
            view = self.model._agents.get(agent)
            if view is not None and isinstance(view.status, AgentStatus):
                out[agent] = view.status.mode
        return out

    def wait_landed(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        resend = time.monotonic() + CONTROL_RESEND_S
        while True:
            self.pump(0.05)
            heights = self._heights()
            flying = [a for a in self.ids if a in heights and heights[a][0]
                      and (heights[a][1] is None or heights[a][1] > LANDED_M)
                      and f"bridge-{a}" not in self.dead_in_flight]
            if not flying:
                for name in sorted(n for n in self.dead_in_flight if n.startswith("bridge-")):
                    self.say(f"[bold red]{name.removeprefix('bridge-')} was not landed[/]: its "
                             "bridge is gone; land it from the RC or a ground station")
                return True
            # a one-shot put can be lost on a fresh zenoh route: repeat until it shows
            if time.monotonic() >= resend:
                resend = time.monotonic() + CONTROL_RESEND_S
                self.send("land", repeat=True)
            if time.monotonic() > deadline or self.interrupts >= 2:
                self.failures.append(f"not landed within {timeout_s:.0f} s: {', '.join(flying)}")
                return False

    def start_gate(self) -> dict[str, str]:
        """Agents not yet ready to start tracking -> why (empty: all ready).

        Ready: a status since take-off with its yaw within tolerance and every expected
        out-link inside s̃ (the agents' own start gate, see agents.daemon).
        """
        from swarm.messages import AgentStatus

        waiting: dict[str, str] = {}
        edges = [(self.ids[i], self.ids[j]) for i, j in self.scenario.edges]
        for agent in self.ids:
            view = self.model._agents.get(agent)
            status = view.status if view is not None else None
            if not isinstance(status, AgentStatus):
                waiting[agent] = "no status"
                continue
            why = []
            if status.yaw_mismatch:
                want = self.scenario.agents[self.scenario.agent_index(agent)].yaw_rad
                tol = self.scenario.safety.yaw_tolerance_rad
                why.append(f"yaw {math.degrees(status.yaw_rad):.0f} deg, the scenario's "
                           f"{math.degrees(want):.0f} +- {math.degrees(tol):.0f} deg")
            links = {link.target: link for link in status.links}
            for src, dst in edges:
                if src != agent:
                    continue
                link = links.get(dst)
                if link is None:
                    why.append(f"no margins for {dst}")
                elif not link.inside_approx:
                    why.append(f"{dst} outside s~ (margin {min(link.margins_m):.2f} m)")
            if why:
                waiting[agent] = ", ".join(why)
        return waiting

    def wait_start_gate(self, timeout_s: float) -> None:
        """Wait (bounded) until every agent may start tracking, saying whom it waits for."""
        deadline = time.monotonic() + timeout_s
        next_say = time.monotonic() + 2.0
        t0 = time.monotonic()
        while True:
            self.pump(0.05)
            if self.interrupted.is_set():
                raise KeyboardInterrupt
            self.check_children()
            waiting = self.start_gate()
            if not waiting:
                if time.monotonic() - t0 > 0.5:
                    self.say(f"start gate open after {time.monotonic() - t0:.1f} s")
                return
            now = time.monotonic()
            text = "; ".join(f"{a}: {why}" for a, why in waiting.items())
            if now > deadline:
                raise LaunchError(f"not starting: after {timeout_s:.0f} s still waiting for "
                                  f"{text}")
            if now >= next_say:
                next_say = now + 5.0
                self.say(f"waiting before start for {text}")

    def fly(self) -> None:
        """Send start, run the duration with a progress bar, return (landing is separate)."""
        from rich.progress import BarColumn, Progress, TextColumn

        wall_s = self.duration_s / self.cfg.speed
        self.stats.started_mono_s = time.monotonic()
        self.flying = True
        self.send("start")
        start_resend = time.monotonic() + CONTROL_RESEND_S
        end = self.stats.started_mono_s + wall_s
        columns = (TextColumn("[bold]flying"), BarColumn(), TextColumn("{task.description}"))
        interactive = self.console.is_terminal
        next_line = time.monotonic() + 5.0
        with Progress(*columns, console=self.console, transient=False,
                      disable=not interactive) as progress:
            task = progress.add_task("", total=wall_s)
            next_check = 0.0
            while True:
                now = time.monotonic()
                if now >= end or self.interrupted.is_set():
                    break
                self.pump(min(0.25, end - now, max(0.0, next_check - now)))
                now = time.monotonic()
                if now < next_check:
                    continue  # events come in all the time: the rest at 10 Hz, not per event
                next_check = now + 0.1
                self.check_children()
                if start_resend and now >= start_resend:
                    # repeated until every agent's status shows it left idle: a one-shot
                    # put can be lost while a zenoh route is still being set up
                    if all(self._agent_modes().get(a, "idle") != "idle" for a in self.ids):
                        start_resend = 0.0
                    else:
                        start_resend = now + CONTROL_RESEND_S
                        self.send("start", repeat=True)
                text = self._progress_text(now)
                progress.update(task, completed=min(wall_s, now - self.stats.started_mono_s),
                                description=text)
                if not interactive and now >= next_line:
                    next_line = now + 5.0
                    self.say(text)
        self.flying = False

    def _progress_text(self, now: float) -> str:
        t_sim = (now - (self.stats.started_mono_s or now)) * self.cfg.speed
        snap_links = self.model.links()
        held = sum(1 for _, lk in snap_links if lk.sector >= 0 and lk.inside_sector)
        broken = len(self.stats.broken)
        low = self.stats.min_margin_m
        return (f"t {t_sim:5.1f}/{self.duration_s:.0f} s  links {held}/{len(snap_links)} held"
                f"{f' ({broken} broke)' if broken else ''}  min margin {_fmt_m(low)}")

    # ---- report --------------------------------------------------------------------
    def _recover_if_unfinished(self) -> None:
        """A recorder that had to be killed leaves no footer: keep the flight record anyway.

        The recovered file replaces the unfinished one (which is kept beside it), and the
        recorder's failure stays in the failures, so the exit code still says so.
        """
        from logs.recorder import recover

        with open(self.mcap_path, "rb") as f:
            f.seek(max(0, self.mcap_path.stat().st_size - len(MCAP_MAGIC)))
            if f.read() == MCAP_MAGIC:  # a finished file ends with the footer's magic
                return
        broken = self.mcap_path.with_suffix(".unfinished.mcap")
        self.mcap_path.replace(broken)
        result = recover(broken, self.mcap_path)
        self.say(f"recording did not finish cleanly: recovered {result.messages} messages "
                 f"into {self.mcap_path} (original kept as {broken.name})")

    def report(self) -> dict[str, Any]:
        """The verdict: from the MCAP through ``swarm report`` (or the launcher's own
        observations with --no-record)."""
        if not self.cfg.record:
            return {
                "source": "launcher (no recording)",
                "links_held": not self.stats.broken and len(self.stats.links_seen) > 0,
                "min_margin_m": self.stats.min_margin_m,
                "broken_links": [f"{a}>{b}" for a, b in self.stats.broken],
            }
        if not self.mcap_path.is_file():
            raise LaunchError(f"the recorder left no MCAP at {self.mcap_path}")
        self._recover_if_unfinished()
        log_path = self.logs_dir / "report.log"
        argv = swarm_argv("report", str(self.mcap_path), "--out", str(self.report_dir), "--json")
        with open(log_path, "wb") as log:
            try:
                done = subprocess.run(argv, stdout=subprocess.PIPE, stderr=log, timeout=120,
                                      start_new_session=True, check=False)
            except subprocess.TimeoutExpired as err:
                raise LaunchError(f"swarm report did not finish within 120 s ({log_path})") from err
            log.write(done.stdout)
        lines = [ln for ln in done.stdout.decode(errors="replace").splitlines() if ln.strip()]
        try:
            verdict = json.loads(lines[-1])
        except (IndexError, ValueError) as err:
            text = log_path.read_text(errors="replace")[-2000:]
            raise LaunchError(f"swarm report gave no JSON verdict (exit {done.returncode}); "
                              f"{log_path}:\n{text}") from err
        if not isinstance(verdict, dict):
            raise LaunchError(f"swarm report printed {type(verdict).__name__}, not a JSON object")
        verdict.setdefault("source", "report")
        return verdict

    # ---- the whole run -------------------------------------------------------------
    def run(self) -> int:
        from swarm import bus as busmod
        from swarm import keys

        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / "scenario.toml").write_text(self.scenario.source_text, encoding="utf-8")
        n = len(self.ids)
        start_timeout = self.cfg.start_timeout_s or (30.0 + 1.5 * (2 * n + 2))
        takeoff_timeout = self.cfg.takeoff_timeout_s or (
            SITL_TAKEOFF_TIMEOUT_S if self.sitl else 120.0 if self.external else
            (20.0 + 2.0 * self.scenario.altitude_m) / self.cfg.speed + 15.0)
        land_timeout = self.cfg.land_timeout_s or (
            120.0 if self.external or self.sitl else
            (10.0 + 3.0 * self.scenario.altitude_m) / self.cfg.speed + 10.0)
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        proto = "tls" if self.cfg.secure else "tcp"
        port = free_tcp_port()
        endpoint = f"{proto}/127.0.0.1:{port}"
        code = 0
        verdict: dict[str, Any] | None = None
        self._raise_on_signal = True
        try:
            if self.cfg.secure:
                from swarm import security

                security.init_keys(self.keys_dir, swarm=self.swarm, agents=self.ids,
                                   grounds=("ground",), routers=("router",), sims=("sim",),
                                   force=True)
            if self.cfg.router:
                router = self._add("router", "router", swarm_argv(
                    "router", "--listen", endpoint, "--no-multicast",
                    *(["--zenoh-config", str(security.role_config_path(self.keys_dir, "router"))]
                      if self.cfg.secure else [])))
                router.child.start()
                router.child.wait_line(_ready_word, 20.0)
                opts = self._launcher_options(listen=(), connect=(endpoint,))
            else:
                opts = self._launcher_options(listen=(endpoint,), connect=())
            self.bus = busmod.Bus.open(opts)
            # Only what the launcher reads (heights from state; links, margins and modes
            # from status; the controls): not swarm/<s>/** -- at 16 UAVs the uwb, pose
            # and cmd streams are 2400 of the 2640 samples/s, decoded here for nothing.
            for expr in (keys.kind_glob(self.swarm, "state"),
                         keys.kind_glob(self.swarm, "status"), keys.ctl_key(self.swarm)):
                self.bus.subscribe_raw(expr, self._on_sample)
            self.bus.subscribe_liveliness(keys.all_alive_glob(self.swarm), self._on_alive)
            self.ctl = self.bus.publisher(keys.ctl_key(self.swarm), reliable=True)
            self.plan(endpoint)
            self.say(f"starting {len(self.procs)} processes for {n} UAVs "
                     f"({self._backend_text()}, "
                     f"speed {self.cfg.speed:g}x, bus {endpoint}); logs in {self.logs_dir}")
            t0 = time.monotonic()
            self.start_all()
            self.wait_up(start_timeout)
            self.say(f"all {len(self.procs)} processes up in {time.monotonic() - t0:.1f} s; "
                     "taking off")
            self.wait_airborne(takeoff_timeout)
            self.wait_start_gate(self.cfg.start_gate_timeout_s)
            self.say(f"all {n} airborne; flying {self.duration_s:g} s of scenario "
                     f"({self.duration_s / self.cfg.speed:.1f} s wall)")
            self.fly()
        except KeyboardInterrupt:
            self.interrupted.set()
        except (ChildError, LaunchError, ValueError, OSError) as err:
            self.failures.append(str(err))
            self.console.print(f"[bold red]swarm up:[/] {err}", highlight=False)
        finally:
            self._raise_on_signal = False
            self.flying = False
            try:
                # only bridges that were started can have a vehicle in the air
                if self.ctl is not None and self._started("bridge"):
                    with contextlib.suppress(Exception):
                        self.send("land")
                        t_land = time.monotonic()
                        if self.wait_landed(land_timeout):
                            self.say(f"all landed in {time.monotonic() - t_land:.1f} s")
            finally:
                self._stop_everything()
                for s, h in previous.items():
                    signal.signal(s, h)
        if self.interrupted.is_set():
            self.say("interrupted: landed and stopped")
        try:
            if self.cfg.record and self._started("recorder") and not self.mcap_path.is_file():
                raise LaunchError(f"the recorder left no MCAP at {self.mcap_path}")
            if self.stats.started_mono_s is not None or self.mcap_path.is_file():
                verdict = self.report()
        except LaunchError as err:
            self.failures.append(str(err))
            self.console.print(f"[bold red]swarm up:[/] {err}", highlight=False)
        held = _all_held(verdict)
        if self.interrupted.is_set():
            code = 130
        elif self.failures or not held:
            code = 1
        self._print_result(verdict, code)
        return code

    def _started(self, group: str) -> bool:
        """Whether any process of ``group`` was started (a start-up can fail before)."""
        return any(p.group == group and p.child.proc is not None for p in self.procs)

    def _backend_text(self) -> str:
        if self.sitl:
            return (f"ArduCopter SITL instances "
                    f"{', '.join(str(s.instance) for s in self.sitl_specs)}")
        return "external vehicles" if self.external else "simulated vehicles"

    def _launcher_options(self, *, listen: Sequence[str], connect: Sequence[str]) -> Any:
        from swarm import bus as busmod

        if self.cfg.secure:
            from swarm import security

            return security.secure_bus_options(self.keys_dir, "ground", listen=listen,
                                               connect=connect)
        return busmod.BusOptions(mode="peer", listen=tuple(listen), connect=tuple(connect),
                                 multicast=False)

    def _stop_everything(self) -> None:
        # Agents, bridges and vehicles first (together), then the recorder so it keeps
        # every last message, then the router; the launcher's session closes last.
        # The SITL instances go after their bridges (ArduCopter stops on SIGTERM).
        order = (("agent", "bridge", "vehicles", "foxglove"), ("sitl",), ("recorder",), ("router",))
        for groups in order:
            children = [p.child for p in self.procs if p.group in groups]
            # the recorder only drains and writes its summary, but on a loaded machine
            # that can take a while: give it longer before SIGKILL
            timeout_s = RECORDER_STOP_TIMEOUT_S if groups == ("recorder",) else STOP_TIMEOUT_S
            sig = signal.SIGTERM if groups == ("sitl",) else signal.SIGINT
            codes = stop_all(children, timeout_s=timeout_s, sig=sig)
            for name, rc in codes.items():
                if any(f.startswith(f"{name} ") for f in self.failures):
                    continue  # already reported (e.g. it died during start-up)
                if rc not in (0, None, -signal.SIGINT, 130, -sig):
                    self.failures.append(f"{name} exited with code {rc} "
                                         f"(log {self.logs_dir / (name + '.log')})")
        if self.sitl_lease is not None:
            self.sitl_lease.release()
            self.sitl_lease = None
        if self.bus is not None:
            self.bus.close()
            self.bus = None

    def _on_signal(self, signum: int, _frame: Any) -> None:
        self.interrupts += 1
        self.interrupted.set()
        if self._raise_on_signal and threading.current_thread() is threading.main_thread():
            self._raise_on_signal = False
            # Break out of whichever wait we are in; the finally blocks land and stop.
            raise KeyboardInterrupt

    def _print_result(self, verdict: dict[str, Any] | None, code: int) -> None:
        held = _all_held(verdict) if verdict else None
        low = verdict.get("min_margin_m") if verdict else None
        style = "bold green" if held and code == 0 else "bold red"
        word = "links held" if held else ("LINK BROKEN" if verdict else "no verdict")
        self.console.print(f"[{style}]{word}[/]  min margin {_fmt_m(low)}  "
                           f"(verdict from {verdict.get('source') if verdict else '-'})")
        for failure in self.failures:
            self.console.print(f"[red]  - {failure.splitlines()[0]}[/]", highlight=False)
        self.console.print(f"run directory  {self.out_dir}")
        if self.cfg.record:
            self.console.print(f"recording      {self.mcap_path}")
            self.console.print(f"report         {self.report_dir}")
        self.console.print(f"process logs   {self.logs_dir}")
        if self.cfg.json:
            per_edge = verdict.get("links") if verdict else None
            out = {"links_held": held, "min_margin_m": low, "exit_code": code,
                   "links": per_edge if isinstance(per_edge, dict) else None,
                   "interrupted": self.interrupted.is_set(), "failures": self.failures,
                   "out_dir": str(self.out_dir),
                   "mcap": str(self.mcap_path) if self.cfg.record else None,
                   "verdict": verdict}
            print(json.dumps(out, default=str), file=self.stdout, flush=True)


def _all_held(verdict: dict[str, Any] | None) -> bool:
    """Whether every link held, from a ``swarm report`` verdict or the launcher's own."""
    if not verdict:
        return False
    return verdict.get("links_held") is True


def _ready_word(line: str) -> bool:
    # "ready agent uav1 ..." (agent), "ready: recording ..." (recorder), "ready listen=..."
    word = line.split(" ", 1)[0].strip().lower()
    return word in ("ready", "ready:")


def _airborne_text(armed: bool, z: float | None) -> str:
    return f"armed={armed}, height {'-' if z is None else f'{z:.1f} m'}"


def _bridge_key(swarm: str, agent: str) -> str:
    from swarm import keys

    return keys.process_alive_key(swarm, agent, "bridge")


# ------------------------------------------------------------------------------ CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm up",
        description="Run a whole swarm on this machine (vehicles, bridges, agents, recorder), "
        "fly the scenario, record it and report the verdict.",
    )
    p.add_argument("scenario", nargs="?", default="paper", help="scenario name or TOML path")
    p.add_argument("--duration", type=float, default=None,
                   help="scenario seconds to fly after start (default: the scenario's)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated time / wall time")
    p.add_argument("--out", default=None, help="run directory (default runs/<timestamp>/)")
    p.add_argument("--no-record", action="store_true", help="start no recorder (no MCAP)")
    p.add_argument("--router", action="store_true",
                   help="connect everything to a swarm router (the default from "
                   f"{ROUTER_MIN_UAVS} UAVs on)")
    p.add_argument("--mesh", action="store_true",
                   help="no router, whatever the swarm's size: zenoh peers meshed")
    p.add_argument("--mavlink", action="append", default=[], metavar="ID=URL",
                   help="fly an external vehicle for this UAV (give it for every UAV)")
    p.add_argument("--position-source", choices=("uwb", "mavlink"), default=None,
                   help="agents' position source (default: uwb simulated, mavlink external "
                   "and SITL)")
    p.add_argument("--autopilot", choices=AUTOPILOTS, default="sim",
                   help="vehicle back-end: sim (swarm vehicles, the default) or "
                   "arducopter-sitl (one ArduCopter SITL per UAV)")
    p.add_argument("--sitl-binary", metavar="PATH", default=None,
                   help="the ArduCopter SITL binary (default: $SWARM_SITL_ARDUCOPTER)")
    p.add_argument("--sitl-defaults", metavar="FILE", default=None,
                   help="SITL defaults file (default: copter.parm beside the binary, if any)")
    p.add_argument("--sitl-heading", metavar="DEG", type=float, default=None,
                   help="every SITL's home heading, compass degrees (default: each UAV's "
                   "scenario yaw; 0 = facing north)")
    p.add_argument("--secure", action="store_true",
                   help="TLS with mutual authentication and access control (keys in <out>/keys)")
    p.add_argument("--json", action="store_true", help="print the verdict as JSON (last line)")
    p.add_argument("--start-timeout", type=float, default=None, help="bound for start-up, s")
    p.add_argument("--start-gate-timeout", type=float, default=60.0,
                   help="bound on waiting after take-off until every agent's yaw is within "
                        "tolerance and its targets inside s~, s (default 60)")
    from logs.foxglove_live import add_foxglove_arguments

    add_foxglove_arguments(p, control=True)
    return p


def config_from_args(ns: argparse.Namespace) -> UpConfig:
    """Validate the parsed arguments; ValueError naming the bad one."""
    from swarm.config import load_scenario

    if not (ns.speed > 0 and math.isfinite(ns.speed)):
        raise ValueError(f"--speed must be a positive number, got {ns.speed}")
    if ns.duration is not None and not (ns.duration > 0 and math.isfinite(ns.duration)):
        raise ValueError(f"--duration must be a positive number of seconds, got {ns.duration}")
    if not (ns.start_gate_timeout > 0 and math.isfinite(ns.start_gate_timeout)):
        raise ValueError(f"--start-gate-timeout must be a positive number of seconds, "
                         f"got {ns.start_gate_timeout}")
    if ns.router and ns.mesh:
        raise ValueError("--router and --mesh exclude each other")
    scenario = load_scenario(ns.scenario)
    mavlink = _parse_mavlink(ns.mavlink, scenario.ids)
    router = ns.router or (not ns.mesh and len(scenario.ids) >= ROUTER_MIN_UAVS)
    sitl_binary, sitl_defaults = _sitl_args(ns, scenario, mavlink)
    from logs.foxglove_live import check_foxglove_arguments

    check_foxglove_arguments(ns)
    return UpConfig(scenario=ns.scenario, duration_s=ns.duration, speed=ns.speed,
                    out_dir=Path(ns.out) if ns.out else None, record=not ns.no_record,
                    router=router, mesh=ns.mesh, mavlink=mavlink,
                    position_source=ns.position_source, autopilot=ns.autopilot,
                    sitl_binary=sitl_binary, sitl_defaults=sitl_defaults,
                    sitl_heading_deg=ns.sitl_heading,
                    secure=ns.secure, json=ns.json, start_timeout_s=ns.start_timeout,
                    start_gate_timeout_s=ns.start_gate_timeout,
                    foxglove=ns.foxglove, allow_control=ns.allow_control,
                    foxglove_backlog=ns.foxglove_backlog)


def _sitl_args(ns: argparse.Namespace, scenario: Any,
               mavlink: dict[str, str]) -> tuple[Path | None, Path | None]:
    """Check the ``--autopilot``/``--sitl-*`` options; (binary, defaults) for SITL.

    ValueError (bridges.sitl.SitlError) naming the option and what is wrong."""
    from bridges import sitl

    sitl_opts = [flag for flag, value in (("--sitl-binary", ns.sitl_binary),
                                          ("--sitl-defaults", ns.sitl_defaults),
                                          ("--sitl-heading", ns.sitl_heading))
                 if value is not None]
    if ns.autopilot != "arducopter-sitl":
        if sitl_opts:
            raise sitl.SitlError(f"{', '.join(sitl_opts)} need(s) --autopilot arducopter-sitl")
        return None, None
    if mavlink:
        raise sitl.SitlError("--mavlink flies external vehicles; it excludes --autopilot "
                             "arducopter-sitl (which starts its own)")
    if ns.speed != 1.0:
        # The bridges stamp every state with the wall clock, and the agents take their
        # filter's, acceleration limit's and leader reference's durations from the stamps
        # of their samples: at --speedup N the firmware would fly N times faster than the
        # law thinks (the tags' TDMA slots and the bridges' timeouts too).
        raise sitl.SitlError(
            f"--speed {ns.speed:g}: --autopilot arducopter-sitl runs at --speed 1 only "
            "(SITL's --speedup would scale the firmware's clock, but the bridges stamp "
            "positions with the wall clock and the agents' filter, limits and leader "
            "reference run on those stamps)")
    if ns.sitl_heading is not None:
        sitl.home_of((0.0, 0.0), 0.0, (0.0, 0.0, 0.0), ns.sitl_heading)  # range check
    binary = sitl.resolve_binary(ns.sitl_binary)
    if len(scenario.ids) > sitl.MAX_INSTANCES:
        raise sitl.SitlError(f"scenario {ns.scenario!r} has {len(scenario.ids)} UAVs; "
                             f"--autopilot arducopter-sitl runs at most {sitl.MAX_INSTANCES}")
    return binary, sitl.resolve_defaults(binary, ns.sitl_defaults)


def run_up(cfg: UpConfig) -> int:
    """Run one swarm; returns the exit code (see the module docstring)."""
    return Launch(cfg).run()


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        cfg = config_from_args(ns)
    except ValueError as err:  # ConfigError too
        parser.error(str(err))
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    return run_up(cfg)


if __name__ == "__main__":
    raise SystemExit(main())
