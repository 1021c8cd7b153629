"""The complete messages of a damaged recording, read front to back without its index.

A recording cut short (a full disk, a recorder killed, a copy stopped part way) has
lost what a reader opens first: an MCAP its footer and summary, a ROS 1 bag the index
at its end, a ROS 2 bag folder its metadata.yaml (``ros2 bag record`` writes it on a
clean stop), a sqlite3 bag the pages past the cut.  What was written before the damage
is still there, record by record.  :func:`salvage` reads it the way the formats allow:

========================  ========================================================
container                 read
========================  ========================================================
MCAP (``.mcap``)          record by record with the mcap library's stream reader,
                          CRCs checked; up to the first record that is cut or torn
ROS 1 bag (``.bag``)      record by record (bag format 2.0: connection and message
                          records, in chunks stored plain, bz2 or lz4); a chunk cut
                          short gives the messages it holds whole, if stored plain
ROS 2 bag, sqlite3        the ``topics`` and ``messages`` tables in row order, up to
                          the first page that cannot be read
ROS 2 bag folder          its storage files in name order, each as above
========================  ========================================================

Nothing is trusted for its size: every length is checked against the bytes left in
the file before anything is read or allocated.  :class:`SalvagedRecording` has the
part of rosbags' ``AnyReader`` that :class:`~surfpatch.bags.DepthRecording` uses
(``connections``, ``messages``, ``deserialize``), and says what it recovered:
``messages`` complete messages, ``damage`` why the file could not be opened whole.
"""

import bz2
import os
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

__all__ = ["SalvagedConnection", "SalvagedRecording", "salvage"]

ROS1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_MESSAGE, _OP_CHUNK, _OP_CONNECTION = 0x02, 0x05, 0x07


@dataclass(frozen=True)
class SalvagedConnection:
    id: int
    topic: str
    msgtype: str              # ROS 2 spelling: sensor_msgs/msg/Image
    encoding: str             # "cdr" or "ros1"


def salvage(path, damage):
    """The :class:`SalvagedRecording` of ``path`` (a file or a ROS 2 bag folder), or
    None when it holds no connection at all (it is not a damaged recording, or too
    little of one)."""
    recording = SalvagedRecording(Path(path), damage)
    return recording if recording.connections else None


class SalvagedRecording:
    """A damaged recording's complete messages (see the module doc)."""

    def __init__(self, path, damage):
        self.path, self.damage = path, damage
        self.files = _storage_files(path)
        self.connections, self.messages_read = [], 0
        seen = {}
        for _, connection, raw in self._records():
            if raw is None:
                seen.setdefault((connection.topic, connection.msgtype), connection)
            else:
                self.messages_read += 1
        self.connections = list(seen.values())
        self._stores = {}

    def messages(self, connections=None):
        """(connection, log time ns, raw bytes) in recorded order."""
        wanted = None if connections is None else {(c.topic, c.msgtype) for c in connections}
        for log_ns, connection, raw in self._records():
            if raw is not None and (wanted is None or (connection.topic, connection.msgtype) in wanted):
                yield connection, log_ns, raw

    def deserialize(self, raw, msgtype):
        encoding = next((c.encoding for c in self.connections if c.msgtype == msgtype), "cdr")
        store = self._store(encoding)
        return store.deserialize_ros1(raw, msgtype) if encoding == "ros1" else store.deserialize_cdr(raw, msgtype)

    def close(self):
        pass

    def _store(self, encoding):
        from rosbags.typesys import Stores, get_typestore
        if encoding not in self._stores:
            self._stores[encoding] = get_typestore(Stores.ROS1_NOETIC if encoding == "ros1" else Stores.ROS2_HUMBLE)
        return self._stores[encoding]

    def _records(self):
        """(log ns, connection, raw or None for the connection's first sight) of every
        storage file, front to back, each up to its damage."""
        for path in self.files:
            with open(path, "rb") as stream:
                start = stream.read(len(MCAP_MAGIC))
                stream.seek(0)
                if start == MCAP_MAGIC:
                    yield from _mcap(stream)
                elif start and ROS1_MAGIC.startswith(start):
                    yield from _ros1(stream)
                else:
                    yield from _sqlite(path)


def _storage_files(path):
    if path.is_dir():
        return sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3") and p.is_file())
    return [path]


def _ros2_type(name):
    """``sensor_msgs/Image`` (ROS 1) and ``sensor_msgs/msg/Image`` alike as the latter."""
    package, _, message = name.rpartition("/")
    return name if package.endswith("/msg") or not package else f"{package}/msg/{message}"


# ------------------------------------------------------------------------ MCAP
def _mcap(stream):
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    size = os.fstat(stream.fileno()).st_size
    reader = StreamReader(stream, validate_crcs=True, record_size_limit=size)
    schemas, channels = {}, {}
    try:
        for record in reader.records:
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                encoding = "ros1" if record.message_encoding == "ros1" else "cdr"
                channels[record.id] = SalvagedConnection(record.id, record.topic,
                                                         _ros2_type(schemas.get(record.schema_id, "")), encoding)
                yield 0, channels[record.id], None
            elif isinstance(record, Message) and record.channel_id in channels:
                yield record.log_time, channels[record.channel_id], bytes(record.data)
    except Exception:                # the cut or torn record, whatever the library calls it
        return


# ------------------------------------------------------------------- ROS 1 bag
def _ros1(stream):
    size = os.fstat(stream.fileno()).st_size
    if stream.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
        return
    connections = {}
    while True:
        header, data, whole = _ros1_record(stream, size)
        if header is None:
            return
        if header.get("op") == bytes([_OP_CHUNK]):
            inner = _chunk_data(header, data, whole)
            if inner is None:
                return
            yield from _ros1_records(inner, connections)
        elif whole:
            yield from _ros1_records_of(header, data, connections)
        if not whole:
            return


def _ros1_record(stream, size):
    """(header fields, data, whether all of the data is there) of the next record;
    (None, None, False) at the end or where not even its header is whole."""
    header_bytes = _read_block(stream, size)
    if header_bytes is None:
        return None, None, False
    header = _fields(header_bytes)
    length_bytes = stream.read(4)
    if header is None or len(length_bytes) < 4:
        return None, None, False
    length = struct.unpack("<I", length_bytes)[0]
    data = stream.read(min(length, size - stream.tell()))
    return header, data, len(data) == length


def _read_block(stream, size):
    length_bytes = stream.read(4)
    if len(length_bytes) < 4:
        return None
    length = struct.unpack("<I", length_bytes)[0]
    if length > size - stream.tell():
        return None
    return stream.read(length)


def _fields(block):
    """A record header's ``name=value`` fields, or None if they do not add up."""
    fields, offset = {}, 0
    while offset < len(block):
        if offset + 4 > len(block):
            return None
        length = struct.unpack_from("<I", block, offset)[0]
        field = block[offset + 4:offset + 4 + length]
        name, sep, value = field.partition(b"=")
        if len(field) < length or not sep:
            return None
        fields[name.decode("latin-1")] = value
        offset += 4 + length
    return fields


def _chunk_data(header, data, whole):
    compression = header.get("compression", b"none")
    if compression == b"none":
        return data                  # a cut chunk stored plain still holds whole messages
    if not whole:
        return None
    try:
        if compression == b"bz2":
            return bz2.decompress(data)
        if compression == b"lz4":
            import lz4.frame
            return lz4.frame.decompress(data)
    except Exception:                # a torn chunk ends what can be read
        return None
    return None


def _ros1_records(buffer, connections):
    """The connection and message records in a chunk's bytes, up to one that is cut."""
    offset = 0
    while offset + 4 <= len(buffer):
        header_length = struct.unpack_from("<I", buffer, offset)[0]
        data_at = offset + 4 + header_length + 4
        if data_at > len(buffer):
            return
        header = _fields(buffer[offset + 4:data_at - 4])
        data_length = struct.unpack_from("<I", buffer, data_at - 4)[0]
        if header is None or data_at + data_length > len(buffer):
            return
        yield from _ros1_records_of(header, buffer[data_at:data_at + data_length], connections)
        offset = data_at + data_length


def _ros1_records_of(header, data, connections):
    op = header.get("op")
    if op == bytes([_OP_CONNECTION]) and len(header.get("conn", b"")) == 4:
        number = struct.unpack("<I", header["conn"])[0]
        if number not in connections:
            described = _fields(data) or {}
            msgtype = described.get("type", b"").decode("latin-1")
            connections[number] = SalvagedConnection(number, header.get("topic", b"").decode("latin-1"),
                                                     _ros2_type(msgtype), "ros1")
            yield 0, connections[number], None
    elif op == bytes([_OP_MESSAGE]) and len(header.get("conn", b"")) == 4 and len(header.get("time", b"")) == 8:
        connection = connections.get(struct.unpack("<I", header["conn"])[0])
        if connection is not None:
            seconds, nanoseconds = struct.unpack("<II", header["time"])
            yield seconds * 1_000_000_000 + nanoseconds, connection, bytes(data)


# --------------------------------------------------------------- ROS 2 sqlite3
def _sqlite(path):
    try:
        database = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    except sqlite3.Error:
        return
    try:
        # sqlite calls a file shorter than its header's page count corrupt, unless the
        # schema is "writable": then the pages that are there read (nothing is written).
        database.execute("PRAGMA writable_schema = ON")
        connections = {}
        for number, name, msgtype, serialization in database.execute(
                "SELECT id, name, type, serialization_format FROM topics ORDER BY id"):
            connections[number] = SalvagedConnection(number, name, _ros2_type(msgtype),
                                                     "ros1" if serialization == "ros1" else "cdr")
            yield 0, connections[number], None
        for number, stamp_ns, data in database.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
            if number in connections:
                yield int(stamp_ns), connections[number], bytes(data)
    except sqlite3.Error:            # the first page past the damage
        return
    finally:
        database.close()
