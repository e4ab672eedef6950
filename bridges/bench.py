"""``swarm bench mavlink [--json]``: MAVLink bridge CPU use and setpoint-stream jitter.

For N in (4, 16): one ``swarm vehicles`` process with N simulated vehicles and N
``swarm bridge mavlink`` processes streaming at 50 Hz (not armed: the stream starts after
discovery; the failsafe is pushed out of the window). The vehicle process records each
SET_POSITION_TARGET_LOCAL_NED with the kernel's receive stamp (SO_TIMESTAMPNS, so its own
loop's load does not count against the bridge; its ``--trace``); from those we
report the interval statistics (p50/p99 of the interval, p99 of |interval - 20 ms|) and
each bridge's CPU use (user + system CPU time from /proc over the window / wall time).
Target: interval jitter p99 <= 5 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from swarm.process import cpu_seconds

__all__ = ["main", "run_case"]


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _scenario(n: int, path: Path) -> None:
    from swarm.config import AgentConfig, dump_scenario, load_scenario

    base = load_scenario("paper")
    sectors = base.agents[0].sectors
    agents = [AgentConfig(id=f"uav{k + 1}", role="leader" if k == n - 1 else "follower",
                          start_pos_m=(4.5 * k, 0.0), yaw_rad=0.0, sectors=sectors)
              for k in range(n)]
    edges = [(k, k + 1) for k in range(n - 1)]
    path.write_text(dump_scenario(name=f"bench{n}", agents=agents, edges=edges, base=base))


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGINT)
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(5)


def run_case(n: int, *, rate_hz: float = 50.0, window_s: float = 5.0) -> dict[str, Any]:
    """Run one case (see the module docstring) and return its figures."""
    import numpy as np

    from swarm.bus import Bus, BusOptions

    with tempfile.TemporaryDirectory(prefix="swarm-bench-mav-") as tmp_name:
        tmp = Path(tmp_name)
        scen = tmp / "bench.toml"
        _scenario(n, scen)
        trace = tmp / "trace.jsonl"
        endpoint = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
        base = _free_port(socket.SOCK_DGRAM)
        py = sys.executable
        procs: list[subprocess.Popen[bytes]] = []
        devnull = subprocess.DEVNULL
        with Bus.open(BusOptions(listen=(endpoint,))):
            try:
                veh = subprocess.Popen([py, "-m", "bridges.vehicle", "--scenario", str(scen),
                                        "--base-port", str(base), "--no-uwb", "--trace",
                                        str(trace)], stdout=subprocess.PIPE, stderr=devnull,
                                       start_new_session=True)
                procs.append(veh)
                assert veh.stdout is not None
                veh.stdout.readline()  # the ready line
                bridges = []
                for k in range(n):
                    b = subprocess.Popen(
                        [py, "-m", "bridges.mavlink", "--id", f"uav{k + 1}", "--scenario",
                         str(scen), "--mavlink", f"udpout:127.0.0.1:{base + 10 * k}",
                         "--rate", str(rate_hz), "--failsafe-timeout", "1e6",
                         "--connect", endpoint], stdout=devnull, stderr=devnull,
                        start_new_session=True)
                    procs.append(b)
                    bridges.append(b)
                time.sleep(3.0)  # start-up: discovery and telemetry requests (not measured)
                cpu0 = [cpu_seconds(b.pid) for b in bridges]
                t0 = time.monotonic()
                t0_ns = time.monotonic_ns()
                time.sleep(window_s)  # the measurement window itself
                wall = time.monotonic() - t0
                cpu1 = [cpu_seconds(b.pid) for b in bridges]
                t1_ns = time.monotonic_ns()
            finally:
                for p in reversed(procs):
                    _stop(p)
        arrivals: dict[int, list[int]] = {}
        for line in trace.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            if rec.get("k") == "sp" and t0_ns <= rec["t_ns"] <= t1_ns:
                arrivals.setdefault(rec["v"], []).append(rec["t_ns"])
    intervals = np.concatenate([np.diff(np.array(v)) / 1e6 for v in arrivals.values()
                                if len(v) > 1]) if arrivals else np.array([])
    period_ms = 1000.0 / rate_hz
    cpu = [(c1 - c0) / wall for c0, c1 in zip(cpu0, cpu1, strict=True)]
    return {
        "vehicles": n,
        "rate_hz": rate_hz,
        "window_s": round(wall, 3),
        "setpoints": int(intervals.size + len(arrivals)),
        "vehicles_streaming": len(arrivals),
        "interval_p50_ms": _pct(intervals, 50),
        "interval_p99_ms": _pct(intervals, 99),
        "jitter_p99_ms": (round(float(np.percentile(np.abs(intervals - period_ms), 99)), 3)
                          if intervals.size else None),
        "bridge_cpu_mean_pct": round(100 * float(np.mean(cpu)), 2),
        "bridge_cpu_max_pct": round(100 * float(np.max(cpu)), 2),
    }


def _pct(values: Any, q: float) -> float | None:
    import numpy as np

    return round(float(np.percentile(values, q)), 3) if len(values) else None


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bench mavlink``: print the figures (a table, or JSON with --json)."""
    p = argparse.ArgumentParser(prog="swarm bench mavlink", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 16])
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--window", type=float, default=5.0, help="measurement window, s")
    args = p.parse_args(argv)
    results = [run_case(n, rate_hz=args.rate, window_s=args.window) for n in args.sizes]
    if args.json:
        print(json.dumps({"bench": "mavlink", "target_jitter_p99_ms": 5.0, "cases": results}))
        return 0
    print(f"MAVLink bridge at {args.rate:g} Hz (target jitter p99 <= 5 ms)")
    for r in results:
        print(f"  {r['vehicles']:>3} vehicles: interval p50 {r['interval_p50_ms']} ms, "
              f"p99 {r['interval_p99_ms']} ms, jitter p99 {r['jitter_p99_ms']} ms; bridge CPU "
              f"mean {r['bridge_cpu_mean_pct']} %, max {r['bridge_cpu_max_pct']} % "
              f"({r['setpoints']} setpoints, {r['vehicles_streaming']} streaming)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
