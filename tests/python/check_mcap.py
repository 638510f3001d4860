#!/usr/bin/env python3
"""An independent reader of scoopnet recordings: the official Python `mcap` packages.

    check_mcap.py FILE...              complete files: summary, schemas, every message decoded
    check_mcap.py --unfinished FILE N  a file whose recorder was killed: read it linearly and
                                       require exactly N messages (what scoopnet reads of it)

Checks that every channel has the schema name and encodings Foxglove expects for its topic,
decodes every protobuf message with the schema stored in the file (not with our code), and
sanity-checks the payloads. Exits non-zero with a message naming the file on any failure.
"""

import json
import struct
import sys

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Channel, Message, Schema
from mcap_protobuf.decoder import DecoderFactory

# topic suffix -> (schema name, schema encoding, message encoding)
EXPECTED = {
    "depth": ("foxglove.RawImage", "protobuf", "protobuf"),
    "camera_info": ("foxglove.CameraCalibration", "protobuf", "protobuf"),
    "tf": ("foxglove.FrameTransform", "protobuf", "protobuf"),
    "heightmap": ("foxglove.Grid", "protobuf", "protobuf"),
    "heightmap/after_scoop": ("foxglove.Grid", "protobuf", "protobuf"),
    "goal": ("foxglove.Grid", "protobuf", "protobuf"),
    "goal/region": ("foxglove.Grid", "protobuf", "protobuf"),
    "prediction": ("foxglove.Grid", "protobuf", "protobuf"),
    "action": ("scoopnet.Action", "jsonschema", "json"),
    "events": ("scoopnet.CellEvent", "jsonschema", "json"),
}


def expected_for(topic):
    parts = topic.split("/", 2)  # ["", "cellN", suffix]
    if len(parts) != 3 or not parts[1].startswith("cell"):
        raise AssertionError(f"unexpected topic {topic!r}")
    suffix = parts[2]
    if suffix.startswith("prediction/"):
        suffix = "prediction"
    return EXPECTED[suffix]


def check_channel(path, schema, channel):
    name, schema_encoding, message_encoding = expected_for(channel.topic)
    got = (schema.name, schema.encoding, channel.message_encoding)
    if got != (name, schema_encoding, message_encoding):
        raise AssertionError(f"{path}: {channel.topic} has {got}, expected {(name, schema_encoding, message_encoding)}")


def check_payload(path, topic, decoded, raw):
    if topic.endswith("/goal/region"):
        assert decoded.fields[0].type == 7, f"{path}: {topic} is not FLOAT32 cells"
        values = struct.unpack(f"<{len(decoded.data) // 4}f", decoded.data)
        assert set(values) <= {0.0, 1.0}, f"{path}: {topic} holds values other than 0 and 1"
        assert 1.0 in values, f"{path}: {topic} judges no cell"
    elif topic.endswith("/depth"):
        assert decoded.encoding == "16UC1", f"{path}: {topic} encoding {decoded.encoding}"
        assert len(decoded.data) == decoded.step * decoded.height, f"{path}: {topic} size"
    elif "heightmap" in topic or topic.endswith("/goal") or "/prediction/" in topic:
        assert decoded.fields[0].name == "height_mm", f"{path}: {topic} fields"
        assert len(decoded.data) % decoded.row_stride == 0, f"{path}: {topic} rows"
    elif topic.endswith("/action"):
        record = json.loads(raw)
        assert len(record["action"]) == 9, f"{path}: {topic} has {len(record['action'])} parameters"
    elif topic.endswith("/events"):
        assert json.loads(raw)["kind"], f"{path}: {topic} event without a kind"


def check_complete(path):
    decoder_factory = DecoderFactory()
    decoders = {}
    counts = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None, f"{path}: no summary section (not finished?)"
        assert summary.chunk_indexes, f"{path}: no chunk index"
        for channel in summary.channels.values():
            check_channel(path, summary.schemas[channel.schema_id], channel)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "protobuf":
                decode = decoders.get(channel.id)
                if decode is None:
                    decode = decoder_factory.decoder_for(channel.message_encoding, schema)
                    decoders[channel.id] = decode
                check_payload(path, channel.topic, decode(message.data), message.data)
            else:
                check_payload(path, channel.topic, None, message.data)
        stats = summary.statistics
        assert stats.message_count == sum(counts.values()), f"{path}: statistics disagree"
    print(f"{path}: complete, {sum(counts.values())} messages on {len(counts)} topics, schemas as Foxglove expects")


def check_unfinished(path, expected):
    schemas, channels, messages = {}, {}, 0
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                    check_channel(path, schemas[record.schema_id], record)
                elif isinstance(record, Message):
                    messages += 1
        except Exception as e:  # the chunk that was open when the recorder died
            print(f"{path}: stream stops after {messages} messages ({type(e).__name__})")
    assert messages > 0, f"{path}: no readable messages"
    assert messages == expected, f"{path}: {messages} messages readable here, scoopnet reads {expected}"
    print(f"{path}: unfinished, {messages} messages readable on {len(channels)} channels")


def main(argv):
    if argv[:1] == ["--unfinished"]:
        check_unfinished(argv[1], int(argv[2]))
    else:
        for path in argv:
            check_complete(path)


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except AssertionError as e:
        sys.exit(f"check_mcap: {e}")
