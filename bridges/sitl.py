"""ArduCopter SITL as a vehicle backend of ``swarm up`` (``--autopilot arducopter-sitl``).

What lives here (the launcher only calls it):

- the binary and its defaults: :func:`resolve_binary` (``--sitl-binary`` or the
  ``SWARM_SITL_ARDUCOPTER`` variable), :func:`resolve_defaults` (``copter.parm`` beside the
  binary unless ``--sitl-defaults``);
- one instance per UAV: :func:`plan_instances` gives each UAV a :class:`SitlSpec` (its
  instance number ``-I N``, sysid, home, directory and argv); :func:`lease_instances` picks
  the numbers N (free ports, a lock file per number, so that parallel runs and tests on
  one machine do not collide);
- the per-instance parameter file (:func:`wind_params`, :func:`parm_text`): the scenario's
  ``[wind]`` as SITL's ``SIM_WIND_*`` parameters;
- ``swarm sitl-tags`` (:func:`tags_main`, :class:`SitlTags`): a simulated Pozyx tag per
  UAV from its SITL's ground truth, for ``--position-source uwb``;
- ``swarm sitl-wind`` (:func:`wind_main`, :class:`SitlWind`): the scenario's gusts.

Ports of instance N (ArduPilot's SITL, see ../shared/sitl/arducopter/README.md): MAVLink
on TCP ``5760 + 10 N`` (SERIAL0, one client: the bridge), ``5762 + 10 N`` and
``5763 + 10 N`` (SERIAL1 and 2: the ground-truth tags use SERIAL1, the gusts SERIAL2),
and UDP ``5500 + 10 N`` to ``5505 + 10 N`` for its simulator's RC input and viewer
outputs; it binds them on every interface. SERIAL0 blocks the whole SITL until a client
connects ("Waiting for connection"); SERIAL1 and 2 open only after that.

Wind (the scenario's :class:`swarm.config.WindConfig` -> SITL). The same model and fields
as ``swarm vehicles`` and the batch simulator, unscaled by ``rejection``: SITL blows the
air at the airframe and ArduCopter's own loop does the rejecting that ``rejection``
stands for in the simulators. The per-instance parameter file sets

=================  ==========================================================================
``SIM_WIND_SPD``   ``|mean_mps|``, m/s (until ``swarm sitl-wind`` takes over)
``SIM_WIND_DIR``   the bearing the mean wind comes FROM, degrees true:
                   ``atan2(-mean_e, -mean_n)`` mod 360 (a wind blowing east comes from 270)
``SIM_WIND_TURB``  0: SITL's own turbulence (a signed speed, IIR-filtered over ~40 ms,
                   along an azimuth drawn afresh at every physics step: nearly white) is
                   off; the gusts are the simulator's, below
``SIM_WIND_TC``    :data:`GUST_TC_S`: SITL low-passes its wind toward SIM_WIND_SPD/DIR with
                   this time constant, smoothing the driver's steps
``SIM_WIND_T``     1: the full speed at every altitude (SITL's default square-root profile
                   gives only ~29 % of SIM_WIND_SPD at 5 m)
=================  ==========================================================================

and, when the scenario has gusts (``gust_max_mps > 0``), ``swarm sitl-wind``
(:class:`SitlWind`) sets every instance's SIM_WIND_SPD/DIR each :data:`GUST_PERIOD_S` to
that UAV's wind w_k(t) from :meth:`swarm.sim.WindModel.wind_mps`: the mean plus the
shared and own Ornstein-Uhlenbeck gusts (σ = (gust_max − |mean|)/3 per axis,
``correlation_s``, ``shared_fraction``), clipped at ``gust_max_mps``. What SITL does not
share with the simulators: its wind acts on the airframe's drag and so through its
dynamics, where the simulators subtract ``rejection × w`` from the velocity directly.
"""

from __future__ import annotations

import abc
import contextlib
import fcntl
import math
import os
import random
import socket
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final

from swarm.errors import SwarmError
from swarm.process import add_log_options, setup_logging, stop_event_on_signals

if TYPE_CHECKING:
    from swarm.config import Scenario, WindConfig

__all__ = [
    "DEFAULTS_NAME",
    "MAX_INSTANCES",
    "SITL_ENV",
    "ArduCopterSitl",
    "Backend",
    "Home",
    "InstanceLease",
    "SitlError",
    "SitlSpec",
    "backend_named",
    "compass_heading_deg",
    "hil_state_truth",
    "home_of",
    "instance_ports",
    "lease_instances",
    "parm_text",
    "plan_instances",
    "resolve_binary",
    "resolve_defaults",
    "serial_port",
    "sim_state_latlon_deg",
    "tags_main",
    "wind_from_deg",
    "wind_main",
    "wind_params",
]

#: Environment variable naming the ArduCopter SITL binary (``--sitl-binary`` wins).
SITL_ENV: Final[str] = "SWARM_SITL_ARDUCOPTER"
#: The defaults file looked for beside the binary (ArduPilot's autotest copter defaults).
DEFAULTS_NAME: Final[str] = "copter.parm"
#: ``swarm up`` uses instance numbers 0 .. MAX_INSTANCES - 1 (others are left to tools
#: and engineers running SITL by hand on the same machine).
MAX_INSTANCES: Final[int] = 20
SERIAL0_BASE: Final[int] = 5760
INSTANCE_STRIDE: Final[int] = 10
#: TCP ports of instance 0 (SERIAL0, SERIAL1, SERIAL2) and its simulator's UDP ports.
_TCP_PORTS: Final[tuple[int, ...]] = (5760, 5762, 5763)
_UDP_PORTS: Final[tuple[int, ...]] = (5500, 5501, 5502, 5503, 5504, 5505)
#: SITL's line once SERIAL0 listens (it then waits for the bridge to connect).
READY_WORDS: Final[tuple[str, ...]] = ("Waiting for connection", "SERIAL0 on TCP port")


#: (TCP ports, UDP ports) an instance number binds.
PortsOf = Callable[[int], tuple[tuple[int, ...], tuple[int, ...]]]
_ARDU_PORTS_TEXT: Final[str] = "their TCP 5760/5762/5763 + 10 N or UDP 5500-5505 + 10 N ports"


class SitlError(SwarmError, ValueError):
    """Bad SITL set-up (binary, defaults file, heading, instances); names what is wrong."""


# ---------------------------------------------------------------- binary and defaults
def flag_or_env(flag: str | None, flag_name: str, env_name: str,
                env: Mapping[str, str] | None, missing: str) -> tuple[str, Path]:
    """(where it came from, the path): the flag's value if given, else the environment
    variable's (``env``: os.environ if None); SitlError ``missing`` when neither is set."""
    env = os.environ if env is None else env
    if flag:
        return flag_name, Path(flag).expanduser()
    if env.get(env_name):
        return env_name, Path(env[env_name]).expanduser()
    raise SitlError(f"{missing} (neither is set)")


def resolve_binary(flag: str | None, env: Mapping[str, str] | None = None) -> Path:
    """The SITL binary: ``--sitl-binary`` if given, else ``$SWARM_SITL_ARDUCOPTER``.

    Raises SitlError naming the flag and the variable when neither is set, or when the
    file does not exist or is not executable."""
    where, path = flag_or_env(flag, "--sitl-binary", SITL_ENV, env,
                              "--autopilot arducopter-sitl needs the ArduCopter SITL binary: "
                              f"give --sitl-binary PATH or set {SITL_ENV}")
    if not path.is_file():
        raise SitlError(f"{where}: no such file {str(path)!r} (the ArduCopter SITL binary; "
                        f"give --sitl-binary PATH or set {SITL_ENV})")
    if not os.access(path, os.X_OK):
        raise SitlError(f"{where}: {str(path)!r} is not executable (chmod +x it, or give "
                        f"another with --sitl-binary PATH or {SITL_ENV})")
    return path.resolve()


def resolve_defaults(binary: Path, flag: str | None) -> Path | None:
    """The defaults file: ``--sitl-defaults FILE``, else ``copter.parm`` beside the binary
    if it exists, else None (SITL's built-in defaults). SitlError for a missing FILE."""
    if flag:
        path = Path(flag).expanduser()
        if not path.is_file():
            raise SitlError(f"--sitl-defaults: no such file {str(path)!r}")
        return path.resolve()
    beside = binary.parent / DEFAULTS_NAME
    return beside.resolve() if beside.is_file() else None


# ---------------------------------------------------------------- homes
@dataclass(frozen=True)
class Home:
    """SITL's ``--home``: WGS-84 latitude/longitude (deg), altitude (m AMSL), heading
    (degrees clockwise from true north, the compass heading the copter boots facing)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float

    def arg(self) -> str:
        """``LAT,LON,ALT,HEADING`` (8 decimals of a degree: ~1 mm)."""
        return (f"{self.lat_deg:.8f},{self.lon_deg:.8f},{self.alt_m:.3f},"
                f"{self.heading_deg:.2f}")


def compass_heading_deg(yaw_enu_rad: float) -> float:
    """ENU yaw (rad, counter-clockwise from east) -> compass heading (deg, clockwise from
    north) in [0, 360): ``(90 - degrees(yaw)) mod 360``. Yaw 0 (east) is heading 90."""
    heading = (90.0 - math.degrees(float(yaw_enu_rad))) % 360.0
    return 0.0 if heading >= 360.0 - 1e-9 else heading  # -1e-15 % 360 is 360.0


def home_of(start_pos_m: Sequence[float], yaw_enu_rad: float,
            origin: tuple[float, float, float], heading_deg: float | None = None) -> Home:
    """Home of a UAV that starts on the ground at ENU ``start_pos_m`` ((2,) or (3,), m, in
    the scenario frame at geodetic ``origin`` = (lat deg, lon deg, alt m)), facing
    ``heading_deg`` (compass) or, when None, its scenario yaw ``yaw_enu_rad``."""
    from bridges._mav import enu_to_geodetic

    if heading_deg is None:
        heading_deg = compass_heading_deg(yaw_enu_rad)
    elif not (math.isfinite(heading_deg) and 0.0 <= heading_deg < 360.0):
        raise SitlError(f"--sitl-heading: expected degrees in [0, 360), got {heading_deg}")
    east, north = float(start_pos_m[0]), float(start_pos_m[1])
    lat, lon, alt = enu_to_geodetic((east, north, 0.0), origin)
    return Home(lat, lon, alt, float(heading_deg))


# ---------------------------------------------------------------- instances and ports
def serial_port(instance: int, serial: int = 0) -> int:
    """TCP port of SERIAL``serial`` (0, 1, 2) of instance ``instance``: 5760/5762/5763 +
    10 N."""
    if serial not in (0, 1, 2):
        raise SitlError(f"SITL serial ports are 0, 1, 2, not {serial}")
    return _TCP_PORTS[serial] + INSTANCE_STRIDE * int(instance)


def instance_ports(instance: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(TCP ports, UDP ports) instance ``instance`` binds (see the module docstring)."""
    off = INSTANCE_STRIDE * int(instance)
    return tuple(p + off for p in _TCP_PORTS), tuple(p + off for p in _UDP_PORTS)


def _ports_free(instance: int, ports: PortsOf | None = None) -> bool:
    """True when every port of ``instance`` (``ports(instance)``: (TCP, UDP), default
    ArduCopter's :func:`instance_ports`) can be bound on all interfaces now (SITL binds
    0.0.0.0, so a port taken on any address counts as taken)."""
    tcp, udp = (ports or instance_ports)(instance)
    for kind, numbers in ((socket.SOCK_STREAM, tcp), (socket.SOCK_DGRAM, udp)):
        for port in numbers:
            with socket.socket(socket.AF_INET, kind) as sock:
                try:
                    sock.bind(("0.0.0.0", port))
                except OSError:
                    return False
    return True


class InstanceLease:
    """Instance numbers held for one run: one ``flock``ed file per number in ``lock_dir``.

    The lock keeps a second launcher from picking a number between our port check and
    the SITL binding its ports; the kernel drops it when the process ends, however it
    ends. :meth:`release` (or the context manager) gives the numbers back.
    """

    def __init__(self, instances: Sequence[int], files: Sequence[IO[bytes]]) -> None:
        self.instances = tuple(int(i) for i in instances)
        self._files = list(files)

    def release(self) -> None:
        for f in self._files:
            with contextlib.suppress(OSError):
                fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
        self._files = []

    def __enter__(self) -> InstanceLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


def default_lock_dir() -> Path:
    return Path(tempfile.gettempdir()) / "fovswarm-sitl-instances"


def lease_instances(count: int, *, limit: int = MAX_INSTANCES, first: int = 0,
                    lock_dir: Path | None = None, rng: random.Random | None = None,
                    exclude: Iterable[int] = (), ports: PortsOf | None = None,
                    prefix: str = "instance", ports_text: str = _ARDU_PORTS_TEXT,
                    ) -> InstanceLease:
    """Pick ``count`` instance numbers in [first, limit) whose ports (``ports(n)``: (TCP,
    UDP); default ArduCopter's) are free and whose lock files (``<prefix>-<n>.lock``: one
    namespace per SITL flavour) no one else holds, scanning from a random start (so that
    parallel launches try different numbers first).

    Raises SitlError when fewer than ``count`` are free (naming how many were and, through
    ``ports_text``, which ports they need)."""
    span = limit - first
    if count < 1:
        raise SitlError(f"need at least one SITL instance, got {count}")
    if count > span:
        raise SitlError(f"{count} UAVs but only {span} SITL instance numbers "
                        f"({first}-{limit - 1})")
    lock_dir = default_lock_dir() if lock_dir is None else Path(lock_dir)
    lock_dir.mkdir(parents=True, exist_ok=True)
    rng = rng or random.Random()
    skip = {int(i) for i in exclude}
    start = rng.randrange(span)
    got: list[int] = []
    files: list[IO[bytes]] = []
    for k in range(span):
        n = first + (start + k) % span
        if n in skip:
            continue
        f = open(lock_dir / f"{prefix}-{n}.lock", "wb")  # noqa: SIM115 - kept for the lease
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if not _ports_free(n, ports):
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            continue
        got.append(n)
        files.append(f)
        if len(got) == count:
            return InstanceLease(got, files)
    InstanceLease(got, files).release()
    raise SitlError(f"only {len(got)} of the {count} SITL instances needed are free among "
                    f"{first}-{limit - 1} ({ports_text} are in use, or another swarm up "
                    "holds them)")


# ---------------------------------------------------------------- wind and parm files
def wind_params(wind: WindConfig) -> dict[str, float]:
    """The scenario's ``[wind]`` (a :class:`swarm.config.WindConfig`) as SITL's initial
    wind parameters (see the module docstring: the mean; the gusts come from
    ``swarm sitl-wind``)."""
    east, north = float(wind.mean_mps[0]), float(wind.mean_mps[1])
    speed = math.hypot(east, north)
    return {
        "SIM_WIND_SPD": round(speed, 4),
        "SIM_WIND_DIR": round(wind_from_deg(east, north), 3) if speed > 0 else 0.0,
        "SIM_WIND_TURB": 0.0,
        "SIM_WIND_TC": GUST_TC_S,
        "SIM_WIND_T": 1.0,
    }


def has_gusts(wind: WindConfig) -> bool:
    """True when the scenario's wind varies (``swarm sitl-wind`` must drive SITL's)."""
    return float(wind.gust_max_mps) > 0.0


def parm_text(params: Mapping[str, float], *, comment: str = "") -> str:
    """A MAVProxy/ArduPilot ``.parm`` file: ``NAME VALUE`` per line, ``#`` comments."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    for name, value in params.items():
        if not name or not name.replace("_", "").isalnum() or not name.isupper():
            raise SitlError(f"parameter name {name!r}: expected upper-case letters, digits, _")
        if not math.isfinite(float(value)):
            raise SitlError(f"parameter {name}: value {value!r} is not finite")
        lines.append(f"{name} {float(value):g}")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- instance specs
@dataclass(frozen=True)
class SitlSpec:
    """One UAV's SITL instance: what to run, where, and how to reach it."""

    agent: str
    index: int  # 0-based UAV index in scenario order
    instance: int  # -I N
    home: Home
    workdir: Path  # <run dir>/sitl/<agent>/ (eeprom.bin, logs/)
    binary: Path
    defaults: Path | None
    params: tuple[tuple[str, float], ...]

    @property
    def sysid(self) -> int:
        return self.index + 1

    @property
    def parm_path(self) -> Path:
        return self.workdir / "swarm.parm"

    @property
    def bridge_url(self) -> str:
        """The bridge's pymavlink URL: SERIAL0."""
        return f"tcp:127.0.0.1:{serial_port(self.instance, 0)}"

    @property
    def truth_url(self) -> str:
        """The ground-truth tags' pymavlink URL: SERIAL1."""
        return f"tcp:127.0.0.1:{serial_port(self.instance, 1)}"

    def argv(self) -> list[str]:
        """The SITL's command line (run it with ``workdir`` as its cwd)."""
        files = [str(self.defaults)] if self.defaults is not None else []
        files.append(str(self.parm_path))
        return [str(self.binary), "--model", "+", "--speedup", "1",
                "--defaults", ",".join(files), "-I", str(self.instance),
                "--sysid", str(self.sysid), "--home", self.home.arg(), "--wipe"]

    def env(self) -> dict[str, str] | None:
        """The SITL's environment (None: this process's)."""
        return None

    def prepare(self) -> None:
        """Create ``workdir`` and the files the SITL reads at start."""
        self.write_parm()

    def write_parm(self) -> Path:
        """Create ``workdir`` and write this instance's parameter file into it."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        text = parm_text(dict(self.params), comment=(
            f"fovswarm: {self.agent} (sysid {self.sysid}, SITL instance {self.instance}); "
            "the scenario's [wind], see bridges/sitl.py"))
        self.parm_path.write_text(text, encoding="utf-8")
        return self.parm_path


def check_instances(scenario: Scenario, instances: Sequence[int], what: str,
                    ) -> tuple[float, float, float]:
    """One distinct instance number per UAV of ``scenario`` (SitlError naming ``what``,
    the flavour, if not); returns the scenario's geodetic origin (lat deg, lon deg,
    alt m)."""
    n = len(scenario.agents)
    if len(instances) != n:
        raise SitlError(f"{n} UAVs but {len(instances)} {what} instances")
    if len(set(instances)) != len(instances):
        raise SitlError(f"{what} instance numbers repeat: {list(instances)}")
    return (scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)


def plan_instances(scenario: Scenario, *, binary: Path, defaults: Path | None,
                   instances: Sequence[int], run_dir: Path,
                   heading_deg: float | None = None) -> list[SitlSpec]:
    """One :class:`SitlSpec` per UAV of ``scenario`` (scenario order), UAV k on
    ``instances[k]``, home at its start position, facing ``heading_deg`` (compass, every
    UAV) or its scenario yaw (None), in ``run_dir/sitl/<agent>/``."""
    agents = scenario.agents
    origin = check_instances(scenario, instances, "SITL")
    params = tuple(wind_params(scenario.wind).items())
    return [
        SitlSpec(agent=a.id, index=k, instance=int(instances[k]),
                 home=home_of(a.start_pos_m, a.yaw_rad, origin, heading_deg),
                 workdir=Path(run_dir) / "sitl" / a.id, binary=binary, defaults=defaults,
                 params=params)
        for k, a in enumerate(agents)
    ]


def ready_line(line: str) -> bool:
    """True for SITL's line that says SERIAL0 listens (see :data:`READY_WORDS`)."""
    return any(word in line for word in READY_WORDS)


# ---------------------------------------------------------------- the SITL flavours
class Backend(abc.ABC):
    """One SITL flavour of ``swarm up --autopilot``: what the launcher needs of it.

    An implementation gives the instance numbers it may use and the ports each binds
    (:meth:`instance_ports`, for :meth:`lease`), one spec per UAV (:meth:`plan`: an object
    with ``agent``, ``instance``, ``workdir``, ``bridge_url``, ``argv()``, ``env()`` and
    ``prepare()``), the log line that says an instance is up (:meth:`ready_line`) and the
    link to its simulator's ground truth (:meth:`truth_link`, for ``swarm sitl-tags``).
    :class:`ArduCopterSitl` here, :class:`bridges.px4_sih.Px4Sih` for PX4.
    """

    name: str = ""  # the --autopilot word
    label: str = ""  # for messages
    first_instance: int = 0
    limit: int = MAX_INSTANCES
    lock_prefix: str = "instance"
    ports_text: str = _ARDU_PORTS_TEXT
    ready_what: str = "did not come up"
    #: the agents' own velocity for the look-ahead when they fly on this autopilot's
    #: positions (``swarm agent --velocity-source``): the position filter's here
    #: (ArduCopter SITL's flights were measured with it)
    velocity_source: str = "filter"
    #: whether each instance runs on one CPU of its own choosing (``swarm up`` spreads
    #: them over the CPUs it may use): see :class:`bridges.px4_sih.Px4Sih`
    pin_to_one_cpu: bool = False

    @abc.abstractmethod
    def instance_ports(self, instance: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(TCP ports, UDP ports) instance number ``instance`` binds."""

    def lease(self, count: int, *, lock_dir: Path | None = None) -> InstanceLease:
        return lease_instances(count, first=self.first_instance, limit=self.limit,
                               lock_dir=lock_dir, ports=self.instance_ports,
                               prefix=self.lock_prefix, ports_text=self.ports_text)

    @abc.abstractmethod
    def plan(self, scenario: Any, *, instances: Sequence[int], run_dir: Path) -> list[Any]:
        """One spec per UAV of ``scenario`` on ``instances``, under ``run_dir``."""

    @abc.abstractmethod
    def ready_line(self, line: str) -> bool:
        """Whether an instance's log line says it is up."""

    @abc.abstractmethod
    def truth_link(self, *, index: int, agent: str, instance: int, host: str,
                   origin: tuple[float, float, float], rate_hz: float) -> TruthLink:
        """The link to instance ``instance``'s simulated ground truth."""


class ArduCopterSitl(Backend):
    """ArduCopter's SITL (``--autopilot arducopter-sitl``): see the module docstring."""

    name = "arducopter-sitl"
    label = "ArduCopter SITL"
    ready_what = "did not listen on its SERIAL0 port"

    def __init__(self, binary: Path | None = None, defaults: Path | None = None,
                 heading_deg: float | None = None) -> None:
        self.binary = binary
        self.defaults = defaults
        self.heading_deg = heading_deg

    def instance_ports(self, instance: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        return instance_ports(instance)

    def plan(self, scenario: Any, *, instances: Sequence[int], run_dir: Path) -> list[Any]:
        if self.binary is None:
            raise SitlError("ArduCopter SITL: no binary resolved")
        return list(plan_instances(scenario, binary=self.binary, defaults=self.defaults,
                                   instances=instances, run_dir=run_dir,
                                   heading_deg=self.heading_deg))

    def ready_line(self, line: str) -> bool:
        return ready_line(line)

    def truth_link(self, *, index: int, agent: str, instance: int, host: str,
                   origin: tuple[float, float, float], rate_hz: float) -> TruthLink:
        return TruthLink(index=index, agent=agent, host=host, port=serial_port(instance, 1),
                         origin=origin, rate_hz=rate_hz)


def backend_named(name: str, **options: Any) -> Backend:
    """The :class:`Backend` for an ``--autopilot`` word (SitlError for an unknown one)."""
    if name == ArduCopterSitl.name:
        return ArduCopterSitl(**options)
    from bridges.px4_sih import Px4Sih

    if name == Px4Sih.name:
        return Px4Sih(**options)
    raise SitlError(f"no SITL back-end {name!r} (known: {ArduCopterSitl.name}, {Px4Sih.name})")


# ---------------------------------------------------------------- ground-truth UWB tags
#: SIM_STATE (108): the simulator's true position (lat_int/lon_int degE7, alt m AMSL) and
#: velocity (vn, ve, vd m/s): one message has all a tag needs (SIMSTATE, 164, has no
#: altitude and no velocity).
SIM_STATE_ID: Final[int] = 108
#: HIL_STATE_QUATERNION (115): PX4 SIH's true state on its display link (lat/lon degE7,
#: alt mm AMSL, vx/vy/vz cm/s NED), see bridges/px4_sih.py.
HIL_STATE_QUATERNION_ID: Final[int] = 115
#: A tag sample is skipped (not published) when its instance's last truth is older than
#: this at the slot: the tag would report a position it cannot know.
MAX_TRUTH_AGE_S: Final[float] = 0.25
#: TIMESYNC round trips kept per link for the latency estimate (their median / 2).
_RTT_WINDOW: Final[int] = 15
_TIMESYNC_PERIOD_S: Final[float] = 1.0
_RETRY_S: Final[float] = 0.5


def sim_state_latlon_deg(msg: Any) -> tuple[float, float]:
    """Latitude, longitude (deg) of a SIM_STATE message.

    The MAVLink definition has ``lat``/``lon`` as float degrees and the extension fields
    ``lat_int``/``lon_int`` in degE7. ArduPilot 4.7's SITL sends degE7 in the *float*
    fields too (measured: ``lat : 372296000.0``), and a float32 of degrees would be
    0.4-0.7 m coarse here anyway: take ``lat_int``/``lon_int`` when set, else the floats,
    read as degE7 when they are out of the degree range."""
    lat_i, lon_i = int(getattr(msg, "lat_int", 0) or 0), int(getattr(msg, "lon_int", 0) or 0)
    if lat_i or lon_i:
        return lat_i * 1e-7, lon_i * 1e-7
    lat, lon = float(msg.lat), float(msg.lon)
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        return lat * 1e-7, lon * 1e-7
    return lat, lon


def hil_state_truth(msg: Any) -> tuple[float, float, float, tuple[float, float, float]]:
    """(lat deg, lon deg, alt m AMSL, velocity (3,) ENU m/s) of a HIL_STATE_QUATERNION:
    lat/lon are degE7, alt mm, vx/vy/vz cm/s north/east/down (MAVLink's definition; PX4
    SIH fills them from its ground truth)."""
    vel = (float(msg.vy) / 100.0, float(msg.vx) / 100.0, -float(msg.vz) / 100.0)
    return int(msg.lat) * 1e-7, int(msg.lon) * 1e-7, int(msg.alt) / 1000.0, vel


class _SockWriter:
    """File-like sink for pymavlink: writes each packed packet to a TCP socket, or with
    ``peer`` as one UDP datagram to it."""

    def __init__(self, sock: socket.socket, peer: tuple[str, int] | None = None) -> None:
        self.sock = sock
        self.peer = peer

    def write(self, buf: bytes) -> None:
        if self.peer is None:
            self.sock.sendall(buf)
        else:
            self.sock.sendto(buf, self.peer)


class SitlLink:
    """A MAVLink client on one link of one SITL instance: a TCP serial port (ArduCopter,
    ``transport="tcp"``) or a UDP link (PX4, ``transport="udp"``: we bind ``port``, where
    PX4 sends, and send to ``peer_port``, where it listens).

    :meth:`try_connect` retries without blocking for long (SERIAL1/2 open only once a
    bridge is on SERIAL0); :meth:`read` parses what arrived (robust parsing: a bad packet
    is counted, never acted on) and hands each message to :meth:`handle` with its arrival
    time (CLOCK_MONOTONIC ns of the ``recv``); the autopilot to address is taken from its
    HEARTBEAT (component 1, autopilot not MAV_AUTOPILOT_INVALID). Subclasses add what
    they ask for (:meth:`maintain`, called every loop) and what they read.
    """

    def __init__(self, *, index: int, agent: str, host: str, port: int,
                 source_system: int = 254, source_component: int = 190,
                 transport: str = "tcp", peer_port: int | None = None) -> None:
        from bridges._mav import LinkCounters, mavlink2

        if transport not in ("tcp", "udp") or (transport == "udp") != (peer_port is not None):
            raise SitlError(f"SITL link: transport {transport!r} with peer port {peer_port}")
        self.transport = transport
        self.peer_port = peer_port
        self.index = index
        self.agent = agent
        self.host = host
        self.port = port
        self.source = (int(source_system), int(source_component))
        self.sock: socket.socket | None = None
        self.mav: Any = None
        self._mavlink2 = mavlink2
        self.counters = LinkCounters()
        self.target: tuple[int, int] | None = None
        self._next_try_mono = 0.0
        self.errors: list[str] = []

    def try_connect(self, now_mono: float) -> bool:
        """One bounded connection attempt when due; True once connected."""
        if self.sock is not None:
            return True
        if now_mono < self._next_try_mono:
            return False
        self._next_try_mono = now_mono + _RETRY_S
        peer: tuple[str, int] | None = None
        if self.transport == "udp":
            assert self.peer_port is not None
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind((self.host, self.port))
            except OSError as err:
                sock.close()
                self.errors.append(f"bind udp {self.host}:{self.port}: {err}")
                return False
            peer = (self.host, self.peer_port)
        else:
            try:
                sock = socket.create_connection((self.host, self.port), timeout=0.5)
            except OSError:
                return False
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setblocking(False)
        self.sock = sock
        self.mav = self._mavlink2.MAVLink(_SockWriter(sock, peer), *self.source)
        self.mav.robust_parsing = True
        return True

    def close(self) -> None:
        if self.sock is not None:
            with contextlib.suppress(OSError):
                self.sock.close()
        self.sock = None
        self.mav = None
        self.target = None

    def _drop(self, why: str) -> None:
        self.errors.append(why)
        self.close()

    def _send(self, what: Any) -> None:
        """Call ``what(self.mav)`` to send; a broken link is dropped (and retried)."""
        if self.mav is None or self.target is None:
            return
        try:
            what(self.mav)
        except OSError as err:
            self._drop(f"send: {err}")

    def maintain(self, now_mono: float) -> None:
        """Periodic requests (none here)."""

    def read(self) -> None:
        """Read what the socket has and handle each message (arrival = now). UDP: every
        datagram queued (bounded), one ``recv`` each: reading one per wake-up let a
        backlog of seconds build up on a loaded machine (PX4 round trips of 1.8 s)."""
        for _ in range(1 if self.transport == "tcp" else 256):
            if self.sock is None or not self._read_once():
                return

    def _read_once(self) -> bool:
        """One ``recv``; False when nothing was there (or the link dropped)."""
        assert self.sock is not None
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as err:
            self._drop(f"recv: {err}")
            return False
        arrival_ns = time.monotonic_ns()
        if not data:
            if self.transport == "tcp":
                self._drop("SITL closed the connection")
            return False
        try:
            msgs = self.mav.parse_buffer(data) or []
        except (self._mavlink2.MAVError, ValueError, IndexError, TypeError):
            self.counters.malformed += 1
            return True
        for msg in msgs:
            if self.counters.note(msg):
                try:
                    self.handle(msg, arrival_ns)
                except (ValueError, TypeError, ArithmeticError):  # NaN fields and the like
                    self.counters.malformed += 1
        return True

    def handle(self, msg: Any, arrival_ns: int) -> None:
        if (msg.get_type() == "HEARTBEAT" and self.target is None
                and msg.get_srcComponent() == 1
                and msg.autopilot != self._mavlink2.MAV_AUTOPILOT_INVALID):
            self.target = (msg.get_srcSystem(), 1)

    def stats(self) -> dict[str, Any]:
        return {"agent": self.agent, "port": self.port, "received": self.counters.received,
                "malformed": self.counters.malformed, "errors": self.errors[-3:]}


class LinkSet:
    """Several :class:`SitlLink`s served from one thread: connects (and reconnects) them,
    calls their :meth:`~SitlLink.maintain` and reads whatever arrives."""

    def __init__(self, links: Sequence[SitlLink]) -> None:
        import selectors

        self.links = list(links)
        self._poller = selectors.DefaultSelector()
        self._registered: dict[int, socket.socket] = {}

    def service(self, wait_s: float) -> None:
        """One round: connect what is due, maintain, wait up to ``wait_s`` and read."""
        import selectors

        now = time.monotonic()
        for link in self.links:
            if link.sock is None:
                old = self._registered.pop(link.index, None)
                if old is not None:
                    with contextlib.suppress(KeyError, ValueError):
                        self._poller.unregister(old)
                if link.try_connect(now):
                    assert link.sock is not None
                    self._poller.register(link.sock, selectors.EVENT_READ, link)
                    self._registered[link.index] = link.sock
            link.maintain(now)
        for key, _mask in self._poller.select(max(0.0, wait_s)):
            key.data.read()

    def close(self) -> None:
        self._poller.close()
        for link in self.links:
            link.close()


def _late(links: Sequence[SitlLink], up: Any) -> str:
    return ", ".join(f"{lk.agent} ({lk.transport}:{lk.host}:{lk.port}"
                     f"{'; ' + lk.errors[-1] if lk.errors else ''})"
                     for lk in links if not up(lk))


@dataclass
class Truth:
    """One ground-truth sample: ``t_mono_ns`` (when it was taken, our CLOCK_MONOTONIC),
    ``pos_m`` and ``vel_mps`` ((3,) ENU in the scenario frame)."""

    t_mono_ns: int
    pos_m: Any
    vel_mps: Any


class TruthLink(SitlLink):
    """The ground-truth link of one SITL instance: its true position, and the latency.

    ArduCopter (TCP, SERIAL1): SIM_STATE. PX4 SIH (UDP, its display link):
    HIL_STATE_QUATERNION. Either is asked for with MAV_CMD_SET_MESSAGE_INTERVAL at
    ``rate_hz`` (again each second until it streams) and TIMESYNC is sent every second.

    Time stamp of a sample: SIM_STATE carries no time, so a sample is taken to be
    ``latency`` older than its arrival (CLOCK_MONOTONIC when this process read it), with
    ``latency`` = median over the last 15 TIMESYNC round trips / 2 (on this machine's
    loopback 3-9 ms round trips while four SITL ran; the round trip also holds the
    SITL's time to answer, up to one 400 Hz loop, so this errs on the old side by at most
    ~1 ms). Arrival times are read per ``recv``: messages batched in one TCP segment share
    one arrival.
    """

    def __init__(self, *, index: int, agent: str, host: str, port: int,
                 origin: tuple[float, float, float], rate_hz: float,
                 source_system: int = 254, transport: str = "tcp",
                 peer_port: int | None = None) -> None:
        super().__init__(index=index, agent=agent, host=host, port=port,
                         source_system=source_system, transport=transport,
                         peer_port=peer_port)
        self.truth_msg_id = SIM_STATE_ID if transport == "tcp" else HIL_STATE_QUATERNION_ID
        self.origin = origin
        self.rate_hz = float(rate_hz)
        self.truth: Truth | None = None
        self.samples = 0
        self.rtt_ns: list[int] = []
        self._next_sync_mono = 0.0
        self._last_request_mono = -math.inf

    @property
    def latency_ns(self) -> int:
        if not self.rtt_ns:
            return 0
        ordered = sorted(self.rtt_ns)
        return ordered[len(ordered) // 2] // 2

    def maintain(self, now_mono: float) -> None:
        """Ask for the truth until it streams; TIMESYNC every second."""
        R = self._mavlink2
        target = self.target
        if target is None:
            return
        streaming = self.truth is not None and (
            time.monotonic_ns() - self.truth.t_mono_ns) < 1e9
        if not streaming and now_mono - self._last_request_mono >= 1.0:
            self._last_request_mono = now_mono
            self._send(lambda mav: mav.command_long_send(
                target[0], target[1], R.MAV_CMD_SET_MESSAGE_INTERVAL, 0, self.truth_msg_id,
                1e6 / self.rate_hz, 0, 0, 0, 0, 0))
        if now_mono >= self._next_sync_mono:
            self._next_sync_mono = now_mono + _TIMESYNC_PERIOD_S
            self._send(lambda mav: mav.timesync_send(0, time.monotonic_ns()))

    def handle(self, msg: Any, arrival_ns: int) -> None:
        import numpy as np

        from bridges._mav import geodetic_to_enu

        super().handle(msg, arrival_ns)
        kind = msg.get_type()
        if kind == "TIMESYNC":
            if msg.tc1 != 0 and 0 < msg.ts1 <= arrival_ns:
                self.rtt_ns.append(arrival_ns - int(msg.ts1))
                del self.rtt_ns[:-_RTT_WINDOW]
        elif kind == "SIM_STATE":
            lat, lon = sim_state_latlon_deg(msg)
            pos = geodetic_to_enu(lat, lon, float(msg.alt), self.origin)
            vel = (float(msg.ve), float(msg.vn), -float(msg.vd))
            if not all(math.isfinite(c) for c in (*pos, *vel)):
                raise ValueError("non-finite SIM_STATE")
            self.truth = Truth(arrival_ns - self.latency_ns, np.array(pos), np.array(vel))
            self.samples += 1
        elif kind == "HIL_STATE_QUATERNION":
            lat, lon, alt, vel = hil_state_truth(msg)
            pos = geodetic_to_enu(lat, lon, alt, self.origin)
            if not all(math.isfinite(c) for c in (*pos, *vel)):
                raise ValueError("non-finite HIL_STATE_QUATERNION")
            self.truth = Truth(arrival_ns - self.latency_ns, np.array(pos), np.array(vel))
            self.samples += 1

    def stats(self) -> dict[str, Any]:
        ordered = sorted(self.rtt_ns)
        return {**super().stats(), "truth_samples": self.samples,
                "rtt_ms_median": ordered[len(ordered) // 2] / 1e6 if ordered else None,
                "rtt_ms_max": ordered[-1] / 1e6 if ordered else None}


class SitlTags:
    """The UAVs' simulated UWB tags from their SITL's ground truth (``swarm sitl-tags``).

    The same tag model as ``swarm vehicles``: :class:`swarm.sim.UwbTags` (the TDMA slots
    and the scenario's ``[noise]``) and :class:`bridges.vehicle.UwbPublisher` (the ``uwb``
    samples). Tag k's sample at slot time s is its last truth moved on by its velocity to
    s, plus the tag's noise offset; it is stamped ``t0 + s`` on the epoch clock (``t0``:
    the wall time at which this process started its schedule). A tag gives no sample
    while its SITL has sent no truth yet (counted in ``missing``: SERIAL1 opens only once
    the bridge is on SERIAL0) or when its truth is older than :data:`MAX_TRUTH_AGE_S` at
    its slot (``stale``).
    """

    def __init__(self, scenario: Scenario, links: Sequence[TruthLink], sink: Any, *,
                 seed: int | None = None) -> None:
        import numpy as np

        from bridges.vehicle import UWB_MIN_SLOT_S
        from swarm.sim import UwbNoise, UwbTags

        if len(links) != len(scenario.agents):
            raise SitlError(f"{len(scenario.agents)} UAVs but {len(links)} SITL links")
        rng = np.random.default_rng(scenario.seed if seed is None else seed)
        self.links = list(links)
        self.tags = UwbTags(UwbNoise(scenario.noise, rng), len(links), min_slot_s=UWB_MIN_SLOT_S)
        self.sink = sink
        self.stale = [0] * len(links)
        self.missing = [0] * len(links)
        self.published = [0] * len(links)
        # how old each published sample's truth was at its slot (the extrapolation), s
        self.ages_s: list[float] = []
        self._t0_mono_ns = time.monotonic_ns()
        self._t0_epoch_ns = time.time_ns()

    def t_s(self) -> float:
        return (time.monotonic_ns() - self._t0_mono_ns) / 1e9

    def publish_due(self) -> None:
        for k, slot_s, offset_m in self.tags.due(self.t_s()):
            truth = self.links[k].truth
            slot_mono_ns = self._t0_mono_ns + round(slot_s * 1e9)
            if truth is None:
                self.missing[k] += 1
                continue
            age_s = (slot_mono_ns - truth.t_mono_ns) / 1e9
            if age_s > MAX_TRUTH_AGE_S:
                self.stale[k] += 1
                continue
            pos_m = truth.pos_m + truth.vel_mps * age_s + offset_m
            self.sink(k, self._t0_epoch_ns + round(slot_s * 1e9), pos_m)
            self.published[k] += 1
            if len(self.ages_s) < 1_000_000:
                self.ages_s.append(age_s)

    def run(self, stop: Any, *, connect_timeout_s: float, ready: Any = None) -> None:
        """Serve until ``stop`` is set. SitlError if a link does not stream its truth
        within ``connect_timeout_s`` (naming the UAV and its port)."""
        deadline = time.monotonic() + connect_timeout_s
        announced = False
        links = LinkSet(self.links)
        try:
            while not stop.is_set():
                if not announced:
                    if all(link.truth is not None for link in self.links):
                        announced = True
                        if ready is not None:
                            ready()
                    elif time.monotonic() > deadline:
                        late = _late(self.links, lambda lk: lk.truth is not None)
                        raise SitlError(f"no ground truth within {connect_timeout_s:g} s "
                                        f"from {late}")
                self.publish_due()
                next_slot_mono_s = self._t0_mono_ns / 1e9 + self.tags.next_slot_s()
                links.service(min(0.05, next_slot_mono_s - time.monotonic_ns() / 1e9))
        finally:
            links.close()

    def stats(self) -> dict[str, Any]:
        ages = sorted(self.ages_s)

        def pick(q: float) -> float | None:
            return round(1e3 * ages[min(len(ages) - 1, int(q * len(ages)))], 2) if ages else None

        return {"published": self.published, "missing": self.missing, "stale": self.stale,
                "truth_age_ms": {"p50": pick(0.5), "p95": pick(0.95), "max": pick(1.0)},
                "links": [link.stats() for link in self.links]}


# ---------------------------------------------------------------- the gusts
#: How often ``swarm sitl-wind`` sets each SITL's wind, s, and the SIM_WIND_TC the
#: per-instance file gives SITL to smooth those steps with (SITL low-passes its mean wind
#: toward SIM_WIND_SPD/DIR with that time constant).
GUST_PERIOD_S: Final[float] = 0.2
GUST_TC_S: Final[float] = 0.2


def wind_from_deg(east_mps: float, north_mps: float, *,
                  near_deg: float | None = None) -> float:
    """Bearing a wind blowing toward (east, north) comes FROM, degrees true:
    ``atan2(-east, -north)``; in [0, 360), or (``near_deg`` given) the equivalent angle
    within 180° of ``near_deg``, so that SITL's filter, which low-passes the number,
    turns the wind the short way instead of sweeping through every bearing at a 0/360
    crossing."""
    deg = math.degrees(math.atan2(-float(east_mps), -float(north_mps))) % 360.0
    if near_deg is None:
        return deg
    return near_deg + ((deg - near_deg + 180.0) % 360.0 - 180.0)


class WindLink(SitlLink):
    """SERIAL2 of one SITL instance: its wind set with PARAM_SET (SIM_WIND_SPD, SIM_WIND_DIR)."""

    def __init__(self, *, index: int, agent: str, host: str, port: int,
                 source_system: int = 253) -> None:
        super().__init__(index=index, agent=agent, host=host, port=port,
                         source_system=source_system)
        self.dir_deg: float | None = None
        self.sent = 0

    def set_wind(self, east_mps: float, north_mps: float) -> None:
        """Set the wind blowing toward (east, north), m/s (no-op until connected)."""
        target = self.target
        if target is None:
            return
        speed = math.hypot(east_mps, north_mps)
        if speed > 1e-6:  # a calm has no direction: keep the last one
            self.dir_deg = wind_from_deg(east_mps, north_mps, near_deg=self.dir_deg)
        R = self._mavlink2
        real32 = R.MAV_PARAM_TYPE_REAL32
        direction = 0.0 if self.dir_deg is None else self.dir_deg
        self._send(lambda mav: (
            mav.param_set_send(target[0], target[1], b"SIM_WIND_DIR", direction, real32),
            mav.param_set_send(target[0], target[1], b"SIM_WIND_SPD", speed, real32)))
        self.sent += 1

    def stats(self) -> dict[str, Any]:
        return {**super().stats(), "updates": self.sent}


class SitlWind:
    """Each SITL's wind from :class:`swarm.sim.WindModel` (``swarm sitl-wind``).

    The same wind model and fields as ``swarm vehicles`` and the batch simulator: UAV k's
    wind w_k(t) = mean + √f·shared OU + √(1−f)·own OU, clipped at ``gust_max_mps``
    (:meth:`swarm.sim.WindModel.wind_mps`), but unscaled by ``rejection``: SITL blows
    it at the airframe and ArduCopter's loop does the rejecting. Every
    :data:`GUST_PERIOD_S` each instance gets SIM_WIND_SPD = ‖w_k‖ and SIM_WIND_DIR = the
    bearing w_k comes from; SITL smooths the steps with SIM_WIND_TC = :data:`GUST_TC_S`
    (written in its parameter file, with SIM_WIND_TURB 0: SITL's own turbulence is off,
    the gusts are these).
    """

    def __init__(self, scenario: Scenario, links: Sequence[WindLink], *,
                 seed: int | None = None) -> None:
        import numpy as np

        from swarm.sim import WindModel

        if len(links) != len(scenario.agents):
            raise SitlError(f"{len(scenario.agents)} UAVs but {len(links)} SITL links")
        self.links = list(links)
        self.model = WindModel(scenario.wind, np.random.default_rng(
            scenario.seed if seed is None else seed))
        self.speed_range_mps = [math.inf, 0.0]

    def run(self, stop: Any, *, connect_timeout_s: float, ready: Any = None) -> None:
        """Serve until ``stop`` is set. SitlError if a link is not up within
        ``connect_timeout_s`` (naming the UAV and its port)."""
        deadline = time.monotonic() + connect_timeout_s
        announced = False
        t0 = time.monotonic()
        next_set = t0
        links = LinkSet(self.links)
        try:
            while not stop.is_set():
                now = time.monotonic()
                if not announced:
                    if all(link.target is not None for link in self.links):
                        announced = True
                        if ready is not None:
                            ready()
                    elif now > deadline:
                        late = _late(self.links, lambda lk: lk.target is not None)
                        raise SitlError(f"no HEARTBEAT within {connect_timeout_s:g} s from "
                                        f"{late}")
                if now >= next_set:
                    next_set = max(next_set + GUST_PERIOD_S, now)
                    wind = self.model.wind_mps(now - t0, len(self.links))
                    for link, (east, north) in zip(self.links, wind, strict=True):
                        link.set_wind(float(east), float(north))
                        speed = math.hypot(east, north)
                        self.speed_range_mps = [min(self.speed_range_mps[0], speed),
                                                max(self.speed_range_mps[1], speed)]
                links.service(min(0.05, next_set - time.monotonic()))
        finally:
            links.close()

    def stats(self) -> dict[str, Any]:
        low, high = self.speed_range_mps
        return {"speed_mps_min": None if math.isinf(low) else round(low, 3),
                "speed_mps_max": round(high, 3), "links": [lk.stats() for lk in self.links]}


# ---------------------------------------------------------------- the two commands
def _links_cli(prog: str, description: str, argv: Sequence[str] | None, *,
               bus: bool, autopilot: bool = False) -> Any:
    """Parse the arguments ``swarm sitl-tags`` and ``swarm sitl-wind`` share (the zenoh
    options only with ``bus``).

    Returns (namespace, scenario, instances, bus options or None), or None after printing
    what is wrong with the arguments (the command then exits 2)."""
    import argparse

    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--scenario", default="paper", help="scenario name or TOML path")
    if autopilot:
        p.add_argument("--autopilot", choices=("arducopter-sitl", "px4-sih"),
                       default="arducopter-sitl", help="the SITL flavour (default %(default)s)")
    p.add_argument("--instances", required=True, metavar="N,N,...",
                   help="SITL instance number of each UAV, in scenario order")
    p.add_argument("--host", default="127.0.0.1", help="the SITLs' host (default %(default)s)")
    p.add_argument("--connect-timeout", type=float, default=120.0,
                   help="bound for every link to come up, s (default %(default)s)")
    p.add_argument("--seed", type=int, default=None, help="random seed (default: scenario)")
    add_log_options(p)
    if bus:
        from swarm.bus import add_bus_arguments

        add_bus_arguments(p)
    args = p.parse_args(argv)
    from swarm.config import load_scenario

    setup_logging(args)
    try:  # ConfigError and SitlError are ValueErrors
        scenario = load_scenario(args.scenario)
        try:
            instances = [int(w) for w in args.instances.split(",")]
        except ValueError as err:
            raise SitlError(f"--instances {args.instances!r}: expected N,N,... ({err})") from err
        if len(instances) != len(scenario.agents):
            raise SitlError(f"--instances: {len(instances)} numbers for "
                            f"{len(scenario.agents)} UAVs")
        if not (args.connect_timeout > 0):
            raise SitlError(f"--connect-timeout must be > 0, got {args.connect_timeout}")
        if not bus:
            return args, scenario, instances, None
        from swarm.bus import options_from_args

        return args, scenario, instances, options_from_args(args)
    except ValueError as err:
        import sys

        print(f"{prog}: {err}", file=sys.stderr)
        return None


def _serve(prog: str, *, opts: Any, make: Any, ready_text: str, timeout_s: float,
           key: str) -> int:
    """Open the bus (none when ``opts`` is None), build the server with ``make(bus)``,
    run it until SIGINT/SIGTERM and print its stats as one JSON line (under ``key``).
    Exit 1 when a link does not come up or the bus cannot open."""
    import json
    import sys

    from swarm.bus import Bus, BusError

    stop = stop_event_on_signals()
    try:
        bus = Bus.open(opts) if opts is not None else None
    except BusError as err:
        print(f"{prog}: {err}", file=sys.stderr)
        return 1
    try:
        server = make(bus)
        try:
            server.run(stop, connect_timeout_s=timeout_s,
                       ready=lambda: print(ready_text, flush=True))
        except SitlError as err:
            print(f"{prog}: {err}", file=sys.stderr)
            return 1
        finally:
            print(json.dumps({key: server.stats()}), flush=True)
    finally:
        if bus is not None:
            bus.close()
    return 0


def tags_main(argv: Sequence[str] | None = None) -> int:
    """``swarm sitl-tags``: UWB tags of SITL copters until SIGINT/SIGTERM (exit 1 when a
    link does not come up, 2 on bad arguments)."""
    prog = "swarm sitl-tags"
    parsed = _links_cli(
        prog, "Simulated UWB tags (the scenario's [noise] and TDMA slots) of SITL copters, "
        "from each simulator's ground truth (ArduCopter: SIM_STATE on its SERIAL1 port; "
        "PX4 SIH: HIL_STATE_QUATERNION on its display link).", argv, bus=True, autopilot=True)
    if parsed is None:
        return 2
    args, scenario, instances, opts = parsed
    origin = (scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
    backend = backend_named(args.autopilot)
    links = [backend.truth_link(index=k, agent=a.id, instance=n, host=args.host,
                                origin=origin, rate_hz=scenario.noise.rate_hz)
             for k, (a, n) in enumerate(zip(scenario.agents, instances, strict=True))]

    def make(bus: Any) -> SitlTags:
        from bridges.vehicle import UwbPublisher

        return SitlTags(scenario, links, UwbPublisher(bus, scenario), seed=args.seed)

    return _serve(prog, opts=opts, make=make, ready_text=f"ready sitl-tags {args.instances} "
                  f"rate {scenario.noise.rate_hz:g} Hz", timeout_s=args.connect_timeout,
                  key="sitl_tags")


def wind_main(argv: Sequence[str] | None = None) -> int:
    """``swarm sitl-wind``: the scenario's gusts on SITL copters until SIGINT/SIGTERM
    (exit 1 when a link does not come up, 2 on bad arguments)."""
    prog = "swarm sitl-wind"
    parsed = _links_cli(
        prog, "The scenario's [wind] (mean and gusts, the simulator's model) set on "
        "ArduCopter SITL copters as SIM_WIND_SPD/DIR, through each SITL's SERIAL2 port.",
        argv, bus=False)
    if parsed is None:
        return 2
    args, scenario, instances, _opts = parsed
    links = [WindLink(index=k, agent=a.id, host=args.host, port=serial_port(n, 2))
             for k, (a, n) in enumerate(zip(scenario.agents, instances, strict=True))]
    return _serve(prog, opts=None, make=lambda _bus: SitlWind(scenario, links, seed=args.seed),
                  ready_text=f"ready sitl-wind {args.instances} every {GUST_PERIOD_S:g} s",
                  timeout_s=args.connect_timeout, key="sitl_wind")
