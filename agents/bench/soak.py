"""``swarm bench soak``: a long ``swarm up`` with the memory of every process watched.

``swarm bench soak [SCENARIO] [--duration S] [--speed X] [--sample-s S] [--warmup-s S]
[--out DIR] [--json]`` (defaults: paper-noisy, 1800 s of scenario time at speed 4, a sample
every 15 s wall) runs ``swarm up SCENARIO --duration S --speed X --out DIR --json`` and,
from the launcher's ``sent start`` to its ``sent land``, samples the resident set size
(``VmRSS`` in ``/proc/<pid>/status``) of the launcher and of each of its children. It
prints, per process, RSS at the end of the warm-up (the baseline: imports done, caches and
zenoh buffers filled), at the end, the largest, the growth from the baseline and the slope
over the run's second half (a leak grows to the end; a backlog's high-water mark does
not); then the
flight's verdict from the report: links held, smallest margin, messages lost on the keys
that must lose none (uwb, pose, cmd, ctl; the latest-wins ``state`` and ``status`` are
counted apart, as in ``swarm bench scale``), hold/stale events.

It passes (exit code 0) when every process grew by at most ``--max-growth`` (10 %), nothing
was lost and every link held. A benchmark run by hand (30 minutes of scenario time is
7.5 minutes of wall time at speed 4), not a CI test.
"""

from __future__ import annotations

import argparse
import json
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agents.bench.scale import _children, _role, run_up, split_loss

MAX_GROWTH = 0.10


def rss_kib(pid: int) -> int | None:
    """Resident set size of ``pid`` in KiB (``VmRSS``), None once it has gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


class RssSampler:
    """RSS of the launcher and its children, sampled every ``period_s`` in a thread."""

    def __init__(self, launcher_pid: int, period_s: float) -> None:
        self.pid = launcher_pid
        self.period_s = period_s
        self.samples: dict[str, list[tuple[float, int]]] = {}  # name -> (t since begin, KiB)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0

    def _names(self) -> dict[int, str]:
        names = {self.pid: "launcher"}
        for pid, cmd in _children(self.pid).items():
            words = cmd.split()
            name = _role(cmd)
            if "--id" in words[:-1]:
                name = f"{name}-{words[words.index('--id') + 1]}"
            names[pid] = name
        return names

    def _sample(self) -> None:
        t = time.monotonic() - self._t0
        for pid, name in self._names().items():
            kib = rss_kib(pid)
            if kib is not None:
                self.samples.setdefault(f"{name}[{pid}]", []).append((t, kib))

    def begin(self) -> None:
        self._t0 = time.monotonic()

        def loop() -> None:
            while True:
                self._sample()
                if self._stop.wait(self.period_s):
                    return

        self._thread = threading.Thread(target=loop, name="soak-rss", daemon=True)
        self._thread.start()

    def end(self) -> None:
        if self._thread is not None and not self._stop.is_set():
            self._stop.set()
            self._thread.join(5.0)
            self._sample()  # the last figure, at land

    def summary(self, warmup_s: float) -> dict[str, dict[str, Any]]:
        """name -> {first_kib, baseline_kib, end_kib, max_kib, samples, growth (end /
        baseline - 1), late_kib_per_min, series}.

        ``late_kib_per_min``: the least-squares slope of RSS over the second half of the
        samples after the warm-up, KiB per wall minute: about 0 when the growth is a
        high-water mark reached early (a backlog's buffers, the allocator's arenas),
        positive to the end for a leak. ``series``: every sample, [wall s since the
        start, KiB]."""
        out = {}
        for name, series in sorted(self.samples.items()):
            if len(series) < 2:
                continue
            after = [(t, kib) for t, kib in series if t >= warmup_s]
            base = after[0][1] if len(after) >= 2 else series[0][1]
            end = series[-1][1]
            out[name] = {"first_kib": series[0][1], "baseline_kib": base, "end_kib": end,
                         "max_kib": max(k for _, k in series), "samples": len(series),
                         "growth": end / base - 1.0 if base else 0.0,
                         "late_kib_per_min": late_slope_kib_per_min(after or series),
                         "series": [[round(t, 1), kib] for t, kib in series]}
        return out


def late_slope_kib_per_min(series: Sequence[tuple[float, int]]) -> float:
    """Least-squares slope of (wall s, KiB) over the second half of ``series``, KiB per
    minute (0.0 with fewer than 3 samples there)."""
    late = series[len(series) // 2:]
    if len(late) < 3:
        return 0.0
    n = len(late)
    t_mean = sum(t for t, _ in late) / n
    k_mean = sum(k for _, k in late) / n
    var = sum((t - t_mean) ** 2 for t, _ in late)
    if var <= 0:
        return 0.0
    return 60.0 * sum((t - t_mean) * (k - k_mean) for t, k in late) / var


def run_soak(scenario: str, duration_s: float, speed: float, out_dir: Path, *,
             sample_s: float, warmup_s: float, up_args: Sequence[str] = ()) -> dict[str, Any]:
    """Run the soak (see the module docstring) and return its figures."""
    run = run_up([scenario, "--duration", repr(duration_s), "--speed", repr(speed),
                  "--out", str(out_dir), *up_args],
                 sampler_for=lambda pid: RssSampler(pid, sample_s),
                 timeout_s=duration_s / speed + 600.0, name="soak", interrupt_s=60.0)
    sampler = run.sampler
    result: dict[str, Any] = {"scenario": scenario, "duration_s": duration_s, "speed": speed,
                              "exit_code": run.exit_code, "wall_s": run.wall_s,
                              "out": str(out_dir), "rss": sampler.summary(warmup_s)}
    last = run.last
    if last is None:
        result["error"] = run.console[-3000:]
        result["pass"] = False
        return result
    verdict = last.get("verdict") or {}
    loss = verdict.get("loss") or {}
    result["links_held"] = last.get("links_held")
    result["min_margin_m"] = last.get("min_margin_m")
    result["events"] = verdict.get("events")
    result["lost"], result["lost_latest_wins"] = split_loss(loss)
    result["received"] = sum(v.get("received", 0) for v in loss.values())
    worst = max((r["growth"] for r in result["rss"].values()), default=0.0)
    result["max_growth"] = worst
    result["pass"] = bool(result["links_held"] and not result["lost"] and result["rss"]
                          and worst <= MAX_GROWTH)
    return result


def _table(r: dict[str, Any]) -> str:
    lines = [f"soak {r['scenario']}: {r['duration_s']:.0f} s at speed {r['speed']:g} "
             f"({r['wall_s']:.0f} s wall), exit {r['exit_code']}, run in {r['out']}",
             f"{'process':<28} {'first':>9} {'baseline':>9} {'end':>9} {'max':>9} {'growth':>8} "
             f"{'late KiB/min':>12}"]
    for name, s in r["rss"].items():
        lines.append(f"{name:<28} {s['first_kib'] / 1024:8.1f}M {s['baseline_kib'] / 1024:8.1f}M "
                     f"{s['end_kib'] / 1024:8.1f}M {s['max_kib'] / 1024:8.1f}M "
                     f"{100 * s['growth']:+7.1f}% {s['late_kib_per_min']:+12.0f}")
    if "error" in r:
        lines.append("no verdict from swarm up; its last output:\n" + r["error"])
    else:
        lines.append(f"links held {r['links_held']}, min margin {r['min_margin_m']} m, "
                     f"lost {sum(r['lost'].values())} of {r['received']} received "
                     f"{r['lost'] or ''} (latest-wins state/status: "
                     f"{sum(r.get('lost_latest_wins', {}).values())}), events {r['events']}")
    lines.append(f"largest RSS growth {100 * r.get('max_growth', 0):+.1f}% "
                 f"(limit +{100 * MAX_GROWTH:.0f}%): {'PASS' if r['pass'] else 'FAIL'}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="swarm bench soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("scenario", nargs="?", default="paper-noisy")
    p.add_argument("--duration", type=float, default=1800.0, help="scenario seconds flown")
    p.add_argument("--speed", type=float, default=4.0, help="simulated / wall time")
    p.add_argument("--sample-s", type=float, default=15.0, help="RSS sampling period, wall s")
    p.add_argument("--warmup-s", type=float, default=60.0,
                   help="wall s after start before the RSS baseline (default 60)")
    p.add_argument("--out", type=Path, default=None, help="run directory (default runs/soak-<t>)")
    p.add_argument("--up-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for swarm up (repeatable)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON last")
    ns = p.parse_args(argv)
    for name in ("duration", "speed", "sample_s"):
        if not getattr(ns, name) > 0:
            p.error(f"--{name.replace('_', '-')} must be > 0")
    out = ns.out or Path("runs") / time.strftime("soak-%Y%m%d-%H%M%S")
    r = run_soak(ns.scenario, ns.duration, ns.speed, out, sample_s=ns.sample_s,
                 warmup_s=ns.warmup_s, up_args=ns.up_arg)
    print(_table(r), flush=True)
    if ns.json:
        print(json.dumps(r), flush=True)
    return 0 if r["pass"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
