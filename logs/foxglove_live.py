"""Watch the swarm live in Foxglove: a foxglove-sdk WebSocket server fed from the bus or a file.

``swarm monitor --foxglove [HOST:]PORT``, ``swarm up ... --foxglove [HOST:]PORT`` (a child
process, ``swarm foxglove serve``) and ``swarm replay FILE --foxglove [HOST:]PORT`` serve the
Foxglove WebSocket protocol (foxglove-sdk; subprotocol ``foxglove.sdk.v1``; default host
127.0.0.1, ``8765`` is Foxglove's default connection). Channels:

- one raw channel per zenoh key (topic = the key, encoding ``json``, schema = the key's JSON
  Schema from :func:`swarm.messages.json_schema`, named after the message type): the payload
  bytes exactly as received (or recorded). A payload that fails validation is counted and
  not published (the typed channel only carries what its schema describes); a channel
  nobody subscribes to costs no decoding unless it feeds the derived channels.
- the derived channels of :class:`logs.foxglove.FoxgloveDeriver` (the recorder's code,
  hence the recorder's bytes): ``/foxglove/<agent>/pose`` (foxglove.PoseInFrame),
  ``/foxglove/scene`` (foxglove.SceneUpdate), ``/foxglove/log`` (foxglove.Log), ``/tf``
  (foxglove.FrameTransforms), ``/fovswarm/links`` (margins per link for a Plot panel),
  ``/fovswarm/agents`` (modes for a Table panel); JSON with the schemas the recorder stores.
- ``/fovswarm/server`` (fovswarm.ServerStatus, 1 Hz): clients, subscriptions, messages
  published, invalid payloads, feed drops, slow-client events, controls accepted/refused.

Ground controls (``--allow-control`` only): a service ``/fovswarm/control`` (request JSON
``{"action": "hold", "target": "*"}``; action one of start, hold, resume, land,
emergency_stop) that becomes the same :class:`swarm.messages.Control` as the monitor's
keys, put on ``swarm/<swarm>/ctl`` with issuer ``foxglove-<client id>``. Without the flag
the server advertises no services capability and no service, and the SDK refuses a call.
On a ``--secure`` bus the zenoh access control decides as for any ground process: only a
ground station's certificate may put on ``ctl``.

Slow clients: each client has the SDK's bounded outbox (``--foxglove-backlog`` messages,
default 1024) that drops its oldest data message when full; the server never waits for a
client. foxglove-sdk 0.30 does not report how many it dropped (it logs "outbox for client
ADDR full" at most once per 30 s per process): the status counts those events per client
address. Between the bus and the server a bounded feed queue (drop-oldest, counted) keeps a
starved server from growing without bound.

Threads: zenoh's callback thread only appends ``(receive_ns, key, payload)`` to the feed
deque; one thread (``foxglove-feed``, or ``foxglove-replay`` for a file) decodes, derives
and logs to the SDK; the SDK's own threads send. Service and playback requests come on the
SDK's threads and touch only lock-guarded counters and the player's state.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import msgspec

from logs import foxglove as fg
from swarm import keys as _keys
from swarm import messages as _msgs
from swarm.errors import SwarmError
from swarm.process import catch_stop_signals

if TYPE_CHECKING:
    from swarm.config import Scenario

__all__ = [
    "CONTROL_SERVICE",
    "DEFAULT_BACKLOG",
    "DEFAULT_HOST",
    "SERVER_TOPIC",
    "BusFeed",
    "ControlRequestError",
    "FoxgloveLive",
    "RecordingPlayer",
    "add_foxglove_arguments",
    "layout",
    "layout_main",
    "parse_control_request",
    "parse_endpoint",
    "render_main",
    "render_scene",
    "serve_main",
]

log = logging.getLogger(__name__)

DEFAULT_HOST: Final[str] = "127.0.0.1"
#: Messages per client the SDK buffers before dropping the oldest (the SDK's default).
DEFAULT_BACKLOG: Final[int] = 1024
#: Samples between the bus and the server thread; beyond this the oldest are dropped.
FEED_MAX: Final[int] = 100_000
CONTROL_SERVICE: Final[str] = "/fovswarm/control"
SERVER_TOPIC: Final[str] = "/fovswarm/server"
SERVER_STATUS: Final[str] = "fovswarm.ServerStatus"
STATUS_PERIOD_S: Final[float] = 1.0
ISSUER_PREFIX: Final[str] = "foxglove-"
_ACTIONS: Final[tuple[str, ...]] = ("start", "hold", "resume", "land", "emergency_stop")
_ENC: Final = msgspec.json.Encoder()
_OUTBOX_FULL: Final = re.compile(r"outbox for client (\S+) full")

_CONTROL_REQUEST_SCHEMA: Final[dict[str, Any]] = {
    "title": "fovswarm.ControlRequest", "type": "object",
    "properties": {
        "action": {"type": "string", "enum": list(_ACTIONS)},
        "target": {"type": "string", "description": "an agent id, or * for all (default)"},
    },
    "required": ["action"], "additionalProperties": False,
}
_CONTROL_RESPONSE_SCHEMA: Final[dict[str, Any]] = {
    "title": "fovswarm.ControlResponse", "type": "object",
    "properties": {"ok": {"type": "boolean"}, "action": {"type": "string"},
                   "target": {"type": "string"}, "issuer": {"type": "string"},
                   "seq": {"type": "integer"}},
}
_SERVER_STATUS_SCHEMA: Final[dict[str, Any]] = {
    "title": SERVER_STATUS, "type": "object",
    "$comment": "fovswarm: the Foxglove server's own counters since it started",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
        "clients": {"type": "integer"}, "subscriptions": {"type": "integer"},
        "published": {"type": "integer"}, "invalid": {"type": "integer"},
        "feed_dropped": {"type": "integer"},
        "outbox_full": {"type": "object", "additionalProperties": {"type": "integer"}},
        "controls_accepted": {"type": "integer"}, "controls_refused": {"type": "integer"},
    },
}


# ------------------------------------------------------------------------- arguments
def parse_endpoint(text: str, what: str = "--foxglove") -> tuple[str, int]:
    """``[HOST:]PORT`` → (host, port); host defaults to 127.0.0.1; port 0 = any free port.

    Raises ValueError naming ``what`` and the bad part.
    """
    host, sep, port_text = str(text).strip().rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    host = host.strip("[]")  # [::1]:8765
    if sep and not host:
        raise ValueError(f"{what} {text!r}: empty host before ':' (expected [HOST:]PORT)")
    try:
        port = int(port_text)
    except ValueError:
        raise ValueError(f"{what} {text!r}: port {port_text!r} is not a number "
                         "(expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765)") from None
    if not 0 <= port <= 65535:
        raise ValueError(f"{what} {text!r}: port {port} is outside 0..65535")
    return host, port


def add_foxglove_arguments(parser: argparse.ArgumentParser, *, control: bool) -> None:
    """``--foxglove [HOST:]PORT``, ``--foxglove-backlog N``, (``control``) ``--allow-control``."""
    parser.add_argument("--foxglove", default=None, metavar="[HOST:]PORT",
                        help="serve a live Foxglove view (WebSocket, foxglove-sdk) on this "
                        f"port (host default {DEFAULT_HOST}; 8765 is Foxglove's default)")
    parser.add_argument("--foxglove-backlog", type=int, default=DEFAULT_BACKLOG, metavar="N",
                        help="messages buffered per Foxglove client before its oldest are "
                        f"dropped (default {DEFAULT_BACKLOG})")
    if control:
        parser.add_argument("--allow-control", action="store_true",
                            help="with --foxglove: let Foxglove clients send hold, resume, "
                            f"start, land and emergency stop (service {CONTROL_SERVICE})")


def check_foxglove_arguments(ns: argparse.Namespace) -> tuple[str, int] | None:
    """The (host, port) of ``--foxglove`` or None; ValueError for a bad value or combination."""
    if getattr(ns, "allow_control", False) and ns.foxglove is None:
        raise ValueError("--allow-control needs --foxglove [HOST:]PORT")
    if ns.foxglove_backlog < 1:
        raise ValueError(f"--foxglove-backlog must be >= 1, got {ns.foxglove_backlog}")
    return None if ns.foxglove is None else parse_endpoint(ns.foxglove)


# ------------------------------------------------------------------------- controls
class ControlRequestError(SwarmError, ValueError):
    """A control request that is not ``{"action": <one of the actions>, "target": <id|*>}``."""


def parse_control_request(payload: bytes) -> tuple[str, str]:
    """(action, target) of a ``/fovswarm/control`` request; ControlRequestError says why not."""
    try:
        body = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as err:
        raise ControlRequestError(f"{CONTROL_SERVICE}: request is not JSON ({err})") from None
    if not isinstance(body, dict):
        raise ControlRequestError(f"{CONTROL_SERVICE}: request must be a JSON object, "
                                  f"got {type(body).__name__}")
    unknown = sorted(set(body) - {"action", "target"})
    if unknown:
        raise ControlRequestError(f"{CONTROL_SERVICE}: unknown field(s) {', '.join(unknown)} "
                                  "(expected action, target)")
    action = body.get("action")
    if action not in _ACTIONS:
        raise ControlRequestError(f"{CONTROL_SERVICE}: action {action!r} is not one of "
                                  f"{', '.join(_ACTIONS)}")
    target = body.get("target", "*")
    if target != "*":
        try:
            _keys.validate_id(target, "target")
        except ValueError as err:
            raise ControlRequestError(f"{CONTROL_SERVICE}: {err}") from None
    return str(action), str(target)


class BusControl:
    """Puts :class:`swarm.messages.Control` on ``swarm/<swarm>/ctl`` (reliable), thread-safe."""

    def __init__(self, bus: Any, swarm: str) -> None:
        self._pub = bus.publisher(_keys.ctl_key(swarm), reliable=True)
        self._lock = threading.Lock()
        self._seq = 0

    def __call__(self, action: str, target: str, issuer: str) -> int:
        with self._lock:
            seq = self._seq
            self._seq += 1
            self._pub.put(_msgs.Control(issuer=issuer, t_ns=time.time_ns(), seq=seq,
                                        action=action, target=target))  # type: ignore[arg-type]
        return seq


# ------------------------------------------------------------------------- SDK log tap
class _SdkLogTap(logging.Handler):
    """Counts the SDK's client events from its log (its Python API exposes no counters)."""

    def __init__(self) -> None:
        super().__init__(level=logging.INFO)
        self.counts_lock = threading.Lock()
        self.registered = 0
        self.unregistered = 0
        self.outbox_full: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        with self.counts_lock:
            if text.startswith("Registered client"):
                self.registered += 1
            elif text.startswith("Unregistered client"):
                self.unregistered += 1
            else:
                m = _OUTBOX_FULL.search(text)
                if m:
                    self.outbox_full[m.group(1)] = self.outbox_full.get(m.group(1), 0) + 1
        if record.levelno >= logging.ERROR and "Error sending message" not in text:
            log.warning("foxglove-sdk: %s", text)


_TAP: _SdkLogTap | None = None
_TAP_LOCK = threading.Lock()


def _sdk_log_tap() -> _SdkLogTap:
    """Forward the SDK's (Rust) log at INFO to our tap, once per process, before any server."""
    global _TAP
    with _TAP_LOCK:
        if _TAP is None:
            import foxglove

            root = logging.getLogger()
            if not root.handlers:
                # else the SDK's basicConfig(INFO) would print every INFO line of the
                # process on stderr (over the monitor's screen): warnings only, as before
                handler = logging.StreamHandler()
                handler.setLevel(logging.WARNING)
                handler.setFormatter(logging.Formatter(
                    "%(asctime)s %(name)s %(levelname)s %(message)s"))
                root.addHandler(handler)
            _TAP = _SdkLogTap()
            sdk_logger = logging.getLogger("foxglove")
            sdk_logger.addHandler(_TAP)
            sdk_logger.setLevel(logging.INFO)
            sdk_logger.propagate = False  # per-client chatter stays out of our stderr
            foxglove.set_log_level(logging.INFO)
        return _TAP


# ------------------------------------------------------------------------- the server
@dataclass
class _Route:
    """What the server does with one zenoh key (cached on first sight)."""

    kind: str | None
    decoder: Any = None
    channel: Any = None
    derive: bool = False


@dataclass
class LiveCounts:
    """Counters of one server (owner thread writes, status reads)."""

    published: int = 0
    invalid: int = 0
    unknown: int = 0
    feed_dropped: int = 0
    controls_accepted: int = 0
    controls_refused: int = 0
    subscriptions: dict[int, set[str]] = field(default_factory=dict)


class _Listener:
    """The SDK's ServerListener: subscriptions per client; playback requests to the player."""

    def __init__(self, live: FoxgloveLive) -> None:
        self._live = live

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._live._lock:
            self._live.counts.subscriptions.setdefault(client.id, set()).add(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._live._lock:
            subs = self._live.counts.subscriptions.get(client.id)
            if subs is not None:
                subs.discard(channel.topic)
                if not subs:
                    del self._live.counts.subscriptions[client.id]

    def on_playback_control_request(self, request: Any) -> Any:
        player = self._live.player
        return None if player is None else player.on_request(request)


class FoxgloveLive:
    """A foxglove-sdk WebSocket server publishing one swarm's raw and derived channels.

    swarm: swarm id. scenario: ``swarm.config.Scenario`` (sector geometry in the scene) or
    None. host/port: where to listen (port 0: any free one, see :attr:`port`).
    control: ``(action, target, issuer) -> seq`` that sends a Control (e.g.
    :class:`BusControl`), or None: then no control service is advertised and calls are
    refused. backlog: per-client outbox, messages. playback_range_ns: (first, last) log
    time of a recording: advertises the SDK's playback controls (see
    :class:`RecordingPlayer`). Raises OSError when the port cannot be bound.

    :meth:`publish` must be called from one thread (the owner: a feed or a player).
    """

    def __init__(self, *, swarm: str, scenario: Scenario | None = None, host: str = DEFAULT_HOST,
                 port: int = 8765, control: Callable[[str, str, str], int] | None = None,
                 backlog: int = DEFAULT_BACKLOG,
                 playback_range_ns: tuple[int, int] | None = None,
                 name: str | None = None) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self.swarm = _keys.validate_id(swarm, "swarm id")
        if backlog < 1:
            raise ValueError(f"backlog must be >= 1 message, got {backlog}")
        self._scenario = scenario
        self._tap = _sdk_log_tap()
        self._lock = threading.Lock()
        self.counts = LiveCounts()
        self.player: RecordingPlayer | None = None
        self._routes: dict[str, _Route] = {}
        self._derived: dict[str, Any] = {}
        self._deriver = fg.FoxgloveDeriver(scenario)
        self._control = control
        self._ctx = foxglove.Context()
        self._fg = foxglove
        capabilities = []
        services = []
        if playback_range_ns is not None:
            capabilities.append(Capability.Time)  # the replay broadcasts its time
        if control is not None:
            capabilities.append(Capability.Services)
            services.append(self._control_service())
        try:
            self._server = foxglove.start_server(
                name=name or f"fovswarm {self.swarm}", host=host, port=port, context=self._ctx,
                capabilities=capabilities, server_listener=_Listener(self),
                supported_encodings=["json"] if control is not None else None,
                services=services or None, message_backlog_size=int(backlog),
                playback_time_range=playback_range_ns)
        except RuntimeError as err:  # the SDK reports a bind failure as RuntimeError
            raise OSError(f"Foxglove server on {host}:{port}: {err}") from None
        self.host = host
        self._status_channel = foxglove.Channel(
            SERVER_TOPIC, schema=foxglove.Schema(
                name=SERVER_STATUS, encoding="jsonschema",
                data=json.dumps(_SERVER_STATUS_SCHEMA).encode()),
            message_encoding="json", context=self._ctx)
        self._last_status_s = 0.0
        self._last_outbox: dict[str, int] = {}
        self._closed = False
        self._stopped = threading.Event()
        if scenario is not None:
            self.advertise(scenario.ids)

    def advertise(self, agents: Sequence[str], keys: Sequence[str] = ()) -> None:
        """Create the channels of these agents (raw keys of every kind, ``ctl``, the derived
        ones) and of ``keys`` now, so that a client can subscribe before data flows."""
        for agent in agents:
            for kind in _keys.KINDS:
                self._route(_keys.agent_key(self.swarm, agent, kind))
        self._route(_keys.ctl_key(self.swarm))
        for key in keys:
            self._route(key)
        for topic, schema_name in fg.derived_topics(agents):
            self._derived_channel(topic, schema_name)

    # ---- lifecycle --------------------------------------------------------------
    @property
    def port(self) -> int:
        """The bound TCP port."""
        return int(self._server.port)

    @property
    def server(self) -> Any:
        """The SDK's WebSocketServer (time and playback state broadcasts)."""
        return self._server

    def close(self, timeout_s: float = 2.0) -> bool:
        """Stop the server (idempotent); False if it did not stop within ``timeout_s``.

        The SDK's stop waits for every client's connection to wind down, and a stuck
        client (measured: one that stopped reading) holds it about 50 s; so the stop runs
        in a thread and a caller that must exit uses :func:`exit_process` instead.
        """
        if self._closed:
            return self._stopped.is_set()
        self._closed = True

        def stop() -> None:
            with contextlib.suppress(Exception):
                self._server.stop()
            self._stopped.set()

        threading.Thread(target=stop, name="foxglove-stop", daemon=True).start()
        if not self._stopped.wait(timeout_s):
            log.warning("foxglove: the server did not stop within %.1f s (a client that "
                        "stopped reading holds it)", timeout_s)
            return False
        return True

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def reset_derived(self) -> None:
        """Forget the derived state (after a seek: no scene made of before and after)."""
        self._deriver = fg.FoxgloveDeriver(self._scenario)

    # ---- data -------------------------------------------------------------------
    def _route(self, key: str) -> _Route:
        route = self._routes.get(key)
        if route is None:
            try:
                parts = _keys.parse_key(key)
                cls = _keys.message_type_for_key(key)
            except _keys.KeyFormatError:
                parts, cls = None, None
            if parts is None or cls is None or parts.swarm != self.swarm:
                route = _Route(None)
            else:
                schema = self._fg.Schema(name=cls.__name__, encoding="jsonschema",
                                         data=json.dumps(_msgs.json_schema(cls)).encode())
                channel = self._fg.Channel(key, schema=schema, message_encoding="json",
                                           context=self._ctx, metadata={"kind": parts.kind})
                route = _Route(parts.kind, msgspec.json.Decoder(cls), channel,
                               parts.kind in ("pose", "status", "cmd"))
            self._routes[key] = route
        return route

    def publish(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Publish one sample of ``key`` (raw bytes) and what it derives; owner thread only.

        A payload that fails its schema, or a key outside the swarm's layout, is counted
        and not published; nothing here raises for bad data.
        """
        route = self._route(key)
        if route.decoder is None:
            self.counts.unknown += 1
            return
        base = route.channel.base
        if not route.derive and not base.has_sinks():
            return  # nobody subscribed, nothing derived: skip the validation too
        try:
            msg = route.decoder.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError):
            self.counts.invalid += 1
            return
        if base.has_sinks():
            base.log(payload, log_time_ns)  # the SDK's channel, past its Python wrapper
            self.counts.published += 1
        if route.derive:
            self.publish_derived(self._deriver.on_message(route.kind, msg, log_time_ns))

    def publish_derived(self, derived: Sequence[fg.Derived]) -> None:
        """Log derived Foxglove messages on their channels (created on first use)."""
        for topic, schema_name, t_ns, data in derived:
            channel = self._derived.get(topic) or self._derived_channel(topic, schema_name)
            if channel.base.has_sinks():
                channel.base.log(data, t_ns)
                self.counts.published += 1

    def _derived_channel(self, topic: str, schema_name: str) -> Any:
        channel = self._derived.get(topic)
        if channel is None:
            schema = self._fg.Schema(name=schema_name, encoding="jsonschema",
                                     data=fg.channel_schema(schema_name))
            channel = self._derived[topic] = self._fg.Channel(
                topic, schema=schema, message_encoding="json", context=self._ctx,
                metadata={"fovswarm.derived": "true"})
        return channel

    # ---- status -----------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Counters: clients, subscriptions, published, invalid, drops, controls."""
        with self._lock:
            subs = sum(len(s) for s in self.counts.subscriptions.values())
            subscribed_clients = len(self.counts.subscriptions)
            accepted, refused = self.counts.controls_accepted, self.counts.controls_refused
        with self._tap.counts_lock:
            outbox = dict(self._tap.outbox_full)
            # the tap counts every server of this process; one server per process in use
            connected = max(self._tap.registered - self._tap.unregistered, subscribed_clients)
        return {"clients": connected, "subscriptions": subs,
                "published": self.counts.published, "invalid": self.counts.invalid,
                "unknown": self.counts.unknown, "feed_dropped": self.counts.feed_dropped,
                "outbox_full": outbox, "controls_accepted": accepted,
                "controls_refused": refused}

    def tick(self, now_s: float | None = None) -> None:
        """Publish the status on /fovswarm/server (at most every STATUS_PERIOD_S); a new
        slow-client event also goes to the clients' problems list (publish_status)."""
        now_s = time.monotonic() if now_s is None else now_s
        if now_s - self._last_status_s < STATUS_PERIOD_S:
            return
        self._last_status_s = now_s
        st = self.status()
        body = {"timestamp": fg.stamp(time.time_ns()), **st}
        self._status_channel.log(_ENC.encode(body), log_time=time.time_ns())
        if st["outbox_full"] != self._last_outbox:
            self._last_outbox = st["outbox_full"]
            from foxglove import StatusLevel

            who = ", ".join(f"{a} ({n}x)" for a, n in sorted(st["outbox_full"].items()))
            with contextlib.suppress(Exception):
                self._server.publish_status(
                    f"slow client(s) lost their oldest messages: {who}", StatusLevel.Warning,
                    "fovswarm-slow-clients")
            log.warning("foxglove: slow client(s) lost their oldest messages: %s", who)

    def status_line(self) -> str:
        """One line for a process's exit summary."""
        st = self.status()
        slow = sum(st["outbox_full"].values())
        return (f"{st['published']} messages published, {st['invalid']} invalid, "
                f"{st['feed_dropped']} feed drops, {slow} slow-client events, "
                f"controls {st['controls_accepted']} accepted / {st['controls_refused']} "
                "refused")

    # ---- controls ---------------------------------------------------------------
    def _control_service(self) -> Any:
        fgx = self._fg

        def schema(body: dict[str, Any]) -> Any:
            return fgx.MessageSchema(encoding="json", schema=fgx.Schema(
                name=body["title"], encoding="jsonschema", data=json.dumps(body).encode()))

        return fgx.Service(CONTROL_SERVICE, schema=fgx.ServiceSchema(
            "fovswarm.Control", request=schema(_CONTROL_REQUEST_SCHEMA),
            response=schema(_CONTROL_RESPONSE_SCHEMA)), handler=self._on_control_call)

    def _on_control_call(self, request: Any) -> bytes:  # SDK thread
        issuer = f"{ISSUER_PREFIX}{int(request.client_id)}"
        try:
            if request.encoding != "json":
                raise ControlRequestError(f"{CONTROL_SERVICE}: encoding {request.encoding!r}"
                                          " is not json")
            action, target = parse_control_request(bytes(request.payload))
            assert self._control is not None
            seq = self._control(action, target, issuer)
        except Exception as err:
            with self._lock:
                self.counts.controls_refused += 1
            log.warning("foxglove: refused a control from %s: %s", issuer, err)
            raise  # the SDK answers the client with a service call failure naming it
        with self._lock:
            self.counts.controls_accepted += 1
        log.info("foxglove: %s sent %s to %s", issuer, action, target)
        return _ENC.encode({"ok": True, "action": action, "target": target, "issuer": issuer,
                            "seq": seq})


# ------------------------------------------------------------------------- live feed
class BusFeed:
    """The bus side: a raw subscriber on ``swarm/<swarm>/**`` feeding a FoxgloveLive.

    The zenoh callback appends to a bounded deque (``FEED_MAX``; the oldest sample goes
    when full, counted in ``feed_dropped``); :meth:`run` (thread ``foxglove-feed`` when
    started with :meth:`start`) drains it into :meth:`FoxgloveLive.publish`.
    """

    def __init__(self, bus: Any, live: FoxgloveLive, *, max_queue: int = FEED_MAX) -> None:
        self._bus = bus
        self._live = live
        self._q: collections.deque[tuple[int, str, bytes]] = collections.deque(maxlen=max_queue)
        self._max = max_queue
        self._sub: Any = None
        self._thread: threading.Thread | None = None
        self.stop = threading.Event()

    def _on_sample(self, key: str, payload: bytes) -> None:  # zenoh thread
        if len(self._q) >= self._max:
            self._live.counts.feed_dropped += 1
        self._q.append((time.time_ns(), key, bytes(payload)))

    def subscribe(self) -> None:
        self._sub = self._bus.subscribe_raw(_keys.swarm_glob(self._live.swarm), self._on_sample)

    def run(self) -> None:
        """Publish queued samples until :attr:`stop` is set (then undeclare)."""
        q = self._q
        live = self._live
        while not self.stop.is_set():
            n = 0
            while q:
                t_ns, key, payload = q.popleft()
                try:
                    live.publish(key, payload, t_ns)
                except Exception:  # never let one sample end the view
                    log.exception("foxglove: publishing %s failed", key)
                n += 1
            live.tick()
            if n == 0:
                self.stop.wait(0.005)
        self.unsubscribe()

    def start(self) -> None:
        """Subscribe and run in a daemon thread ``foxglove-feed``."""
        self.subscribe()
        self._thread = threading.Thread(target=self.run, name="foxglove-feed", daemon=True)
        self._thread.start()

    def unsubscribe(self) -> None:
        if self._sub is not None:
            with contextlib.suppress(Exception):
                self._sub.undeclare()
            self._sub = None

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the thread (bounded wait) and undeclare."""
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        self.unsubscribe()


# ------------------------------------------------------------------------- replay
class RecordingPlayer:
    """Plays a recording's raw channels into a FoxgloveLive at their recorded timing.

    The server advertises the SDK's playback controls over [first, last] log time: play,
    pause, speed and seek from Foxglove's timeline (a seek restarts reading at the new
    time with fresh derived state). Messages carry their recorded log time; the server's
    time is broadcast as playback goes. Starts playing at ``speed`` when the first client
    subscribes (``autoplay``), pauses at the end (status Ended) and keeps serving.
    """

    def __init__(self, rec: Any, live: FoxgloveLive, channel_ids: Sequence[int], *,
                 speed: float = 1.0, autoplay: bool = True) -> None:
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed}")
        self._rec = rec
        self._live = live
        self._cids = list(channel_ids)
        self._topics = {cid: ch.topic for cid, ch in rec.channels.items()}
        self.start_ns = int(rec.start_ns)
        self.end_ns = int(rec.end_ns)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self.stop = threading.Event()
        self.playing = False
        self.speed = float(speed)
        self.cursor_ns = self.start_ns
        self._seek_ns: int | None = None
        self._autoplay = autoplay
        self.ended = False
        self.sent = 0
        live.player = self
        live.advertise((), [self._topics[cid] for cid in self._cids])

    # ---- requests (SDK thread) --------------------------------------------------
    def on_request(self, request: Any) -> Any:
        from foxglove.websocket import PlaybackCommand, PlaybackState

        with self._lock:
            self._autoplay = False
            self.playing = request.playback_command == PlaybackCommand.Play
            if request.playback_speed and request.playback_speed > 0:
                self.speed = float(request.playback_speed)
            did_seek = request.seek_time is not None
            if did_seek:
                self._seek_ns = min(max(int(request.seek_time), self.start_ns), self.end_ns)
                self.cursor_ns = self._seek_ns
                self.ended = False
            state = PlaybackState(status=self._status(), current_time=self.cursor_ns,
                                  playback_speed=self.speed, did_seek=did_seek,
                                  request_id=request.request_id)
        self._wake.set()
        return state

    def _status(self) -> Any:
        from foxglove.websocket import PlaybackStatus

        if self.ended:
            return PlaybackStatus.Ended
        return PlaybackStatus.Playing if self.playing else PlaybackStatus.Paused

    def _broadcast_state(self, *, did_seek: bool = False) -> None:
        from foxglove.websocket import PlaybackState

        with self._lock:
            state = PlaybackState(status=self._status(), current_time=self.cursor_ns,
                                  playback_speed=self.speed, did_seek=did_seek, request_id=None)
        with contextlib.suppress(Exception):
            self._live.server.broadcast_playback_state(state)

    # ---- the player thread ------------------------------------------------------
    def _wait_playing(self) -> bool:
        """Block while paused; False when stopping."""
        while not self.stop.is_set():
            with self._lock:
                if self._autoplay and self._live.counts.subscriptions:
                    self._autoplay = False
                    self.playing = True
                    started = True
                else:
                    started = False
                if self.playing or self._seek_ns is not None:
                    break
            self._wake.wait(0.05)
            self._wake.clear()
        else:
            return False
        if started:
            self._broadcast_state()
        return True

    def run(self) -> None:
        """Play until :attr:`stop` is set (thread ``foxglove-replay`` via :meth:`start`)."""
        live = self._live
        while not self.stop.is_set():
            if not self._wait_playing():
                return
            with self._lock:
                seek, self._seek_ns = self._seek_ns, None
                begin = self.cursor_ns if seek is None else seek
            if seek is not None:
                live.reset_derived()
            self._play_from(begin)

    def _play_from(self, begin_ns: int) -> None:
        live = self._live
        wall0 = time.monotonic()
        log0 = begin_ns
        speed = self.speed
        last_time_s = 0.0
        for cid, _seq, log_ns, _pub, data in self._rec.messages(channel_ids=self._cids,
                                                                start_ns=begin_ns):
            while True:  # pace; a pause, speed change or seek re-anchors the clock
                if self.stop.is_set():
                    return
                with self._lock:
                    if self._seek_ns is not None:
                        return
                    paused = not self.playing
                    if self.speed != speed:
                        wall0, log0, speed = time.monotonic(), self.cursor_ns, self.speed
                if paused:
                    if not self._wait_playing():
                        return
                    wall0, log0 = time.monotonic(), self.cursor_ns
                    continue
                due = wall0 + (log_ns - log0) / 1e9 / speed
                delay = due - time.monotonic()
                if delay <= 0:
                    break
                self._wake.wait(min(delay, 0.05))
                self._wake.clear()
                live.tick()
            try:
                live.publish(self._topics[cid], data, log_ns)
            except Exception:
                log.exception("foxglove: replaying %s failed", self._topics[cid])
            self.sent += 1
            with self._lock:
                self.cursor_ns = log_ns
            now = time.monotonic()
            if now - last_time_s >= 0.05:  # the app's timeline follows the server's time
                last_time_s = now
                with contextlib.suppress(Exception):
                    live.server.broadcast_time(log_ns)
                live.tick(now)
        with self._lock:
            self.playing = False
            self.ended = True
            self.cursor_ns = self.end_ns
        self._broadcast_state()

    def start(self) -> threading.Thread:
        thread = threading.Thread(target=self.run, name="foxglove-replay", daemon=True)
        thread.start()
        return thread


# ------------------------------------------------------------------------- layout
def layout(scenario: Scenario | None = None) -> dict[str, Any]:
    """A Foxglove layout (built with foxglove.layouts): 3D scene, margins plot, log, modes
    table and (for ``--allow-control``) one button per control. ``scenario`` adds one plot
    series per sensing link; without it the plot draws every link as a labelled series."""
    import foxglove.layouts as fl

    if scenario is not None:
        ids = scenario.ids
        series = [fl.PlotSeries(
            value=f'{fg.LINKS_TOPIC}.links[:]{{label=="{ids[i]}->{ids[j]}"}}.margin_m',
            label=f"{ids[i]}->{ids[j]}", timestamp_method="receiveTime")
            for i, j in scenario.edges]
    else:
        series = [fl.PlotSeries(value=f"{fg.LINKS_TOPIC}.links", label="margin (m)",
                                timestamp_method="receiveTime", dynamic_label_field="label",
                                dynamic_value_field="margin_m")]
    three_d = fl.ThreeDeePanel(title="swarm", config=fl.ThreeDeeConfig(
        follow_tf=fg.FRAME_ID, fixed_frame=fg.FRAME_ID, follow_mode="follow-none",
        topics={fg.SCENE_TOPIC: fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    plot = fl.PlotPanel(title="link margins (m)", config=fl.PlotConfig(paths=series))
    logs_panel = fl.LogPanel(title="events", config=fl.LogConfig(topic_to_render=fg.LOG_TOPIC))
    table = fl.TablePanel(title="agents", config=fl.TableConfig(
        topic_path=f"{fg.AGENTS_TOPIC}.agents"))
    buttons = [fl.SplitItem(content=fl.ServiceCallPanel(title=action, config=fl.ServiceCallConfig(
        service_name=CONTROL_SERVICE, request_payload=json.dumps({"action": action}),
        button_text=action.replace("_", " "), editing_mode=False,
        button_color="#d32f2f" if action == "emergency_stop" else None)))
        for action in _ACTIONS]
    right = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=3, content=plot),
        fl.SplitItem(proportion=2, content=table),
        fl.SplitItem(proportion=2, content=logs_panel),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=buttons)),
    ])
    root = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=right)]))
    return json.loads(root.to_json())


def layout_main(argv: Sequence[str] | None = None) -> int:
    """``swarm foxglove layout [--scenario S] > fovswarm.json``."""
    p = argparse.ArgumentParser(
        prog="swarm foxglove layout",
        description="Write a Foxglove layout (3D scene, link margins, events, agents' modes, "
        "control buttons) to import once in Foxglove.")
    p.add_argument("--scenario", default=None,
                   help="scenario name or TOML path: one plot series per sensing link")
    p.add_argument("-o", "--out", default=None, help="write here instead of stdout")
    args = p.parse_args(argv)
    scenario = None
    if args.scenario:
        from swarm.config import load_scenario

        try:
            scenario = load_scenario(args.scenario)
        except (ValueError, OSError) as err:
            print(f"swarm foxglove layout: {err}", file=__import__("sys").stderr)
            return 2
    text = json.dumps(layout(scenario), indent=2) + "\n"
    if args.out:
        with open(args.out, "w", encoding="utf-8") as f:
            f.write(text)
    else:
        print(text, end="")
    return 0


# ------------------------------------------------------------------------- render
def render_scene(scene: dict[str, Any], path: str, *, title: str = "") -> None:
    """Draw a foxglove.SceneUpdate (JSON body) from above, as Foxglove's 3D panel shows it
    in 2D mode (x east, y north, m): lines in their colours, UAV bodies, labels. PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5), dpi=120)
    ax.set_facecolor("#15161a")

    def rgba(c: dict[str, float]) -> tuple[float, float, float, float]:
        return (c["r"], c["g"], c["b"], c["a"])

    for entity in scene["entities"]:
        for line in entity["lines"]:
            xs = [p["x"] for p in line["points"]]
            ys = [p["y"] for p in line["points"]]
            width = 1.0 + 12.0 * line["thickness"]
            if line["type"] == 2:  # LINE_LIST: segment pairs
                for k in range(0, len(xs) - 1, 2):
                    ax.plot(xs[k:k + 2], ys[k:k + 2], color=rgba(line["color"]), lw=width)
                continue
            if line["type"] == 1 and xs:  # LINE_LOOP: closed
                xs, ys = [*xs, xs[0]], [*ys, ys[0]]
            ax.plot(xs, ys, color=rgba(line["color"]), lw=width)
        for cyl in entity["cylinders"]:
            pos = cyl["pose"]["position"]
            ax.add_patch(plt.Circle((pos["x"], pos["y"]), cyl["size"]["x"] / 2,
                                    color=rgba(cyl["color"])))
        for sph in entity["spheres"]:
            pos = sph["pose"]["position"]
            ax.add_patch(plt.Circle((pos["x"], pos["y"]), sph["size"]["x"] / 2,
                                    color=rgba(sph["color"]), zorder=3))
        for text in entity["texts"]:
            pos = text["pose"]["position"]
            ax.text(pos["x"], pos["y"] + 0.7, text["text"], color="white", ha="center",
                    fontsize=9, zorder=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north), m")
    ax.set_title(title or "/foxglove/scene (foxglove.SceneUpdate), seen from above")
    ax.grid(color="#333", lw=0.5)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def render_main(argv: Sequence[str] | None = None) -> int:
    """``swarm foxglove render FILE.mcap [--at S] -o scene.png``: one recorded scene."""
    import sys

    from logs._mcapio import McapFormatError, open_recording

    p = argparse.ArgumentParser(prog="swarm foxglove render",
                                description="Draw a recording's /foxglove/scene from above.")
    p.add_argument("file", help="a recording (swarm record, swarm up, swarm simulate --out)")
    p.add_argument("--at", type=float, default=None, metavar="S",
                   help="the scene at S seconds after the first message (default: the last)")
    p.add_argument("-o", "--out", required=True, help="PNG to write")
    args = p.parse_args(argv)
    try:
        with open_recording(args.file) as rec:
            cids = [c for c, ch in rec.channels.items() if ch.topic == fg.SCENE_TOPIC]
            limit = None if args.at is None else rec.start_ns + int(args.at * 1e9)
            chosen: tuple[int, bytes] | None = None
            for _cid, _seq, log_ns, _pub, data in rec.messages(channel_ids=cids):
                if limit is not None and log_ns > limit:
                    break
                chosen = (log_ns, bytes(data))
            start = rec.start_ns
    except (McapFormatError, OSError) as err:
        print(f"swarm foxglove render: {args.file}: {err}", file=sys.stderr)
        return 1
    if chosen is None:
        print(f"swarm foxglove render: {args.file}: no {fg.SCENE_TOPIC} message "
              "(recorded with --no-foxglove?)", file=sys.stderr)
        return 1
    log_ns, data = chosen
    render_scene(json.loads(data), args.out,
                 title=f"{fg.SCENE_TOPIC} at t = {(log_ns - start) / 1e9:.1f} s")
    print(f"swarm foxglove render: {args.out}")
    return 0


# ------------------------------------------------------------------------- serve
def open_live(bus: Any, *, swarm: str, scenario: Scenario | None, endpoint: tuple[str, int],
              allow_control: bool, backlog: int = DEFAULT_BACKLOG) -> tuple[FoxgloveLive, BusFeed]:
    """A server on ``endpoint`` fed from ``bus`` (controls to the bus when allowed), started."""
    control = BusControl(bus, swarm) if allow_control else None
    live = FoxgloveLive(swarm=swarm, scenario=scenario, host=endpoint[0], port=endpoint[1],
                        control=control, backlog=backlog)
    feed = BusFeed(bus, live)
    feed.start()
    return live, feed


def ready_line(live: FoxgloveLive, what: str) -> str:
    """The line a process prints once it serves (``swarm up`` waits on its first word)."""
    host = live.host if ":" not in live.host else f"[{live.host}]"
    return (f"ready: foxglove ws://{host}:{live.port} ({what}; controls "
            f"{'allowed' if live._control is not None else 'off'})")


def serve_main(argv: Sequence[str] | None = None) -> int:
    """``swarm foxglove serve --foxglove [HOST:]PORT --swarm S [--scenario S] [--allow-control]``.

    The process ``swarm up --foxglove`` starts: serves the bus until SIGINT/SIGTERM.
    """
    import sys

    from swarm import bus as _bus

    p = argparse.ArgumentParser(prog="swarm foxglove serve",
                                description="Serve a swarm's bus to Foxglove (WebSocket).")
    p.add_argument("--foxglove", required=True, metavar="[HOST:]PORT",
                   help=f"where to serve (host default {DEFAULT_HOST})")
    p.add_argument("--swarm", default=None, help="swarm id (default: the scenario's)")
    p.add_argument("--scenario", default=None, help="scenario name or TOML path (sectors)")
    p.add_argument("--allow-control", action="store_true",
                   help=f"let clients send controls (service {CONTROL_SERVICE})")
    p.add_argument("--foxglove-backlog", type=int, default=DEFAULT_BACKLOG, metavar="N",
                   help="messages buffered per client before its oldest are dropped")
    _bus.add_bus_arguments(p)
    args = p.parse_args(argv)
    try:
        endpoint = parse_endpoint(args.foxglove)
        scenario = None
        if args.scenario:
            from swarm.config import load_scenario

            scenario = load_scenario(args.scenario)
        swarm = args.swarm or (scenario.swarm if scenario is not None else None)
        if swarm is None:
            raise ValueError("give --swarm or --scenario")
        _keys.validate_id(swarm, "--swarm")
        if args.foxglove_backlog < 1:
            raise ValueError(f"--foxglove-backlog must be >= 1, got {args.foxglove_backlog}")
        opts = _bus.options_from_args(args)
    except (ValueError, OSError) as err:
        print(f"swarm foxglove serve: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = catch_stop_signals(stop)
    try:
        with _bus.Bus.open(opts) as bus:
            live, feed = open_live(bus, swarm=swarm, scenario=scenario, endpoint=endpoint,
                                   allow_control=args.allow_control,
                                   backlog=args.foxglove_backlog)
            token = bus.liveliness_token(_keys.process_alive_key(swarm, "_ground", "foxglove"))
            try:
                print(ready_line(live, f"swarm {swarm}"), flush=True)
                stop.wait()
            finally:
                feed.close()
                live.close()
                with contextlib.suppress(Exception):
                    token.undeclare()
            print(f"swarm foxglove serve: {live.status_line()}", flush=True)
    except (OSError, _bus.BusError) as err:
        print(f"swarm foxglove serve: {err}", file=sys.stderr)
        return 1
    finally:
        restore()
    return exit_process(0, live)


def exit_process(code: int, live: FoxgloveLive) -> int:
    """Return ``code``, or end the process now with it if ``live`` did not stop in time:
    the SDK's exit hook would wait for a stuck client again (about 50 s)."""
    if live.close():
        return code
    import os
    import sys

    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def finite_speed(speed: float) -> float:
    """A replay speed for the player (``swarm replay --speed 0`` = as fast as possible)."""
    return 1e6 if not math.isfinite(speed) else speed
