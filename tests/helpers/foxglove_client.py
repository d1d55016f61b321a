"""Test helper: a Foxglove WebSocket client (protocol foxglove.sdk.v1) that waits for the
server, takes the channels advertised for the topics wanted, subscribes and collects
messages."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"


async def _connect(port: int, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL])
        except OSError:
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.1)


async def _collect(port: int, topics: list[str], per_topic: int, timeout_s: float,
                   graph_shows: str = "") -> tuple[dict, dict, list[int], dict]:
    ws = await _connect(port, timeout_s)
    async with ws:
        deadline = time.monotonic() + timeout_s
        channels: dict[int, dict] = {}
        times: list[int] = []
        while not set(topics) <= {c["topic"] for c in channels.values()}:
            raw = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            if isinstance(raw, bytes):  # the server's time, before anything is subscribed
                if raw[0] == 2:
                    times.append(struct.unpack_from("<Q", raw, 1)[0])
                continue
            m = json.loads(raw)
            if m.get("op") == "advertise":
                channels.update({c["id"]: c for c in m["channels"]})
        by_topic = {c["topic"]: c for c in channels.values() if c["topic"] in topics}
        subs = dict(enumerate(topics))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": by_topic[t]["id"]} for i, t in subs.items()]}))
        got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
        if graph_shows:
            await ws.send(json.dumps({"op": "subscribeConnectionGraph"}))
        published: set[str] = set()
        while (min(len(v) for v in got.values()) < per_topic
               or (graph_shows and graph_shows not in published)):
            m = await asyncio.wait_for(ws.recv(), deadline - time.monotonic())
            if isinstance(m, str):
                body = json.loads(m)
                if body.get("op") == "connectionGraphUpdate":
                    published |= {t["name"] for t in body.get("publishedTopics", [])}
                elif body.get("op") == "advertise":
                    channels.update({c["id"]: c for c in body["channels"]})
            elif m[0] == 1:  # messageData: sub id, log time, payload
                sid, log_time = struct.unpack_from("<IQ", m, 1)
                got[subs[sid]].append((log_time, m[13:]))
            elif m[0] == 2:  # time
                times.append(struct.unpack_from("<Q", m, 1)[0])
        return by_topic, got, times, {c["topic"]: c for c in channels.values()}


def collect(port: int, topics: list[str], per_topic: int = 2, timeout_s: float = 30.0,
            graph_shows: str = "") -> tuple[dict, dict, list[int], dict]:
    """(channel advertisement by topic, [(log time, payload)] by topic, server times, every
    channel advertised by the end, by topic); with ``graph_shows``, also until the server's
    connection graph lists that topic as published."""
    return asyncio.run(_collect(port, topics, per_topic, timeout_s, graph_shows))
