#!/usr/bin/env python3
"""Independent reader of a console recording: the official `mcap` and `mcap-protobuf-support`
packages decode every message from the file alone (schemas embedded as FileDescriptorSets).

Prints one JSON object: message counts and types per topic, metadata records, summary
statistics. Exits non-zero if any message fails to decode or disagrees with its schema name.
"""
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory


def main(path):
    topics = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            raise SystemExit(f"{path}: no summary section")
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            full_name = decoded.DESCRIPTOR.full_name
            if full_name != schema.name:
                raise SystemExit(f"{channel.topic}: decoded {full_name}, schema says {schema.name}")
            t = topics.setdefault(channel.topic, {"type": full_name, "count": 0})
            t["count"] += 1
            if full_name == "foxglove.CompressedImage":
                if decoded.format != "jpeg" or bytes(decoded.data[:2]) != b"\xff\xd8":
                    raise SystemExit(f"{channel.topic}: not a JPEG frame")
            elif full_name in ("rdt.JointState", "rdt.JointCommand"):
                if len(decoded.names) != len(decoded.position):
                    raise SystemExit(f"{channel.topic}: names and positions differ in length")
            if full_name.startswith("rdt.") and decoded.header.seq == 0:
                raise SystemExit(f"{channel.topic}: header missing after decoding")
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    print(json.dumps({
        "messages": sum(t["count"] for t in topics.values()),
        "summary_message_count": summary.statistics.message_count,
        "chunks": len(summary.chunk_indexes),
        "topics": topics,
        "metadata": metadata,
    }))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        raise SystemExit("usage: read_mcap.py FILE.mcap")
    main(sys.argv[1])
