"""PX4 SITL with its built-in SIH physics as a vehicle backend of ``swarm up``
(``--autopilot px4-sih``): the :class:`bridges.sitl.Backend` for PX4.

The firmware: PX4 v1.15.2 built ``px4_sitl_sih`` (../shared/sitl/px4/README.md), a
directory ``DIR`` holding ``bin/px4`` and ``etc/`` (the ROMFS) as the archive unpacks;
``--px4-dir DIR`` or ``$SWARM_SITL_PX4`` (:func:`resolve_px4_dir`). One instance per UAV:
``DIR/bin/px4 -i N -d DIR/etc`` run in ``<run>/sitl/<agent>/`` (PX4 writes its
parameters, dataman and ``log/*.ulg`` in its cwd; they are kept), airframe 10040
``sihsim_quadx``, MAVLink system id ``N + 1``.

Start-up hooks: PX4's rcS sources ``px4-rc.params`` and ``px4-rc.mavlink`` from the
first directory on PATH that has them; each instance gets its own in
``<workdir>/rc-hook/`` (:meth:`Px4Spec.hook_files`), put first on its PATH:

- ``px4-rc.params`` (after the airframe, before the simulator starts): the home altitude
  ``SIH_LOC_H0`` (PX4 v1.15.2 does not read ``PX4_HOME_ALT``) and :data:`PARAMS`;
  the home latitude/longitude go in ``PX4_HOME_LAT``/``PX4_HOME_LON`` as integers in
  degE7 (the only form v1.15.2 reads; a decimal is truncated to whole degrees);
- ``px4-rc.mavlink``, instead of PX4's own: the links below. PX4's own sends its API
  link to UDP 14549 for every instance from 10 on (one port shared by all), and its
  first partner is kept for good (a bridge restarted on another port would hear
  nothing), so each instance here sends to ports of its own that the bridge and the
  tags bind.

Links of instance N (UDP, 127.0.0.1; PX4 binds the first port, sends to the second):

==============  =================  ==============================================
ground station  18570 + N -> 14550 PX4's own GCS link (QGroundControl may listen)
bridge (API)    14580 + N -> 14600 + N  ``-m custom``: only the streams the bridge asks
                                   for with SET_MESSAGE_INTERVAL (and heartbeats,
                                   acks, status texts); the bridge listens:
                                   ``udpin:127.0.0.1:<14600 + N>``
ground truth    19450 + N -> 19410 + N  SIH's display link: HIL_STATE_QUATERNION (the
                                   simulator's true state) at the scenario's UWB
                                   rate, for ``swarm sitl-tags --autopilot px4-sih``
==============  =================  ==============================================

``swarm up`` leases instance numbers 10-19 (:data:`FIRST_INSTANCE`, :data:`LIMIT`):
0-9 are left to PX4 run by hand with its stock ports (14540 + N, 14580 + N, 18570 + N).

What SIH is not (measured, see the README there): it has no wind model (a scenario
with wind is refused, :meth:`Px4Sih.check_scenario`), and every copter boots facing
north (no home heading: the bridge turns it to the scenario's yaw during take-off).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

from bridges.sitl import Backend, SitlError, TruthLink, check_instances, flag_or_env, parm_text

__all__ = [
    "FIRST_INSTANCE",
    "LIMIT",
    "PARAMS",
    "PX4_ENV",
    "Px4Sih",
    "Px4Spec",
    "px4_ports",
    "resolve_px4_dir",
]

#: Environment variable naming the unpacked PX4 SITL directory (``--px4-dir`` wins).
PX4_ENV: Final[str] = "SWARM_SITL_PX4"
AIRFRAME: Final[int] = 10040  # sihsim_quadx
FIRST_INSTANCE: Final[int] = 10
LIMIT: Final[int] = 20
#: PX4's line once its start-up script has run (its MAVLink links are up by then).
READY_WORDS: Final[tuple[str, ...]] = ("Startup script returned successfully",)
#: Parameters every instance gets (px4-rc.params), beyond the home altitude:
#: - COM_OBL_RC_ACT 5: offboard lost (no setpoint for COM_OF_LOSS_T) -> Hold
#:   (AUTO.LOITER). The default 0 (Position mode) needs an RC stick there is none of;
#:   Hold is the last layer below the bridge's own watchdog: the copter stops where it is.
#: - COM_OF_LOSS_T 1 s: PX4's default, written so that the failsafe is explicit.
#: - MPC_XY_VEL_I_ACC 2.0 (default 0.4), MPC_XY_VEL_P_ACC 2.5 (default 1.8): the
#:   horizontal velocity loop tuned for this airframe, as one tunes a real copter. SIH's
#:   quadrotor has linear drag (SIH_KDV 1, left as it is) that the default gains leave
#:   to a slow integrator: measured (tests/sitl/_px4fly.py, steps 0.5/1/2 m/s and a ramp
#:   to 1.5 m/s) 0.42/0.92/1.80 m/s after 4-5 s (10-20 % short), half-rise 0.6 s, and
#:   the paper broke all three links (-0.75, -0.65, -0.92 m) with mavlink positions.
#:   Tuned: 0.51/1.02/1.99 m/s, half-rise 0.44 s, 90 % at 0.9-1.1 s, overshoot <= 8 %.
#: - EKF2's sensor noise set to SIH's own (sih.cpp: gyro 0.14/0.07/0.03 rad/s, accel
#:   0.5/1.7/1.4 m/s2 per 250 Hz sample, GPS 0.2 m and 0.06-0.08 m/s white at 20 Hz with
#:   no delay), as one sets EKF2 to a real airframe's sensors: EKF2_GYR_NOISE 0.1
#:   (default 0.015), EKF2_ACC_NOISE 1.0 (0.35), EKF2_GPS_P_NOISE 0.2 (0.5),
#:   EKF2_GPS_V_NOISE 0.1 (0.3), EKF2_GPS_DELAY 0 (110 ms). With the defaults EKF2
#:   trusted a gyro ten times noisier than it assumed: its horizontal velocity was
#:   0.28-0.38 m/s RMS off the truth (slowly: a tilt error leaking gravity; along north
#:   it followed only 0.05-0.2 of the true velocity), and PX4's velocity loop, which
#:   flies that estimate, let the copters wander by as much; the paper's links broke
#:   with the autopilot's positions and held by 0.017 m with the simulator's. Set:
#:   0.13-0.15 m/s and position 0.07-0.09 m RMS off (was 0.15-0.26 m), and the paper
#:   held every link on the autopilot's positions (+1.19 / +0.63 / +0.20 m).
PARAMS: Final[dict[str, float]] = {"COM_OBL_RC_ACT": 5, "COM_OF_LOSS_T": 1.0,
                                   "MPC_XY_VEL_I_ACC": 2.0, "MPC_XY_VEL_P_ACC": 2.5,
                                   "EKF2_GYR_NOISE": 0.1, "EKF2_ACC_NOISE": 1.0,
                                   "EKF2_GPS_P_NOISE": 0.2, "EKF2_GPS_V_NOISE": 0.1,
                                   "EKF2_GPS_DELAY": 0.0}


def px4_ports(instance: int) -> dict[str, int]:
    """The UDP ports of instance N (module docstring): PX4's ``gcs``, ``api``, ``display``
    and ours, ``bridge`` and ``truth``."""
    n = int(instance)
    if not 0 <= n < 100:
        raise SitlError(f"PX4 instance number {n}: expected 0-99")
    return {"gcs": 18570 + n, "api": 14580 + n, "display": 19450 + n,
            "bridge": 14600 + n, "truth": 19410 + n}


def resolve_px4_dir(flag: str | None, env: Mapping[str, str] | None = None) -> Path:
    """The unpacked PX4 SITL directory: ``--px4-dir`` if given, else ``$SWARM_SITL_PX4``.

    SitlError naming the flag and the variable when neither is set, or when the directory
    has no executable ``bin/px4`` or no ``etc/init.d-posix/rcS``."""
    where, path = flag_or_env(flag, "--px4-dir", PX4_ENV, env,
                              "--autopilot px4-sih needs the PX4 SITL directory (bin/px4 and "
                              f"etc/, as the archive unpacks): give --px4-dir DIR or set {PX4_ENV}")
    binary = path / "bin" / "px4"
    if not binary.is_file() or not os.access(binary, os.X_OK):
        raise SitlError(f"{where}: no executable bin/px4 in {str(path)!r} (unpack "
                        "px4_sitl_sih-*.tar.gz there, or give another with --px4-dir DIR "
                        f"or {PX4_ENV})")
    if not (path / "etc" / "init.d-posix" / "rcS").is_file():
        raise SitlError(f"{where}: no etc/init.d-posix/rcS in {str(path)!r} (PX4's ROMFS, "
                        "unpacked beside bin/)")
    return path.resolve()


def _degE7(deg: float) -> int:
    return round(float(deg) * 1e7)


@dataclass(frozen=True)
class Px4Spec:
    """One UAV's PX4 instance: what to run, where, and how to reach it.

    home: (lat deg, lon deg, alt m AMSL) of the UAV's start position. rate_hz: the ground
    truth's stream rate (the scenario's UWB rate)."""

    agent: str
    index: int
    instance: int
    home: tuple[float, float, float]
    workdir: Path
    px4_dir: Path
    params: tuple[tuple[str, float], ...]
    rate_hz: float

    @property
    def sysid(self) -> int:
        return self.instance + 1  # PX4's MAV_SYS_ID for instance N

    @property
    def ports(self) -> dict[str, int]:
        return px4_ports(self.instance)

    @property
    def bridge_url(self) -> str:
        return f"udpin:127.0.0.1:{self.ports['bridge']}"

    @property
    def hook_dir(self) -> Path:
        return self.workdir / "rc-hook"

    def argv(self) -> list[str]:
        """PX4's command line (run it in ``workdir`` with :meth:`env`)."""
        return [str(self.px4_dir / "bin" / "px4"), "-i", str(self.instance), "-d",
                str(self.px4_dir / "etc")]

    def env(self, base: Mapping[str, str] | None = None) -> dict[str, str]:
        out = dict(os.environ if base is None else base)
        out.update({
            "PATH": f"{self.hook_dir}{os.pathsep}{out.get('PATH', '/usr/bin:/bin')}",
            "PX4_SYS_AUTOSTART": str(AIRFRAME), "PX4_SIMULATOR": "sihsim",
            "PX4_SIM_MODEL": "sihsim_quadx",
            "PX4_HOME_LAT": str(_degE7(self.home[0])), "PX4_HOME_LON": str(_degE7(self.home[1])),
        })
        out.pop("PX4_HOME_ALT", None)  # not read by v1.15.2: the hook sets SIH_LOC_H0
        return out

    def hook_files(self) -> dict[str, str]:
        """name -> text of this instance's start-up hooks (see the module docstring)."""
        p = self.ports
        params = {"SIH_LOC_H0": round(self.home[2], 3), **dict(self.params)}
        lines = [f"param set {name} {float(value):g}"
                 for name, value in _checked(params).items()]
        head = (f"#!/bin/sh\n# fovswarm: {self.agent} (PX4 instance {self.instance}, "
                f"system id {self.sysid}); see bridges/px4_sih.py\n")
        mavlink = [
            "# ground station link (PX4's own)",
            f"mavlink start -x -u {p['gcs']} -r 4000000 -f",
            "# the bridge: only the streams it asks for",
            f"mavlink start -x -u {p['api']} -r 4000000 -f -m custom -o {p['bridge']}",
            "# SIH's ground truth for the simulated UWB tags",
            f"mavlink start -x -u {p['display']} -r 400000 -m custom -o {p['truth']}",
            f"mavlink stream -r {self.rate_hz:g} -s HIL_STATE_QUATERNION -u {p['display']}",
        ]
        return {"px4-rc.params": head + "\n".join(lines) + "\n",
                "px4-rc.mavlink": head + "\n".join(mavlink) + "\n"}

    def prepare(self) -> None:
        """Create ``workdir`` and write the hooks (and a parm-style list of the params)."""
        self.hook_dir.mkdir(parents=True, exist_ok=True)
        for name, text in self.hook_files().items():
            path = self.hook_dir / name
            path.write_text(text, encoding="utf-8")
            path.chmod(0o755)
        (self.workdir / "swarm.parm").write_text(parm_text(
            {"SIH_LOC_H0": self.home[2], **dict(self.params)},
            comment=f"fovswarm: {self.agent}, PX4 instance {self.instance} (set by "
                    "rc-hook/px4-rc.params)"), encoding="utf-8")


def _checked(params: Mapping[str, float]) -> dict[str, float]:
    parm_text(params)  # names and values checked once, the same way as ArduCopter's
    return dict(params)


class Px4Sih(Backend):
    """PX4 SITL with SIH (``--autopilot px4-sih``): see the module docstring."""

    name = "px4-sih"
    label = "PX4 SIH"
    first_instance = FIRST_INSTANCE
    limit = LIMIT
    lock_prefix = "px4-instance"
    ports_text = ("their UDP ports 18570/14580/19450 + N (PX4's) or 14600/19410 + N "
                  "(the bridge's and the tags')")
    ready_what = "did not finish its start-up script"
    #: With PX4's positions the agents take PX4's velocity too (EKF2's, from the same
    #: estimator, LOCAL_POSITION_NED). PX4's velocity loop flies EKF2's velocity, so the
    #: true drift that leaves is invisible in EKF2's position, and the position filter's
    #: derivative of EKF2's position (whose 0.07-0.09 m error changes in about 1 s) fed
    #: the look-ahead that error's rate as well: in the batch simulator fed the errors
    #: recorded on SIH, uav3>uav4 kept +0.17-0.28 m (truth) with the filter's velocity,
    #: +0.24-0.35 m with PX4's (README "Flying PX4 SITL").
    velocity_source = "autopilot"
    #: One CPU per instance. PX4 v1.15.2 SITL, four instances on two cores, now and then
    #: stops running every interval-scheduled work item the moment it arms (simulated
    #: baro, compass, GPS and battery, load_mon, manual_control), then fails safe on the
    #: ground (CI, 2026-12-24). Our reading of its posix timer queue (platforms/posix
    #: drv_hrt.cpp): a callout runs with the queue's lock released and a periodic call is
    #: re-entered after it, so a thread that re-schedules that call meanwhile, from the
    #: other core, enters it twice and the list loses what follows. On one CPU, PX4's
    #: threads (SCHED_FIFO where it may set that) do not run beside the timer thread's
    #: callout. Measured: README "Flying PX4 SITL".
    pin_to_one_cpu = True

    def __init__(self, px4_dir: Path | None = None) -> None:
        self.px4_dir = px4_dir

    def instance_ports(self, instance: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
        return (), tuple(px4_ports(instance).values())

    @staticmethod
    def check_scenario(scenario: Any) -> None:
        """SitlError when the scenario has wind: SIH v1.15.2 has no wind model."""
        wind = scenario.wind
        mean = math.hypot(float(wind.mean_mps[0]), float(wind.mean_mps[1]))
        if mean > 0 or float(wind.gust_max_mps) > 0:
            raise SitlError(
                f"scenario {scenario.name!r} has wind (mean {mean:g} m/s, gusts up to "
                f"{float(wind.gust_max_mps):g} m/s), but PX4's SIH simulator has no wind "
                "model (v1.15.2, nor upstream): fly it on --autopilot arducopter-sitl or sim")

    def plan(self, scenario: Any, *, instances: Sequence[int], run_dir: Path) -> list[Any]:
        from bridges._mav import enu_to_geodetic

        if self.px4_dir is None:
            raise SitlError("PX4 SIH: no PX4 directory resolved")
        self.check_scenario(scenario)
        agents = scenario.agents
        origin = check_instances(scenario, instances, "PX4")
        specs = []
        for k, a in enumerate(agents):
            home = enu_to_geodetic((float(a.start_pos_m[0]), float(a.start_pos_m[1]), 0.0),
                                   origin)
            specs.append(Px4Spec(agent=a.id, index=k, instance=int(instances[k]),
                                 home=(float(home[0]), float(home[1]), float(home[2])),
                                 workdir=Path(run_dir) / "sitl" / a.id,
                                 px4_dir=Path(self.px4_dir), params=tuple(PARAMS.items()),
                                 rate_hz=float(scenario.noise.rate_hz)))
        return specs

    def ready_line(self, line: str) -> bool:
        return any(word in line for word in READY_WORDS)

    def truth_link(self, *, index: int, agent: str, instance: int, host: str,
                   origin: tuple[float, float, float], rate_hz: float) -> TruthLink:
        p = px4_ports(instance)
        return TruthLink(index=index, agent=agent, host=host, port=p["truth"],
                         origin=origin, rate_hz=rate_hz, transport="udp",
                         peer_port=p["display"])
