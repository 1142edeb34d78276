"""A Foxglove WebSocket client written from the protocol's spec
(https://github.com/foxglove/ws-protocol, subprotocol ``foxglove.sdk.v1``),
independent of the server's code: the view's tests, its latency benchmark
and its docs picture read what ``view_node`` / ``bag_view`` serve with it.

It connects, reads ``serverInfo`` and ``advertise``, subscribes to the
channels asked for, and decodes each message by the schema its channel
advertised: ``protobuf`` (a base64 ``FileDescriptorSet``, built with
``google.protobuf``), ``ros2msg`` + ``cdr`` (mcap-ros2-support's dynamic
decoder), ``jsonschema`` + ``json``.

    with FoxgloveClient("ws://127.0.0.1:8765") as c:
        c.subscribe(["/view/scene", "/odom"])
        for m in c.messages(timeout_s=5):
            print(m.topic, m.log_time_ns, m.value)
"""

from __future__ import annotations

import base64
import json
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02


@dataclass
class ChannelInfo:
    id: int
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: str


@dataclass
class Message:
    topic: str
    log_time_ns: int
    data: bytes
    value: Any


@dataclass
class FoxgloveClient:
    url: str
    open_timeout_s: float = 10.0
    #: SO_RCVBUF of the socket (None: the system's): a small one makes a slow
    #: reader felt by the server at once, instead of after the kernel's buffers.
    recv_buffer_bytes: int | None = None
    channels: dict[int, ChannelInfo] = field(default_factory=dict)
    statuses: list[dict] = field(default_factory=list)
    server_info: dict | None = None

    def __post_init__(self) -> None:
        self._ws = None
        self._subs: dict[int, int] = {}  # subscription id -> channel id
        self._decoders: dict[int, Any] = {}
        self._next_sub = 1

    # -- connection ----------------------------------------------------------
    def connect(self) -> FoxgloveClient:
        import socket
        from urllib.parse import urlparse

        from websockets.sync.client import connect

        sock = None
        if self.recv_buffer_bytes is not None:
            u = urlparse(self.url)
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.recv_buffer_bytes)
            sock.settimeout(self.open_timeout_s)
            try:
                sock.connect((u.hostname, u.port))
            except OSError:
                sock.close()
                raise
        self._ws = connect(
            self.url,
            sock=sock,
            subprotocols=[SUBPROTOCOL],
            open_timeout=self.open_timeout_s,
            max_size=None,
        )
        if self._ws.subprotocol != SUBPROTOCOL:
            raise ConnectionError(f"server chose subprotocol {self._ws.subprotocol!r}")
        # serverInfo, then the advertisements (each channel advertised once)
        deadline = time.monotonic() + self.open_timeout_s
        while self.server_info is None and time.monotonic() < deadline:
            self._recv(timeout_s=max(0.0, deadline - time.monotonic()))
        if self.server_info is None:
            raise ConnectionError("no serverInfo from the server")
        return self

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> FoxgloveClient:
        return self.connect()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def ws(self):
        return self._ws

    # -- protocol ------------------------------------------------------------
    def wait_for_topics(self, topics: list[str], timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not set(topics) <= {c.topic for c in self.channels.values()}:
            left = deadline - time.monotonic()
            if left <= 0:
                have = sorted(c.topic for c in self.channels.values())
                raise TimeoutError(f"channels {topics} not all advertised; have {have}")
            self._recv(timeout_s=left)

    def subscribe(self, topics: list[str], timeout_s: float = 10.0) -> None:
        self.wait_for_topics(topics, timeout_s)
        subs = []
        for ch in self.channels.values():
            if ch.topic in topics and ch.id not in self._subs.values():
                sid = self._next_sub
                self._next_sub += 1
                self._subs[sid] = ch.id
                subs.append({"id": sid, "channelId": ch.id})
        if subs:
            self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _recv(self, timeout_s: float | None) -> Message | None:
        raw = self._ws.recv(timeout=timeout_s)
        if isinstance(raw, str):
            self._on_text(json.loads(raw))
            return None
        if not raw:
            return None
        op = raw[0]
        if op == OP_MESSAGE_DATA:
            sid, log_time = struct.unpack_from("<IQ", raw, 1)
            payload = bytes(raw[13:])
            ch = self.channels.get(self._subs.get(sid, -1))
            if ch is None:
                return None
            return Message(ch.topic, log_time, payload, self._decode(ch, payload))
        return None  # OP_TIME and others: not needed here

    def _on_text(self, msg: dict) -> None:
        op = msg.get("op")
        if op == "serverInfo":
            self.server_info = msg
        elif op == "advertise":
            for c in msg["channels"]:
                self.channels[c["id"]] = ChannelInfo(
                    id=c["id"],
                    topic=c["topic"],
                    encoding=c["encoding"],
                    schema_name=c.get("schemaName", ""),
                    schema_encoding=c.get("schemaEncoding", ""),
                    schema=c.get("schema", ""),
                )
        elif op == "unadvertise":
            for cid in msg.get("channelIds", []):
                self.channels.pop(cid, None)
        elif op == "status":
            self.statuses.append(msg)

    def messages(self, timeout_s: float = 5.0, idle_s: float | None = None) -> Iterator[Message]:
        """Messages until `timeout_s` has passed (or, with `idle_s`, until
        none came for that long); a closed connection ends it too."""
        from websockets.exceptions import ConnectionClosed

        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            wait = left if idle_s is None else min(left, idle_s)
            try:
                m = self._recv(timeout_s=wait)
            except TimeoutError:
                if idle_s is not None:
                    return
                continue
            except ConnectionClosed:
                return
            if m is not None:
                yield m

    # -- decoding by the advertised schema -------------------------------------
    def _decode(self, ch: ChannelInfo, payload: bytes) -> Any:
        dec = self._decoders.get(ch.id)
        if dec is None:
            dec = self._decoders[ch.id] = _decoder(ch)
        return dec(payload)


def _decoder(ch: ChannelInfo):
    if ch.encoding == "protobuf" and ch.schema_encoding == "protobuf":
        from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

        fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(ch.schema))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(ch.schema_name))
        return cls.FromString
    if ch.encoding == "cdr" and ch.schema_encoding == "ros2msg":
        from mcap_ros2._dynamic import generate_dynamic

        decoders = generate_dynamic(ch.schema_name, ch.schema)
        return decoders[ch.schema_name]
    if ch.encoding == "json":
        return lambda b: json.loads(b.decode())
    raise ValueError(f"channel {ch.topic}: no decoder for {ch.encoding}/{ch.schema_encoding}")


def main(argv: list[str] | None = None) -> int:
    """`python -m visdyn_bridge.foxglove_client ws://127.0.0.1:8765 --seconds 10`:
    a viewer that subscribes to every channel, decodes everything for that
    long (or until the server goes), and prints one JSON line of counts."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__.splitlines()[0])
    ap.add_argument("url")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--connect-timeout", type=float, default=30.0)
    args = ap.parse_args(argv)
    deadline = time.monotonic() + args.connect_timeout
    while True:
        try:
            client = FoxgloveClient(args.url, open_timeout_s=5).connect()
            break
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)
    counts: dict[str, int] = {}
    started = time.monotonic()
    with client:
        # every channel advertised within the first second
        for _ in client.messages(timeout_s=1.0):
            pass
        client.subscribe(sorted({c.topic for c in client.channels.values()}))
        for m in client.messages(timeout_s=args.seconds):
            counts[m.topic] = counts.get(m.topic, 0) + 1
    print(
        json.dumps(
            {
                "messages": sum(counts.values()),
                "per_topic": counts,
                "seconds": round(time.monotonic() - started, 2),
            }
        ),
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
