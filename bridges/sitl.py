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
  ``[wind]`` as SITL's ``SIM_WIND_*`` parameters.

Ports of instance N (ArduPilot's SITL, see ../shared/sitl/arducopter/README.md): MAVLink
on TCP ``5760 + 10 N`` (SERIAL0, one client: the bridge), ``5762 + 10 N`` and
``5763 + 10 N`` (SERIAL1/2: the ground-truth tags use SERIAL1), and UDP ``5500 + 10 N``
to ``5505 + 10 N`` for its simulator's RC input and viewer outputs; it binds them on every
interface. SERIAL0 blocks the whole SITL until a client connects ("Waiting for
connection"); SERIAL1 and 2 open only after that.

Wind mapping (the scenario's :class:`swarm.config.WindConfig` -> SITL):

=================  ==========================================================================
``SIM_WIND_SPD``   ``|mean_mps|``: the mean wind, m/s, *not* scaled by ``rejection`` (SITL
                   blows the air at the airframe; ArduCopter's own loop does the rejecting
                   that ``rejection`` stands for in ``swarm vehicles`` and the batch simulator)
``SIM_WIND_DIR``   the bearing the mean wind comes FROM, degrees true:
                   ``atan2(-mean_e, -mean_n)`` mod 360 (a wind blowing east comes from 270)
``SIM_WIND_TURB``  ``sqrt(2) * gust_max_mps / 3``: the same per-axis variance as the
                   simulator's gusts (σ = gust_max/3 per axis). SITL's turbulence is a
                   signed speed of standard deviation ``SIM_WIND_TURB`` (an IIR filter,
                   ~40 ms) along an azimuth drawn afresh at every physics step, so its
                   per-axis variance is TURB²/2, but its spectrum is close to white: it
                   does not reproduce the simulator's correlation time ``correlation_s``
                   nor ``shared_fraction`` (every instance draws its own), and it moves a
                   copter far less than gusts of the same variance with a 3 s correlation.
``SIM_WIND_TC``    1 s: how fast SITL's mean wind follows a change of SPD/DIR (the wind of
                   a scenario is constant; this only ramps it in after boot)
``SIM_WIND_T``     1: the full speed at every altitude (SITL's default square-root profile
                   gives only ~29 % of SIM_WIND_SPD at 5 m)
=================  ==========================================================================
"""

from __future__ import annotations

import contextlib
import fcntl
import math
import os
import random
import socket
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Final

__all__ = [
    "DEFAULTS_NAME",
    "MAX_INSTANCES",
    "SITL_ENV",
    "Home",
    "InstanceLease",
    "SitlError",
    "SitlSpec",
    "compass_heading_deg",
    "home_of",
    "instance_ports",
    "lease_instances",
    "parm_text",
    "plan_instances",
    "resolve_binary",
    "resolve_defaults",
    "serial_port",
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
#: SIM_WIND_TC written for a scenario's (constant) wind, s: see the module docstring.
WIND_TC_S: Final[float] = 1.0


class SitlError(ValueError):
    """Bad SITL set-up (binary, defaults file, heading, instances); names what is wrong."""


# ---------------------------------------------------------------- binary and defaults
def resolve_binary(flag: str | None, env: Mapping[str, str] | None = None) -> Path:
    """The SITL binary: ``--sitl-binary`` if given, else ``$SWARM_SITL_ARDUCOPTER``.

    Raises SitlError naming the flag and the variable when neither is set, or when the
    file does not exist or is not executable."""
    env = os.environ if env is None else env
    if flag:
        where, value = "--sitl-binary", flag
    elif env.get(SITL_ENV):
        where, value = SITL_ENV, env[SITL_ENV]
    else:
        raise SitlError("--autopilot arducopter-sitl needs the ArduCopter SITL binary: give "
                        f"--sitl-binary PATH or set {SITL_ENV} (neither is set)")
    path = Path(value).expanduser()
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


def _ports_free(instance: int) -> bool:
    """True when every port of ``instance`` can be bound on all interfaces now (SITL
    binds 0.0.0.0, so a port taken on any address counts as taken)."""
    tcp, udp = instance_ports(instance)
    for kind, ports in ((socket.SOCK_STREAM, tcp), (socket.SOCK_DGRAM, udp)):
        for port in ports:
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


def lease_instances(count: int, *, limit: int = MAX_INSTANCES, lock_dir: Path | None = None,
                    rng: random.Random | None = None,
                    exclude: Iterable[int] = ()) -> InstanceLease:
    """Pick ``count`` instance numbers in [0, limit) whose ports are free and whose lock
    files no one else holds, scanning from a random start (so that parallel launches
    try different numbers first).

    Raises SitlError when fewer than ``count`` are free (naming how many were)."""
    if count < 1:
        raise SitlError(f"need at least one SITL instance, got {count}")
    if count > limit:
        raise SitlError(f"{count} UAVs but only {limit} SITL instance numbers (0-{limit - 1})")
    lock_dir = default_lock_dir() if lock_dir is None else Path(lock_dir)
    lock_dir.mkdir(parents=True, exist_ok=True)
    rng = rng or random.Random()
    skip = {int(i) for i in exclude}
    start = rng.randrange(limit)
    got: list[int] = []
    files: list[IO[bytes]] = []
    for k in range(limit):
        n = (start + k) % limit
        if n in skip:
            continue
        f = open(lock_dir / f"instance-{n}.lock", "wb")  # noqa: SIM115 - kept for the lease
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.close()
            continue
        if not _ports_free(n):
            fcntl.flock(f, fcntl.LOCK_UN)
            f.close()
            continue
        got.append(n)
        files.append(f)
        if len(got) == count:
            return InstanceLease(got, files)
    InstanceLease(got, files).release()
    raise SitlError(f"only {len(got)} of the {count} SITL instances needed are free among "
                    f"0-{limit - 1} (their TCP 5760/5762/5763 + 10 N or UDP 5500-5505 + 10 N "
                    "ports are in use, or another swarm up holds them)")


# ---------------------------------------------------------------- wind and parm files
def wind_params(wind: Any) -> dict[str, float]:
    """The scenario's ``[wind]`` (a :class:`swarm.config.WindConfig`) as SITL parameters
    (see the module docstring for the mapping and what it does not reproduce)."""
    east, north = float(wind.mean_mps[0]), float(wind.mean_mps[1])
    speed = math.hypot(east, north)
    from_deg = math.degrees(math.atan2(-east, -north)) % 360.0 if speed > 0 else 0.0
    turb = math.sqrt(2.0) * float(wind.gust_max_mps) / 3.0
    return {
        "SIM_WIND_SPD": round(speed, 4),
        "SIM_WIND_DIR": round(from_deg, 3),
        "SIM_WIND_TURB": round(turb, 4),
        "SIM_WIND_TC": WIND_TC_S,
        "SIM_WIND_T": 1.0,
    }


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

    def write_parm(self) -> Path:
        """Create ``workdir`` and write this instance's parameter file into it."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        text = parm_text(dict(self.params), comment=(
            f"fovswarm: {self.agent} (sysid {self.sysid}, SITL instance {self.instance}); "
            "the scenario's [wind], see bridges/sitl.py"))
        self.parm_path.write_text(text, encoding="utf-8")
        return self.parm_path


def plan_instances(scenario: Any, *, binary: Path, defaults: Path | None,
                   instances: Sequence[int], run_dir: Path,
                   heading_deg: float | None = None) -> list[SitlSpec]:
    """One :class:`SitlSpec` per UAV of ``scenario`` (scenario order), UAV k on
    ``instances[k]``, home at its start position, facing ``heading_deg`` (compass, every
    UAV) or its scenario yaw (None), in ``run_dir/sitl/<agent>/``."""
    agents = scenario.agents
    if len(instances) != len(agents):
        raise SitlError(f"{len(agents)} UAVs but {len(instances)} SITL instances")
    if len(set(instances)) != len(instances):
        raise SitlError(f"SITL instance numbers repeat: {list(instances)}")
    origin = (scenario.origin.lat_deg, scenario.origin.lon_deg, scenario.origin.alt_m)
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
