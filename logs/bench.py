"""``swarm bench record [--json]``: recorder and replay throughput, measured in one run.

1. **raw**: a publisher process (its own zenoh peer, BLOCK congestion control) sends N
   ~200-byte Uwb payloads as fast as it can to a raw zenoh subscriber in this process
   that only counts them: the floor, msg/s from the first to the last sample received.
2. **recorder**: the same publisher again, now into the real recorder
   (:class:`logs.recorder.Recorder` + :class:`RecordingWriter`: decode, validate, write
   zstd-chunked MCAP); msg/s from the first sample received to the last one written, and
   ``lost`` = N − messages found in the file when it is read back.
3. **replay**: offline read of that file through the replay's reader
   (:func:`logs._mcapio.open_recording` ``.messages()``), msg/s.

Targets (issue 5): recorder ≥ 100,000 msg/s and ≥ 0.5 × raw; replay ≥ 500,000 msg/s.
Figures are printed, not asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from logs.recorder import Recorder, RecordingWriter

__all__ = ["main", "payloads"]

SWARM = "bench"


def payloads(n: int, size: int = 200) -> list[bytes]:
    """``n`` valid Uwb payloads of about ``size`` bytes (the agent id pads them)."""
    from swarm.messages import Uwb, encode

    pos = (1.2345678901234567, -2.345678901234567, 5.123456789012345)
    err = 0.07123456789012345  # long floats: a realistic ~200-byte message
    base = encode(Uwb(agent="a", t_ns=time.time_ns(), seq=n, pos_m=pos, err_m=err))
    agent = "u" * min(max(size - len(base) + 1, 1), 64)
    t = time.time_ns()
    return [encode(Uwb(agent=agent, t_ns=t + i, seq=i, pos_m=pos, err_m=err)) for i in range(n)]


def _publisher(endpoint: str, n: int, size: int) -> int:
    """Child process: wait for a subscriber, put n payloads (BLOCK), print 'done'."""
    from swarm import keys
    from swarm.bus import Bus, BusOptions

    data = payloads(n, size)
    key = keys.agent_key(SWARM, "u0", "uwb")
    with Bus.open(BusOptions(connect=(endpoint,))) as bus:
        pub = bus.publisher(key, reliable=True)
        print("ready", flush=True)
        if not pub.wait_for_subscribers(10.0):
            print("no subscriber", flush=True)
            return 1
        sys.stdin.readline()  # go
        put = pub.put_bytes
        for d in data:
            put(d)
        print("done", flush=True)
        sys.stdin.readline()  # keep the session until told (so nothing is cut in flight)
    return 0


class _Child:
    """The publisher process, started in its own process group, always stopped."""

    def __init__(self, endpoint: str, n: int, size: int) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "logs.bench", "--publisher", endpoint, str(n), str(size)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True)

    def expect(self, word: str, timeout_s: float) -> None:
        assert self.proc.stdout is not None
        result: list[str] = []
        t = threading.Thread(target=lambda: result.append(self.proc.stdout.readline()),
                             name="bench-child-read", daemon=True)
        t.start()
        t.join(timeout_s)
        if not result or result[0].strip() != word:
            raise RuntimeError(f"publisher: expected {word!r}, got {result[:1]!r}")

    def send(self, line: str = "go") -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.send("quit")
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, 9)
            self.proc.wait(5)


def _free_endpoint() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class _Arrivals:
    """Arrivals counted from zenoh's callback thread: how many, the first and the last
    (perf_counter s); ``done`` once ``n`` came."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.count = 0
        self.first_s = 0.0
        self.last_s = 0.0
        self.done = threading.Event()

    def on_sample(self, _key: str, _payload: bytes) -> None:
        now = time.perf_counter()
        if self.count == 0:
            self.first_s = now
        self.count += 1
        self.last_s = now
        if self.count >= self.n:
            self.done.set()


def _run_raw(n: int, size: int, timeout_s: float) -> dict[str, Any]:
    from swarm import keys
    from swarm.bus import Bus, BusOptions

    ep = _free_endpoint()
    arrivals = _Arrivals(n)
    with Bus.open(BusOptions(listen=(ep,))) as bus:
        bus.subscribe_raw(keys.swarm_glob(SWARM), arrivals.on_sample)
        child = _Child(ep, n, size)
        try:
            child.expect("ready", 60)
            child.send()
            arrivals.done.wait(timeout_s)
        finally:
            child.stop()
    dt = arrivals.last_s - arrivals.first_s
    return {"msgs_per_s": (arrivals.count - 1) / dt if dt > 0 else 0.0,
            "received": arrivals.count, "lost": n - arrivals.count}


class _FirstArrival:
    """A sample callback that stamps its first call (perf_counter s) and passes every
    call on to ``inner``."""

    def __init__(self, inner: Callable[[str, bytes], None]) -> None:
        self.inner = inner
        self.first_s = 0.0

    def __call__(self, key: str, payload: bytes) -> None:
        if not self.first_s:
            self.first_s = time.perf_counter()
        self.inner(key, payload)


class _RecordedWatch:
    """Stops the recorder once it wrote ``n`` messages (or after ``timeout_s``);
    ``end_s``: when it had them (perf_counter s; 0: never)."""

    def __init__(self, writer: RecordingWriter, rec: Recorder, n: int, timeout_s: float) -> None:
        self.writer, self.rec, self.n, self.timeout_s = writer, rec, n, timeout_s
        self.end_s = 0.0

    def run(self) -> None:
        deadline = time.monotonic() + self.timeout_s
        while time.monotonic() < deadline:
            if self.writer.stats.total >= self.n:
                self.end_s = time.perf_counter()
                break
            time.sleep(0.001)
        self.rec.stop.set()


def _run_recorder(n: int, size: int, timeout_s: float, path: Path) -> dict[str, Any]:
    from logs._mcapio import open_recording
    from logs.recorder import Recorder, RecordingWriter
    from swarm.bus import Bus, BusOptions

    ep = _free_endpoint()
    with open(path, "wb") as f, Bus.open(BusOptions(listen=(ep,))) as bus:
        writer = RecordingWriter(f, swarm=SWARM)
        rec = Recorder(bus, SWARM, writer)
        stamp = _FirstArrival(rec._on_sample)
        rec._on_sample = stamp  # type: ignore[method-assign]  # stamp the first arrival
        rec.start()
        child = _Child(ep, n, size)
        watch = _RecordedWatch(writer, rec, n, timeout_s)
        try:
            child.expect("ready", 60)
            watcher = threading.Thread(target=watch.run, name="bench-watch", daemon=True)
            child.send()
            watcher.start()
            rec.run()
            watcher.join(5)
        finally:
            child.stop()
            rec.unsubscribe()
        writer.finish()
    with open_recording(path) as r:
        stored = sum(n_ for cid, n_ in (r.statistics.channel_message_counts.items()
                                        if r.statistics else [])
                     if not r.channels[cid].topic.startswith("/"))
    dt = (watch.end_s or time.perf_counter()) - stamp.first_s
    return {"msgs_per_s": writer.stats.total / dt if dt > 0 else 0.0, "recorded": stored,
            "lost": n - stored, "file_bytes": path.stat().st_size}


def _run_replay_read(path: Path, repeats: int = 3) -> dict[str, Any]:
    from logs._mcapio import open_recording
    from logs.replay import iter_replay

    best = 0.0
    count = 0
    for _ in range(repeats):
        t = time.perf_counter()
        with open_recording(path) as rec:
            count = sum(1 for _m in iter_replay(rec))
        dt = time.perf_counter() - t
        best = max(best, count / dt if dt > 0 else 0.0)
    return {"msgs_per_s": best, "messages": count}


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm bench record [--json] [-n N] [--size BYTES]``."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    if args_list[:1] == ["--publisher"]:
        return _publisher(args_list[1], int(args_list[2]), int(args_list[3]))
    p = argparse.ArgumentParser(prog="swarm bench record", description=__doc__.split("\n")[0])
    p.add_argument("-n", type=int, default=300_000, help="messages per phase (default 300000)")
    p.add_argument("--size", type=int, default=200, help="payload bytes (default 200)")
    p.add_argument("--timeout", type=float, default=120.0, help="per phase (s)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(args_list)
    with tempfile.TemporaryDirectory(prefix="swarm-bench-") as tmp:
        path = Path(tmp) / "bench.mcap"
        raw = _run_raw(args.n, args.size, args.timeout)
        recorder = _run_recorder(args.n, args.size, args.timeout, path)
        replay = _run_replay_read(path)
    out = {"raw": raw, "recorder": recorder, "replay": replay, "n": args.n,
           "payload_bytes": len(payloads(1, args.size)[0])}
    if args.json:
        print(json.dumps(out))
    else:
        ratio = recorder["msgs_per_s"] / raw["msgs_per_s"] if raw["msgs_per_s"] else 0.0
        print(f"raw subscriber   {raw['msgs_per_s']:>12,.0f} msg/s  (lost {raw['lost']})")
        print(f"recorder (MCAP)  {recorder['msgs_per_s']:>12,.0f} msg/s  lost {recorder['lost']}"
              f"  = {ratio:.2f} x raw  (target >= 100,000 and >= 0.5 x raw)")
        print(f"replay read      {replay['msgs_per_s']:>12,.0f} msg/s  (target >= 500,000)")
        print(f"payload {out['payload_bytes']} bytes, {args.n} messages per phase")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
