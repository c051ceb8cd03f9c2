"""The run log `DIR/log.mcap`: its topics, a writer that survives SIGKILL, and a reader that survives truncation.

Every message is JSON (MCAP message encoding "json", schema encoding "jsonschema") so that Foxglove opens
the file with no plugin and its Plot panel can graph any field (e.g. `/formation/error.error_m`).

Topics (all positions world ENU, z up, metres; all times run clock, seconds):
    /vehicle/<id>/state    the state messages as sent (wire v1 map)         schema formation.State
    /vehicle/<id>/status   the status messages as sent                       schema formation.Status
    /cmd                   operator commands as sent                          schema formation.Command
    /formation/error       max over edges of ||(p_i - p_j) - d_ij(t)||, m     schema formation.FormationError
    /vehicle/<id>/error    ||p_i - p_i^d(t)|| and |z_i - z_i^d(t)|, m         schema formation.TrackingError
    /scene                 vehicles, slots and edges for the 3D panel         schema foxglove.SceneUpdate
    /tf                    world -> vehicle_<id> frames                       schema foxglove.FrameTransforms
    /undecoded             samples that were not msgpack maps (key, hex)      schema formation.Undecoded
MCAP log_time is the recorder's receive time (run clock, ns); publish_time is the sender's `t` when it has one.

Durability: chunks close on a wall-clock timer (`flush_interval_s`, default 0.5 s), never on size alone, and
are written to the OS at once; a SIGKILL therefore loses at most the last interval (the page cache keeps what
was written). The reader walks the records in order and stops quietly at a torn tail.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

PROFILE = ""  # no ROS profile: plain JSON channels
CHUNK_BYTES_MAX = 8 * 1024 * 1024  # size never closes a chunk in practice; the flush timer does
FLUSH_INTERVAL_S = 0.5


class LogError(Exception):
    """A run log that cannot be read; the message is one line for the user."""


def state_topic(vid: int | str) -> str:
    return f"/vehicle/{vid}/state"


def status_topic(vid: int | str) -> str:
    return f"/vehicle/{vid}/status"


def error_topic(vid: int | str) -> str:
    return f"/vehicle/{vid}/error"


CMD_TOPIC = "/cmd"
FORMATION_ERROR_TOPIC = "/formation/error"
SCENE_TOPIC = "/scene"
TF_TOPIC = "/tf"
UNDECODED_TOPIC = "/undecoded"

# ------------------------------------------------------------------------------------------------ schemas

_NUM = {"type": "number"}
_VEC3 = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_XYZ = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_RGBA = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}
_POSE = {"type": "object", "properties": {"position": _XYZ, "orientation": _QUAT}}


def _obj(title: str, props: dict, description: str = "") -> dict:
    # additionalProperties stays open: wire messages may carry extra keys (forward compatibility).
    return {"title": title, "description": description, "type": "object", "properties": props}


SCHEMAS: dict[str, dict] = {
    "formation.State": _obj("formation.State", {
        "ver": {"type": "integer"}, "id": {"type": "integer"}, "seq": {"type": "integer"}, "t": _NUM,
        "p": _VEC3, "vel": _VEC3, "acc": _VEC3, "phase": {"type": "string"}, "run": {"type": "integer"}},
        "Vehicle state, world ENU (z up), m, m/s, m/s^2; t run clock s"),
    "formation.Status": _obj("formation.Status", {
        "id": {"type": "integer"}, "t": _NUM, "phase": {"type": "string"}, "armed": {"type": "boolean"},
        "failsafe": {"type": ["string", "null"]}, "loop": {"type": "object"}, "comms": {"type": "object"},
        "saturated_ticks": {"type": "integer"}}, "Agent status (~2 Hz)"),
    "formation.Command": _obj("formation.Command", {
        "cmd": {"type": "string"}, "cid": {"type": "string"}, "t": _NUM, "start_t": _NUM}, "Operator command"),
    "formation.FormationError": _obj("formation.FormationError", {
        "t": _NUM, "formation_t": _NUM, "error_m": _NUM,
        "edges": {"type": "array", "items": _obj("edge", {"from": {"type": "integer"}, "to": {"type": "integer"},
                                                         "error_m": _NUM})}},
        "max over edges j->i of ||(p_i - p_j) - d_ij(t)||, m"),
    "formation.TrackingError": _obj("formation.TrackingError", {
        "t": _NUM, "formation_t": _NUM, "tracking_error_m": _NUM, "altitude_error_m": _NUM, "p": _VEC3,
        "p_desired": _VEC3}, "||p_i - p_i^d||, |z_i - z_i^d|, m"),
    "formation.Undecoded": _obj("formation.Undecoded", {"key": {"type": "string"}, "hex": {"type": "string"}}),
    "foxglove.FrameTransforms": _obj("foxglove.FrameTransforms", {"transforms": {"type": "array", "items": _obj(
        "foxglove.FrameTransform", {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                    "child_frame_id": {"type": "string"}, "translation": _XYZ,
                                    "rotation": _QUAT})}}),
    "foxglove.SceneUpdate": _obj("foxglove.SceneUpdate", {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": _obj("foxglove.SceneEntity", {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"},
            "spheres": {"type": "array", "items": _obj("foxglove.SpherePrimitive",
                                                       {"pose": _POSE, "size": _XYZ, "color": _RGBA})},
            "cubes": {"type": "array", "items": _obj("foxglove.CubePrimitive",
                                                     {"pose": _POSE, "size": _XYZ, "color": _RGBA})},
            "lines": {"type": "array", "items": {"type": "object"}},
            "texts": {"type": "array", "items": {"type": "object"}}})}}),
}


def schema_for(topic: str) -> str:
    """The schema name of a topic of the layout above."""
    if topic == CMD_TOPIC:
        return "formation.Command"
    if topic == FORMATION_ERROR_TOPIC:
        return "formation.FormationError"
    if topic == SCENE_TOPIC:
        return "foxglove.SceneUpdate"
    if topic == TF_TOPIC:
        return "foxglove.FrameTransforms"
    if topic == UNDECODED_TOPIC:
        return "formation.Undecoded"
    for suffix, name in (("/state", "formation.State"), ("/status", "formation.Status"),
                         ("/error", "formation.TrackingError")):
        if topic.endswith(suffix):
            return name
    raise ValueError(f"no schema for topic {topic!r}")


# ------------------------------------------------------------------------------------------------- JSON


def _jsonable(x: Any) -> Any:
    """msgpack may carry bytes and non-finite floats; JSON (and Foxglove) takes neither."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, bytes | bytearray):
        return bytes(x).hex()
    return x


def to_json_bytes(obj: Any) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError):
        return json.dumps(_jsonable(obj), separators=(",", ":"), allow_nan=False).encode()


def ns(t_s: float) -> int:
    """Run-clock seconds -> MCAP nanoseconds (MCAP times are unsigned)."""
    return max(0, int(round(t_s * 1e9)))


# ------------------------------------------------------------------------------------------------ writer


class LogWriter:
    """An MCAP file of JSON channels, registered on first use, flushed to the OS every `flush_interval_s`.

    Not thread-safe: one thread writes (the recorder's writer thread, or the lockstep loop)."""

    def __init__(self, path: str | Path, flush_interval_s: float = FLUSH_INTERVAL_S,
                 metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")  # noqa: SIM115 - closed by close()
        self._w = Writer(self._f, chunk_size=CHUNK_BYTES_MAX, compression=CompressionType.ZSTD)
        self._w.start(profile=PROFILE, library="zenoh-formation recorder")
        if metadata:
            self._w.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.count = 0
        self.closed = False
        self._f.flush()

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name = schema_for(topic)
            sid = self._schemas.get(name)
            if sid is None:
                sid = self._w.register_schema(name, "jsonschema", json.dumps(SCHEMAS[name]).encode())
                self._schemas[name] = sid
            cid = self._w.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: str, obj: Any, log_time_s: float, publish_time_s: float | None = None) -> None:
        cid = self._channel(topic)
        pt = log_time_s if publish_time_s is None else publish_time_s
        self._w.add_message(cid, log_time=ns(log_time_s), data=to_json_bytes(obj), publish_time=ns(pt),
                            sequence=self.count & 0xFFFFFFFF)
        self.count += 1
        self.maybe_flush()

    def attach(self, name: str, data: bytes, log_time_s: float, media_type: str = "text/plain") -> None:
        self._w.add_attachment(create_time=ns(log_time_s), log_time=ns(log_time_s), name=name,
                               media_type=media_type, data=data)

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """Close the chunk in progress and hand it to the OS (survives SIGKILL; not fsync'd)."""
        self._w.flush()
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the summary (indexes, statistics) and the footer: a complete, seekable MCAP file."""
        if self.closed:
            return
        self.closed = True
        self._w.finish()
        self._f.close()


# ------------------------------------------------------------------------------------------------ reader


@dataclass(frozen=True)
class LogMessage:
    topic: str
    log_time_s: float  # recorder receive time, run clock
    publish_time_s: float
    data: Any  # the decoded JSON object


@dataclass
class RawLog:
    """All messages of a log in file order, and whether the file ended before its footer (a killed recorder)."""

    messages: list[LogMessage] = field(default_factory=list)
    truncated: bool = False
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)

    def topic(self, name: str) -> list[LogMessage]:
        return [m for m in self.messages if m.topic == name]


def iter_records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from StreamReader(f, record_size_limit=1 << 30).records


def read_log(path: str | Path) -> RawLog:
    """Read every message of an MCAP run log; tolerate a torn tail, raise LogError on anything else."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    out = RawLog()
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    n_records = 0
    try:
        for rec in iter_records(p):
            n_records += 1
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or ch.message_encoding != "json":
                    continue
                try:
                    data = json.loads(rec.data)
                except ValueError:
                    continue
                out.messages.append(LogMessage(ch.topic, rec.log_time / 1e9, rec.publish_time / 1e9, data))
            elif isinstance(rec, Metadata):
                out.metadata[rec.name] = dict(rec.metadata)
            elif isinstance(rec, Attachment):
                out.attachments[rec.name] = rec.data
    except (McapError, EOFError) as exc:
        if n_records == 0:
            why = str(exc) or "the file ends before its first record"
            raise LogError(f"{p}: not a readable MCAP file ({why})") from None
        out.truncated = True
    except Exception as exc:  # a torn or corrupt chunk surfaces as struct/zstd/unicode errors
        if n_records == 0:
            raise LogError(f"{p}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
        out.truncated = True
    return out
