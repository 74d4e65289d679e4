#!/usr/bin/env python3
"""The live bridge checked by an independent Foxglove WebSocket client (CI).

Runs the stack of rt-config/sim.toml with its osl-bridge entry enabled, connects with the
`websockets` package (not the Foxglove SDK the bridge is built on), and checks:

* the server advertises no capability (no client publish, services or parameters);
* one channel per recorded topic, with the recording's schema name and JSON Schema (compared
  with the MCAP file the same run writes, read with the `mcap` package);
* at least 95 % of the sensor frames of 5 s arrive, in order;
* a client that advertises a publication gets an error status, one that calls a service a call
  failure, and the stack's run ends OK;
* every message path of the shipped layout (tools/foxglove/osl-session.json) names a topic
  the bridge serves and a field its schema has.

Usage: check_bridge.py TARGET_RELEASE_DIR
"""

import asyncio
import json
import pathlib
import socket
import struct
import subprocess
import sys
import tempfile
import time

import websockets
from mcap.reader import make_reader

REPO = pathlib.Path(__file__).resolve().parent.parent
# The SDK names its protocol foxglove.sdk.v1 (the Foxglove WebSocket protocol, v1 framing).
SUBPROTOCOL = "foxglove.sdk.v1"
FRAME_TOPIC = "osl/sensor/frame"


LAYOUT = REPO / "tools/foxglove/osl-session.json"


def layout_paths(layout):
    """Every message path of a Foxglove layout's panels (Plot paths, Raw Messages topics)."""
    for cfg in layout["configById"].values():
        for p in cfg.get("paths", []):
            yield p["value"]
        if "topicPath" in cfg:
            yield cfg["topicPath"]


def split_path(path):
    """'"topic"{filter}.a.b[0]' -> (topic, [filter fields], ['a', 'b', 0])."""
    assert path.startswith('"'), f"{path}: quote the topic"
    end = path.index('"', 1)
    topic, rest = path[1:end], path[end + 1:]
    filters, fields = [], []
    while rest:
        if rest[0] == "{":
            close = rest.index("}")
            filters.append(rest[1:close].split("==")[0])
            rest = rest[close + 1:]
        elif rest[0] == ".":
            name = ""
            rest = rest[1:]
            while rest and (rest[0].isalnum() or rest[0] == "_"):
                name, rest = name + rest[0], rest[1:]
            fields.append(name)
        elif rest[0] == "[":
            close = rest.index("]")
            fields.append(int(rest[1:close]))
            rest = rest[close + 1:]
        else:
            raise AssertionError(f"{path}: cannot parse {rest!r}")
    return topic, filters, fields


def resolve(schema, node, fields, path):
    """Walks `fields` down a JSON Schema; fails naming the path when a field is not there."""
    for f in fields:
        while "$ref" in node:
            node = schema["$defs"][node["$ref"].split("/")[-1]]
        if isinstance(f, int):
            items = node.get("prefixItems") or node.get("items")
            assert items is not None, f"{path}: [{f}] on a value that is no array"
            node = items[f] if isinstance(items, list) else items
        else:
            props = node.get("properties", {})
            assert f in props, f"{path}: no field {f!r} (has {sorted(props)})"
            node = props[f]
    return node


def check_layout(channels):
    layout = json.loads(LAYOUT.read_text())
    n = 0
    for path in layout_paths(layout):
        topic, filters, fields = split_path(path)
        assert topic in channels, f"{path}: the bridge serves no topic {topic!r}"
        schema = json.loads(channels[topic]["schema"])
        for f in filters:
            resolve(schema, schema, [f], path)
        resolve(schema, schema, fields, path)
        n += 1
    return n


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config_with_bridge(dir, port):
    text = (REPO / "rt-config/sim.toml").read_text()
    entry = "".join(
        f"# {k}\n"
        for k in [
            "[[process]]",
            'name = "osl-bridge"',
            'command = "osl-bridge"',
            'role = "other"',
            "start_order = 4",
            'ready = "status"',
            'restart = "permanent"',
            "critical = false",
            "rt = {}",
        ]
    )
    assert entry in text, "sim.toml has the commented osl-bridge entry"
    text = text.replace(entry, entry.replace("# ", ""))
    assert "port = 8765" in text
    text = text.replace("port = 8765", f"port = {port}", 1)
    text = text.replace('"../models/', f'"{REPO}/models/')
    p = pathlib.Path(dir) / "bridge.toml"
    p.write_text(text)
    return p


async def connect(url, timeout_s):
    end = time.monotonic() + timeout_s
    while True:
        try:
            return await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.2)


async def session(url):
    ws = await connect(url, 30)
    out = {
        "subprotocol": ws.subprotocol,
        "channels": {},
        "seqs": [],
        "errors": [],
        "call_failures": [],
    }
    info = json.loads(await ws.recv())
    assert info["op"] == "serverInfo", info
    out["capabilities"] = info.get("capabilities", [])
    # Advertisements until every topic is known.
    while len(out["channels"]) < 10:
        msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if msg["op"] == "advertise":
            for c in msg["channels"]:
                out["channels"][c["topic"]] = c
    subs = {i + 1: c for i, c in enumerate(out["channels"].values())}
    await ws.send(
        json.dumps(
            {
                "op": "subscribe",
                "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subs.items()],
            }
        )
    )
    frame_sub = next(i for i, c in subs.items() if c["topic"] == FRAME_TOPIC)

    async def read_for(seconds, keep):
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                msg = await asyncio.wait_for(ws.recv(), left)
            except asyncio.TimeoutError:
                break
            if isinstance(msg, bytes):
                if msg[0] == 1:
                    sub, _ts = struct.unpack_from("<IQ", msg, 1)
                    if keep and sub == frame_sub:
                        out["seqs"].append(json.loads(msg[13:])["seq"])
            else:
                m = json.loads(msg)
                if m.get("op") == "status" and m.get("level") == 2:
                    out["errors"].append(m.get("message", ""))
                if m.get("op") == "serviceCallFailure":
                    out["call_failures"].append(m.get("message", ""))

    # Until the frames flow (the stack may still be starting), then 5 s counted.
    for _ in range(100):
        await read_for(0.2, True)
        if out["seqs"]:
            break
    out["seqs"] = []
    await read_for(5.0, True)

    # Trying to command the leg: a client publication and a service call.
    await ws.send(
        json.dumps(
            {
                "op": "advertise",
                "channels": [
                    {"id": 1, "topic": "osl/ctrl/command", "encoding": "json", "schemaName": "x"}
                ],
            }
        )
    )
    await read_for(1.0, False)
    out["errors_after_publish"] = len(out["errors"])
    call = struct.pack("<BIII", 2, 1, 1, 4) + b"json" + b"{}"
    await ws.send(call)
    await read_for(1.0, False)
    await ws.close()
    return out


def main():
    target = pathlib.Path(sys.argv[1])
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        cfg = config_with_bridge(tmp, port)
        logs = pathlib.Path(tmp) / "logs"
        summary = pathlib.Path(tmp) / "run.json"
        sup = subprocess.Popen(
            [
                str(target / "osl-supervisor"),
                "--config", str(cfg),
                "--prefix", "ci-bridge",
                "--duration", "20s",
                "--log-dir", str(logs),
                "--summary-json", str(summary),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        try:
            got = asyncio.run(session(f"ws://127.0.0.1:{port}"))
        finally:
            out, _ = sup.communicate(timeout=90)
        print(out[-2000:])
        assert sup.returncode == 0, f"the stack's run failed ({sup.returncode})"
        run = json.loads(summary.read_text())

        assert got["subprotocol"] == SUBPROTOCOL, got["subprotocol"]
        assert got["capabilities"] == [], f"capabilities advertised: {got['capabilities']}"
        files = sorted(logs.glob("*.mcap"))
        assert files, "the run wrote a recording"
        with open(files[0], "rb") as f:
            summ = make_reader(f).get_summary()
        recorded = {c.topic: summ.schemas[c.schema_id] for c in summ.channels.values()}
        assert set(got["channels"]) == set(recorded), (set(got["channels"]), set(recorded))
        for topic, c in got["channels"].items():
            s = recorded[topic]
            assert c["encoding"] == "json", (topic, c["encoding"])
            assert c["schemaName"] == s.name, (topic, c["schemaName"], s.name)
            assert json.loads(c["schema"]) == json.loads(s.data), f"{topic}: schema differs"

        seqs = got["seqs"]
        assert len(seqs) > 1, "no frames arrived"
        assert all(b > a for a, b in zip(seqs, seqs[1:])), "frames out of order"
        span = seqs[-1] - seqs[0] + 1
        share = len(seqs) / span
        print(f"bridge: {len(seqs)} of {span} frames in 5 s ({100 * share:.1f} %), in order")
        assert span >= 400, f"only {span} frames in 5 s"
        assert share >= 0.95, f"{100 * share:.1f} % of the frames"
        assert got["errors_after_publish"] >= 1, "a client publication was not refused"
        assert got["call_failures"], "a service call was not refused"
        print("refused:", "; ".join(got["errors"] + got["call_failures"]))
        print(f"layout: {check_layout(got['channels'])} message paths resolve in the schemas")
        assert run.get("ok") is True, f"the run did not end OK: {run.get('failure')}"
    print("bridge check passed")


if __name__ == "__main__":
    main()
