"""Scale benchmark for ``swarm up`` (run by hand, not in CI; it prints figures).

``python -m agents.scale_bench --agents 8,16,24 [--duration 60] [--out DIR]`` writes a
scenario for each N with ``swarm scenario new --agents N``, runs ``swarm up`` on it (one
agent and one bridge process per UAV, simulated vehicles, recorder) and prints, from the
recording: links held, smallest margin, command latency (``cmd.t_ns - cmd.src_t_ns``:
UWB sample stamped by the vehicles -> command published by the agent, same host clock)
p50/p99/max, the UWB -> recorder latency p99, loss, and the launcher's exit code and
wall time. A size passes when every link held and the command latency p99 <= 10 ms.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

P99_LIMIT_MS = 10.0


def _latency_figures(mcap_path: Path) -> dict[str, Any]:
    """Command latency percentiles (ms) of the flight recorded in ``mcap_path``."""
    from logs._mcapio import open_recording
    from logs.report import load_flight

    with open_recording(str(mcap_path)) as rec:
        fd = load_flight(rec)
    step, e2e = [], []
    for meta in fd.cmd_meta.values():
        for log_ns, _mode, _reason, t_ns, src in meta:
            if src:
                step.append(t_ns - src)
                e2e.append(log_ns - src)
    out: dict[str, Any] = {"n_cmds": len(step)}
    for name, vals in (("cmd", step), ("uwb_to_recorder", e2e)):
        arr = np.asarray(vals, dtype=np.float64) / 1e6
        if arr.size:
            out[name] = {"p50": float(np.percentile(arr, 50)),
                         "p99": float(np.percentile(arr, 99)), "max": float(arr.max())}
    return out


def run_one(n: int, duration_s: float, out_root: Path) -> dict[str, Any]:
    out_root.mkdir(parents=True, exist_ok=True)
    scenario = out_root / f"swarm{n}.toml"
    subprocess.run([sys.executable, "-m", "swarm.cli", "scenario", "new", "--agents", str(n),
                    "--out", str(scenario)], check=True, capture_output=True, timeout=120)
    run_dir = out_root / f"run{n}"
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "swarm.cli", "up", str(scenario), "--duration",
                           str(duration_s), "--out", str(run_dir), "--json"],
                          capture_output=True, text=True, timeout=600 + 20 * n, check=False)
    wall_s = time.monotonic() - t0
    result: dict[str, Any] = {"agents": n, "exit_code": done.returncode, "wall_s": wall_s}
    try:
        last = json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        result["error"] = done.stderr[-2000:]
        return result
    result["links_held"] = last.get("links_held")
    result["min_margin_m"] = last.get("min_margin_m")
    result["failures"] = last.get("failures")
    verdict = last.get("verdict") or {}
    loss = verdict.get("loss") or {}
    result["lost"] = sum(v.get("lost", 0) for v in loss.values())
    result["received"] = sum(v.get("received", 0) for v in loss.values())
    mcap_path = run_dir / "run.mcap"
    if mcap_path.is_file():
        result["latency_ms"] = _latency_figures(mcap_path)
    p99 = result.get("latency_ms", {}).get("cmd", {}).get("p99")
    result["pass"] = bool(result["links_held"] and p99 is not None and p99 <= P99_LIMIT_MS)
    return result


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.scale_bench", description=__doc__)
    p.add_argument("--agents", default="8,16", help="comma-separated swarm sizes")
    p.add_argument("--duration", type=float, default=60.0, help="scenario seconds flown")
    p.add_argument("--out", default="runs/scale", help="where scenarios and runs go")
    ns = p.parse_args(argv)
    sizes = [int(x) for x in ns.agents.split(",") if x.strip()]
    for n in sizes:
        r = run_one(n, ns.duration, Path(ns.out))
        lat = r.get("latency_ms", {})
        cmd, e2e = lat.get("cmd", {}), lat.get("uwb_to_recorder", {})
        nan = float("nan")
        print(f"N={n:3d} pass={r.get('pass')} exit={r['exit_code']} "
              f"links_held={r.get('links_held')} min_margin={r.get('min_margin_m')} "
              f"cmd p50/p99/max={cmd.get('p50', nan):.2f}/{cmd.get('p99', nan):.2f}/"
              f"{cmd.get('max', nan):.1f} ms  uwb->rec p99={e2e.get('p99', nan):.2f} ms"
              f"  lost {r.get('lost')}/{r.get('received')}  wall {r['wall_s']:.0f} s", flush=True)
        print(json.dumps(r), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
