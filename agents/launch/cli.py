"""``swarm up``'s command line: its flags (a contract: tests and tools use them), their
checks, and :func:`main`/:func:`run_up`."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from agents.launch.plan import (
    AUTOPILOTS,
    PACK_HOSTS_PER_CORE,
    PACK_SINGLE_MAX_UAVS,
    ROUTER_MIN_UAVS,
    SITL_AUTOPILOTS,
    UpConfig,
    auto_pack,
)
from agents.launch.run import Launch

if TYPE_CHECKING:
    from swarm.config import Scenario

__all__ = ["build_parser", "config_from_args", "main", "run_up"]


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
                   help="vehicle back-end: sim (swarm vehicles, the default), "
                   "arducopter-sitl (one ArduCopter SITL per UAV) or px4-sih (one PX4 SITL "
                   "with its SIH physics per UAV)")
    p.add_argument("--px4-dir", metavar="DIR", default=None,
                   help="the unpacked PX4 SITL (bin/px4 and etc/; default: $SWARM_SITL_PX4)")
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
    p.add_argument("--pack", default="auto", metavar="K|auto",
                   help="agents and bridges per host process, each host on one zenoh session "
                   "(1: one process per agent, as on real UAVs; auto, the default: 1 up to "
                   f"{PACK_SINGLE_MAX_UAVS} UAVs, else about {PACK_HOSTS_PER_CORE} hosts "
                   "per core; faster than real time by the load UAVs x --speed, so that "
                   "paper at --speed 4 is one host of 4)")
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
    sitl_binary, sitl_defaults, px4_dir = _sitl_args(ns, scenario, mavlink)
    # --secure runs each agent with its own identity: auto means one per process then
    pack = 1 if ns.secure and ns.pack == "auto" else _pack_arg(ns.pack, len(scenario.ids), ns.speed)
    if pack > 1 and ns.secure:
        raise ValueError("--pack > 1 and --secure exclude each other (an agent host would "
                         "need every one of its agents' identities)")
    from logs.foxglove_live import check_foxglove_arguments

    check_foxglove_arguments(ns)
    return UpConfig(scenario=ns.scenario, duration_s=ns.duration, speed=ns.speed,
                    out_dir=Path(ns.out) if ns.out else None, record=not ns.no_record,
                    router=router, mesh=ns.mesh, mavlink=mavlink,
                    position_source=ns.position_source, autopilot=ns.autopilot,
                    sitl_binary=sitl_binary, sitl_defaults=sitl_defaults,
                    sitl_heading_deg=ns.sitl_heading, px4_dir=px4_dir,
                    secure=ns.secure, json=ns.json, start_timeout_s=ns.start_timeout,
                    start_gate_timeout_s=ns.start_gate_timeout,
                    foxglove=ns.foxglove, allow_control=ns.allow_control,
                    foxglove_backlog=ns.foxglove_backlog, pack=pack)


def _pack_arg(text: str, n_uavs: int, speed: float = 1.0) -> int:
    """``--pack``: a whole number >= 1 or ``auto`` (:func:`agents.launch.plan.auto_pack`)."""
    if text == "auto":
        return auto_pack(n_uavs, os.cpu_count(), speed)
    try:
        k = int(text)
    except ValueError:
        k = 0
    if k < 1:
        raise ValueError(f"--pack must be a whole number >= 1 or 'auto', got {text!r}")
    return k


def _sitl_args(ns: argparse.Namespace, scenario: Scenario, mavlink: dict[str, str],
               ) -> tuple[Path | None, Path | None, Path | None]:
    """Check the ``--autopilot``/``--sitl-*``/``--px4-dir`` options; (ArduCopter binary,
    defaults, PX4 directory) for SITL.

    ValueError (bridges.sitl.SitlError) naming the option and what is wrong."""
    from bridges import sitl

    ardu_opts = [flag for flag, value in (("--sitl-binary", ns.sitl_binary),
                                          ("--sitl-defaults", ns.sitl_defaults),
                                          ("--sitl-heading", ns.sitl_heading))
                 if value is not None]
    if ns.autopilot != "arducopter-sitl" and ardu_opts:
        raise sitl.SitlError(f"{', '.join(ardu_opts)} need(s) --autopilot arducopter-sitl"
                             + (" (SIH boots every copter facing north; the bridge turns it "
                                "to the scenario's yaw)" if ns.autopilot == "px4-sih" else ""))
    if ns.autopilot != "px4-sih" and ns.px4_dir is not None:
        raise sitl.SitlError("--px4-dir needs --autopilot px4-sih")
    if ns.autopilot not in SITL_AUTOPILOTS:
        return None, None, None
    if mavlink:
        raise sitl.SitlError(f"--mavlink flies external vehicles; it excludes --autopilot "
                             f"{ns.autopilot} (which starts its own)")
    if ns.speed != 1.0:
        # The bridges stamp every state with the wall clock, and the agents take their
        # filter's, acceleration limit's and leader reference's durations from the stamps
        # of their samples: at --speedup N the firmware would fly N times faster than the
        # law thinks (the tags' TDMA slots and the bridges' timeouts too).
        raise sitl.SitlError(
            f"--speed {ns.speed:g}: --autopilot {ns.autopilot} runs at --speed 1 only "
            "(SITL's speed-up would scale the firmware's clock, but the bridges stamp "
            "positions with the wall clock and the agents' filter, limits and leader "
            "reference run on those stamps)")
    if ns.autopilot == "px4-sih":
        return None, None, _px4_dir(ns, scenario)
    if ns.sitl_heading is not None:
        sitl.home_of((0.0, 0.0), 0.0, (0.0, 0.0, 0.0), ns.sitl_heading)  # range check
    binary = sitl.resolve_binary(ns.sitl_binary)
    if len(scenario.ids) > sitl.MAX_INSTANCES:
        raise sitl.SitlError(f"scenario {ns.scenario!r} has {len(scenario.ids)} UAVs; "
                             f"--autopilot arducopter-sitl runs at most {sitl.MAX_INSTANCES}")
    return binary, sitl.resolve_defaults(binary, ns.sitl_defaults), None


def _px4_dir(ns: argparse.Namespace, scenario: Scenario) -> Path:
    """``--autopilot px4-sih``: the scenario flyable on SIH (no wind, at most as many UAVs
    as PX4 instances) and the PX4 directory resolved; SitlError naming what is wrong."""
    from bridges import px4_sih, sitl

    px4_sih.Px4Sih.check_scenario(scenario)
    most = px4_sih.LIMIT - px4_sih.FIRST_INSTANCE
    if len(scenario.ids) > most:
        raise sitl.SitlError(
            f"scenario {ns.scenario!r} has {len(scenario.ids)} UAVs; --autopilot px4-sih "
            f"runs at most {most} (PX4 instances {px4_sih.FIRST_INSTANCE}-{px4_sih.LIMIT - 1})")
    return px4_sih.resolve_px4_dir(ns.px4_dir)


def run_up(cfg: UpConfig) -> int:
    """Run one swarm; returns the exit code (see the package docstring)."""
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
