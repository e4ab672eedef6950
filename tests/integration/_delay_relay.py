"""A delaying TCP relay: the 20 ms of ``tc netem delay 20ms`` where the kernel has no netem.

``python _delay_relay.py --listen HOST:PORT --to HOST:PORT --delay-ms 20`` accepts TCP
connections on ``--listen`` and, for each, opens one to ``--to`` and forwards both byte
streams, delivering every chunk ``delay`` after the relay read it (each direction, in
order). It prints ``ready HOST:PORT`` once listening and, on SIGINT/SIGTERM, a JSON line
``{"relay": {...}}`` with its counters, then exits 0.

Timing: a chunk read at monotonic time t is written at t + delay (a per-direction FIFO of
``(due, bytes)``), so the delay adds latency, not a per-chunk cost: a stream of chunks
arriving 1 ms apart leaves 1 ms apart, 20 ms later. The reader keeps reading while the
writer waits; the queue is bounded (``MAX_QUEUED`` chunks per direction) so a stalled
receiver pushes back on the sender through TCP as a slow link would. ``late_ms_max`` in
the counters is the worst lateness of a write past its due time (the event loop's and the
scheduler's share, not part of the emulated delay).

Half-close is forwarded (EOF one way -> ``write_eof`` the other way after the queued bytes);
an error on either socket closes both of that connection. Use :class:`DelayRelay` in a
process (a thread runs its event loop) or the CLI in another network namespace.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import socket
import sys
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from swarm.process import stop_event_on_signals

#: Chunks queued per direction before the reader waits for the writer (x 64 KiB at most).
MAX_QUEUED = 256
#: Bytes asked for per read.
READ_BYTES = 65536
#: Bound for connecting to the target, s (a refused or silent target closes the client).
CONNECT_TIMEOUT_S = 5.0


@dataclass
class RelayStats:
    """Counters (bytes: ``up`` client -> target, ``down`` target -> client)."""

    connections: int = 0
    refused: int = 0  # clients closed because the target could not be reached
    bytes_up: int = 0
    bytes_down: int = 0
    chunks: int = 0
    late_ms_max: float = 0.0


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


class DelayRelay:
    """The relay's event loop in a daemon thread: ``start()`` (bounded), ``close()``.

    ``listen``: (host, port), port 0 picks a free one (``address`` after start).
    ``target``: (host, port) to forward to. ``delay_s``: added one-way, each direction.
    """

    def __init__(self, listen: tuple[str, int], target: tuple[str, int], delay_s: float
                 ) -> None:
        if not delay_s >= 0:
            raise ValueError(f"delay_s: must be >= 0, got {delay_s}")
        self.listen, self.target, self.delay_s = listen, target, float(delay_s)
        self.stats = RelayStats()
        self.address: tuple[str, int] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ---- public
    def start(self, timeout_s: float = 5.0) -> DelayRelay:
        self._thread = threading.Thread(target=self._main, name="delay-relay", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise RuntimeError(f"delay relay on {self.listen} not listening within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"delay relay on {self.listen}: {self._error}") from self._error
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop ended on its own
                loop.call_soon_threadsafe(stop.set)
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"delay relay did not stop within {timeout_s} s")

    def __enter__(self) -> DelayRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- the loop
    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as err:  # handed to start(), or printed once serving
            self._error = err
            if self._ready.is_set():
                print(f"delay relay: {err!r}", file=sys.stderr)
        finally:
            self._ready.set()

    async def _serve(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        conns: set[asyncio.Task[None]] = set()

        async def on_client(reader: asyncio.StreamReader, writer: asyncio.StreamWriter
                            ) -> None:
            task = asyncio.current_task()
            assert task is not None
            conns.add(task)
            try:
                await self._connection(reader, writer)
            finally:
                conns.discard(task)

        server = await asyncio.start_server(on_client, *self.listen, reuse_address=True)
        sock = server.sockets[0]
        self.address = sock.getsockname()[:2]
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            server.close()
            for task in list(conns):
                task.cancel()
            if conns:
                await asyncio.wait(conns, timeout=2.0)
            await server.wait_closed()

    async def _connection(self, c_reader: asyncio.StreamReader,
                          c_writer: asyncio.StreamWriter) -> None:
        try:
            t_reader, t_writer = await asyncio.wait_for(
                asyncio.open_connection(*self.target), CONNECT_TIMEOUT_S)
        except (TimeoutError, OSError):
            self.stats.refused += 1
            c_writer.close()
            return
        self.stats.connections += 1
        for w in (c_writer, t_writer):
            s = w.get_extra_info("socket")
            if s is not None:  # the delay is ours to add: no Nagle wait on top of it
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        pipes = [asyncio.ensure_future(self._pipe(c_reader, t_writer, "bytes_up")),
                 asyncio.ensure_future(self._pipe(t_reader, c_writer, "bytes_down"))]
        try:
            done, _ = await asyncio.wait(pipes, return_when=asyncio.FIRST_EXCEPTION)
            if any(not t.cancelled() and t.exception() is not None for t in done):
                for t in pipes:
                    t.cancel()
        finally:
            for t in pipes:
                t.cancel()
            await asyncio.gather(*pipes, return_exceptions=True)
            for w in (c_writer, t_writer):
                w.close()

    async def _pipe(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    counter: str) -> None:
        """One direction: read -> (due, bytes) FIFO -> write at due."""
        loop = asyncio.get_running_loop()
        fifo: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue(MAX_QUEUED)

        async def pump_in() -> None:
            while True:
                data = await reader.read(READ_BYTES)
                await fifo.put((loop.time() + self.delay_s, data))
                if not data:
                    return

        async def pump_out() -> None:
            while True:
                due, data = await fifo.get()
                wait_s = due - loop.time()
                if wait_s > 0:
                    await asyncio.sleep(wait_s)
                late_ms = (loop.time() - due) * 1e3
                if not data:
                    if writer.can_write_eof():
                        writer.write_eof()
                    return
                writer.write(data)
                await writer.drain()
                st = self.stats
                setattr(st, counter, getattr(st, counter) + len(data))
                st.chunks += 1
                st.late_ms_max = max(st.late_ms_max, late_ms)

        tasks = [asyncio.ensure_future(pump_in()), asyncio.ensure_future(pump_out())]
        try:
            await asyncio.gather(*tasks)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="_delay_relay.py", description=__doc__.split("\n")[0])
    p.add_argument("--listen", type=_hostport, required=True, metavar="HOST:PORT")
    p.add_argument("--to", type=_hostport, required=True, metavar="HOST:PORT")
    p.add_argument("--delay-ms", type=float, required=True)
    args = p.parse_args(argv)
    if not args.delay_ms >= 0:
        p.error(f"--delay-ms: must be >= 0, got {args.delay_ms}")
    stop = stop_event_on_signals()
    try:
        relay = DelayRelay(args.listen, args.to, args.delay_ms / 1e3).start()
    except RuntimeError as err:
        print(f"_delay_relay.py: {err}", file=sys.stderr)
        return 1
    assert relay.address is not None
    print(f"ready {relay.address[0]}:{relay.address[1]}", flush=True)
    while not stop.wait(0.2):
        if relay._thread is not None and not relay._thread.is_alive():
            print(f"_delay_relay.py: relay stopped: {relay._error!r}", file=sys.stderr)
            return 1
    relay.close()
    print(json.dumps({"relay": asdict(relay.stats)}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
