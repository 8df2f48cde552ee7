"""MCAP session files: writing the bus (every message as it came, plus what Foxglove draws) and
reading it back, truncated files included.

Raw bus messages keep their key expression as the topic, `msgpack` as the message encoding and a
JSON schema `maopose.<kind>` generated from schema.SPECS, so a file says what it holds and replay
is byte-exact. Drawn channels use the Foxglove protobuf schemas. A file cut short (SIGKILL, full
disk) loses only its open chunk: the stream reader reads every complete chunk before it.
"""

import json
import socket
import time
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from ..errors import InputError
from ..plumbing import schema

PROFILE = "maopose"
SESSION_METADATA = "maopose.session"
CHUNK_SIZE = 1 << 20


class RecordingError(OSError):
    """Writing the file failed (disk full, file too large, I/O error): recording cannot go on."""


class SessionError(InputError):
    """A file that cannot be read (empty, not MCAP, truncated, corrupt)."""


class TruncatedSession(SessionError):
    """A file that ends early (a killed recorder, a full disk): what came before is readable."""


def kind_schema(kind):
    """A JSON schema of one message kind as it travels (a msgpack map); arrays are
    {"__nd__": true, "dtype", "shape", "data"} maps."""
    def field(spec):
        if isinstance(spec, tuple) and spec[0] == "optional":
            return field(spec[1])
        if isinstance(spec, tuple):
            _, dtypes, shape, _ = spec
            return {"type": "object", "description": f"array dtype {'|'.join(map(str, dtypes))} shape {list(shape)}",
                    "properties": {"dtype": {"type": "string"}, "shape": {"type": "array"}, "data": {}}}
        return {schema.INT: {"type": "integer"}, schema.FLOAT: {"type": "number"}, schema.BOOL: {"type": "boolean"},
                schema.STR: {"type": "string"}, schema.INTS: {"type": "array", "items": {"type": "integer"}},
                schema.BYTES: {"description": "bytes"}}[spec]
    specs = schema.SPECS[kind]
    props = {"v": {"const": schema.SCHEMA_VERSION}, "kind": {"const": kind},
             **{name: field(spec) for name, spec in specs.items()}}
    required = [n for n in props if not (isinstance(specs.get(n), tuple) and specs[n][0] == "optional")]
    return {"title": f"maopose.{kind}", "type": "object", "properties": props, "required": required}


class SessionWriter:
    """One MCAP file, chunked and compressed (zstd)."""

    def __init__(self, path, metadata, chunk_size=CHUNK_SIZE):
        self.path = Path(path)
        try:
            self.file = open(self.path, "wb")
        except OSError as exc:
            raise InputError(f"{self.path}: cannot write the session there ({exc.strerror or exc}); expected a "
                             "path in a writable directory") from None
        self.writer = Writer(self.file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self.schemas, self.channels = {}, {}
        self.messages = 0
        self._guard(lambda: (self.writer.start(profile=PROFILE, library="maopose"),
                             self.writer.add_metadata(SESSION_METADATA, {k: str(v) for k, v in metadata.items()})))

    def _guard(self, write):
        try:
            write()
            self.file.flush()  # a chunk written is a chunk on disk, even if this process is killed next
        except OSError as exc:
            raise RecordingError(exc.errno, f"writing {self.path} failed after {self.messages} messages "
                                            f"({self.file.tell() / 1e6:.1f} MB): {exc.strerror or exc}") from None

    def _channel(self, topic, schema_name, schema_encoding, schema_data, message_encoding):
        """The channel of `topic`, registered (with its schema) the first time; `schema_data` is a
        function, called only then."""
        channel = self.channels.get(topic)
        if channel is None:
            schema_id = self.schemas.get(schema_name)
            if schema_id is None:
                schema_id = self.schemas[schema_name] = self.writer.register_schema(
                    schema_name, schema_encoding, schema_data())
            channel = self.channels[topic] = self.writer.register_channel(topic, message_encoding, schema_id)
        return channel

    def _add(self, channel, data, log_ns):
        self._guard(lambda: self.writer.add_message(channel, log_time=log_ns, data=data, publish_time=log_ns,
                                                    sequence=self.messages))
        self.messages += 1

    def raw(self, key, kind, payload, log_ns):
        """A bus message exactly as it came; `kind` None (a key outside the schema) is kept schemaless."""
        if kind is None:
            channel = self._channel(key, "", "", bytes, "msgpack")
        else:
            channel = self._channel(key, f"maopose.{kind}", "jsonschema",
                                    lambda: json.dumps(kind_schema(kind)).encode(), "msgpack")
        self._add(channel, bytes(payload), log_ns)

    def drawn(self, topic, message, log_ns):
        """A Foxglove message (foxglove.messages.*)."""
        channel = self.channels.get(topic)
        if channel is None:
            s = type(message).get_schema()
            channel = self._channel(topic, s.name, s.encoding, lambda: bytes(s.data), "protobuf")
        self._add(channel, message.encode(), log_ns)

    def json(self, topic, schema_json, value, log_ns):
        channel = self._channel(topic, schema_json["title"], "jsonschema", lambda: json.dumps(schema_json).encode(),
                                "json")
        self._add(channel, json.dumps(value).encode(), log_ns)

    def close(self):
        try:
            self._guard(self.writer.finish)
        finally:
            self.file.close()

    def abandon(self):
        """Close the file after a write error, without the summary (the stream reader still reads it)."""
        try:
            self.file.close()
        except OSError:
            pass


@dataclass
class RecordedMessage:
    topic: str
    schema: str
    encoding: str
    log_ns: int
    data: bytes


class Session:
    """A session file read with the stream reader: messages, channels and metadata."""

    def __init__(self, path):
        self.path = Path(path)
        if not self.path.is_file():
            raise SessionError(f"{self.path}: no such file")
        self.size = self.path.stat().st_size
        if self.size == 0:
            raise SessionError(f"{self.path}: empty file (0 bytes), expected an MCAP session")
        self.metadata = {}
        self.schemas = {}  # name -> mcap Schema record (encoding, data), as read

    def messages(self):
        """Every message in file order; SessionError says what is wrong and how much was read."""
        channels, schemas = {}, {}
        count, complete = 0, False
        with open(self.path, "rb") as f:
            try:
                for record in StreamReader(f, skip_magic=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = self.schemas[record.name] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Message):
                        channel = channels[record.channel_id]
                        s = schemas.get(channel.schema_id)
                        count += 1
                        yield RecordedMessage(channel.topic, s.name if s else "", channel.message_encoding,
                                              record.log_time, record.data)
                    elif isinstance(record, Footer):
                        complete = True
            except SessionError:
                raise
            except Exception as exc:  # the reader raises its own and struct/zstd errors on damage
                error = TruncatedSession if type(exc).__name__ == "EndOfFile" else SessionError
                raise error(self._damage(exc, count, f.tell())) from None
        if not complete:
            raise TruncatedSession(f"{self.path}: truncated (no footer): {count} messages read before the end "
                               f"at byte {self.size} (the open chunk of a killed recorder is lost)")

    def _damage(self, exc, count, offset):
        name = type(exc).__name__
        if count == 0 and name == "InvalidMagic":
            return f"{self.path}: not an MCAP file (bad magic bytes), expected an MCAP session"
        what = "truncated" if name == "EndOfFile" else f"unreadable ({name}: {exc})"
        return f"{self.path}: {what} after {count} messages, at byte {min(offset, self.size)} of {self.size}"

    def read_all(self):
        """(messages, error or None): everything readable, and what stopped the reading."""
        out = []
        try:
            for m in self.messages():
                out.append(m)
        except SessionError as exc:
            return out, exc
        return out, None


def session_metadata(args, min_confidence, triangulation):
    """What a recorder writes of its run: the scene flags, and how fusion ran, so that a replay
    fuses the same way."""
    return {"scene": args.scene, "people": args.people or "", "frames": args.frames, "seed": args.seed,
            "fps": args.fps, "dome": args.dome, "calibration": args.calibration or "", "cameras": args.cameras,
            "world": args.world, "drones": args.drones,
            "prefix": args.prefix, "triangulation": triangulation,
            "min_confidence": min_confidence, "schema_version": schema.SCHEMA_VERSION,
            "started_ns": time.time_ns(), "host": socket.gethostname()}


def session_dome(meta):
    """The viewpoints a recorded session's cameras chose among (the dome's, or the drones' virtual one)."""
    from types import SimpleNamespace

    from ..plumbing.node import dome_of

    return dome_of(SimpleNamespace(world=meta.get("world", "dome"), drones=meta.get("drones", ""), dome=meta["dome"],
                                   calibration=meta.get("calibration") or None, scene=meta.get("scene", "")))


def session_path(out):
    """`out` itself, or a new time-stamped file in it when it is a directory (a restarted recorder
    starts a new file rather than overwrite the last)."""
    if not out:
        return None
    path = Path(out)
    if out.endswith("/") or path.is_dir():
        path.mkdir(parents=True, exist_ok=True)
        return path / time.strftime("session-%Y%m%d-%H%M%S.mcap")
    return path


class Recording:
    """The session file, until a write fails: then one log line, and the stack goes on without it."""

    def __init__(self, path, metadata, chunk_size, log, recording, written):
        self.writer = SessionWriter(path, metadata, chunk_size) if path else None
        self.log, self.recording, self.written = log, recording, written
        recording.set(self.writer is not None)

    def write(self, action):
        if self.writer is None:
            return
        try:
            action(self.writer)
            self.written.set(self.writer.file.tell())
        except RecordingError as exc:
            self.log.error("recording stopped: %s; the stack goes on without it", exc)
            self.writer.abandon()
            self.writer = None
            self.recording.set(0)

    def close(self):
        if self.writer:
            self.writer.close()
            self.log.info("closed %s: %d messages", self.writer.path, self.writer.messages)
