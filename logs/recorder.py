"""``swarm record``: the swarm's traffic to MCAP, and ``swarm log recover`` after a crash.

Layout of a fovswarm recording (also written by :func:`write_simulation`):

- one channel per zenoh key: topic = the key, message encoding ``json``, schema = the
  JSON Schema of the key's message type (:func:`swarm.messages.json_schema`, schema name =
  type name, encoding ``jsonschema``); the payload bytes exactly as received;
  log_time = receive time (ns, this host's clock), publish_time = the sender's ``t_ns``,
  sequence = the sender's ``seq`` (mod 2**32).
- a sample that fails validation, or comes on a key outside the layout, goes to a raw
  schemaless channel on the same topic (schema id 0; encoding ``json`` if it parses as
  JSON, else ``application/octet-stream``; channel metadata ``fovswarm.raw``) and is
  counted: nothing is dropped silently.
- derived Foxglove channels (:mod:`logs.foxglove`): ``/foxglove/<agent>/pose``,
  ``/foxglove/scene``, ``/foxglove/log``.
- a metadata record ``fovswarm`` (scenario, swarm, versions, host, start time) and, with
  a scenario, its TOML as the attachment ``scenario.toml``.

Crash safety: chunks are closed every ``--flush-interval`` (0.5 s) or 1 MiB and handed to
the OS at once, so a SIGKILL loses at most the open chunk; ``swarm log recover`` rebuilds
an indexed file from the complete chunks. SIGINT/SIGTERM: the recorder drains its queue,
writes the summary and footer, prints a summary line and exits 0. A write error (disk
full) is reported with what stays recoverable and the recorder exits 1 at once, closing
its zenoh session so that publishers are never held up by it.

Threads: zenoh's callback thread only stamps the receive time and appends
``(t_ns, key, payload)`` to a deque; the main thread decodes, writes and derives.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import datetime as _dt
import importlib.metadata
import json
import logging
import os
import platform
import socket
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Final

import msgspec

from logs import foxglove as fg
from logs._mcapio import McapFormatError, McapWriter, scan
from swarm import keys as _keys
from swarm import messages as _msgs
from swarm.process import catch_stop_signals, settle_heap

if TYPE_CHECKING:
    from swarm.config import Scenario

__all__ = [
    "METADATA_NAME",
    "RAW_ENCODING",
    "RECORDER_AGENT",
    "Recorder",
    "RecordingWriter",
    "main",
    "recover",
    "recover_main",
    "write_simulation",
]

log = logging.getLogger(__name__)

METADATA_NAME: Final[str] = "fovswarm"
RAW_ENCODING: Final[str] = "application/octet-stream"
#: Agent-id slot of the recorder's liveliness token: ``swarm/<swarm>/_recorder/alive``.
RECORDER_AGENT: Final[str] = "_recorder"
_SCENARIO_ATTACHMENT: Final[str] = "scenario.toml"
_DERIVED_KINDS: Final[frozenset[str]] = frozenset({"pose", "status", "cmd"})
_MAX_QUEUE: Final[int] = 2_000_000  # samples; beyond this the recorder counts drops


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def versions() -> dict[str, str]:
    """Versions recorded in the metadata record."""
    return {
        "fovswarm": _version("fovswarm"),
        "zenoh": _version("eclipse-zenoh"),
        "mcap": _version("mcap"),
        "python": platform.python_version(),
        "schema_version": str(_msgs.SCHEMA_VERSION),
    }


@dataclass
class _KeyRoute:
    kind: str | None
    cls: type[msgspec.Struct] | None
    channel_id: int = 0  # 0: not yet registered
    raw_json: int = 0
    raw_octets: int = 0
    valid: int = 0
    invalid: int = 0
    derive: bool = False
    # msgspec decoder of the key's type: the same struct type, so the same validation as
    # swarm.messages.decode (whose MessageError text is produced on the slow path only)
    decoder: Any = None


@dataclass
class RecordStats:
    """Counts per key: valid messages, invalid payloads, samples on unknown keys."""

    valid: dict[str, int] = field(default_factory=dict)
    invalid: dict[str, int] = field(default_factory=dict)
    unknown: dict[str, int] = field(default_factory=dict)
    derived: int = 0
    dropped: int = 0

    @property
    def total(self) -> int:
        return sum(self.valid.values()) + sum(self.invalid.values()) + sum(self.unknown.values())

    def line(self) -> str:
        n_keys = len(set(self.valid) | set(self.invalid) | set(self.unknown))
        return (f"{self.total} messages on {n_keys} keys: {sum(self.valid.values())} valid, "
                f"{sum(self.invalid.values())} invalid, "
                f"{sum(self.unknown.values())} on unknown keys, {self.derived} derived, "
                f"{self.dropped} dropped")


class RecordingWriter:
    """The fovswarm recording layout over :class:`logs._mcapio.McapWriter`.

    stream: a binary file opened for writing. scenario: a ``swarm.config.Scenario`` or
    None (then the Foxglove scene has no sectors). derive: write the Foxglove channels.
    start_ns: start time for the metadata record (epoch ns).
    """

    def __init__(self, stream: BinaryIO, *, scenario: Scenario | None = None, swarm: str = "",
                 derive: bool = True, start_ns: int | None = None,
                 chunk_size_bytes: int = 1 << 20,
                 extra_metadata: Mapping[str, str] | None = None) -> None:
        self._w = McapWriter(stream, chunk_size_bytes=chunk_size_bytes,
                             library=f"fovswarm {_version('fovswarm')}")
        self._w.start()
        self._stats = RecordStats()
        self._routes: dict[str, _KeyRoute] = {}
        self._schema_ids: dict[str, int] = {}
        self._derived_channels: dict[str, int] = {}
        self._deriver = fg.FoxgloveDeriver(scenario) if derive else None
        start_ns = time.time_ns() if start_ns is None else start_ns
        meta = {
            "scenario": getattr(scenario, "name", "") if scenario is not None else "",
            "swarm": swarm or (getattr(scenario, "swarm", "") if scenario is not None else ""),
            "host": socket.gethostname(),
            "start_time_ns": str(start_ns),
            "start_time": _dt.datetime.fromtimestamp(start_ns / 1e9, _dt.UTC).isoformat(),
            **versions(),
            **dict(extra_metadata or {}),
        }
        self._w.add_metadata(METADATA_NAME, meta)
        if scenario is not None and getattr(scenario, "source_text", ""):
            self._w.add_attachment(_SCENARIO_ATTACHMENT, "application/toml",
                                   scenario.source_text.encode("utf-8"), log_time_ns=start_ns,
                                   create_time_ns=start_ns)

    @property
    def message_count(self) -> int:
        return self._w.message_count

    @property
    def stats(self) -> RecordStats:
        """Counts so far (valid and invalid per key, unknown keys, derived, dropped)."""
        st = self._stats
        st.valid = {k: r.valid for k, r in self._routes.items() if r.valid}
        st.invalid = {k: r.invalid for k, r in self._routes.items() if r.invalid}
        return st

    @property
    def pending(self) -> bool:
        """Messages in the open chunk (not yet on disk)."""
        return self._w.pending_messages

    def _schema(self, name: str, data: bytes) -> int:
        sid = self._schema_ids.get(name)
        if sid is None:
            sid = self._schema_ids[name] = self._w.add_schema(name, "jsonschema", data)
        return sid

    def _route(self, key: str) -> _KeyRoute:
        route = self._routes.get(key)
        if route is None:
            try:
                parts = _keys.parse_key(key)
                cls = _keys.message_type_for_key(key)
                route = _KeyRoute(parts.kind, cls)
            except _keys.KeyFormatError:
                route = _KeyRoute(None, None)
            if route.cls is not None:
                route.decoder = msgspec.json.Decoder(route.cls)
                route.derive = self._deriver is not None and route.kind in _DERIVED_KINDS
            self._routes[key] = route
        return route

    def write_batch(self, items: Sequence[tuple[int, str, bytes]] | Any) -> int:
        """Record ``(log_time_ns, key, payload)`` samples in order; the recorder's hot path.

        Same result as :meth:`write_sample` for each; returns how many were written.
        Raises OSError from the file (disk full).
        """
        routes = self._routes
        add = self._w.add_message
        max_len = _msgs.MAX_PAYLOAD
        n = 0
        for t_ns, key, payload in items:
            n += 1
            route = routes.get(key)
            if route is None or route.decoder is None or route.derive or route.channel_id == 0 \
                    or len(payload) > max_len:
                self.write_sample(key, payload, t_ns)
                continue
            try:
                msg = route.decoder.decode(payload)
            except (msgspec.ValidationError, msgspec.DecodeError):
                self.write_sample(key, payload, t_ns)  # slow path: error text, raw channel
                continue
            add(route.channel_id, t_ns, msg.t_ns, msg.seq, payload)
            route.valid += 1
        return n

    def write_sample(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one sample; valid ones on the key's typed channel, others raw (counted).

        Raises OSError from the file (disk full).
        """
        route = self._route(key)
        cls = route.cls
        if cls is None:
            self._stats.unknown[key] = self._stats.unknown.get(key, 0) + 1
            self._write_raw(route, key, payload, log_time_ns, "unknown key")
            return
        try:
            msg = _msgs.decode(cls, payload)
        except _msgs.MessageError as err:
            route.invalid += 1
            self._write_raw(route, key, payload, log_time_ns, str(err))
            return
        cid = route.channel_id
        if cid == 0:
            sid = self._schema(cls.__name__, json.dumps(_msgs.json_schema(cls)).encode())
            cid = route.channel_id = self._w.add_channel(key, "json", sid,
                                                         {"kind": route.kind or ""})
        self._w.add_message(cid, log_time_ns, msg.t_ns, msg.seq, payload)
        route.valid += 1
        if route.derive and self._deriver is not None:
            self.write_derived(self._deriver.on_message(route.kind, msg, log_time_ns))

    def write_message(self, key: str, msg: msgspec.Struct, log_time_ns: int) -> None:
        """Encode a message and record it as if it had been received (simulation)."""
        self.write_sample(key, _msgs.encode(msg), log_time_ns)

    def write_derived(self, derived: Sequence[fg.Derived]) -> None:
        """Write Foxglove messages produced by :class:`logs.foxglove.FoxgloveDeriver`."""
        for topic, schema_name, t_ns, data in derived:
            cid = self._derived_channels.get(topic)
            if cid is None:
                sid = self._schema(schema_name, fg.channel_schema(schema_name))
                cid = self._derived_channels[topic] = self._w.add_channel(
                    topic, "json", sid, {"fovswarm.derived": "true"})
            self._w.add_message(cid, t_ns, t_ns, 0, data)
            self._stats.derived += 1

    def log_event(self, t_ns: int, level: int, text: str, name: str) -> None:
        """A foxglove.Log event on /foxglove/log (e.g. a simulation event)."""
        if self._deriver is not None:
            self.write_derived([self._deriver.log(t_ns, level, text, name)])

    def _write_raw(self, route: _KeyRoute, key: str, payload: bytes, log_time_ns: int,
                   reason: str) -> None:
        try:
            msgspec.json.decode(payload)
            is_json = True
        except msgspec.DecodeError:
            is_json = False
        cid = route.raw_json if is_json else route.raw_octets
        if cid == 0:
            cid = self._w.add_channel(key, "json" if is_json else RAW_ENCODING, 0,
                                      {"fovswarm.raw": reason[:500]})
            if is_json:
                route.raw_json = cid
            else:
                route.raw_octets = cid
        self._w.add_message(cid, log_time_ns, log_time_ns, 0, payload)

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS."""
        self._w.flush()

    def finish(self) -> None:
        """Write the summary and footer (a valid indexed file)."""
        self._w.finish()


# ------------------------------------------------------------------------ live recorder
class Recorder:
    """Live recorder: a raw subscriber on ``swarm/<swarm>/**`` feeding a RecordingWriter.

    The zenoh callback appends ``(receive_ns, key, payload)`` to a deque (cheap, no
    decoding there); :meth:`run` drains it on the calling thread, closes a chunk at least
    every ``flush_interval_s`` and returns when ``stop`` is set (after draining).
    """

    def __init__(self, bus: Any, swarm: str, writer: RecordingWriter, *,
                 flush_interval_s: float = 0.5) -> None:
        self._bus = bus
        self._swarm = _keys.validate_id(swarm, "swarm id")
        self._writer = writer
        self._flush_interval_s = flush_interval_s
        self._queue: collections.deque[tuple[int, str, bytes]] = collections.deque()
        self._sub: Any = None
        self._token: Any = None
        self.stop = threading.Event()

    def _on_sample(self, key: str, payload: bytes) -> None:  # zenoh thread
        if len(self._queue) >= _MAX_QUEUE:
            self._writer._stats.dropped += 1
            return
        self._queue.append((time.time_ns(), key, payload))

    def start(self) -> None:
        """Subscribe and declare the liveliness token ``swarm/<swarm>/_recorder/alive``."""
        self._sub = self._bus.subscribe_raw(_keys.swarm_glob(self._swarm), self._on_sample)
        self._token = self._bus.liveliness_token(_keys.alive_key(self._swarm, RECORDER_AGENT))

    def unsubscribe(self) -> None:
        """Stop receiving (idempotent)."""
        for entity in (self._sub, self._token):
            if entity is not None:
                with contextlib.suppress(Exception):
                    entity.undeclare()
        self._sub = self._token = None

    def drain(self) -> int:
        """Write everything queued so far; returns how many samples were written."""
        q = self._queue
        pop = q.popleft

        def items() -> Any:
            while q:
                yield pop()

        return self._writer.write_batch(items())

    def run(self) -> None:
        """Record until :attr:`stop` is set; then drain and return, still subscribed
        (finishing the file, then :meth:`unsubscribe`, are the caller's: zenoh's teardown
        can block, and the file must not wait for it).

        Raises OSError from the file (disk full) at once.
        """
        last_flush = time.monotonic()
        while not self.stop.is_set():
            n = self.drain()
            now = time.monotonic()
            if now - last_flush >= self._flush_interval_s:
                if self._writer.pending:
                    self._writer.flush()
                last_flush = now
            if n == 0:
                self.stop.wait(0.002)  # idle: poll the deque at 500 Hz
        self.drain()


def _default_out() -> str:
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return f"swarm-{stamp}.mcap"


def _load_scenario(spec: str) -> Any:
    from swarm.config import load_scenario

    return load_scenario(spec)


def main(argv: Sequence[str] | None = None) -> int:
    """``swarm record [--out FILE.mcap] [--swarm NAME] [--scenario S] [bus options]``."""
    from swarm import bus as _bus

    parser = argparse.ArgumentParser(prog="swarm record", description=__doc__.split("\n")[0])
    parser.add_argument("--out", "-o", default=None, help="output file (default swarm-DATE.mcap)")
    parser.add_argument("--swarm", default=None,
                        help="swarm id (default: the scenario's, or 'default')")
    parser.add_argument("--scenario", default=None,
                        help="scenario name or TOML path: metadata, attachment, Foxglove sectors")
    parser.add_argument("--flush-interval", type=float, default=0.5, metavar="S",
                        help="close a chunk at least this often (s; bounds data lost in a crash)")
    parser.add_argument("--no-foxglove", action="store_true", help="do not write derived channels")
    parser.add_argument("--chunk-size", type=int, default=1 << 20, metavar="BYTES",
                        help="close a chunk at this uncompressed size (default 1 MiB)")
    _bus.add_bus_arguments(parser)
    args = parser.parse_args(argv)
    try:
        scenario = _load_scenario(args.scenario) if args.scenario else None
        swarm = args.swarm or (scenario.swarm if scenario is not None else "default")
        _keys.validate_id(swarm, "--swarm")
        opts = _bus.options_from_args(args)
    except (ValueError, OSError) as err:
        print(f"swarm record: {err}", file=sys.stderr)
        return 2
    if not 0.05 <= args.flush_interval <= 10:
        print("swarm record: --flush-interval must be within 0.05..10 s", file=sys.stderr)
        return 2
    out = args.out or _default_out()
    try:
        stream = open(out, "wb")  # noqa: SIM115 - closed in the finally below
    except OSError as err:
        print(f"swarm record: cannot open {out}: {err.strerror or err}", file=sys.stderr)
        return 1
    rc = 0
    t0 = time.monotonic()
    recorder: Recorder | None = None
    writer: RecordingWriter | None = None
    restore: Callable[[], None] | None = None  # puts the signal handlers back
    try:
        writer = RecordingWriter(stream, scenario=scenario, swarm=swarm,
                                 derive=not args.no_foxglove,
                                 chunk_size_bytes=max(args.chunk_size, 1024))
        writer.flush()
        with _bus.Bus.open(opts) as bus:
            recorder = Recorder(bus, swarm, writer, flush_interval_s=args.flush_interval)
            restore = catch_stop_signals(recorder.stop)
            recorder.start()
            print(f"ready: recording {_keys.swarm_glob(swarm)} to {out}", flush=True)
            settle_heap()
            try:
                recorder.run()
                # The file is complete before zenoh's teardown (undeclaring, closing the
                # session) begins: that can block for seconds (close: about 10 s, then
                # "close operation timed out", eclipse-zenoh/zenoh #2675, #2012), and a
                # supervisor that loses patience first must not leave the recording
                # without its summary (CI, 2026-12-24: test_netns, then
                # test_sigkill_agent_...: no footer, the recorder killed at stop).
                # Samples that arrive meanwhile came after the stop: not recorded.
                writer.finish()
                dt = time.monotonic() - t0
                print(f"swarm record: {writer.stats.line()} in {dt:.1f} s -> {out}",
                      flush=True)
            finally:
                recorder.unsubscribe()
    except OSError as err:
        rc = 1
        kept = writer.message_count if writer is not None else 0
        print(f"swarm record: write to {out} failed: {err.strerror or err} "
              f"(errno {err.errno}); stopped recording. Up to {kept} messages were written; "
              f"run `swarm log recover {out}` for a valid file.", file=sys.stderr, flush=True)
        if recorder is not None:
            recorder.unsubscribe()
    except _bus.BusError as err:
        rc = 1
        print(f"swarm record: {err}", file=sys.stderr)
    finally:
        if restore is not None:
            restore()
        with contextlib.suppress(OSError):
            stream.close()
    return rc


# ------------------------------------------------------------------------ recovery
@dataclass(frozen=True)
class RecoverResult:
    """What :func:`recover` kept: messages, channels, whether the input was complete."""

    messages: int
    channels: int
    complete: bool
    stopped_at: str | None
    out: str


def recover(src: str | os.PathLike[str], out: str | os.PathLike[str]) -> RecoverResult:
    """Write a valid indexed MCAP at ``out`` from what is readable in ``src``.

    Keeps every schema, channel, metadata, attachment and every message of the complete
    chunks (in file order) before the first cut or corrupt record, and adds a metadata
    record ``fovswarm.recovery`` saying what was kept.

    Raises McapFormatError if ``src`` is not MCAP at all; OSError for I/O.
    """
    res = scan(src)
    with open(out, "wb") as f:
        w = McapWriter(f, library=f"fovswarm {_version('fovswarm')} (recovered)")
        w.start()
        schema_map: dict[int, int] = {0: 0}
        for sid, s in sorted(res.schemas.items()):
            schema_map[sid] = w.add_schema(s.name, s.encoding, bytes(s.data))
        channel_map: dict[int, int] = {}
        for cid, c in sorted(res.channels.items()):
            channel_map[cid] = w.add_channel(c.topic, c.message_encoding,
                                             schema_map.get(c.schema_id, 0), dict(c.metadata))
        for name, data in res.metadata:
            w.add_metadata(name, data)
        for name, media, data, log_t, create_t in res.attachments:
            w.add_attachment(name, media, data, log_time_ns=log_t, create_time_ns=create_t)
        for channel, seq, log_t, pub_t, data in res.messages:
            w.add_message(channel_map[channel], log_t, pub_t, seq, data)
        w.add_metadata("fovswarm.recovery", {
            "source": str(src), "messages_kept": str(len(res.messages)),
            "complete": str(res.complete).lower(), "stopped_at": res.error or "",
        })
        w.finish()
    return RecoverResult(len(res.messages), len(res.channels), res.complete, res.error, str(out))


def recover_main(argv: Sequence[str] | None = None) -> int:
    """``swarm log recover FILE [-o OUT]``."""
    parser = argparse.ArgumentParser(
        prog="swarm log recover",
        description="write a valid indexed MCAP from a crashed (SIGKILLed) recording")
    parser.add_argument("file", help="the recording to recover")
    parser.add_argument("-o", "--out", default=None, help="output (default FILE.recovered.mcap)")
    args = parser.parse_args(argv)
    src = Path(args.file)
    out = args.out or str(src.with_suffix("")) + ".recovered.mcap"
    if Path(out).resolve() == src.resolve():
        print("swarm log recover: the output must differ from the input", file=sys.stderr)
        return 2
    try:
        result = recover(src, out)
    except McapFormatError as err:
        print(f"swarm log recover: {err}", file=sys.stderr)
        return 1
    except OSError as err:
        print(f"swarm log recover: {err.filename or src}: {err.strerror or err}", file=sys.stderr)
        return 1
    how = ("the input was complete" if result.complete
           else f"stopped at: {result.stopped_at}")
    print(f"swarm log recover: kept {result.messages} messages on {result.channels} channels "
          f"from {src} ({how}) -> {out}")
    return 0


# ------------------------------------------------------------------------ simulations
def write_simulation(result: Any, scenario: Scenario, path: str | os.PathLike[str], *,
                     start_ns: int | None = None, status_rate_hz: float = 5.0) -> int:
    """Write a batch simulation in the recording layout; returns the message count.

    result: ``swarm.sim.SimResult`` (t_s (T,), pos_m (T, n, 2), vel_mps, cmd_mps (T, n, 2),
    margins_m (T, E, 4), inside_sector / inside_approx (T, E), energy, events). Per step
    and agent: ``uwb`` and ``pose`` carry the simulator's *true* position (and velocity),
    so that the report, which judges every recording from its poses, reproduces the
    simulator's verdict (computed on true positions) exactly; ``cmd`` the step's command
    (``nbr_seq`` = the step index of each out-neighbour's pose); at ``status_rate_hz``
    ``status`` with each link's margins and energy.
    Times: t_ns = start_ns + t_s; log_time = t_ns. Events become foxglove.Log entries.
    """
    import numpy as np

    t_s = np.asarray(result.t_s, dtype=np.float64)
    pos = np.asarray(result.pos_m, dtype=np.float64)
    vel_all = np.asarray(getattr(result, "vel_mps", np.zeros_like(pos)), dtype=np.float64)
    cmd = np.asarray(result.cmd_mps, dtype=np.float64)
    margins = np.asarray(result.margins_m, dtype=np.float64)
    inside = np.asarray(result.inside_sector, dtype=bool)
    inside_a = np.asarray(getattr(result, "inside_approx", np.all(margins >= 0, axis=-1)),
                          dtype=bool)
    energy_all = getattr(result, "energy", None)
    steps, n = pos.shape[0], pos.shape[1]
    ids = scenario.ids
    if len(ids) != n:
        raise ValueError(f"SimResult has {n} agents, scenario {scenario.name!r} has {len(ids)}")
    edges = list(scenario.edges)
    sectors = [int(k) for k in scenario.edge_sectors()]
    geoms = scenario.sector_geoms()
    radii = [np.asarray(geoms[i][k].vp.radii_m, dtype=np.float64)
             for (i, _), k in zip(edges, sectors, strict=True)]
    start_ns = time.time_ns() if start_ns is None else int(start_ns)
    alt = float(scenario.altitude_m)
    sigma = float(scenario.noise.sigma_m)
    r_c = float(scenario.collision.r_c_m)
    status_every = max(round(float(scenario.control_rate_hz) / status_rate_hz), 1)
    events = sorted(getattr(result, "events", []) or [], key=lambda e: e.t_s)
    ev_i = 0
    swarm = scenario.swarm
    key = {(a, kind): _keys.agent_key(swarm, a, kind) for a in ids
           for kind in ("uwb", "pose", "cmd", "status")}
    out_nbrs = {i: [j for (a, j) in edges if a == i] for i in range(n)}
    with open(path, "wb") as f:
        w = RecordingWriter(f, scenario=scenario, swarm=swarm, start_ns=start_ns,
                            extra_metadata={"source": "swarm simulate"})
        for k in range(steps):
            t_ns = start_ns + round(t_s[k] * 1e9)
            vel = vel_all[k]
            while ev_i < len(events) and events[ev_i].t_s <= t_s[k]:
                ev = events[ev_i]
                level = fg.LEVEL_WARNING if ev.kind in ("hold", "stale", "clamp", "collision") \
                    else fg.LEVEL_INFO
                w.log_event(t_ns, level, f"{ev.agent}: {ev.kind}: {ev.detail}", str(ev.agent))
                ev_i += 1
            for i, a in enumerate(ids):
                p3 = (float(pos[k, i, 0]), float(pos[k, i, 1]), alt)
                w.write_message(key[a, "uwb"], _msgs.Uwb(agent=a, t_ns=t_ns, seq=k, pos_m=p3,
                                                         err_m=sigma), t_ns)
            for i, a in enumerate(ids):
                p3 = (float(pos[k, i, 0]), float(pos[k, i, 1]), alt)
                v3 = (float(vel[i, 0]), float(vel[i, 1]), 0.0)
                w.write_message(key[a, "pose"], _msgs.Pose(agent=a, t_ns=t_ns, seq=k, pos_m=p3,
                                                           vel_mps=v3, src_t_ns=t_ns), t_ns)
            for i, a in enumerate(ids):
                c3 = (float(cmd[k, i, 0]), float(cmd[k, i, 1]), 0.0)
                w.write_message(key[a, "cmd"], _msgs.VelocityCmd(
                    agent=a, t_ns=t_ns, seq=k, vel_mps=c3, yaw_rate_radps=0.0, mode="track",
                    reason="", src_t_ns=t_ns,
                    nbr_seq={ids[j]: k for j in out_nbrs[i]}), t_ns)
            if k % status_every == 0:
                for i, a in enumerate(ids):
                    links = []
                    for e, (src, dst) in enumerate(edges):
                        if src != i:
                            continue
                        m = margins[k, e]
                        d = float(np.linalg.norm(pos[k, src] - pos[k, dst]))
                        links.append(_msgs.LinkStatus(
                            target=ids[dst], sector=sectors[e],
                            margins_m=tuple(float(x) for x in m),
                            inside_sector=bool(inside[k, e]),
                            inside_approx=bool(inside_a[k, e]), in_collision=d < r_c,
                            energy=(min(float(energy_all[k, e]), 1e12)
                                    if energy_all is not None and np.isfinite(energy_all[k, e])
                                    else _energy(m, radii[e]))))
                    w.write_message(key[a, "status"], _msgs.AgentStatus(
                        agent=a, t_ns=t_ns, seq=k // status_every, mode="track", hold_reason="",
                        links=tuple(links), loop_hz=float(scenario.control_rate_hz), invalid={},
                        yaw_rad=float(scenario.agents[i].yaw_rad), yaw_mismatch=False), t_ns)
        w.finish()
        return w.message_count


def _energy(margins_m: Any, radii_m: Any) -> float:
    """Barrier energy Σ_q 1/(d_q² − ρ_q²)² from the margins (MATH.md §3), clamped finite.

    q1: d = ρ − margin; q2..4: d = ρ + margin.
    """
    total = 0.0
    for q in range(4):
        rho = float(radii_m[q])
        d = rho - float(margins_m[q]) if q == 0 else rho + float(margins_m[q])
        s = d * d - rho * rho
        total += 1.0 / (s * s) if s != 0 else 1e12
    return min(total, 1e12)

