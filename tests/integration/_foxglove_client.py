"""A Foxglove WebSocket protocol client for tests (``websockets``, subprotocol foxglove.sdk.v1).

It speaks the wire protocol itself (JSON text ops, binary opcodes), so the tests check
what a Foxglove app would see: serverInfo, advertise (channels with their schemas),
advertiseServices, subscribe/unsubscribe, binary message data (opcode 1: subscription id
u32 LE, log time u64 LE, payload), service calls (client opcode 2; response opcode 3 or a
``serviceCallFailure``), playback control requests (client opcode 3).
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

from websockets.sync.client import ClientConnection, connect

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02
OP_SERVICE_CALL_RESPONSE = 0x03
OP_PLAYBACK_STATE = 0x05
PLAYBACK_STATUS = ("playing", "paused", "buffering", "ended")


@dataclass
class Frame:
    """One message data frame: the channel's topic, its log time (ns) and payload bytes."""

    topic: str
    log_time_ns: int
    payload: bytes


@dataclass
class FoxgloveClient:
    """A connected client; :meth:`pump` reads frames into the fields below."""

    ws: ClientConnection
    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> advertise
    services: dict[str, dict[str, Any]] = field(default_factory=dict)  # name -> service
    statuses: list[dict[str, Any]] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    responses: dict[int, bytes] = field(default_factory=dict)  # call id -> payload
    frames: list[Frame] = field(default_factory=list)
    playback_states: list[dict[str, Any]] = field(default_factory=list)
    times_ns: list[int] = field(default_factory=list)
    other_binary: list[bytes] = field(default_factory=list)
    subs: dict[int, str] = field(default_factory=dict)  # subscription id -> topic
    _next_sub: int = 1
    _next_call: int = 1

    @classmethod
    def open(cls, port: int, *, host: str = "127.0.0.1", timeout_s: float = 10.0,
             max_queue: int | None = 64) -> FoxgloveClient:
        ws = connect(f"ws://{host}:{port}", subprotocols=[SUBPROTOCOL],
                     open_timeout=timeout_s, max_size=None, max_queue=max_queue,
                     ping_interval=None)  # no keepalive: a stuck test client stays connected
        ws.__enter__()  # the context-manager form (the other one is deprecated); close() exits
        client = cls(ws)
        client.wait(lambda c: bool(c.server_info), timeout_s)
        return client

    def close(self) -> None:
        self.ws.close()

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # ---- reading ----------------------------------------------------------------
    def _handle(self, msg: str | bytes) -> None:
        if isinstance(msg, str):
            body = json.loads(msg)
            op = body["op"]
            if op == "serverInfo":
                self.server_info = body
            elif op == "advertise":
                for ch in body["channels"]:
                    self.channels[ch["topic"]] = ch
            elif op == "unadvertise":
                gone = set(body["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
            elif op == "advertiseServices":
                for svc in body["services"]:
                    self.services[svc["name"]] = svc
            elif op == "status":
                self.statuses.append(body)
            elif op == "serviceCallFailure":
                self.failures.append(body)
            return
        opcode = msg[0]
        if opcode == OP_MESSAGE_DATA:
            sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
            topic = self.subs.get(sub_id)
            if topic is not None:
                self.frames.append(Frame(topic, log_ns, bytes(msg[13:])))
        elif opcode == OP_SERVICE_CALL_RESPONSE:
            _service, call_id, n = struct.unpack_from("<III", msg, 1)
            self.responses[call_id] = bytes(msg[13 + n:])
        elif opcode == OP_TIME:
            self.times_ns.append(struct.unpack_from("<Q", msg, 1)[0])
        elif opcode == OP_PLAYBACK_STATE:
            status, now_ns, speed, did_seek, n = struct.unpack_from("<BQfBI", msg, 1)
            self.playback_states.append({
                "status": PLAYBACK_STATUS[status], "current_time_ns": now_ns, "speed": speed,
                "did_seek": bool(did_seek), "request_id": bytes(msg[19:19 + n]).decode()})
        else:
            self.other_binary.append(bytes(msg))

    def pump(self, timeout_s: float = 0.05) -> int:
        """Read what arrives within ``timeout_s`` (then whatever is already queued)."""
        n = 0
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = max(0.0, deadline - time.monotonic())
            try:
                msg = self.ws.recv(timeout=remaining if n == 0 else 0)
            except TimeoutError:
                return n
            self._handle(msg)
            n += 1

    def wait(self, cond: Any, timeout_s: float, what: str = "condition") -> None:
        """Pump until ``cond(self)`` holds; AssertionError after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not cond(self):
            if time.monotonic() > deadline:
                raise AssertionError(f"foxglove client: no {what} within {timeout_s} s "
                                     f"(channels: {sorted(self.channels)})")
            self.pump(0.1)

    # ---- requests ---------------------------------------------------------------
    def subscribe(self, *topics: str) -> dict[str, int]:
        """Subscribe to advertised topics; returns topic -> subscription id."""
        subs = []
        out = {}
        for topic in topics:
            sid = self._next_sub
            self._next_sub += 1
            self.subs[sid] = topic
            out[topic] = sid
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        return out

    def unsubscribe(self, *sub_ids: int) -> None:
        self.ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": list(sub_ids)}))
        for sid in sub_ids:
            self.subs.pop(sid, None)

    def call(self, service_id: int, payload: bytes, *, encoding: str = "json") -> int:
        """Send a service call request (client opcode 2); returns its call id."""
        call_id = self._next_call
        self._next_call += 1
        enc = encoding.encode()
        self.ws.send(bytes([0x02]) + struct.pack("<III", service_id, call_id, len(enc)) + enc
                     + payload)
        return call_id

    def playback(self, *, play: bool, speed: float = 1.0, seek_ns: int | None = None,
                 request_id: str = "req") -> None:
        """A playback control request (client opcode 3)."""
        rid = request_id.encode()
        self.ws.send(bytes([0x03, 0 if play else 1]) + struct.pack("<f", speed)
                     + bytes([1 if seek_ns is not None else 0])
                     + struct.pack("<QI", seek_ns or 0, len(rid)) + rid)

    def topic_frames(self, topic: str) -> list[Frame]:
        return [f for f in self.frames if f.topic == topic]
