"""Overload: ``swarm up`` a swarm of 16 on simulated vehicles while the CPU is taken away.

In the middle of the flight, for ``LOAD_S`` seconds, the swarm's processes (every
thread of the launcher and of its children) are confined to one core, and a busy-loop
process competes with them there (a busy companion computer, a thermal throttle, a noisy
neighbour process): a swarm that needs ~1.5-2 cores gets less than one.

Pass (issue 14, item 2): no link broken, whether every agent kept tracking or the
starved ones held with a reason (their inputs' ages count the time they waited); nothing
lost on the must-not-lose keys (uwb, pose, cmd, ctl: no seq gap in the MCAP);
after the load goes the swarm flies on by itself (every agent tracks again before the
landing, with no command from outside); the report lists the holds. Every process the
run started, the load's too, is gone at the end.

The figures (min margin, holds, the load's CPU, the machine's load) are printed: run
with ``-s`` to see them.

The swarm runs as ``swarm up --pack auto`` does for 16 UAVs on this machine (agent and
bridge hosts of 4, one shared zenoh session each, demultiplexed), the shape in which a
single machine simulates a large swarm.

History: before the bridges sent each cmd to the autopilot at once, ``swarm up`` gave
the bridges of 8+ UAVs a 10 Hz setpoint stream sampled a wake-up late, which added
~0.2 s of loop delay; the 16-UAV line's tail (0.33 m of margin in the batch simulator)
then broke its links without any load, 8-10 s after the load in 3 of 5 runs, and this
test was red.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from _swarm import assert_nothing_lost, no_children_left

from agents.bench.scale import CpuSampler, _children, run_up
from swarm.process import cpu_seconds

pytestmark = [pytest.mark.integration, pytest.mark.slow]

N_UAVS = 16
#: swarm up --pack: what a single machine simulating a large swarm runs
PACK = "auto"
#: Scenario seconds flown (swarm up --duration).
FLIGHT_S = 36.0
#: The load starts this long after the launcher's "sent start" and lasts LOAD_S.
LOAD_AT_S = 8.0
LOAD_S = 12.0
#: In this window before the landing every agent flies on by itself: it tracks in at
#: least TRACK_MIN_FRAC of its cmds (a neighbour's short hold, which a machine shared with
#: other work gives now and then also unloaded, is no failure), the swarm in SWARM_MIN_FRAC.
TRACK_BEFORE_LAND_S = 3.0
TRACK_MIN_FRAC = 0.5
SWARM_MIN_FRAC = 0.9
#: Bound on the whole `swarm up` (start-up of 49 processes, flight, landing, report).
UP_TIMEOUT_S = 150.0

_BUSY = "while True:\n    pass\n"


def _set_affinity(pids: list[int], cpus: set[int]) -> int:
    """Every thread of ``pids`` onto ``cpus``; the number of threads moved."""
    n = 0
    for pid in pids:
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        except OSError:
            continue  # gone
        for tid in tids:
            try:
                os.sched_setaffinity(tid, cpus)
                n += 1
            except OSError:
                continue
    return n


class LoadWindow:
    """The ``sampler_for`` of :func:`agents.bench.scale.run_up`: the CPU sampler of the
    flight, plus, from ``LOAD_AT_S`` after the start for ``LOAD_S``, the swarm confined
    to core 0 with a busy loop there (ended early by :meth:`end`; :meth:`stop` undoes
    it: the swarm back on every core, the busy loop killed)."""

    def __init__(self, launcher_pid: int) -> None:
        self.pid = launcher_pid
        self.cpu = CpuSampler(launcher_pid)
        self.window_cpu = CpuSampler(launcher_pid)  # the swarm's CPU during the load
        self.all_cpus = os.sched_getaffinity(0)
        self.confined_threads = 0
        self._pids: list[int] = []
        self._lock = threading.Lock()
        self._procs: list[subprocess.Popen[bytes]] = []
        self._timers: list[threading.Timer] = []
        self.on_wall_ns: int | None = None
        self.off_wall_ns: int | None = None
        self.busy_cpu_s: list[float] = []
        self.load1_during: float | None = None
        self._done = False

    def begin(self) -> None:
        self.cpu.begin()
        self._later(LOAD_AT_S, self._on)

    def _later(self, delay_s: float, fn: Any) -> None:
        t = threading.Timer(delay_s, fn)
        t.daemon = True
        with self._lock:
            if self._done:
                return
            self._timers.append(t)
        t.start()

    def _on(self) -> None:
        with self._lock:
            if self._done:
                return
            self.on_wall_ns = time.time_ns()
            self._pids = [self.pid, *_children(self.pid)]
            self.confined_threads = _set_affinity(self._pids, {0})
            busy = subprocess.Popen([sys.executable, "-c", _BUSY])
            self._procs.append(busy)
            _set_affinity([busy.pid], {0})
            self.window_cpu.begin()
        self._later(LOAD_S - 1.0, self._sample_load)
        self._later(LOAD_S, self.stop)

    def _sample_load(self) -> None:
        self.load1_during = os.getloadavg()[0]

    def stop(self) -> None:
        """Kill the busy loops (their CPU time is kept as figures); idempotent."""
        with self._lock:
            procs, self._procs = self._procs, []
            if procs and self.off_wall_ns is None:
                self.off_wall_ns = time.time_ns()
                self.window_cpu.end()
                _set_affinity(self._pids, self.all_cpus)
            for p in procs:
                try:
                    self.busy_cpu_s.append(cpu_seconds(p.pid))
                except OSError:
                    self.busy_cpu_s.append(0.0)
                p.kill()
        for p in procs:
            p.wait(10)

    def end(self) -> None:
        """The flight ended (``sent land``, or the launcher exited): no load from now."""
        with self._lock:
            self._done = True
            timers = list(self._timers)
        for t in timers:
            t.cancel()
        self.stop()
        self.cpu.end()


def _modes_before_land(mcap: Path) -> tuple[dict[str, list[str]], int | None, int]:
    """Per agent the cmd modes in the last TRACK_BEFORE_LAND_S before the land control,
    that control's log time and the recording's t0 (the report's time origin), both on
    the recorder's (epoch) clock, ns."""
    from logs._mcapio import open_recording
    from logs.report import load_flight

    with open_recording(str(mcap)) as rec:
        fd = load_flight(rec)
    land = fd.land_ns
    if land is None:
        return {}, None, fd.t0_ns
    lo = land - int(TRACK_BEFORE_LAND_S * 1e9)
    return {a: [mode for log_ns, mode, *_ in meta if lo <= log_ns < land]
            for a, meta in fd.cmd_meta.items()}, land, fd.t0_ns


@pytest.mark.timeout(300)
def test_sixteen_uavs_with_the_cpu_taken_away_hold_or_track_and_fly_on(tmp_path: Path) -> None:
    scenario = tmp_path / f"swarm{N_UAVS}-line.toml"
    subprocess.run([sys.executable, "-m", "swarm.cli", "scenario", "new", "--agents",
                    str(N_UAVS), "--layout", "line", "--out", str(scenario)],
                   check=True, capture_output=True, timeout=120)
    run_dir = tmp_path / "run"
    loads: list[LoadWindow] = []

    def sampler_for(pid: int) -> LoadWindow:
        loads.append(LoadWindow(pid))
        return loads[-1]

    try:
        run = run_up([str(scenario), "--duration", repr(FLIGHT_S), "--out", str(run_dir),
                      "--pack", PACK],
                     sampler_for=sampler_for, timeout_s=UP_TIMEOUT_S, name="overload",
                     interrupt_s=20.0)
    finally:
        for load in loads:
            load.end()
    try:
        load = loads[0]
        last = run.last
        assert last is not None, f"swarm up printed no verdict:\n{run.console[-4000:]}"
        verdict = last.get("verdict") or {}
        holds = verdict.get("holds")
        figures = {
            "wall_s": round(run.wall_s, 1), "exit_code": run.exit_code,
            "links_held": last.get("links_held"), "min_margin_m": last.get("min_margin_m"),
            "holds": len(holds or ()), "held_agents": sorted({h["agent"] for h in holds or ()}),
            "hold_reasons": sorted({h["reason"] for h in holds or ()})[:8],
            "busy_cpu_s": [round(c, 1) for c in load.busy_cpu_s],
            "confined_threads": load.confined_threads,
            "swarm_cpu_during_load_pct": load.window_cpu.result.get("total_pct"),
            "load1_during": load.load1_during,
            "flight_cpu_total_pct": load.cpu.result.get("total_pct"),
            "events": verdict.get("events"),
        }
        print("overload figures:", json.dumps(figures))
        # the load was there: the swarm's threads confined (every process has several)
        # and its CPU at most one core meanwhile
        assert load.on_wall_ns is not None and load.off_wall_ns is not None, run.console[-3000:]
        assert load.confined_threads >= 3 * N_UAVS, figures
        assert load.window_cpu.result["total_pct"] <= 105.0, figures
        # the report lists the holds (a list, possibly empty when nobody had to hold)
        assert isinstance(holds, list), sorted(verdict)
        # no link broken
        assert last.get("links_held") is True, (figures, run.console[-4000:])
        assert run.exit_code == 0, (figures, run.console[-4000:])
        mcap = run_dir / "run.mcap"
        # nothing lost on the must-not-lose keys
        assert_nothing_lost(mcap)
        # the swarm flew on by itself: every agent tracked before the landing
        modes, land_ns, t0_ns = _modes_before_land(mcap)
        assert land_ns is not None and land_ns > load.off_wall_ns + 5e9, (land_ns, figures)
        frac = {a: (m.count("track") / len(m) if m else 0.0) for a, m in modes.items()}
        figures["track_frac_before_land"] = round(min(frac.values()), 2)
        print("overload figures:", json.dumps(figures))
        assert len(frac) == N_UAVS and min(frac.values()) >= TRACK_MIN_FRAC, (frac, figures)
        n_track = sum(m.count("track") for m in modes.values())
        assert n_track >= SWARM_MIN_FRAC * sum(len(m) for m in modes.values()), (frac, figures)
        # every hold that began in the flight ended before the landing, or is the landing's
        for h in holds:
            if t0_ns + h["from_s"] * 1e9 < land_ns - TRACK_BEFORE_LAND_S * 1e9:
                assert h["to_s"] is not None, (h, figures)
                assert h["reason"], h
    finally:
        no_children_left(run_dir)

