"""The independent check of a log's scene channels (issue 17 §1), run by tests/plot.rs.

Reads an MCAP with Foxglove's Python `mcap` and decodes with `rosbags`, an independent ROS 2
message parser: every standard channel with the ROS 2 Humble definitions rosbags ships (not
the log's own), the log's embedded definitions checked against those field by field, and our
`omav_msgs` channels with rosbags' parse of their embedded definitions. Prints one JSON object:
message counts, the largest difference between each standard channel and the channel of ours it
was derived from (at the same log time), the frames no transform chain joins to `world`, and the
static transforms. The Rust test asserts on it.

With a Foxglove layout as the second argument, also every message path its panels plot or
show: its topic must be a channel of the log, and its fields must be in the topic's messages.

usage: python3 scene_check.py LOG.mcap [LAYOUT.json]
"""

import json
import math
import sys

from mcap.reader import make_reader
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

STANDARD = ("/tf", "/tf_static", "/scene/")


def layout_paths(layout):
    """Every message path of a layout's panels (plot paths, raw-message topics)."""
    for config in layout["configById"].values():
        for p in config.get("paths", []):
            yield p["value"]
        if "topicPath" in config:
            yield config["topicPath"]


def walk(message, fields):
    """Follows `a.b[2].c` (modifiers such as `@negative` left out) into a decoded message."""
    for token in fields:
        if token.startswith("@"):
            continue
        name, _, index = token.partition("[")
        message = getattr(message, name)
        if index:
            message = message[int(index.rstrip("]"))]
    return message


def main(path, layout_path=None):
    humble = get_typestore(Stores.ROS2_HUMBLE)
    ours = get_typestore(Stores.EMPTY)
    out = {"counts": {}, "diff": {}, "unresolved_frames": [], "static": {}, "definition_mismatch": [], "decode_errors": 0}
    reader = make_reader(open(path, "rb"))
    summary = reader.get_summary()
    for schema in summary.schemas.values():
        types = get_types_from_msg(schema.data.decode(), schema.name)
        if schema.name.startswith("omav_msgs/"):
            ours.register(types)
            continue
        # The log's own definition of a standard type against rosbags' Humble one.
        for name, (_, fields) in types.items():
            want = humble.fielddefs[name][1]
            if [f[0] for f in fields] != [f[0] for f in want]:
                out["definition_mismatch"].append(name)

    first_of = {}  # topic -> its first decoded message
    ours_at = {}  # (topic, log_time) -> decoded message of ours
    scene = []  # (topic, log_time, decoded standard message)
    for schema, channel, message in reader.iter_messages():
        topic = channel.topic
        if topic.startswith(STANDARD):
            out["counts"][topic] = out["counts"].get(topic, 0) + 1
            try:
                scene.append((topic, message.log_time, humble.deserialize_cdr(message.data, schema.name)))
            except Exception:  # noqa: BLE001 - a message rosbags cannot read is the finding
                out["decode_errors"] += 1
        elif topic in ("/estimate/state", "/sensors/ft", "/sensors/imu", "/sim/truth", "/reference/setpoint"):
            ours_at[(topic, message.log_time)] = ours.deserialize_cdr(message.data, schema.name)
        if topic not in first_of:
            store = ours if schema.name.startswith("omav_msgs/") else humble
            first_of[topic] = store.deserialize_cdr(message.data, schema.name)

    def worst(key, a, b):
        d = max(abs(x - y) for x, y in zip(a, b))
        out["diff"][key] = max(out["diff"].get(key, 0.0), d)

    def xyz(v):
        return [v.x, v.y, v.z]

    def xyzw(q):
        return [q.x, q.y, q.z, q.w]

    def wxyz_as_xyzw(q):
        return [q[1], q[2], q[3], q[0]]

    edges = {}  # child -> parent
    frames_used = set()
    for topic, t, m in scene:
        if topic in ("/tf", "/tf_static"):
            for tr in m.transforms:
                edges[tr.child_frame_id] = tr.header.frame_id
                if topic == "/tf_static":
                    out["static"][tr.child_frame_id] = {"parent": tr.header.frame_id, "translation": xyz(tr.transform.translation), "rotation_xyzw": xyzw(tr.transform.rotation)}
                if tr.header.frame_id == "world" and tr.child_frame_id == "base_link":
                    e = ours_at.get(("/estimate/state", t))
                    if e is not None:
                        worst("tf_base_link", xyz(tr.transform.translation) + xyzw(tr.transform.rotation), list(e.position_w_m) + wxyz_as_xyzw(e.q_wb))
            continue
        if topic == "/scene/markers":
            for mk in m.markers:
                frames_used.add(mk.header.frame_id)
            continue
        frames_used.add(m.header.frame_id)
        if topic == "/scene/estimate/pose":
            e = ours_at[("/estimate/state", t)]
            worst("estimate_pose", xyz(m.pose.position) + xyzw(m.pose.orientation), list(e.position_w_m) + wxyz_as_xyzw(e.q_wb))
        elif topic == "/scene/estimate/interaction_wrench":
            e = ours_at[("/estimate/state", t)]
            worst("interaction_wrench", xyz(m.wrench.force), list(e.force_i_b_n))
        elif topic == "/scene/truth/pose":
            s = ours_at[("/sim/truth", t)]
            worst("truth_pose", xyz(m.pose.position) + xyzw(m.pose.orientation), list(s.position_w_m) + wxyz_as_xyzw(s.q_wb))
        elif topic == "/scene/truth/contact_wrench":
            s = ours_at[("/sim/truth", t)]
            worst("truth_contact_wrench", xyz(m.wrench.force), list(s.contact_force_b_n))
        elif topic == "/scene/ft/wrench":
            f = ours_at[("/sensors/ft", t)]
            worst("ft_wrench", xyz(m.wrench.force) + xyz(m.wrench.torque), list(f.force_b_n) + list(f.torque_b_nm))
        elif topic == "/scene/imu":
            i = ours_at[("/sensors/imu", t)]
            worst("imu", xyz(m.angular_velocity) + xyz(m.linear_acceleration), list(i.omega_b_radps) + list(i.accel_b_mps2))
        elif topic == "/scene/reference/pose":
            r = ours_at[("/reference/setpoint", t)]
            worst("reference_pose", xyz(m.pose.position) + xyzw(m.pose.orientation), list(r.position_w_m) + wxyz_as_xyzw(r.q_wb))
        # The stamp is the message's own, in ROS 2's (sec, nanosec).
        if not (m.header.stamp.nanosec < 1_000_000_000 and m.header.stamp.sec >= 0):
            out["decode_errors"] += 1

    for frame in sorted(frames_used | set(edges)):
        f, hops = frame, 0
        while f != "world" and f in edges and hops < 32:
            f, hops = edges[f], hops + 1
        if f != "world":
            out["unresolved_frames"].append(frame)
    out["frames"] = sorted(frames_used | set(edges) | {"world"})

    if layout_path:
        topics = sorted((c.topic for c in summary.channels.values()), key=len, reverse=True)
        out["layout_paths"], out["layout_bad_paths"] = 0, []
        for p in layout_paths(json.load(open(layout_path))):
            out["layout_paths"] += 1
            topic = next((t for t in topics if p == t or p.startswith(t + ".")), None)
            if topic is None:
                out["layout_bad_paths"].append(p + ": no such channel")
                continue
            fields = [f for f in p[len(topic) + 1 :].split(".") if f]
            if topic in first_of:
                try:
                    value = walk(first_of[topic], fields)
                    if fields and not isinstance(value, (int, float)):
                        out["layout_bad_paths"].append(p + ": not a number")
                except (AttributeError, IndexError, ValueError) as e:
                    out["layout_bad_paths"].append(f"{p}: {e}")
    print(json.dumps(out))


if __name__ == "__main__":
    main(*sys.argv[1:3])
