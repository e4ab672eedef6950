"""``swarm agent`` (also ``python -m agents.agent``): one agent until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``swarm agent`` argument parser (the bus options of :mod:`swarm.bus`, the log
    options of :mod:`swarm.process`)."""
    from swarm import bus as busmod
    from swarm.process import add_log_options

    p = argparse.ArgumentParser(
        prog="swarm agent",
        description="Per-UAV agent daemon: own position and neighbours' poses in, "
        "FOV velocity commands out.",
    )
    p.add_argument("--id", required=True, help="this agent's id (as in the scenario)")
    p.add_argument("--scenario", required=True, help="built-in scenario name or TOML path")
    p.add_argument(
        "--position-source",
        choices=("uwb", "mavlink"),
        default="uwb",
        help="own position from the uwb key, or scenario_pos_m of the bridge's state (default uwb)",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=None,
        metavar="S",
        help="age (s) after which data is stale (default: the scenario's safety.stale_s)",
    )
    p.add_argument("--status-hz", type=float, default=5.0, help="status rate (default 5 Hz)")
    p.add_argument("--state-dir", type=Path, default=None, metavar="DIR",
                   help="where the crash-resume file lives, so that a restarted leader keeps "
                   "its reference phase (default: $XDG_RUNTIME_DIR/fovswarm or "
                   "/tmp/fovswarm-<uid>)")
    p.add_argument("--no-resume", action="store_true",
                   help="no crash-resume file: a restarted agent starts its reference anew")
    p.add_argument("--force", action="store_true", help="load a scenario that fails its checks")
    add_log_options(p)
    busmod.add_bus_arguments(p)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm agent``: run one agent until SIGINT/SIGTERM (exit code 0).

    Prints ``ready agent <id> swarm <swarm>`` on stdout once every subscription and the
    liveliness token are declared. Exit codes: 0 clean stop, 1 bus failure or a dead
    worker, 2 bad arguments or scenario.
    """
    from agents.agent.resume import default_state_dir
    from agents.agent.runtime import AgentRuntime
    from swarm import bus as busmod
    from swarm.config import ConfigError, load_scenario
    from swarm.process import setup_logging, stop_on_signals

    args = build_parser().parse_args(argv)
    setup_logging(args, tag=args.id)
    try:
        scenario = load_scenario(args.scenario, force=args.force)
        scenario.agent_index(args.id)
        if args.stale is not None and not (math.isfinite(args.stale) and args.stale > 0):
            raise ValueError(f"--stale must be a number of seconds > 0, got {args.stale}")
        if not (math.isfinite(args.status_hz) and args.status_hz > 0):
            raise ValueError(f"--status-hz must be > 0, got {args.status_hz}")
        opts = busmod.options_from_args(args)
    except (ConfigError, KeyError, ValueError) as exc:
        text = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"swarm agent: {text}", file=sys.stderr)
        return 2

    state_dir = None if args.no_resume else (args.state_dir or default_state_dir())
    with stop_on_signals() as stop:
        try:
            with AgentRuntime(scenario, args.id, opts, position_source=args.position_source,
                              stale_s=args.stale, status_hz=args.status_hz,
                              state_dir=state_dir) as agent:
                print(f"ready agent {args.id} swarm {scenario.swarm}", flush=True)
                return agent.run(stop)
        except busmod.BusError as exc:
            print(f"swarm agent: {exc}", file=sys.stderr)
            return 1
