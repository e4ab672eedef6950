"""Scale benchmark for ``swarm up`` (run by hand, not in CI; it prints figures).

``python -m agents.bench.scale --agents 8,16,24 [--duration 60] [--layout grid|line]
[--out DIR]`` writes a scenario for each N with ``swarm scenario new --agents N --layout
L``, runs ``swarm up``
on it (one agent and one bridge process per UAV, simulated vehicles, recorder) and prints:

- links held and the smallest margin (the report's verdict, computed from the MCAP);
- the command latency that matters, ``latency_ms.pipeline`` of the report: the UWB sample
  seen by the recorder -> the command computed from it seen by the recorder, both on the
  recorder's clock (p50/p99/max), and the hold/stale event counts;
- CPU per process type during the flight (from ``start`` to ``land``), sampled from
  ``/proc/<pid>/stat`` of the launcher's children: % of one core per process (mean over
  the processes of that type) and the type's total, plus the machine's load.

``--pack K|auto`` is ``swarm up``'s (agents per host process); ``cpu_per_uav_pct`` is
the flight window's total CPU (every process, % of one core) divided by the number of
UAVs. ``--json`` prints only the JSON object of each size (one line each).

A size passes when every link held, the pipeline latency p99 over the flight (from
``start`` to ``land``; the whole run's figure, start-up included, is printed beside it)
is <= 10 ms and nothing was lost on the must-not-lose keys (``lost``: uwb, pose, cmd,
ctl; the latest-wins state and status may drop under congestion: ``lost_latest_wins``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm.process import cpu_seconds

P99_LIMIT_MS = 10.0
#: (role, words that identify it in a child's argv), first match wins
_ROLES = (("vehicles", " vehicles "), ("bridge", " bridge mavlink "), ("agent", " agent "),
          ("recorder", " record "), ("report", " report "), ("router", " router "))


def _role(cmdline: str) -> str:
    for role, words in _ROLES:
        if words in cmdline:
            return role
    return "other"


def _children(ppid: int) -> dict[int, str]:
    """pid -> argv (space-joined) of the live children of ``ppid``."""
    out = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat") as f:
                stat = f.read()
            if int(stat.rsplit(")", 1)[1].split()[1]) != ppid:
                continue
            with open(f"/proc/{entry.name}/cmdline", "rb") as f:
                out[int(entry.name)] = " " + f.read().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError, IndexError):
            continue
    return out


class CpuSampler:
    """CPU time of the launcher and its children between :meth:`begin` and :meth:`end`."""

    def __init__(self, launcher_pid: int) -> None:
        self.pid = launcher_pid
        self._t0: float | None = None
        self._first: dict[int, tuple[str, float]] = {}
        self.result: dict[str, Any] = {}

    def begin(self) -> None:
        procs = _children(self.pid)
        procs[self.pid] = " launcher "
        self._t0 = time.monotonic()
        self._load0 = os.getloadavg()[0]
        for pid, cmd in procs.items():
            cpu_s = cpu_seconds(pid)
            if not math.isnan(cpu_s):
                self._first[pid] = ("launcher" if pid == self.pid else _role(cmd), cpu_s)

    def end(self) -> None:
        if self._t0 is None or self.result:  # not begun, or already ended
            return
        wall_s = time.monotonic() - self._t0
        per_role: dict[str, list[float]] = {}
        for pid, (role, t0) in self._first.items():
            t1 = cpu_seconds(pid)
            if math.isnan(t1):
                continue
            per_role.setdefault(role, []).append((t1 - t0) / wall_s * 100.0)
        self.result = {
            "window_s": wall_s,
            "load1": os.getloadavg()[0],
            "roles": {r: {"n": len(v), "mean_pct": sum(v) / len(v), "total_pct": sum(v)}
                      for r, v in sorted(per_role.items())},
            "total_pct": sum(sum(v) for v in per_role.values()),
        }


def flight_latency_ms(mcap_path: Path) -> dict[str, float] | None:
    """Pipeline latency (the report's definition, recorder clock) over the flight only:
    commands whose UWB sample the recorder saw between the first ``start`` and the first
    ``land`` Control (start-up, with 34 processes importing at once, and landing are out).
    """
    import numpy as np

    from logs._mcapio import open_recording
    from logs.report import load_flight
    from swarm import keys, messages

    with open_recording(str(mcap_path)) as rec:
        fd = load_flight(rec)
        ctl_key = keys.ctl_key(fd.scenario.swarm)
        ctl = [cid for cid, ch in rec.channels.items() if ch.topic == ctl_key]
        times: dict[str, int] = {}
        for _cid, _seq, log_ns, _pub, data in rec.messages(channel_ids=ctl):
            action = messages.decode(messages.Control, data).action
            times.setdefault(action, log_ns)
    lo, hi = times.get("start"), times.get("land")
    if lo is None or hi is None:
        return None
    vals = []
    for agent, meta in fd.cmd_meta.items():
        seen = fd.uwb_log.get(agent, {})
        for log_ns, _mode, _reason, _t_ns, src in meta:
            if src and src in seen and lo <= seen[src] <= hi:
                vals.append((log_ns - seen[src]) / 1e6)
    if not vals:
        return None
    arr = np.asarray(vals)
    return {"p50": float(np.percentile(arr, 50)), "p99": float(np.percentile(arr, 99)),
            "max": float(arr.max()), "n": int(arr.size)}


@dataclass
class UpRun:
    """A finished ``swarm up --json``: its exit code, wall time, the verdict it printed
    last (None when it printed none), its console (stderr) and the sampler that watched it."""

    exit_code: int | None
    wall_s: float
    last: dict[str, Any] | None
    console: str
    sampler: Any


def run_up(up_args: Sequence[str], *, sampler_for: Callable[[int], Any], timeout_s: float,
           name: str, interrupt_s: float = 0.0) -> UpRun:
    """Run ``swarm up *up_args --json`` in its own process group, watched by
    ``sampler_for(launcher_pid)``: its ``begin()`` and ``end()`` are called at the
    launcher's "sent start" and "sent land" console lines (the flight window; ``end()``
    once more when it exits). After ``timeout_s`` it is stopped: SIGINT and
    ``interrupt_s`` to land and finish (0: none), then SIGKILL."""
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "swarm.cli", "up", *up_args, "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    sampler = sampler_for(proc.pid)
    console: list[str] = []
    out_lines: list[str] = []

    def watch() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            console.append(line)
            if "sent start" in line:
                sampler.begin()
            elif "sent land" in line:
                sampler.end()

    threads = [threading.Thread(target=watch, name=f"{name}-console", daemon=True),
               threading.Thread(target=lambda: out_lines.extend(proc.stdout or ()),
                                name=f"{name}-stdout", daemon=True)]
    for t in threads:
        t.start()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        console.append(f"{name}: swarm up still running after {timeout_s:.0f} s: stopped\n")
    finally:
        if proc.poll() is None and interrupt_s > 0:
            os.killpg(proc.pid, signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(interrupt_s)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        sampler.end()
    for t in threads:
        t.join(5.0)
    try:
        last = json.loads("".join(out_lines).strip().splitlines()[-1])
    except (IndexError, ValueError):
        last = None
    return UpRun(proc.returncode, time.monotonic() - t0, last, "".join(console), sampler)


def run_one(n: int, duration_s: float, out_root: Path, up_args: Sequence[str] = (), *,
            layout: str = "grid", spacing_m: float | None = None,
            pack: str = "auto") -> dict[str, Any]:
    out_root.mkdir(parents=True, exist_ok=True)
    scenario = out_root / f"swarm{n}-{layout}.toml"
    spacing = ["--spacing", repr(spacing_m)] if spacing_m is not None else []
    subprocess.run([sys.executable, "-m", "swarm.cli", "scenario", "new", "--agents", str(n),
                    "--layout", layout, *spacing, "--out", str(scenario)],
                   check=True, capture_output=True, timeout=120)
    run_dir = out_root / f"run{n}-{layout}"
    pack_args = ["--pack", pack]
    run = run_up([str(scenario), "--duration", str(duration_s), "--out", str(run_dir),
                  *pack_args, *up_args],
                 sampler_for=CpuSampler, timeout_s=600 + 20 * n, name="scale-bench")
    cpu = run.sampler.result
    result: dict[str, Any] = {"agents": n, "layout": layout, "exit_code": run.exit_code,
                              "wall_s": run.wall_s, "cpu": cpu, "pack": pack,
                              "cpu_per_uav_pct": (cpu["total_pct"] / n if cpu else None)}
    last = run.last
    if last is None:
        result["error"] = run.console[-2000:]
        return result
    verdict = last.get("verdict") or {}
    result["links_held"] = last.get("links_held")
    result["min_margin_m"] = last.get("min_margin_m")
    result["failures"] = last.get("failures")
    result["events"] = verdict.get("events")
    loss = verdict.get("loss") or {}
    result["lost"], result["lost_latest_wins"] = loss_totals(loss)
    result["received"] = sum(v.get("received", 0) for v in loss.values())
    result["latency_ms"] = verdict.get("latency_ms") or {}
    mcap_path = run_dir / "run.mcap"
    result["flight_latency_ms"] = flight_latency_ms(mcap_path) if mcap_path.is_file() else None
    p99 = (result["flight_latency_ms"] or {}).get("p99")
    result["pass"] = bool(result["links_held"] and p99 is not None and p99 <= P99_LIMIT_MS
                          and result["lost"] == 0)
    return result


def split_loss(loss: dict[str, dict[str, int]]) -> tuple[dict[str, int], dict[str, int]]:
    """The keys of a report's ``loss`` table (key -> {"lost": n, ...}) that lost samples,
    as (must-not-lose key -> n, latest-wins key -> n): uwb, pose, cmd and ctl must not lose
    a sample (:data:`swarm.bus.RELIABLE_KINDS`); state and status may drop under congestion."""
    from swarm.bus import reliable_for_key

    must: dict[str, int] = {}
    latest: dict[str, int] = {}
    for key, row in loss.items():
        n = int(row.get("lost", 0))
        if n:
            (must if reliable_for_key(key) else latest)[key] = n
    return must, latest


def loss_totals(loss: dict[str, dict[str, int]]) -> tuple[int, int]:
    """(lost on the must-not-lose keys, lost on the latest-wins ones): :func:`split_loss`
    summed."""
    must, latest = split_loss(loss)
    return sum(must.values()), sum(latest.values())


def _line(r: dict[str, Any]) -> str:
    nan = float("nan")
    pipe = (r.get("latency_ms") or {}).get("pipeline") or {}
    fl = r.get("flight_latency_ms") or {}
    roles = (r.get("cpu") or {}).get("roles") or {}
    cpu = "  ".join(f"{k} {v['mean_pct']:.0f}%x{v['n']}" for k, v in roles.items())
    ev = r.get("events") or {}
    return (f"N={r['agents']:3d} {r['layout']} pass={r.get('pass')} exit={r['exit_code']} "
            f"links_held={r.get('links_held')} min_margin={r.get('min_margin_m')} "
            f"flight p50/p99/max={fl.get('p50', nan):.2f}/{fl.get('p99', nan):.2f}/"
            f"{fl.get('max', nan):.1f} ms (whole run p99 {pipe.get('p99', nan):.1f})  "
            f"hold/stale={ev.get('hold')}/{ev.get('stale')}  "
            f"cpu[{cpu}] total {(r.get('cpu') or {}).get('total_pct', nan):.0f}% "
            f"({r.get('cpu_per_uav_pct') or nan:.1f}%/UAV, pack {r.get('pack')})  "
            f"load {(r.get('cpu') or {}).get('load1', nan):.1f}  wall {r['wall_s']:.0f} s")


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.bench.scale", description=__doc__)
    p.add_argument("--agents", default="8,16", help="comma-separated swarm sizes")
    p.add_argument("--duration", type=float, default=60.0, help="scenario seconds flown")
    p.add_argument("--out", default="runs/scale", help="where scenarios and runs go")
    p.add_argument("--layout", choices=("grid", "line"), default="grid",
                   help="swarm scenario new --layout (default grid)")
    p.add_argument("--spacing", type=float, default=None, help="swarm scenario new --spacing, m")
    p.add_argument("--pack", default="auto", metavar="K|auto",
                   help="swarm up --pack: agents and bridges per host process (default auto, "
                        "swarm up's default)")
    p.add_argument("--json", action="store_true",
                   help="print only one JSON object per size (no figure line)")
    p.add_argument("--up-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for swarm up (repeatable), e.g. --up-arg=--router")
    ns = p.parse_args(argv)
    sizes = [int(x) for x in ns.agents.split(",") if x.strip()]
    for n in sizes:
        r = run_one(n, ns.duration, Path(ns.out), ns.up_arg, layout=ns.layout,
                    spacing_m=ns.spacing, pack=ns.pack)
        if not ns.json:
            print(_line(r), flush=True)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
