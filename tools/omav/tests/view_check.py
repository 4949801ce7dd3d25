"""A plain Foxglove WebSocket client for `omav view` (issue 17 §2), run by tests/cli.rs.

Connects with the Python `websockets` package (not Foxglove's SDK, which serves), reads the
server's advertisements, subscribes to the channels named on the command line, and decodes
every message that arrives with `rosbags`: the standard ROS 2 channels with ROS 2 Humble's own
definitions, ours with rosbags' parse of the schema the server advertised. Prints one JSON
object: per channel the messages decoded, the span of their log times, decode errors, and a
sample (the frames a TF message names, a pose's position, a wrench's force).

usage: python3 view_check.py PORT SECONDS TOPIC...   (VIEW_CHECK_COUNT_ONLY=1: count, do not
decode: a client as light as the server's cost alone, for the latency comparison)
"""

import json
import os
import struct
import sys
import time

from rosbags.typesys import Stores, get_typestore, get_types_from_msg
from websockets.sync.client import connect


def sample(topic, m):
    if topic in ("/tf", "/tf_static"):
        return sorted(f"{t.header.frame_id}>{t.child_frame_id}" for t in m.transforms)
    if hasattr(m, "pose"):
        p = m.pose.position
        return [p.x, p.y, p.z]
    if hasattr(m, "wrench"):
        f = m.wrench.force
        return [f.x, f.y, f.z]
    if hasattr(m, "markers"):
        return sorted({mk.ns for mk in m.markers})
    if hasattr(m, "position_w_m"):
        return list(m.position_w_m)
    return None


def main(port, seconds, topics):
    humble = get_typestore(Stores.ROS2_HUMBLE)
    ours = get_typestore(Stores.EMPTY)
    channels = {}  # channel id -> advertised channel
    out = {"advertised": [], "channels": {}}
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], open_timeout=10, max_size=None) as ws:
        out["subprotocol"] = ws.subprotocol
        subscribed = {}  # subscription id -> topic
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = []
                    for c in msg["channels"]:
                        channels[c["id"]] = c
                        out["advertised"].append(c["topic"])
                        if c["topic"] in topics and c["topic"] not in subscribed.values():
                            sid = len(subscribed) + 1
                            subscribed[sid] = c["topic"]
                            new.append({"id": sid, "channelId": c["id"]})
                            if c["schemaName"].startswith("omav_msgs/"):
                                ours.register(get_types_from_msg(c["schema"], c["schemaName"]))
                            out["channels"][c["topic"]] = {"schema": c["schemaName"], "encoding": c["encoding"], "messages": 0, "errors": 0, "first_ns": None, "last_ns": None, "sample": None, "sid": sid, "cid": c["id"]}
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                continue
            if frame[0] != 0x01:  # not MessageData
                continue
            sid, log_ns = struct.unpack_from("<IQ", frame, 1)
            topic = subscribed.get(sid)
            if topic is None:
                continue
            ch = out["channels"][topic]
            if os.environ.get("VIEW_CHECK_COUNT_ONLY"):
                ch["messages"] += 1
                continue
            store = ours if ch["schema"].startswith("omav_msgs/") else humble
            try:
                m = store.deserialize_cdr(bytes(frame[13:]), ch["schema"])
            except Exception:  # noqa: BLE001 - a message rosbags cannot read is the finding
                ch["errors"] += 1
                continue
            ch["messages"] += 1
            ch["first_ns"] = ch["first_ns"] or log_ns
            ch["last_ns"] = log_ns
            if topic in ("/tf", "/scene/markers"):
                seen = set(ch["sample"] or [])
                seen.update(sample(topic, m))
                ch["sample"] = sorted(seen)
            else:
                ch["sample"] = sample(topic, m)
    print(json.dumps(out))


if __name__ == "__main__":
    main(int(sys.argv[1]), float(sys.argv[2]), sys.argv[3:])
