"""What ``swarm up`` starts: its configuration, the run directory and every child's argv.

Nothing here starts a process: :class:`Planner` turns an :class:`UpConfig` and its
scenario into :class:`~agents.launch.supervisor.Proc` entries (name, group, argv, how to
tell it is up), in start order. The SITL back-end's instance numbers are leased here
(``bridges.sitl.Backend.lease``: ArduCopter's SITL or PX4's SIH) and given back by
:meth:`Planner.release`.

Rates and timeouts the children measure on the wall clock are scaled by ``--speed`` so
that they keep their meaning in simulated time.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import random
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Final

from agents.launch.supervisor import Child, Proc, ready_word, swarm_argv
from swarm.errors import SwarmError

if TYPE_CHECKING:
    from bridges.sitl import Backend, InstanceLease, SitlSpec
    from swarm.config import Scenario

__all__ = [
    "PACK_HOSTS_PER_CORE",
    "PACK_SINGLE_MAX_UAVS",
    "LaunchError",
    "Planner",
    "RunPaths",
    "UpConfig",
    "auto_pack",
    "free_tcp_port",
    "free_udp_base",
    "vehicle_tick_hz",
]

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
#: zenoh clients instead of a mesh of peers; see :meth:`Planner.bus_args`).
ROUTER_MIN_UAVS: Final[int] = 8
#: Vehicle back-ends of ``--autopilot``: ``sim`` (``swarm vehicles``) and real firmware
#: in SITL: ArduCopter's SITL and PX4 with its SIH physics (bridges.sitl.Backend).
SITL_AUTOPILOTS: Final[tuple[str, ...]] = ("arducopter-sitl", "px4-sih")
AUTOPILOTS: Final[tuple[str, ...]] = ("sim", *SITL_AUTOPILOTS)
#: ``--pack auto`` keeps one agent per process up to this many UAVs (the real deployment's
#: shape, and at 8 UAVs the machine has room for it).
PACK_SINGLE_MAX_UAVS: Final[int] = 8
#: ``--pack auto`` above PACK_SINGLE_MAX_UAVS: this many agent host processes per core,
#: so that the hosts' GILs still let both cores work while zenoh's per-process costs
#: (sessions, routes, cold caches per delivered sample) are paid once per host.
PACK_HOSTS_PER_CORE: Final[int] = 2
#: ``--pack auto`` at ``--speed`` > 1: the most load (agents x speed) one host carries; 16
#: is a 16-UAV swarm's at speed 1, which four hosts of 4 carried at 14 % of a core each.
PACK_HOST_LOAD: Final[float] = 16.0


def auto_pack(n_uavs: int, cores: int | None, speed: float = 1.0) -> int:
    """``--pack auto``: agents per host process for a swarm of ``n_uavs`` on ``cores``
    cores (``os.cpu_count()``; None counts as 1) flown at ``--speed`` ``speed``.

    At speed 1: 1 up to :data:`PACK_SINGLE_MAX_UAVS` UAVs, else ceil(n / (PACK_HOSTS_PER_CORE
    * cores)), i.e. about two hosts per core. Faster than real time every stream runs
    ``speed`` times as fast, so the swarm loads the machine like n * speed UAVs: above
    PACK_SINGLE_MAX_UAVS of that load, the agents are packed so that no host carries more
    than :data:`PACK_HOST_LOAD` (agents * speed), and never fewer per host than at speed 1.
    The paper's 4 UAVs at speed 4 (the soak) are then one host of 4: with one process per
    agent that run broke its links on this 2-core VM (−6.5 m, 1402 holds, 2026-12-24);
    packed, the links came within centimetres (held once in three), and packed with the
    heaps settled (:func:`swarm.process.settle_heap`) three runs in a row held (0.21-0.24 m).
    """
    if n_uavs <= PACK_SINGLE_MAX_UAVS:
        k = 1
    else:
        k = max(1, math.ceil(n_uavs / (PACK_HOSTS_PER_CORE * max(1, cores or 1))))
    load = n_uavs * speed
    if speed > 1.0 and load > PACK_SINGLE_MAX_UAVS:
        hosts = math.ceil(load / PACK_HOST_LOAD)  # >= 1: load > PACK_SINGLE_MAX_UAVS here
        k = max(k, math.ceil(n_uavs / hosts))
    return k


def vehicle_tick_hz(speed: float) -> float:
    """The simulated vehicles' --tick-hz for ``--speed``: 10 ms of simulated time per tick."""
    return min(VEHICLE_TICK_MAX_HZ, VEHICLE_TICK_HZ * speed)


class LaunchError(SwarmError, RuntimeError):
    """The swarm could not be brought up or flown; the message says which process/step."""


@dataclass(frozen=True)
class UpConfig:
    """What ``swarm up`` runs (validated by :func:`agents.launch.cli.config_from_args`).

    duration_s: scenario time to fly after ``start``, simulated s (None: the scenario's).
    speed: simulated time / wall time. mavlink: agent id -> MAVLink URL of an external
    vehicle (all UAVs or none). position_source: ``uwb`` or ``mavlink`` (None: ``uwb`` in
    simulation, ``mavlink`` for external vehicles and SITL). autopilot: one of
    :data:`AUTOPILOTS`; for ``arducopter-sitl`` the resolved binary, the defaults file
    (None: SITL's own) and the home heading of every UAV (compass deg; None: each UAV's
    scenario yaw); for ``px4-sih`` the resolved PX4 directory (``bin/px4``, ``etc/``).
    pack: agents (and bridges) per host process (1: one ``swarm agent --id`` and one
    ``swarm bridge mavlink --id`` per UAV; K > 1: ``swarm agent --ids`` and ``swarm bridge
    mavlink --ids`` with K ids each, each host on one zenoh session).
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
    px4_dir: Path | None = None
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
    pack: int = 1


@dataclass(frozen=True)
class RunPaths:
    """The run directory's layout (``--out``, default ``runs/<timestamp>/``)."""

    out_dir: Path

    @classmethod
    def of(cls, out_dir: Path | None) -> RunPaths:
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        return cls(Path(out_dir) if out_dir is not None else Path("runs") / stamp)

    @property
    def logs_dir(self) -> Path:
        return self.out_dir / "logs"

    @property
    def mcap_path(self) -> Path:
        return self.out_dir / "run.mcap"

    @property
    def report_dir(self) -> Path:
        return self.out_dir / "report"

    @property
    def keys_dir(self) -> Path:
        return self.out_dir / "keys"


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


#: where free_udp_base looks for its ports (and, if the kernel's ephemeral range leaves
#: no room below it, up to FREE_UDP_HIGH)
FREE_UDP_LOW: Final[int] = 20000
FREE_UDP_HIGH: Final[int] = 60000


def _ephemeral_low(path: str = "/proc/sys/net/ipv4/ip_local_port_range") -> int | None:
    """The first port of the kernel's ephemeral range (None where it cannot be read)."""
    try:
        with open(path, encoding="ascii") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def free_udp_base(n: int, *, spacing: int = 10, tries: int = 200) -> int:
    """A base port P such that UDP P + spacing*k (k < n) are all free on 127.0.0.1 now.

    Below the kernel's ephemeral range where it leaves room: any socket that connects
    takes an ephemeral port at any time, and one taking a vehicle's port between this
    check and the vehicles' bind failed a CI run (``cannot bind UDP 127.0.0.1:35900``)."""
    rng = random.Random()
    top = FREE_UDP_HIGH
    low = _ephemeral_low()
    if low is not None and low - spacing * n > FREE_UDP_LOW + spacing * n:
        top = low
    for _ in range(tries):
        base = rng.randrange(FREE_UDP_LOW, top - spacing * n)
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


class Planner:
    """The process list of one run, built without starting anything.

    ``position_source`` is the agents' (resolved: ``uwb`` in simulation, ``mavlink`` for
    external vehicles and SITL); ``sitl_backend`` is the SITL flavour
    (:class:`bridges.sitl.Backend`, None without SITL), ``sitl_lease``/``sitl_specs`` are
    set by :meth:`plan` with SITL.
    """

    def __init__(self, cfg: UpConfig, scenario: Scenario, paths: RunPaths) -> None:
        self.cfg = cfg
        self.scenario = scenario
        self.paths = paths
        self.ids = scenario.ids
        self.external = bool(cfg.mavlink)
        self.sitl = cfg.autopilot in SITL_AUTOPILOTS
        self.sitl_backend: Backend | None = None
        if self.sitl:
            from bridges import sitl

            self.sitl_backend = sitl.backend_named(cfg.autopilot, **(
                {"px4_dir": cfg.px4_dir} if cfg.autopilot == "px4-sih" else
                {"binary": cfg.sitl_binary, "defaults": cfg.sitl_defaults,
                 "heading_deg": cfg.sitl_heading_deg}))
        self.position_source = cfg.position_source or (
            "mavlink" if self.external or self.sitl else "uwb")
        # the agents' look-ahead velocity: the SITL backend's choice on its positions
        self.velocity_source = (self.sitl_backend.velocity_source
                                if self.sitl_backend is not None
                                and self.position_source == "mavlink" else "filter")
        self.sitl_lease: InstanceLease | None = None  # while SITL runs
        self.sitl_specs: list[SitlSpec] = []  # one per UAV

    # ---- pieces -----------------------------------------------------------------------
    def bus_args(self, endpoint: str, role: str) -> list[str]:
        """A child's bus flags: connect to ``endpoint`` as ``role`` (its --secure identity)."""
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

            args += ["--zenoh-config", str(security.role_config_path(self.paths.keys_dir, role))]
        return args

    def _proc(self, name: str, group: str, argv: list[str], *, token: str | None = None,
              ready: Callable[[str], bool] | None = None, cwd: Path | None = None,
              env: dict[str, str] | None = None, cpus: tuple[int, ...] | None = None,
              tokens: tuple[str, ...] = (), members: tuple[str, ...] = ()) -> Proc:
        return Proc(Child(name, argv, self.paths.logs_dir / f"{name}.log", cwd=cwd, env=env,
                          cpus=cpus),
                    group, token, ready, tokens, members)

    def router(self, endpoint: str) -> Proc:
        """The zenoh router listening on ``endpoint`` (with --router)."""
        secure: list[str] = []
        if self.cfg.secure:
            from swarm import security

            secure = ["--zenoh-config",
                      str(security.role_config_path(self.paths.keys_dir, "router"))]
        return self._proc("router", "router", swarm_argv(
            "router", "--listen", endpoint, "--no-multicast", *secure))

    # ---- the whole list ---------------------------------------------------------------
    def plan(self, endpoint: str) -> list[Proc]:
        """Every process but the router, in start order, their children connecting to
        ``endpoint``."""
        procs = self._ground(endpoint)
        urls = dict(self.cfg.mavlink)
        if self.sitl:
            sitl_procs, urls = self._sitl(endpoint)
            procs += sitl_procs
        elif not self.external:
            vehicles, urls = self._vehicles(endpoint)
            procs.append(vehicles)
        return procs + self._agents(endpoint) + self._bridges(endpoint, urls)

    def _ground(self, endpoint: str) -> list[Proc]:
        """The recorder and the live Foxglove server, if asked for."""
        sc = self.cfg.scenario
        procs: list[Proc] = []
        if self.cfg.record:
            procs.append(self._proc(
                "recorder", "recorder",
                swarm_argv("record", "--out", str(self.paths.mcap_path), "--swarm",
                           self.scenario.swarm, "--scenario", sc,
                           *self.bus_args(endpoint, "ground")),
                # its token is swarm/<s>/_recorder/alive, not the API's
                # process_alive_key form: wait on its 'ready' line only
                token=None, ready=ready_word))
        if self.cfg.foxglove is not None:
            procs.append(self._proc(
                "foxglove", "foxglove",
                swarm_argv("foxglove", "serve", "--foxglove", self.cfg.foxglove,
                           "--swarm", self.scenario.swarm, "--scenario", sc,
                           "--foxglove-backlog", str(self.cfg.foxglove_backlog),
                           *(["--allow-control"] if self.cfg.allow_control else []),
                           *self.bus_args(endpoint, "ground")),
                token=None, ready=ready_word))
        return procs

    def _vehicles(self, endpoint: str) -> tuple[Proc, dict[str, str]]:
        """``swarm vehicles`` on a free block of UDP ports, and the bridges' URLs."""
        base = free_udp_base(len(self.ids))
        speed = ["--speed", repr(self.cfg.speed)] if self.cfg.speed != 1.0 else []
        proc = self._proc(
            "vehicles", "vehicles",
            swarm_argv("vehicles", "--scenario", self.cfg.scenario, "--base-port", str(base),
                       *speed, "--tick-hz", repr(vehicle_tick_hz(self.cfg.speed)),
                       *self.bus_args(endpoint, "sim")),
            token=None, ready=lambda line: line.startswith('{"vehicles"'))
        return proc, {a: f"udpout:127.0.0.1:{base + 10 * k}" for k, a in enumerate(self.ids)}

    def _sitl(self, endpoint: str) -> tuple[list[Proc], dict[str, str]]:
        """One SITL instance per UAV, the gusts' driver if the scenario has gusts
        (ArduCopter; PX4 SIH refuses wind), the tags with UWB positions; and the bridges'
        URLs.

        The instance numbers are leased (``bridges.sitl.Backend.lease``) until
        :meth:`release` gives them back."""
        from bridges import sitl

        backend = self.sitl_backend
        assert backend is not None  # self.sitl
        self.sitl_lease = backend.lease(len(self.ids))
        self.sitl_specs = backend.plan(self.scenario, instances=self.sitl_lease.instances,
                                       run_dir=self.paths.out_dir)
        procs: list[Proc] = []
        cpus = sorted(os.sched_getaffinity(0))
        for k, spec in enumerate(self.sitl_specs):
            spec.prepare()
            procs.append(self._proc(f"sitl-{spec.agent}", "sitl", spec.argv(),
                                    ready=backend.ready_line, cwd=spec.workdir,
                                    env=spec.env(),
                                    cpus=(cpus[k % len(cpus)],) if backend.pin_to_one_cpu
                                    else None))
        instances = ["--scenario", self.cfg.scenario, "--instances",
                     ",".join(str(s.instance) for s in self.sitl_specs)]
        if backend.name == sitl.ArduCopterSitl.name and sitl.has_gusts(self.scenario.wind):
            procs.append(self._proc("sitl-wind", "vehicles", swarm_argv("sitl-wind", *instances),
                                    token=None, ready=ready_word))
        if self.position_source == "uwb":
            procs.append(self._proc(
                "sitl-tags", "vehicles",
                swarm_argv("sitl-tags", *instances, "--autopilot", backend.name,
                           *self.bus_args(endpoint, "sim")),
                token=None, ready=ready_word))
        return procs, {spec.agent: spec.bridge_url for spec in self.sitl_specs}

    def _agents(self, endpoint: str) -> list[Proc]:
        from swarm import keys

        # The agents have no --speed: their limits are wall-clock seconds, so scale them
        # to keep their meaning in simulated time (x speed faster data).
        x = self.cfg.speed
        safety = self.scenario.safety
        agent_speed = (["--stale", repr(safety.stale_s / x), "--own-wait",
                        repr(safety.own_wait_s / x)] if x != 1.0 else [])
        rate = self.own_clock_rate()
        if rate is not None:
            agent_speed += ["--own-clock-rate", repr(rate)]
        if self.cfg.pack > 1:
            return self._agent_hosts(endpoint, agent_speed)
        return [self._proc(
            f"agent-{agent}", "agent",
            swarm_argv("agent", "--id", agent, "--scenario", self.cfg.scenario,
                       "--position-source", self.position_source, *self._velocity_args(),
                       *agent_speed,
                       "--state-dir", str(self.paths.out_dir / "state"),
                       *self.bus_args(endpoint, agent)),
            token=keys.alive_key(self.scenario.swarm, agent), ready=ready_word)
            for agent in self.ids]

    def own_clock_rate(self) -> float | None:
        """The rate of the agents' own-sample clocks against the wall clock, when this
        launch knows it: the simulated vehicles' uwb stamps run at ``--speed``; the
        bridges stamp the autopilot's positions on the host's clock (rate 1). SITL's
        tags run on the simulator's clock, which can lag under load: fitted (None)."""
        if self.position_source == "mavlink":
            return 1.0
        return None if self.sitl or self.external else self.cfg.speed

    def _velocity_args(self) -> list[str]:
        """``--velocity-source`` when it is not the agents' default (the filter's)."""
        return [] if self.velocity_source == "filter" else [
            "--velocity-source", self.velocity_source]

    def _agent_hosts(self, endpoint: str, agent_speed: list[str]) -> list[Proc]:
        """``--pack K``: the agents K at a time in ``swarm agent --ids`` host processes,
        named ``agents-<first id>``; each waits for its K liveliness tokens and names its
        agents (``agent-<id>``) as its members, so that a dead host reports them."""
        from swarm import keys

        k, sw = self.cfg.pack, self.scenario.swarm
        procs = []
        for i in range(0, len(self.ids), k):
            group = list(self.ids[i:i + k])
            procs.append(self._proc(
                f"agents-{group[0]}", "agent",
                swarm_argv("agent", "--ids", ",".join(group), "--scenario", self.cfg.scenario,
                           "--position-source", self.position_source,
                           *self._velocity_args(), *agent_speed,
                           "--state-dir", str(self.paths.out_dir / "state"),
                           *self.bus_args(endpoint, "agents")),
                token=keys.alive_key(sw, group[0]), ready=ready_word,
                tokens=tuple(keys.alive_key(sw, a) for a in group[1:]),
                members=tuple(f"agent-{a}" for a in group)))
        return procs

    def bridge_rates(self) -> list[str]:
        """The bridges' rate and timeout flags for this swarm's size, speed and position
        source."""
        # Like the agents, the bridges measure on the wall clock: scaled by --speed.
        x = self.cfg.speed
        large_swarm = len(self.ids) >= ROUTER_MIN_UAVS
        rate_hz = BRIDGE_RATE_LARGE_HZ if large_swarm else BRIDGE_RATE_HZ
        flags = [
            "--cmd-timeout", repr(BRIDGE_CMD_TIMEOUT_S / x),
            "--failsafe-timeout", repr(BRIDGE_FAILSAFE_TIMEOUT_S / x),
        ] if x != 1.0 else []
        flags += ["--rate", repr(min(BRIDGE_RATE_MAX_HZ, rate_hz * x))]
        large = large_swarm and self.position_source == "uwb"
        state_hz = BRIDGE_STATE_LARGE_HZ if large else BRIDGE_STATE_HZ
        flags += ["--state-hz", repr(min(BRIDGE_STATE_MAX_HZ, state_hz * x))]
        if self.position_source == "mavlink":
            # the agents step on the autopilot's positions: ask for them at the control
            # rate (a 10 Hz position, up to 100 ms old when stepped, was one of the lags
            # that broke links on ArduCopter SITL)
            flags += ["--telemetry-hz", repr(self.scenario.control_rate_hz)]
        elif large:  # telemetry no faster than the states made of it (simulated-time Hz)
            flags += ["--telemetry-hz", repr(state_hz)]
        return flags

    def _bridges(self, endpoint: str, urls: dict[str, str]) -> list[Proc]:
        from swarm import keys

        rates = self.bridge_rates()
        alt = self.scenario.altitude_m
        if self.cfg.pack > 1:
            return self._bridge_hosts(endpoint, urls, rates)
        return [self._proc(
            f"bridge-{agent}", "bridge",
            swarm_argv("bridge", "mavlink", "--id", agent, "--mavlink", urls[agent],
                       "--arm", "--takeoff", repr(alt), "--scenario", self.cfg.scenario,
                       *rates, *self.bus_args(endpoint, agent)),
            token=keys.process_alive_key(self.scenario.swarm, agent, "bridge"))
            for agent in self.ids]

    def _bridge_hosts(self, endpoint: str, urls: dict[str, str],
                      rates: list[str]) -> list[Proc]:
        """``--pack K``: the bridges K at a time in ``swarm bridge mavlink --ids`` host
        processes (``bridges-<first id>``), one ``--mavlink`` per id in the ids' order;
        each waits for its K bridge tokens and names its bridges as members."""
        from swarm import keys

        k, sw = self.cfg.pack, self.scenario.swarm
        procs = []
        for i in range(0, len(self.ids), k):
            group = list(self.ids[i:i + k])
            links = [w for a in group for w in ("--mavlink", urls[a])]
            procs.append(self._proc(
                f"bridges-{group[0]}", "bridge",
                swarm_argv("bridge", "mavlink", "--ids", ",".join(group), *links,
                           "--arm", "--takeoff", repr(self.scenario.altitude_m),
                           "--scenario", self.cfg.scenario, *rates,
                           *self.bus_args(endpoint, "bridges")),
                token=keys.process_alive_key(sw, group[0], "bridge"),
                tokens=tuple(keys.process_alive_key(sw, a, "bridge") for a in group[1:]),
                members=tuple(f"bridge-{a}" for a in group)))
        return procs

    def backend_text(self) -> str:
        """The vehicles' back-end, for the start-up line."""
        if self.sitl_backend is not None:
            return (f"{self.sitl_backend.label} instances "
                    f"{', '.join(str(s.instance) for s in self.sitl_specs)}")
        return "external vehicles" if self.external else "simulated vehicles"

    def release(self) -> None:
        """Give the SITL instance numbers back (once the instances are stopped)."""
        if self.sitl_lease is not None:
            self.sitl_lease.release()
            self.sitl_lease = None
