"""``swarm agent`` (also ``python -m agents.agent``): one agent until SIGINT/SIGTERM, or
with ``--ids`` an agent host: K agents (K :class:`~agents.agent.runtime.AgentRuntime`
objects) in one process on one shared zenoh session, for simulating a swarm on one
machine or a ground computer."""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["build_parser", "main", "parse_ids"]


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
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--id", help="this agent's id (as in the scenario)")
    who.add_argument("--ids", metavar="ID,ID,...",
                     help="an agent host: these agents in one process on one zenoh session "
                     "(comma-separated ids of the scenario)")
    p.add_argument("--scenario", required=True, help="built-in scenario name or TOML path")
    p.add_argument(
        "--position-source",
        choices=("uwb", "mavlink"),
        default="uwb",
        help="own position from the uwb key, or scenario_pos_m of the bridge's state (default uwb)",
    )
    p.add_argument(
        "--velocity-source",
        choices=("filter", "autopilot"),
        default="filter",
        help="own velocity for the law's look-ahead: the position filter's (default), or, "
        "with --position-source mavlink, the autopilot's estimate (the state's "
        "local_vel_mps, from the same estimator as its position)",
    )
    p.add_argument(
        "--stale",
        type=float,
        default=None,
        metavar="S",
        help="age (s) after which data is stale (default: the scenario's safety.stale_s)",
    )
    p.add_argument(
        "--own-wait",
        type=float,
        default=None,
        metavar="S",
        help="own samples handled more than S after they were sent, for S on end, hold "
             "the agent (default: the scenario's safety.own_wait_s)",
    )
    p.add_argument(
        "--own-clock-rate",
        type=float,
        default=None,
        metavar="X",
        help="the own samples' clock runs X s per s of this host's (simulated vehicles at "
             "swarm up --speed X: X); default: fitted from the samples",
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


def parse_ids(args: argparse.Namespace) -> list[str]:
    """The agents of this process: ``--id``, or ``--ids`` split on commas (ValueError
    naming the flag on an empty or repeated id)."""
    if args.id is not None:
        return [args.id]
    ids = [x.strip() for x in args.ids.split(",")]
    if any(not x for x in ids):
        raise ValueError(f"--ids: an empty id in {args.ids!r}")
    repeated = sorted({x for x in ids if ids.count(x) > 1})
    if repeated:
        raise ValueError(f"--ids: repeated id(s) {', '.join(repeated)}")
    return ids


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm agent``: run one agent (``--id``) or an agent host (``--ids``) until
    SIGINT/SIGTERM (exit code 0).

    Prints ``ready agent <id> swarm <swarm>`` on stdout per agent once its subscriptions
    and liveliness token are declared. In a host, an agent whose worker dies leaves the
    others flying (its death is logged and the exit code says so at the stop). Exit
    codes: 0 clean stop, 1 bus failure or a dead worker, 2 bad arguments or scenario.
    """
    from agents.agent.resume import default_state_dir
    from swarm import bus as busmod
    from swarm.clock import check_known_rate
    from swarm.config import ConfigError, load_scenario
    from swarm.process import setup_logging, stop_on_signals

    args = build_parser().parse_args(argv)
    setup_logging(args, tag=args.id or f"host-{args.ids.split(',')[0]}")
    try:
        ids = parse_ids(args)
        scenario = load_scenario(args.scenario, force=args.force)
        for agent_id in ids:
            scenario.agent_index(agent_id)
        if args.stale is not None and not (math.isfinite(args.stale) and args.stale > 0):
            raise ValueError(f"--stale must be a number of seconds > 0, got {args.stale}")
        check_known_rate("--own-clock-rate", args.own_clock_rate)
        if not (math.isfinite(args.status_hz) and args.status_hz > 0):
            raise ValueError(f"--status-hz must be > 0, got {args.status_hz}")
        opts = busmod.options_from_args(args)
    except (ConfigError, KeyError, ValueError) as exc:
        text = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"swarm agent: {text}", file=sys.stderr)
        return 2

    state_dir = None if args.no_resume else (args.state_dir or default_state_dir())
    if args.velocity_source == "autopilot" and args.position_source != "mavlink":
        print("swarm agent: --velocity-source autopilot needs --position-source mavlink "
              "(the velocity comes with the autopilot's position)", file=sys.stderr)
        return 2
    kwargs = {"position_source": args.position_source, "stale_s": args.stale,
              "own_wait_s": args.own_wait, "own_clock_rate": args.own_clock_rate,
              "velocity_source": args.velocity_source,
              "status_hz": args.status_hz, "state_dir": state_dir}
    with stop_on_signals() as stop:
        try:
            if args.id is not None:
                return _run_one(scenario, args.id, opts, kwargs, stop)
            return _run_host(scenario, ids, opts, kwargs, stop)
        except busmod.BusError as exc:
            print(f"swarm agent: {exc}", file=sys.stderr)
            return 1


def _run_one(scenario: Any, agent_id: str, opts: Any, kwargs: dict[str, Any],
             stop: threading.Event) -> int:
    """One agent on its own session (the real deployment: one process per UAV)."""
    from agents.agent.runtime import AgentRuntime
    from swarm.process import settle_heap

    with AgentRuntime(scenario, agent_id, opts, **kwargs) as agent:
        print(f"ready agent {agent_id} swarm {scenario.swarm}", flush=True)
        settle_heap()
        return agent.run(stop)


def _run_host(scenario: Any, ids: list[str], opts: Any, kwargs: dict[str, Any],
              stop: threading.Event) -> int:
    """K agents on one session that this host owns: opened in order (each prints its
    ready line), watched until ``stop``, closed in reverse order before the session.
    A dead worker is logged once and its agent closed (its final command sent); the
    others fly on. Returns 1 if any worker died, else 0."""
    from agents.agent.runtime import AgentRuntime, agent_logger
    from swarm import bus as busmod
    from swarm.process import settle_heap

    with contextlib.ExitStack() as stack:
        bus = stack.enter_context(busmod.Bus.open(opts))
        agents: list[AgentRuntime] = []
        for agent_id in ids:
            agent = stack.enter_context(AgentRuntime(scenario, agent_id, bus=bus, **kwargs))
            agents.append(agent)
            print(f"ready agent {agent_id} swarm {scenario.swarm}", flush=True)
        settle_heap()
        dead: list[str] = []
        while not stop.wait(0.5):
            for agent in agents:
                if agent.agent_id not in dead and not agent.running:
                    dead.append(agent.agent_id)
                    agent_logger(agent.agent_id).error(
                        "worker thread ended unexpectedly; the host's other agents fly on")
                    agent.close()
        if dead:
            print(f"swarm agent: worker died: {', '.join(dead)}", file=sys.stderr)
        return 1 if dead else 0
