"""The zenoh adapter: the only module of fovswarm that imports zenoh.

A :class:`Bus` is one zenoh session opened from typed :class:`BusOptions`, with typed
publishers and validating subscribers for the messages of :mod:`swarm.messages` on the
keys of :mod:`swarm.keys`, liveliness tokens, and a clean, idempotent close. Every command
shares the same zenoh flags through :func:`add_bus_arguments` / :func:`options_from_args`.

Congestion control (DESIGN.md: drop is allowed only for latest-wins data), chosen per key
by :func:`reliable_for_key` unless the caller says otherwise:

===========  =============================  ===============================================
kind         policy                         why
===========  =============================  ===============================================
``uwb``      reliable, BLOCK                every sample drives one control step and is
                                            needed by ``swarm replay --verify``
``pose``     reliable, BLOCK                neighbours' inputs to the control step; verify
``cmd``      reliable, BLOCK                commands must not be lost
``ctl``      reliable, BLOCK                start/hold/land/emergency_stop must arrive
``state``    latest-wins, DROP              telemetry at a fixed rate; next one supersedes
``status``   latest-wins, DROP              ~5 Hz summary for monitors; next one supersedes
===========  =============================  ===============================================

BLOCK makes ``put`` wait when zenoh's transmission queue is full instead of dropping
(measured in DESIGN.md: 5 % of 100k puts lost with DROP at 700k msg/s offered, none with
BLOCK at 580k msg/s). Latest-wins keys use DROP and best-effort reliability so a slow link
never back-pressures a publisher for data whose next sample makes the old one worthless.

Threads: zenoh calls subscriber callbacks on its own threads. Typed subscribers decode and
validate there and hand the typed message to the user callback; the callback should be
quick (put it in a queue) and must not call :meth:`Bus.close`. A payload that fails
validation is counted per key (:meth:`Bus.invalid_counts`), logged through ``logging`` at
most once a second per key, and dropped; nothing raised in a callback reaches zenoh.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import re
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Final, Literal, Self

import msgspec
import zenoh

from swarm import keys as _keys
from swarm.errors import SwarmError
from swarm.messages import MessageError, decode, encode

__all__ = [
    "DEFAULT_ROUTER_LISTEN",
    "MODES",
    "OTHER_KEYS",
    "READY_PREFIX",
    "RELIABLE_KINDS",
    "Bus",
    "BusError",
    "BusOptions",
    "Demux",
    "DemuxHandle",
    "LivelinessToken",
    "Publisher",
    "Subscription",
    "add_bus_arguments",
    "options_from_args",
    "reliable_for_key",
    "router_main",
]

log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
MODES: Final[tuple[str, ...]] = ("peer", "client", "router")
#: Kinds that must not be lost (BLOCK + reliable); the others are latest-wins (DROP).
RELIABLE_KINDS: Final[frozenset[str]] = frozenset({"uwb", "pose", "cmd", "ctl"})
DEFAULT_ROUTER_LISTEN: Final[str] = "tcp/0.0.0.0:7447"
#: First word of the line ``swarm router`` prints on stdout once it is listening.
READY_PREFIX: Final[str] = "ready"
#: Bucket for invalid-payload counts once :data:`_MAX_COUNTED_KEYS` keys are being counted,
#: so a flood of garbage on random keys cannot grow the table (or a status message) forever.
OTHER_KEYS: Final[str] = "(other keys)"
_MAX_COUNTED_KEYS: Final[int] = 256
_MAX_KEY_CHARS: Final[int] = 200
_LOG_INTERVAL_S: Final[float] = 1.0
_JSON: Final = zenoh.Encoding.APPLICATION_JSON


class BusError(SwarmError, RuntimeError):
    """A zenoh operation failed; the message says which one and zenoh's reason."""


_RUST_SOURCE = re.compile(r"\s+at /\S+\.rs:\d+\.?")


def _reason(err: BaseException) -> str:
    """zenoh's error text without the Rust source locations it appends."""
    return _RUST_SOURCE.sub("", str(err)).strip() or type(err).__name__


@dataclass(frozen=True)
class BusOptions:
    """How to open a zenoh session.

    mode: ``peer`` (default), ``client`` (needs a router in ``connect``) or ``router``.
    listen / connect: zenoh endpoints such as ``tcp/127.0.0.1:7447``.
    multicast: multicast scouting (UDP 224.0.0.224:7446); off by default so that processes
    only meet the endpoints they are given (tests, several swarms on one LAN).
    config_file: a zenoh JSON5 configuration file, used as the base; the typed options
    above are applied on top of it and ``overrides`` last.
    overrides: ``(KEY, VALUE)`` pairs (or ``"KEY:VALUE"`` strings) for
    ``zenoh.Config.insert_json5``; VALUE is JSON5, e.g. ``("transport/unicast/max_links",
    "2")``.

    Raises:
        ValueError: an option is malformed (named in the message).
    """

    mode: Mode = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast: bool = False
    config_file: str | Path | None = None
    overrides: tuple[tuple[str, str], ...] = field(default=())

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"bus mode {self.mode!r}: expected one of {', '.join(MODES)}")
        for name in ("listen", "connect"):
            value = getattr(self, name)
            endpoints = (value,) if isinstance(value, str) else tuple(value)
            for endpoint in endpoints:
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ValueError(
                        f"bus {name} endpoint {endpoint!r}: expected PROTOCOL/ADDRESS, "
                        "e.g. tcp/127.0.0.1:7447"
                    )
            object.__setattr__(self, name, endpoints)
        if not isinstance(self.multicast, bool):
            raise ValueError(f"bus multicast must be a bool, got {self.multicast!r}")
        object.__setattr__(self, "overrides", tuple(_parse_override(o) for o in self.overrides))


def _parse_override(item: str | Sequence[str]) -> tuple[str, str]:
    if isinstance(item, str):
        key, sep, value = item.partition(":")
        if not sep:
            raise ValueError(f"zenoh override {item!r}: expected KEY:VALUE (VALUE is JSON5)")
    else:
        key, value = item
    key = key.strip().strip("/")
    if not key or not isinstance(value, str) or not value.strip():
        raise ValueError(f"zenoh override {item!r}: expected a non-empty KEY and JSON5 VALUE")
    return key, value


def add_bus_arguments(parser: argparse.ArgumentParser, *, include_mode: bool = True) -> None:
    """Add the shared zenoh options to ``parser`` (one group, same flags in every command).

    --mode, --listen ENDPOINT (repeatable), --connect ENDPOINT (repeatable),
    --multicast/--no-multicast (default off), --zenoh-config FILE, --cfg KEY:VALUE
    (repeatable). ``include_mode=False`` leaves out --mode (``swarm router``).
    """
    group = parser.add_argument_group("zenoh")
    if include_mode:
        group.add_argument("--mode", choices=MODES, default="peer",
                           help="zenoh session mode (default: peer)")
    group.add_argument("--listen", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--connect", metavar="ENDPOINT", action="append", default=[],
                       help="endpoint to connect to, e.g. tcp/10.0.0.1:7447 (repeatable)")
    group.add_argument("--multicast", action=argparse.BooleanOptionalAction, default=False,
                       help="multicast scouting for peers on the LAN (default: off)")
    group.add_argument("--zenoh-config", metavar="FILE", default=None,
                       help="zenoh JSON5 configuration file (base; flags apply on top)")
    group.add_argument("--cfg", metavar="KEY:VALUE", action="append", default=[],
                       help="zenoh config override, VALUE in JSON5, e.g. "
                       "--cfg 'transport/unicast/max_links:2' (repeatable)")


def options_from_args(ns: argparse.Namespace) -> BusOptions:
    """BusOptions from a namespace parsed with :func:`add_bus_arguments`.

    Raises:
        ValueError: a malformed endpoint or ``--cfg`` (named in the message).
    """
    return BusOptions(
        mode=getattr(ns, "mode", "peer"),
        listen=tuple(ns.listen or ()),
        connect=tuple(ns.connect or ()),
        multicast=bool(ns.multicast),
        config_file=ns.zenoh_config,
        overrides=tuple(ns.cfg or ()),
    )


def reliable_for_key(key: str) -> bool:
    """Whether ``key`` must not drop samples (see the table in the module docstring).

    Keys outside the fovswarm layout are treated as reliable.
    """
    try:
        kind = _keys.parse_key(key).kind
    except _keys.KeyFormatError:
        return True
    return kind in RELIABLE_KINDS


#: how a session retries a connect endpoint it lost (a restarted router), unless a
#: ``--zenoh-config`` file says otherwise: every 0.25 s at first, at most every 1 s
CONNECT_RETRY: Final[dict[str, float]] = {
    "period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def _config(opts: BusOptions) -> zenoh.Config:
    try:
        config = (zenoh.Config.from_file(str(opts.config_file)) if opts.config_file is not None
                  else zenoh.Config())
    except zenoh.ZError as err:
        path = str(opts.config_file)
        raise BusError(f"cannot read zenoh config file {path!r}: {_reason(err)}") from err
    settings: list[tuple[str, str]] = [
        ("mode", json.dumps(opts.mode)),
        ("scouting/multicast/enabled", json.dumps(opts.multicast)),
    ]
    if opts.listen:
        settings.append(("listen/endpoints", json.dumps(list(opts.listen))))
    if opts.connect:
        settings.append(("connect/endpoints", json.dumps(list(opts.connect))))
        if opts.config_file is None:
            # zenoh retries a lost endpoint after 1, 2, 4, 4... s: a restarted router was
            # re-joined up to 4 s after it was back (CI once: 0 of 11 sessions in 5 s)
            settings.append(("connect/retry", json.dumps(CONNECT_RETRY)))
    for key, value in (*settings, *opts.overrides):
        try:
            config.insert_json5(key, value)
        except zenoh.ZError as err:
            raise BusError(f"invalid zenoh option {key}={value}: {_reason(err)}") from err
    return config


class _Declared:
    """A zenoh declaration owned by a Bus: undeclared explicitly, by ``with``, or on close."""

    def __init__(self, bus: Bus, inner: Any) -> None:
        self._bus = bus
        self._inner = inner

    def undeclare(self) -> None:
        """Withdraw the declaration; idempotent."""
        self._bus._forget(self)
        with contextlib.suppress(zenoh.ZError):
            self._inner.undeclare()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.undeclare()


class Publisher(_Declared):
    """A declared publisher on one key; :meth:`put` validates, encodes and sends a message."""

    def __init__(self, bus: Bus, key: str, inner: Any, *, reliable: bool,
                 expected: type[msgspec.Struct] | None) -> None:
        super().__init__(bus, inner)
        self.key = key
        self.reliable = reliable
        self._expected = expected

    def put(self, msg: msgspec.Struct) -> None:
        """Publish ``msg`` as JSON.

        Raises:
            TypeError: ``msg`` is not the type this key carries (e.g. a Pose on a cmd key).
            MessageError: ``msg`` fails validation (names the field).
            BusError: zenoh refused the put (e.g. the session is closed).
        """
        if self._expected is not None and type(msg) is not self._expected:
            raise TypeError(
                f"{self.key} carries {self._expected.__name__}, got {type(msg).__name__}"
            )
        self.put_bytes(encode(msg))

    def put_bytes(self, payload: bytes) -> None:
        """Publish an already-encoded JSON payload as it is (replay, tests of receivers)."""
        try:
            self._inner.put(payload)
        except zenoh.ZError as err:
            raise BusError(f"put on {self.key} failed: {_reason(err)}") from err

    @property
    def congestion(self) -> str:
        """``"block"`` (nothing dropped) or ``"drop"`` (latest-wins), as declared to zenoh."""
        block = self._inner.congestion_control == zenoh.CongestionControl.BLOCK
        return "block" if block else "drop"

    @property
    def has_subscribers(self) -> bool:
        """Whether zenoh currently knows of a subscriber matching this key."""
        try:
            return bool(self._inner.matching_status)
        except zenoh.ZError:
            return False

    def wait_for_subscribers(self, timeout_s: float) -> bool:
        """Block until zenoh reports a matching subscriber or ``timeout_s`` passes.

        A hint, not a delivery guarantee: measured with zenoh 1.10 in peer mode, the
        status can turn true just before the remote subscriber's declaration is routed,
        and a put made at that instant reaches nobody. Where the first sample matters
        (a one-shot Control), repeat it until its effect is seen (e.g. in a status).
        """
        matched = threading.Event()

        def on_status(status: Any) -> None:
            if status.matching:
                matched.set()

        try:
            listener = self._inner.declare_matching_listener(on_status)
        except zenoh.ZError as err:
            raise BusError(f"matching listener on {self.key} failed: {_reason(err)}") from err
        try:
            return self.has_subscribers or matched.wait(timeout_s)
        finally:
            with contextlib.suppress(zenoh.ZError):
                listener.undeclare()


class Subscription(_Declared):
    """Handle of a subscriber (typed, raw or liveliness); undeclare it or close the bus.

    ``undeclare`` must not be called from this subscriber's own callback.
    """

    def __init__(self, bus: Bus, key_expr: str, inner: Any) -> None:
        super().__init__(bus, inner)
        self.key_expr = key_expr


class LivelinessToken(_Declared):
    """A liveliness token: alive for others while declared and the session is open.

    ``undeclare`` withdraws it (subscribers see ``alive=False``).
    """

    def __init__(self, bus: Bus, key: str, inner: Any) -> None:
        super().__init__(bus, inner)
        self.key = key


class DemuxHandle:
    """One handler of a :class:`Demux` subscription; :meth:`undeclare` removes it (the
    zenoh subscription goes with its last handler). Idempotent."""

    def __init__(self, demux: Demux, entry: _DemuxEntry, handler: Callable[..., object]) -> None:
        self._demux = demux
        self._entry: _DemuxEntry | None = entry
        self._handler = handler
        self.key_expr = entry.key_expr

    def undeclare(self) -> None:
        entry, self._entry = self._entry, None
        if entry is not None:
            self._demux._remove(entry, self._handler)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.undeclare()


@dataclass
class _DemuxEntry:
    key_expr: str
    handlers: tuple[Callable[..., object], ...] = ()
    sub: Subscription | None = None


class Demux:
    """One zenoh subscription per key expression for any number of local handlers.

    Several agents in one host process (``swarm agent --ids``) subscribe the same keys:
    the ground's ``ctl``, every agent's ``state`` (the collision gates), the poses of
    shared neighbours and collision candidates. zenoh-python's cost is per delivered
    sample and per subscription (a callback into Python, a payload copy, for typed keys a
    decode), so K subscriptions on one key cost K times one. A demux keeps one
    subscription per distinct ``key_expr`` (and message type) and hands each sample to
    its handlers in Python, one after another in zenoh's thread: a typed sample is decoded
    once and the same (immutable) message goes to every handler.

    The handler tuple is replaced, never mutated, so a sample in flight is delivered to
    the handlers of the moment it arrived (a handler removed meanwhile may get that one
    more sample). A handler's exception is counted on the bus (:meth:`Bus.callback_error_counts`)
    and does not keep the sample from the others. (Un)declaring the zenoh subscription
    happens outside the demux's lock: zenoh may wait there for a running callback.
    """

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._lock = threading.Lock()
        self._entries: dict[tuple[str, Any], _DemuxEntry] = {}

    def subscribe(self, key_expr: str, msg_type: type[msgspec.Struct] | None,
                  callback: Callable[[str, Any], object]) -> DemuxHandle:
        """As :meth:`Bus.subscribe` (validated messages), shared per (key_expr, type)."""
        return self._add(("typed", key_expr, msg_type), key_expr, callback,
                         lambda fan: self._bus.subscribe(key_expr, msg_type, fan))

    def subscribe_raw(self, key_expr: str, callback: Callable[[str, bytes], object]) -> DemuxHandle:
        """As :meth:`Bus.subscribe_raw` (payload bytes), shared per key_expr."""
        return self._add(("raw", key_expr), key_expr, callback,
                         lambda fan: self._bus.subscribe_raw(key_expr, fan))

    def subscription_count(self) -> int:
        """zenoh subscriptions this demux holds (distinct keys with a handler)."""
        with self._lock:
            return sum(1 for e in self._entries.values() if e.handlers)

    def _add(self, ident: tuple[str, Any], key_expr: str, callback: Callable[..., object],
             declare: Callable[[Callable[[str, Any], None]], Subscription]) -> DemuxHandle:
        with self._lock:
            entry = self._entries.get(ident)
            fresh = entry is None
            if entry is None:
                entry = self._entries[ident] = _DemuxEntry(key_expr)
            entry.handlers = (*entry.handlers, callback)
        if fresh:
            try:
                sub = declare(lambda key, item: self._fan(entry, key, item))
            except BaseException:
                with self._lock:
                    self._entries.pop(ident, None)
                raise
            with self._lock:
                entry.sub = sub
        return DemuxHandle(self, entry, callback)

    def _fan(self, entry: _DemuxEntry, key: str, item: Any) -> None:
        for handler in entry.handlers:
            try:
                handler(key, item)
            except Exception:  # one handler's bug must not starve the others
                self._bus._count_callback_error(key)

    def _remove(self, entry: _DemuxEntry, handler: Callable[..., object]) -> None:
        sub = None
        with self._lock:
            handlers = list(entry.handlers)
            if handler in handlers:
                handlers.remove(handler)
            entry.handlers = tuple(handlers)
            if not handlers:
                for ident, e in list(self._entries.items()):
                    if e is entry:
                        del self._entries[ident]
                sub, entry.sub = entry.sub, None
        if sub is not None:
            sub.undeclare()



class Bus:
    """One zenoh session (a context manager): typed pub/sub, liveliness, clean close.

    ``with Bus.open(BusOptions(listen=("tcp/127.0.0.1:7447",))) as bus: ...``

    Raises:
        BusError: zenoh could not open the session (bad config, port in use, no router
            reachable in client mode), with zenoh's reason.
    """

    def __init__(self, opts: BusOptions | None = None) -> None:
        self.options = opts if opts is not None else BusOptions()
        config = _config(self.options)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as err:
            mode = self.options.mode
            raise BusError(f"cannot open zenoh session ({mode}): {_reason(err)}") from err
        self._lock = threading.Lock()
        self._entities: list[Publisher | Subscription | LivelinessToken] = []
        self._invalid: dict[str, int] = {}
        self._callback_errors: dict[str, int] = {}
        self._last_log: dict[str, float] = {}
        self._closed = False
        self._demux: Demux | None = None

    @classmethod
    def open(cls, opts: BusOptions | None = None) -> Bus:
        """Open a session from ``opts`` (default: a peer with multicast scouting off)."""
        return cls(opts)

    # ---- context manager and close ----
    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare every publisher, subscriber and token, then close the session.

        Idempotent; safe from any thread except inside one of this bus's callbacks.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in reversed(entities):
            with contextlib.suppress(zenoh.ZError):
                entity._inner.undeclare()
        try:
            self._session.close()
        except zenoh.ZError as err:
            log.warning("closing the zenoh session: %s", _reason(err))

    def _track(self, entity: Publisher | Subscription | LivelinessToken) -> None:
        with self._lock:
            self._entities.append(entity)

    def _forget(self, entity: object) -> None:
        with self._lock, contextlib.suppress(ValueError):
            self._entities.remove(entity)  # type: ignore[arg-type]

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BusError(f"{what}: the bus is closed")

    # ---- identity ----
    @property
    def zid(self) -> str:
        """This session's zenoh id (hex)."""
        return str(self._session.zid())

    def peers(self) -> list[str]:
        """Zenoh ids of the peers this session is connected to."""
        return [str(z) for z in self._session.info.peers_zid()]

    def routers(self) -> list[str]:
        """Zenoh ids of the routers this session is connected to."""
        return [str(z) for z in self._session.info.routers_zid()]

    def wait_settled(self, *, quiet_s: float = 0.3, timeout_s: float = 3.0) -> bool:
        """Block until the set of connected peers and routers has not changed for
        ``quiet_s`` (True) or ``timeout_s`` passed (False).

        Why: a peer that joins a mesh is first reached through a peer that brokers for it,
        then gossip connects it directly to the others; a sample put while the routes move
        over can be lost (seen as a one-sample seq gap on a restarted agent's keys). A
        process that must lose nothing waits here before its first reliable put.
        """
        self._check_open("wait_settled")
        deadline = time.monotonic() + timeout_s
        last = (sorted(self.peers()), sorted(self.routers()))
        since = time.monotonic()
        while True:
            now = time.monotonic()
            if now - since >= quiet_s:
                return True
            if now >= deadline:
                return False
            time.sleep(min(0.02, max(0.0, deadline - now)))
            links = (sorted(self.peers()), sorted(self.routers()))
            if links != last:
                last, since = links, time.monotonic()

    # ---- publishing ----
    def publisher(self, key: str, *, reliable: bool | None = None,
                  express: bool = False) -> Publisher:
        """Declare a publisher on a concrete ``key``.

        reliable: True -> congestion BLOCK + reliable; False -> DROP + best effort
        (latest-wins data only); None (default) -> :func:`reliable_for_key`. express: send
        each sample at once instead of batching (lower latency, more packets).

        Raises:
            BusError: zenoh refused the declaration (bad key, closed session).
        """
        self._check_open(f"publisher on {key}")
        reliable = reliable_for_key(key) if reliable is None else reliable
        try:
            expected = _keys.message_type_for_key(key)
        except _keys.KeyFormatError:
            expected = None
        try:
            inner = self._session.declare_publisher(
                key,
                encoding=_JSON,
                congestion_control=(zenoh.CongestionControl.BLOCK if reliable
                                    else zenoh.CongestionControl.DROP),
                reliability=(zenoh.Reliability.RELIABLE if reliable
                             else zenoh.Reliability.BEST_EFFORT),
                express=express,
            )
        except zenoh.ZError as err:
            raise BusError(f"cannot declare publisher on {key!r}: {_reason(err)}") from err
        pub = Publisher(self, key, inner, reliable=reliable, expected=expected)
        self._track(pub)
        return pub

    def put(self, key: str, msg: msgspec.Struct, *, reliable: bool | None = None) -> None:
        """One-off typed put (e.g. a Control from the ground); validates like Publisher.put."""
        expected = None
        with contextlib.suppress(_keys.KeyFormatError):
            expected = _keys.message_type_for_key(key)
        if expected is not None and type(msg) is not expected:
            raise TypeError(f"{key} carries {expected.__name__}, got {type(msg).__name__}")
        self.put_raw(key, encode(msg), reliable=reliable)

    def put_raw(self, key: str, payload: bytes, *, reliable: bool | None = None) -> None:
        """Put bytes on ``key`` as they are (replay, garbage-flood tests).

        Raises:
            BusError: zenoh refused the put.
        """
        self._check_open(f"put on {key}")
        reliable = reliable_for_key(key) if reliable is None else reliable
        try:
            self._session.put(
                key,
                payload,
                encoding=_JSON,
                congestion_control=(zenoh.CongestionControl.BLOCK if reliable
                                    else zenoh.CongestionControl.DROP),
            )
        except zenoh.ZError as err:
            raise BusError(f"put on {key!r} failed: {_reason(err)}") from err

    # ---- subscribing ----
    def subscribe(self, key_expr: str, msg_type: type[msgspec.Struct] | None,
                  callback: Callable[[str, Any], object]) -> Subscription:
        """Subscribe to ``key_expr`` and call ``callback(key, msg)`` with validated messages.

        msg_type: the type to decode; None -> the type each sample's key carries
        (:func:`swarm.keys.message_type_for_key`), so ``swarm/<s>/**`` yields every kind.
        Invalid payloads (or keys outside the layout when msg_type is None) are counted per
        key, logged at most once a second per key and dropped. The callback runs on a
        zenoh thread; exceptions it raises are logged the same way and never reach zenoh.
        """

        def on_sample(sample: Any) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            try:
                cls = msg_type
                if cls is None:
                    cls = _keys.message_type_for_key(key)
                    if cls is None:
                        raise _keys.KeyFormatError(f"key {key!r} carries no messages")
                msg = decode(cls, sample.payload.to_bytes())
            except (MessageError, _keys.KeyFormatError) as err:
                self._count_invalid(key, err)
                return
            try:
                callback(key, msg)
            except Exception:  # the user's bug must not kill zenoh's thread
                self._count_callback_error(key)

        return self._declare_subscriber(key_expr, on_sample)

    def subscribe_raw(self, key_expr: str, callback: Callable[..., object], *,
                      with_timestamp: bool = False) -> Subscription:
        """Subscribe to ``key_expr`` and call ``callback(key, payload_bytes)`` for every put.

        with_timestamp: call ``callback(key, payload_bytes, ts_ns)`` where ts_ns is the
        sample's zenoh timestamp in ns since the epoch (None unless the sender or a router
        stamps samples). The recorder copies these bytes as they are.
        """

        def on_sample(sample: Any) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            key = str(sample.key_expr)
            try:
                if with_timestamp:
                    stamp = sample.timestamp
                    ts_ns = stamp.get_time_as_ntp64().as_nanos() if stamp is not None else None
                    callback(key, sample.payload.to_bytes(), ts_ns)
                else:
                    callback(key, sample.payload.to_bytes())
            except Exception:
                self._count_callback_error(key)

        return self._declare_subscriber(key_expr, on_sample)

    def _declare_subscriber(self, key_expr: str, on_sample: Callable[[Any], None]) -> Subscription:
        self._check_open(f"subscriber on {key_expr}")
        try:
            inner = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as err:
            raise BusError(f"cannot subscribe to {key_expr!r}: {_reason(err)}") from err
        sub = Subscription(self, key_expr, inner)
        self._track(sub)
        return sub

    @property
    def demux(self) -> Demux:
        """This session's :class:`Demux` (created on first use): the subscriptions that
        several users of one shared session (an agent host) make alike."""
        with self._lock:
            if self._demux is None:
                self._demux = Demux(self)
            return self._demux

    # ---- liveliness ----
    def liveliness_token(self, key: str) -> LivelinessToken:
        """Declare a liveliness token on ``key`` (e.g. :func:`swarm.keys.alive_key`)."""
        self._check_open(f"liveliness token {key}")
        try:
            inner = self._session.liveliness().declare_token(key)
        except zenoh.ZError as err:
            raise BusError(f"cannot declare liveliness token {key!r}: {_reason(err)}") from err
        token = LivelinessToken(self, key, inner)
        self._track(token)
        return token

    def subscribe_liveliness(self, key_expr: str, callback: Callable[[str, bool], object], *,
                             history: bool = True) -> Subscription:
        """Call ``callback(key, alive)`` when a token matching ``key_expr`` appears or goes.

        history: also report the tokens alive at declaration time (as ``alive=True``).
        A token goes when it is undeclared, its session closes, or its process dies.
        """

        def on_sample(sample: Any) -> None:
            key = str(sample.key_expr)
            try:
                callback(key, sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                self._count_callback_error(key)

        self._check_open(f"liveliness subscriber on {key_expr}")
        try:
            inner = self._session.liveliness().declare_subscriber(
                key_expr, on_sample, history=history
            )
        except zenoh.ZError as err:
            raise BusError(f"cannot subscribe to liveliness {key_expr!r}: {_reason(err)}") from err
        sub = Subscription(self, key_expr, inner)
        self._track(sub)
        return sub

    def alive_keys(self, key_expr: str, *, timeout_s: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens matching ``key_expr`` alive now (bounded query).

        For "is every process alive" checks, e.g. ``alive_keys(keys.alive_glob(swarm))``.
        """
        self._check_open(f"liveliness query {key_expr}")
        found: set[str] = set()
        try:
            replies = self._session.liveliness().get(key_expr, timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    found.add(str(reply.ok.key_expr))
        except zenoh.ZError as err:
            raise BusError(f"liveliness query {key_expr!r} failed: {_reason(err)}") from err
        return found

    # ---- invalid payload accounting ----
    def invalid_counts(self) -> dict[str, int]:
        """Dropped invalid payloads per key since open (a copy)."""
        with self._lock:
            return dict(self._invalid)

    def callback_error_counts(self) -> dict[str, int]:
        """Exceptions raised by user callbacks per key since open (a copy)."""
        with self._lock:
            return dict(self._callback_errors)

    def _bump(self, table: dict[str, int], key: str) -> tuple[int, bool]:
        """Count one event for ``key``; returns (count, whether to log now)."""
        now = time.monotonic()
        if len(key) > _MAX_KEY_CHARS:  # keep counts printable and inside AgentStatus limits
            key = key[: _MAX_KEY_CHARS - 3] + "..."
        with self._lock:
            if key not in table and len(table) >= _MAX_COUNTED_KEYS:
                key = OTHER_KEYS
            count = table.get(key, 0) + 1
            table[key] = count
            log_key = f"{id(table)}:{key}"
            due = now - self._last_log.get(log_key, -_LOG_INTERVAL_S) >= _LOG_INTERVAL_S
            if due:
                if len(self._last_log) > 4 * _MAX_COUNTED_KEYS:
                    self._last_log.clear()
                self._last_log[log_key] = now
        return count, due

    def _count_invalid(self, key: str, err: Exception) -> None:
        count, due = self._bump(self._invalid, key)
        if due:
            log.warning("dropped invalid payload on %s (%d so far): %s", key, count, err)

    def _count_callback_error(self, key: str) -> None:
        count, due = self._bump(self._callback_errors, key)
        if due:
            log.exception("subscriber callback failed on %s (%d so far)", key, count)


# ---- swarm router ----
def router_main(argv: Sequence[str] | None = None) -> int:
    """``swarm router [--listen ENDPOINT ...] [bus options]``: a zenoh router until signalled.

    Listens on ``tcp/0.0.0.0:7447`` unless ``--listen`` is given, prints one line
    ``ready listen=<endpoints> zid=<id>`` on stdout once the session is open (launchers
    wait for it), runs until SIGINT/SIGTERM, closes the session and returns 0. Returns 1
    (with the reason on stderr) if the session cannot be opened, e.g. the port is taken.
    """
    parser = argparse.ArgumentParser(
        prog="swarm router",
        description="Run a zenoh router (router mode of the same library) for multi-host "
        "set-ups; sessions reach it with --mode client --connect ENDPOINT.",
    )
    add_bus_arguments(parser, include_mode=False)
    ns = parser.parse_args(list(argv) if argv is not None else None)
    try:
        opts = replace(options_from_args(ns), mode="router")
    except ValueError as err:
        parser.error(str(err))
    if not opts.listen:
        opts = replace(opts, listen=(DEFAULT_ROUTER_LISTEN,))

    from swarm.process import catch_stop_signals

    stop = threading.Event()
    restore = catch_stop_signals(stop)
    try:
        try:
            bus = Bus.open(opts)
        except BusError as err:
            print(f"swarm router: {err}", file=sys.stderr)
            return 1
        with bus:
            print(f"{READY_PREFIX} listen={','.join(opts.listen)} zid={bus.zid}", flush=True)
            while not stop.wait(0.5):
                pass
    finally:
        restore()
    return 0
