"""The ``swarm`` command: a thin dispatcher to each package's ``main(argv)``.

Every subcommand lives in the module that owns its logic; this file only maps words
to modules, so ``swarm --help`` works without importing zenoh, pymavlink or mcap.
"""

from __future__ import annotations

import importlib
import logging
import os
import sys
from collections.abc import Sequence

# word -> (module, function, one-line help). Nested groups map a second word.
_COMMANDS: dict[str, tuple[str, str, str]] = {
    "check": ("swarm.tools", "check_main", "stability report of a scenario or edge list"),
    "simulate": ("swarm.tools", "simulate_main", "batch simulation of a scenario, with a verdict"),
    "router": ("swarm.bus", "router_main", "run a zenoh router for multi-host set-ups"),
    "agent": ("agents.agent.cli", "main", "per-UAV agent daemon (FOV control)"),
    "up": ("agents.launch", "main", "run a whole swarm on this machine, record and report"),
    "monitor": ("agents.monitor", "main", "ground-station live view"),
    "vehicles": ("bridges.vehicle", "main", "simulated MAVLink vehicles (and their UWB tags)"),
    "sitl-tags": ("bridges.sitl", "tags_main",
                  "simulated UWB tags of ArduCopter SITL copters, from SITL's ground truth"),
    "sitl-wind": ("bridges.sitl", "wind_main", "the scenario's gusts set on ArduCopter SITL"),
    "record": ("logs.recorder", "main", "record the swarm's traffic to MCAP"),
    "replay": ("logs.replay", "main", "replay an MCAP recording onto zenoh, or --verify it"),
    "report": ("logs.report", "main", "figures and a verdict from an MCAP recording"),
}
_GROUPS: dict[str, dict[str, tuple[str, str, str]]] = {
    "scenario": {
        "new": ("swarm.tools", "scenario_new_main", "write a valid scenario for N UAVs"),
    },
    "bridge": {
        "mavlink": ("bridges.mavlink", "main", "bridge commands to an ArduPilot/PX4 autopilot"),
        "uwb": ("bridges.uwb", "main", "publish a Pozyx UWB tag's position"),
    },
    "bench": {
        "bus": ("agents.bench.bus", "main", "zenoh CPU per sample by burst, express, subscription"),
        "core": ("swarm.bench", "main", "control-step and batch-simulator speed"),
        "latency": ("agents.bench.latency", "main", "zenoh floor and uwb->cmd pipeline latency"),
        "mavlink": ("bridges.bench", "main", "bridge CPU use and setpoint jitter"),
        "record": ("logs.bench", "main", "recorder and replay throughput"),
        "scale": ("agents.bench.scale", "main", "swarm up with N UAVs: links, latency, CPU"),
        "soak": ("agents.bench.soak", "main", "long swarm up: RSS of every process, loss, links"),
    },
    "log": {
        "recover": ("logs.recorder", "recover_main", "make a valid MCAP from a crashed recording"),
    },
    "foxglove": {
        "layout": ("logs.foxglove_live", "layout_main", "write a Foxglove layout (import once)"),
        "serve": ("logs.foxglove_live", "serve_main", "serve a swarm's bus to Foxglove"),
        "render": ("logs.foxglove_live", "render_main", "draw a recorded scene from above"),
    },
    "keys": {
        "init": ("swarm.security", "keys_init_main", "make a CA, certificates and zenoh configs"),
    },
}


def _usage() -> str:
    lines = ["usage: swarm <command> [options]", "", "commands:"]
    for word, (_, _, text) in _COMMANDS.items():
        lines.append(f"  {word:<18} {text}")
    for group, subs in _GROUPS.items():
        for word, (_, _, text) in subs.items():
            lines.append(f"  {group + ' ' + word:<18} {text}")
    lines.append("")
    lines.append("'swarm <command> --help' shows a command's options.")
    return "\n".join(lines)


def _dispatch(target: tuple[str, str, str], argv: list[str]) -> int:
    module_name, func_name, _ = target
    func = getattr(importlib.import_module(module_name), func_name)
    return int(func(argv) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``swarm`` console script; returns the process exit code."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help", "help"}:
        print(_usage())
        return 0 if args else 2
    word, rest = args[0], args[1:]
    if word in _COMMANDS:
        return _dispatch(_COMMANDS[word], rest)
    if word in _GROUPS:
        subs = _GROUPS[word]
        if not rest or rest[0] not in subs:
            names = ", ".join(subs)
            print(f"swarm {word}: expected one of: {names}", file=sys.stderr)
            return 2
        return _dispatch(subs[rest[0]], rest[1:])
    print(f"swarm: unknown command {word!r}\n\n{_usage()}", file=sys.stderr)
    return 2


def run() -> None:
    """The process entry (the ``swarm`` script, ``python -m swarm.cli``): :func:`main`,
    then the exit code, without Python's interpreter finalization.

    Every command has closed its zenoh sessions, files and MAVLink links when ``main``
    returns, but zenoh's native threads (and, in a host, a bridge's thread past its join
    timeout) may still come back into Python. On Python < 3.14 a thread that takes the
    GIL back while the interpreter finalizes is ended with ``pthread_exit``, whose forced
    unwind through a Rust frame aborts the process (``FATAL: exception not rethrown``,
    SIGABRT: a bridge host's exit code -6 once at the end of a 16-UAV run; PyO3 issues
    #4874, #6084). Leaving with ``os._exit`` after flushing skips that window. An
    exception out of ``main`` still exits the normal way, with its traceback."""
    code = main()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing left to say there
            pass
    os._exit(code)


if __name__ == "__main__":
    run()
