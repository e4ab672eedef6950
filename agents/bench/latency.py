"""``swarm bench latency [--json]``: the zenoh floor and the uwb -> cmd pipeline, in one run.

(a) **raw**: zenoh one-hop latency between two processes on loopback. This process pings a
    child echo process (a bare zenoh peer that republishes each payload from its callback);
    both legs are measured one-way on the shared ``CLOCK_MONOTONIC`` (same machine), so
    "one hop" is a real one-way figure, not half a round trip. Same schedule and payload
    size as the pipeline (``--agents`` streams at ``--rate-hz`` each, evenly interleaved).
(b) **pipeline**: ``uwb`` sample published here -> ``swarm agent`` process steps -> ``cmd``
    received here, with ``--agents`` agent processes of the scenario (default the paper's
    four) started, each fed its own uwb stream at ``--rate-hz`` (50 Hz) along a rigid
    translation of the start formation (the leader's cosine profile, so the links hold and
    the agents track rather than hold). Each cmd is matched to its sample by ``src_t_ns``;
    samples without a cmd after a drain period are lost. The tag streams are interleaved
    (stream k at phase k/(n·rate)), as independent UWB tags are; ``--sync`` publishes all
    samples of a period at once instead (worst case for the 2-core CPU budget).
All publishers here use zenoh's express mode, as the agent does for cmd and pose (samples
sent at once, not batched), so the floor and the pipeline see the same transport.
The two are measured in alternating blocks (``--block``, 0.4 s: shorter than the agents'
stale age, so they keep tracking across the gaps) with the echo peer and the agents
running throughout: on a shared machine both then see the same background load, which
matters more for a p99 ratio than any code path. ``--block 0`` runs them one after the
other. Also: each agent's resident set (VmRSS at the end, VmHWM peak), in MB, and its CPU
use during the pipeline blocks.

Targets (issue 3): pipeline p99 <= 1.5 ms and <= 3x the raw one-hop p99, nothing lost,
agent RSS <= 80 MB. The figures are printed, not asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from swarm.process import cpu_seconds

if TYPE_CHECKING:
    from swarm.bus import Bus
    from swarm.config import Scenario

__all__ = ["ChildProc", "free_tcp_port", "main", "percentiles"]

_PING = "bench/latency/ping"
_PONG = "bench/latency/pong"


def percentiles(values_ms: Sequence[float]) -> dict[str, float]:
    """p50, p90, p99, max and mean (ms) of ``values_ms`` (nearest-rank); NaN when empty."""
    v = sorted(values_ms)
    n = len(v)
    if n == 0:
        nan = math.nan
        return {"p50_ms": nan, "p90_ms": nan, "p99_ms": nan, "max_ms": nan, "mean_ms": nan}

    def rank(p: float) -> float:
        return v[min(n - 1, max(0, math.ceil(p * n) - 1))]

    return {
        "p50_ms": rank(0.50),
        "p90_ms": rank(0.90),
        "p99_ms": rank(0.99),
        "max_ms": v[-1],
        "mean_ms": sum(v) / n,
    }


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of ``pid`` in MB (1e6 bytes), NaN if unreadable."""
    rss = hwm = math.nan
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    rss = int(line.split()[1]) * 1024 / 1e6
                elif line.startswith("VmHWM:"):
                    hwm = int(line.split()[1]) * 1024 / 1e6
    except OSError:
        pass
    return rss, hwm


class ChildProc:
    """A child process in its own process group, stopped with SIGTERM then SIGKILL."""

    def __init__(self, argv: list[str]) -> None:
        self.argv = argv
        self._err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 - kept for the error text
        self.p = subprocess.Popen(
            argv,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._err,
            text=True,
            start_new_session=True,
        )
        self._ready = threading.Event()
        self._eof = threading.Event()
        self.lines: list[str] = []  # its stdout, every line
        threading.Thread(target=self._read, name=f"bench-stdout-{self.p.pid}", daemon=True).start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line)
            if line.startswith("ready"):
                self._ready.set()
        self._eof.set()

    def output(self, timeout_s: float) -> list[str]:
        """Its stdout lines once it has exited by itself (RuntimeError after ``timeout_s``)."""
        try:
            self.p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            raise RuntimeError(f"{' '.join(self.argv[2:6])}: still running after "
                               f"{timeout_s} s") from None
        self._eof.wait(timeout_s)
        return list(self.lines)

    def wait_ready(self, timeout_s: float) -> None:
        if not self._ready.wait(timeout_s):
            self._err.seek(0)
            tail = self._err.read()[-2000:]
            raise RuntimeError(
                f"{' '.join(self.argv[2:6])}: no 'ready' line in {timeout_s} s; stderr:\n{tail}"
            )

    def stop(self, timeout_s: float = 3.0) -> int | None:
        if self.p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait(timeout_s)
        return self.p.returncode


def _echo_main(endpoint: str) -> int:
    """The raw floor's peer: republish every ping, adding our arrival time (mono ns)."""
    from swarm.bus import Bus, BusOptions
    from swarm.process import stop_event_on_signals

    stop = stop_event_on_signals()
    with Bus.open(BusOptions(connect=(endpoint,))) as bus:
        pub = bus.publisher(_PONG, reliable=True, express=True)

        def on_ping(_key: str, payload: bytes) -> None:
            arrival = time.monotonic_ns()
            pub.put_bytes(b"%d " % arrival + payload)

        bus.subscribe_raw(_PING, on_ping)
        print("ready echo", flush=True)
        stop.wait()
    return 0


def _paced(n_streams: int, rate_hz: float, duration_s: float, sync: bool, send: Any, *,
           first: int = 0) -> int:
    """Call ``send(k, i)`` for stream k, sample i = first, first+1, ... on an absolute
    schedule (no drift); returns the next sample index."""
    period_ns = round(1e9 / rate_hz)
    phase_ns = 0 if sync else period_ns // n_streams
    n_samples = max(1, round(duration_s * rate_hz))
    t0 = time.monotonic_ns() + 2_000_000
    events = sorted(
        (t0 + i * period_ns + k * phase_ns, i, k)
        for i in range(n_samples)
        for k in range(n_streams)
    )
    for due, i, k in events:
        delay = (due - time.monotonic_ns()) / 1e9
        if delay > 0:
            time.sleep(delay)
        send(k, first + i)
    return first + n_samples


class _RawFloor:
    """Ping-pong with a bare zenoh echo peer; both legs timed one-way (shared monotonic)."""

    _PAD = b"x" * 100  # about the size of an encoded Uwb

    def __init__(self, bus: Bus, endpoint: str, *, n_streams: int, rate_hz: float,
                 sync: bool) -> None:
        self.n_streams, self.rate_hz, self.sync = n_streams, rate_hz, sync
        self.legs: list[float] = []
        self.rtts: list[float] = []
        self.sent = 0
        self.received = 0
        self.echo = ChildProc([sys.executable, "-m", "agents.bench.latency", "--_echo", endpoint])
        bus.subscribe_raw(_PONG, self._on_pong)
        self.pub = bus.publisher(_PING, reliable=True, express=True)

    def _on_pong(self, _key: str, payload: bytes) -> None:
        now = time.monotonic_ns()
        arrival_s, sent_s, _pad = payload.split(b" ", 2)
        arrival, sent = int(arrival_s), int(sent_s)
        self.legs.append((arrival - sent) / 1e6)
        self.legs.append((now - arrival) / 1e6)
        self.rtts.append((now - sent) / 1e6)
        self.received += 1

    def _ping(self, _k: int = 0, _i: int = 0) -> None:
        self.sent += 1
        self.pub.put_bytes(b"%d %s" % (time.monotonic_ns(), self._PAD))

    def setup(self) -> None:
        self.echo.wait_ready(20.0)
        if not self.pub.wait_for_subscribers(10.0):
            raise RuntimeError("raw: the echo peer did not subscribe")
        for _ in range(20):  # warm-up round trips (connection set-up) are not counted
            self._ping()
            time.sleep(0.005)
        deadline = time.monotonic() + 2.0
        while self.received < self.sent and time.monotonic() < deadline:
            time.sleep(0.01)
        self.legs.clear()
        self.rtts.clear()
        self.sent = self.received = 0

    def block(self, seconds: float) -> None:
        _paced(self.n_streams, self.rate_hz, seconds, self.sync, self._ping)

    def result(self) -> dict[str, Any]:
        deadline = time.monotonic() + 1.0
        while self.received < self.sent and time.monotonic() < deadline:
            time.sleep(0.01)
        out: dict[str, Any] = percentiles(self.legs)
        out.update(
            samples=len(self.legs),
            lost=self.sent - self.received,
            rtt_p50_ms=percentiles(self.rtts)["p50_ms"],
            rtt_p99_ms=percentiles(self.rtts)["p99_ms"],
        )
        return out


def _trajectory(scenario: Scenario, t_s: float) -> list[tuple[float, float]]:
    """Start formation translated by the leader's cosine displacement at t_s (ENU m)."""
    ref = scenario.reference
    w = 2.0 * math.pi / ref.period_s
    d = ref.amplitude_mps / w * math.sin(w * t_s)
    ax, ay = ref.axis
    n = math.hypot(ax, ay) or 1.0
    return [(a.start_pos_m[0] + d * ax / n, a.start_pos_m[1] + d * ay / n) for a in scenario.agents]


class _Pipeline:
    """Agent processes fed uwb samples; each cmd matched to its sample by src_t_ns."""

    def __init__(self, bus: Bus, endpoint: str, scenario: Scenario, *, scenario_arg: str,
                 n_agents: int, rate_hz: float, sync: bool) -> None:
        from swarm import keys
        from swarm.messages import Uwb, VelocityCmd

        self._uwb_cls = Uwb
        self.bus, self.scenario, self.rate_hz, self.sync = bus, scenario, rate_hz, sync
        self.ids = list(scenario.ids)[:n_agents]
        self.published: dict[tuple[str, int], int] = {}
        self.lat_ms: list[float] = []
        self.timer_cmds = 0
        self.modes: dict[str, int] = {}
        self.n_pub = 0
        self.index = 0
        self.cpu_s = 0.0
        self.block_s = 0.0
        self.lock = threading.Lock()
        self.seqs = [0] * len(self.ids)
        sw = scenario.swarm
        for a in self.ids:
            bus.subscribe(keys.agent_key(sw, a, "cmd"), VelocityCmd, self._on_cmd)
        self.pubs = [bus.publisher(keys.agent_key(sw, a, "uwb"), reliable=True, express=True)
                     for a in self.ids]
        self.agents = [
            ChildProc([sys.executable, "-m", "agents.agent", "--id", a, "--scenario", scenario_arg,
                   "--connect", endpoint])
            for a in self.ids
        ]

    def _on_cmd(self, _key: str, cmd: Any) -> None:
        now = time.monotonic_ns()
        with self.lock:
            if cmd.src_t_ns == 0:  # a timer hold or the final shutdown command: not a step
                self.timer_cmds += 1
                return
            self.modes[cmd.mode] = self.modes.get(cmd.mode, 0) + 1
            sent = self.published.pop((cmd.agent, cmd.src_t_ns), None)
            if sent is not None:
                self.lat_ms.append((now - sent) / 1e6)

    def _send(self, k: int, i: int) -> None:
        x, y = _trajectory(self.scenario, i / self.rate_hz)[k]
        t_ns = time.time_ns()
        msg = self._uwb_cls(agent=self.ids[k], t_ns=t_ns, seq=self.seqs[k],
                            pos_m=(x, y, self.scenario.altitude_m), err_m=0.0)
        self.seqs[k] += 1
        with self.lock:
            self.published[(self.ids[k], t_ns)] = time.monotonic_ns()
        self.pubs[k].put(msg)
        self.n_pub += 1

    def setup(self) -> None:
        from swarm import keys
        from swarm.messages import Control

        for p in self.agents:
            p.wait_ready(30.0)
        for pub in self.pubs:
            if not pub.wait_for_subscribers(10.0):
                raise RuntimeError(f"pipeline: nobody subscribed {pub.key}")
        self.bus.put(keys.ctl_key(self.scenario.swarm),
                     Control(issuer="bench", t_ns=time.time_ns(), seq=0, action="start"))

    def warm(self) -> None:
        """A warm-up second (first steps, neighbours' first poses), not counted."""
        self.index = _paced(len(self.ids), self.rate_hz, 1.0, self.sync, self._send)
        deadline = time.monotonic() + 2.0
        while self.published and time.monotonic() < deadline:
            time.sleep(0.01)
        with self.lock:
            self.published.clear()
            self.lat_ms.clear()
            self.modes.clear()
            self.timer_cmds = 0
        self.n_pub = 0

    def block(self, seconds: float) -> None:
        cpu0 = sum(cpu_seconds(p.p.pid) for p in self.agents)
        self.index = _paced(len(self.ids), self.rate_hz, seconds, self.sync, self._send,
                            first=self.index)
        self.cpu_s += sum(cpu_seconds(p.p.pid) for p in self.agents) - cpu0
        self.block_s += seconds

    def result(self) -> dict[str, Any]:
        deadline = time.monotonic() + 1.0
        while self.published and time.monotonic() < deadline:
            time.sleep(0.01)
        rss = {}
        for a, p in zip(self.ids, self.agents, strict=True):
            cur, peak = _rss_mb(p.p.pid)
            rss[a] = {"rss_mb": cur, "hwm_mb": peak}
        with self.lock:
            out: dict[str, Any] = percentiles(self.lat_ms)
            out.update(
                agents=len(self.ids),
                rate_hz=self.rate_hz,
                samples=self.n_pub,
                received=len(self.lat_ms),
                lost=len(self.published),
                timer_holds=self.timer_cmds,
                agent_cpu_pct=100.0 * self.cpu_s / max(self.block_s, 1e-9) / len(self.ids),
                modes=dict(self.modes),
            )
        return {"pipeline": out, "rss": rss}

    def stop(self) -> list[int | None]:
        return [p.stop() for p in self.agents]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="swarm bench latency",
        description="Raw zenoh one-hop latency (the floor) and the uwb -> agent -> cmd "
        "pipeline latency with agent processes on loopback.",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scenario", default="paper", help="scenario (default: paper)")
    p.add_argument("--agents", type=int, default=4, help="agent processes (default 4)")
    p.add_argument("--rate-hz", type=float, default=50.0, help="uwb rate per agent (50)")
    p.add_argument("--duration", type=float, default=10.0, help="measured seconds per phase (10)")
    p.add_argument("--block", type=float, default=0.4, metavar="S",
                   help="alternate raw and pipeline blocks of S seconds, so that both see "
                   "the same background load (default 0.4 s, below the agents' stale age); "
                   "0: one block each")
    p.add_argument("--sync", action="store_true",
                   help="publish all agents' samples at the same instant (default: interleaved)")
    p.add_argument("--_echo", metavar="ENDPOINT", help=argparse.SUPPRESS)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bench latency``: run both phases and print the figures (or JSON)."""
    args = _parser().parse_args(argv)
    if args._echo:
        return _echo_main(args._echo)
    from swarm.bus import Bus, BusOptions
    from swarm.config import ConfigError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
    except ConfigError as exc:
        print(f"swarm bench latency: {exc}", file=sys.stderr)
        return 2
    if not 1 <= args.agents <= scenario.n:
        print(f"swarm bench latency: --agents must be in 1..{scenario.n}", file=sys.stderr)
        return 2
    if not (args.rate_hz > 0 and args.duration > 0):
        print("swarm bench latency: --rate-hz and --duration must be > 0", file=sys.stderr)
        return 2
    if not (math.isfinite(args.block) and args.block >= 0):
        print("swarm bench latency: --block must be >= 0", file=sys.stderr)
        return 2
    block_s = args.block if 0 < args.block < args.duration else args.duration
    n_blocks = max(1, round(args.duration / block_s))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with Bus.open(BusOptions(listen=(endpoint,))) as bus:
        floor = _RawFloor(bus, endpoint, n_streams=args.agents, rate_hz=args.rate_hz,
                          sync=args.sync)
        pipeline = _Pipeline(bus, endpoint, scenario, scenario_arg=args.scenario,
                             n_agents=args.agents, rate_hz=args.rate_hz, sync=args.sync)
        try:
            floor.setup()
            pipeline.setup()
            for b in range(n_blocks):
                floor.block(block_s)
                if b == 0:  # right before the first pipeline block: no stale gap after it
                    pipeline.warm()
                pipeline.block(block_s)
            raw = floor.result()
            pipe = pipeline.result()
        finally:
            codes = pipeline.stop()
            floor.echo.stop()
    pipe["pipeline"]["exit_codes"] = codes
    rss = pipe["rss"]
    peak = max((v["hwm_mb"] for v in rss.values()), default=math.nan)
    current = max((v["rss_mb"] for v in rss.values()), default=math.nan)
    p99 = pipe["pipeline"]["p99_ms"]
    result: dict[str, Any] = {
        "raw": raw,
        "pipeline": pipe["pipeline"],
        "agent_rss_mb": current,
        "agent_rss_peak_mb": peak,
        "agent_rss_by_agent": rss,
        "ratio_p99": p99 / raw["p99_ms"] if raw["p99_ms"] > 0 else math.nan,
        "targets": {
            "pipeline_p99_le_1_5_ms": p99 <= 1.5,
            "pipeline_p99_le_3x_raw": p99 <= 3.0 * raw["p99_ms"],
            "nothing_lost": pipe["pipeline"]["lost"] == 0,
            "agent_rss_le_80_mb": peak <= 80.0,
        },
        "interleaved_tags": not args.sync,
        "blocks": n_blocks,
        "block_s": block_s,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    r, pp = raw, pipe["pipeline"]
    print(f"raw zenoh one hop ({r['samples']} legs): p50 {r['p50_ms']:.3f}  p99 {r['p99_ms']:.3f}"
          f"  max {r['max_ms']:.3f} ms   (rtt p50 {r['rtt_p50_ms']:.3f}, lost {r['lost']})")
    print(f"pipeline uwb->cmd ({pp['agents']} agents x {pp['rate_hz']:g} Hz, {pp['samples']} "
          f"samples): p50 {pp['p50_ms']:.3f}  p99 {pp['p99_ms']:.3f}  max {pp['max_ms']:.3f} ms"
          f"   lost {pp['lost']}   modes {pp['modes']}   agent CPU {pp['agent_cpu_pct']:.1f} %")
    print(f"p99 ratio pipeline/raw: {result['ratio_p99']:.2f}   agent RSS {current:.1f} MB "
          f"(peak {peak:.1f} MB)")
    for name, ok in result["targets"].items():
        print(f"  {'ok  ' if ok else 'MISS'} {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
