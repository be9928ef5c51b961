#!/usr/bin/env python3
"""Checks a Tenma episode MCAP with the reference `mcap` and `mcap-ros2-support` readers.

Independent of our Rust reader: counts messages per channel, decodes one message of every
channel from its ros2msg schema text, and checks the "episode" metadata. Exits non-zero on any
mismatch.

    scripts/check_mcap.py FILE --expect-frames N --cameras a,b
"""

import argparse
import json
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

IMAGE = "sensor_msgs/msg/Image"
JOINT_STATE = "sensor_msgs/msg/JointState"


def check(path, frames, cameras):
    """Returns a list of problems; prints what it read."""
    problems = []
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        counts = Counter()
        schemas = {}
        for schema, channel, _ in reader.iter_messages(log_time_order=False):
            counts[channel.topic] += 1
            schemas[channel.topic] = (schema.name if schema else None, channel.message_encoding)
        expected = {f"/camera/{c}": IMAGE for c in cameras}
        expected.update({"/proprio": JOINT_STATE, "/action": JOINT_STATE})
        for topic in sorted(set(expected) | set(counts)):
            print(f"{topic}: {counts[topic]} messages")
        for topic, schema in expected.items():
            if counts[topic] != frames:
                problems.append(f"{topic}: {counts[topic]} messages, expected {frames}")
            elif schemas[topic] != (schema, "cdr"):
                problems.append(f"{topic}: schema/encoding {schemas[topic]}, expected ({schema}, cdr)")

        meta = {m.name: m.metadata for m in reader.iter_metadata()}.get("episode")
        if meta is None:
            problems.append('no "episode" metadata record')
        else:
            print("metadata:", json.dumps(meta, sort_keys=True))
            if json.loads(meta.get("cameras", "null")) != cameras:
                problems.append(f'metadata cameras {meta.get("cameras")}, expected {cameras}')
        if frames == 0 or problems:
            return problems

        for topic in expected:
            decoded = next(reader.iter_decoded_messages(topics=[topic], log_time_order=False))
            msg, log_time = decoded.decoded_message, decoded.message.log_time
            stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
            if stamp != log_time:
                problems.append(f"{topic}: header stamp {stamp} ns, log time {log_time} ns")
            if topic.startswith("/camera/"):
                print(f"{topic}: first image {msg.width}x{msg.height} {msg.encoding}, step {msg.step}, {len(msg.data)} bytes")
                if msg.encoding != "rgb8" or msg.step != 3 * msg.width or len(msg.data) != msg.step * msg.height:
                    problems.append(f"{topic}: inconsistent image {msg.width}x{msg.height} {msg.encoding} step {msg.step}")
            else:
                names = json.loads(meta["proprio_names" if topic == "/proprio" else "action_names"])
                if list(msg.name) != names or len(msg.position) != len(names):
                    problems.append(f"{topic}: names {list(msg.name)} with {len(msg.position)} positions, metadata says {names}")
    return problems


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file")
    parser.add_argument("--expect-frames", type=int, required=True)
    parser.add_argument("--cameras", required=True, help="comma-separated camera names, in order")
    args = parser.parse_args()
    cameras = [c for c in args.cameras.split(",") if c]
    try:
        problems = check(args.file, args.expect_frames, cameras)
    except Exception as e:  # a reader error on a corrupt file is a failed check, not a crash
        problems = [f"{type(e).__name__}: {e}"]
    for p in problems:
        print(f"{args.file}: {p}", file=sys.stderr)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
