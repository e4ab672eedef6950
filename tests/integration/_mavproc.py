"""Helpers for the MAVLink integration tests: processes, the vehicles' trace, a UDP relay."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


class Proc:
    """A ``python -m module`` child in its own process group, stdout/stderr to files."""

    def __init__(self, tmp: Path, name: str, module: str, *args: str) -> None:
        self.out_path = tmp / f"{name}.out"
        self.err_path = tmp / f"{name}.err"
        self._out = open(self.out_path, "wb")  # noqa: SIM115
        self._err = open(self.err_path, "wb")  # noqa: SIM115
        self.p = subprocess.Popen([sys.executable, "-m", module, *args], stdout=self._out,
                                  stderr=self._err, start_new_session=True,
                                  cwd=str(Path(__file__).resolve().parents[2]))

    def stdout(self) -> str:
        return self.out_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_stdout(self, pred: Callable[[str], bool], timeout_s: float) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for line in self.stdout().splitlines():
                if pred(line):
                    return line
            if self.p.poll() is not None:
                break
            time.sleep(0.02)
        raise AssertionError(f"no matching stdout line; stderr:\n{self.stderr()[-2000:]}")

    def kill(self) -> None:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGKILL)
        self.p.wait(5)

    def stop(self) -> None:
        try:
            if self.p.poll() is None:
                os.killpg(self.p.pid, signal.SIGINT)
                try:
                    self.p.wait(5)
                except subprocess.TimeoutExpired:
                    os.killpg(self.p.pid, signal.SIGKILL)
                    self.p.wait(5)
        finally:
            self._out.close()
            self._err.close()


@contextmanager
def procs() -> Iterator[list[Proc]]:
    started: list[Proc] = []
    try:
        yield started
    finally:
        for p in reversed(started):
            p.stop()


class Trace:
    """Reads the vehicles' JSON-lines trace as it grows."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def records(self, kind: str | None = None, v: int | None = None) -> list[dict[str, Any]]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue  # a line being written
            if (kind is None or rec["k"] == kind) and (v is None or rec["v"] == v):
                out.append(rec)
        return out

    def wait(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float,
             kind: str | None = None, v: int | None = None) -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for rec in self.records(kind, v):
                if pred(rec):
                    return rec
            time.sleep(0.02)
        raise AssertionError(f"trace: no matching {kind} record for vehicle {v}")

    def events(self, v: int) -> list[str]:
        return [r["ev"] for r in self.records("ev", v)]


class Relay:
    """UDP relay between a bridge (udpout to ``port``) and a vehicle, which can inject
    datagrams in either direction (garbage, packets from an intruder)."""

    def __init__(self, vehicle_port: int,
                 drop_to_bridge: Callable[[bytes], bool] | None = None) -> None:
        """``drop_to_bridge(datagram)``: True drops that vehicle -> bridge datagram."""
        self.drop_to_bridge = drop_to_bridge
        self.vehicle = ("127.0.0.1", vehicle_port)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.port = self.front.getsockname()[1]
        self.client: tuple[str, int] | None = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="udp-relay", daemon=True)
        self._t.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            r, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in r:
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                if s is self.front:
                    self.client = addr
                    self.back.sendto(data, self.vehicle)
                elif self.client is not None:
                    if self.drop_to_bridge is not None and self.drop_to_bridge(data):
                        continue
                    self.front.sendto(data, self.client)

    def to_vehicle(self, data: bytes) -> None:
        self.back.sendto(data, self.vehicle)

    def to_bridge(self, data: bytes) -> None:
        if self.client is not None:
            self.front.sendto(data, self.client)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.front.close()
        self.back.close()


class StateWatch:
    """Collects VehicleState messages of the bus (zenoh callback thread -> list)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[Any] = []

    def __call__(self, _key: str, msg: Any) -> None:
        with self.lock:
            self.items.append(msg)

    def latest(self) -> Any:
        with self.lock:
            return self.items[-1] if self.items else None

    def wait(self, pred: Callable[[Any], bool], timeout_s: float, what: str) -> Any:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.latest()
            if m is not None and pred(m):
                return m
            time.sleep(0.02)
        raise AssertionError(f"VehicleState never showed {what}; last: {self.latest()}")
