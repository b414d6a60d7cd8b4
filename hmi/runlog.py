"""The run log: every tick of the cooperation loop as MCAP records with JSON-schema messages, one
topic per kind of record, which Foxglove opens as it is (File > Open local file). First one `/scene`
record, the obstacles the run stood among (as their scene file has them); as the run ends one
`/outcome` record, the lever's final angle, the goal and the task's verdict on them (models.task).
`/scene3d` has the rig in Foxglove's SceneUpdate (hmi.scene3d): the obstacles first, then each tick
the arm and the lever. `/rig` says once how a simulated rig differed from the model (sim.variation).

The writer writes unchunked and uncompressed and flushes after every tick, so a killed process
loses at most the tick it was writing; `read_log` reads a log with or without its footer and
drops a torn last record. A killed run's file lacks MCAP's summary and footer, which the mcap
library's own readers (and other MCAP tools) want: `recover` (`mimir log recover LOG`) writes the
same records again as a complete file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import io
import json
import math
import os
import struct
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from hmi import scene3d
from hmi.loop import Tick
from models import ArmState, lever, omx, task
from models.errors import InvalidValue
from models.workspace import scene_from_table

_NUMBER = {"type": ["number", "null"]}
_VECTOR = {"type": ["array", "null"], "items": {"type": "number"}}
_TEXT = {"type": ["string", "null"]}
_FLAG = {"type": "boolean"}
_PAIR = {"type": ["array", "null"], "items": {"type": "string"}}
_COMMAND = {"dq": _VECTOR, "gripper": _NUMBER, "source": _TEXT, "duration": _NUMBER}
TOPICS = {
    "/tick": {"time": _NUMBER, "state": _TEXT, "gesture": _TEXT, "zone": _TEXT, "ai_phase": _TEXT, "goal": _NUMBER,
              "bulb": _FLAG, "let_go": _FLAG, "reward": _NUMBER, "collisions": _NUMBER},
    "/command/nominal": _COMMAND,
    "/command/filtered": _COMMAND,
    "/safety": {"intervened": _FLAG, "delta_norm": _NUMBER, "min_clearance": _NUMBER, "closest_pair": _PAIR,
                "solve_time": _NUMBER, "backup_used": _FLAG, "infeasible": _FLAG,
                "closest_points": {"type": ["array", "null"], "items": _VECTOR}},
    "/arm": {"q": _VECTOR, "dq": _VECTOR, "gripper": _NUMBER, "tool": _VECTOR, "pitch": _NUMBER},
    "/lever": {"angle_measured": _NUMBER, "position_measured": _VECTOR, "angle_estimated": _NUMBER,
               "position_estimated": _VECTOR, "tip": _VECTOR, "age": _NUMBER},
}
SCENE_TOPIC = "/scene"  # once, first: the obstacles the run stood among, as their scene file has them
SCENE = {"lever_x": _NUMBER, "obstacle": {"type": "array", "items": {"type": "object"}}}
RIG_TOPIC = "/rig"  # once, first: how a simulated rig differed from the model (sim.variation), if it did
RIG = {"variation": {"type": ["object", "null"]}}
OUTCOME_TOPIC = "/outcome"
OUTCOME = {"time": _NUMBER, "final_angle": _NUMBER, "judged_on": _TEXT, "goal": _NUMBER, "success": _FLAG,
           "agent": _TEXT}


def _plain(value):
    """JSON-ready: arrays to lists, enums to their values, inf and nan to null."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer, np.bool_)):
        return value.item()
    if hasattr(value, "value") and not isinstance(value, (int, bool)):
        return value.value
    return value


def tick_messages(tick: Tick, let_go: bool, estimate=None) -> dict[str, dict]:
    """The records of one tick by topic. `estimate`: (angle, position) from a second lever source."""
    reading = tick.lever
    reward = None
    if reading is not None:
        reward = float(task.reward("sparse", [reading.angle], [tick.goal]))
    command = lambda c: {"dq": c.dq, "gripper": c.gripper, "source": c.source, "duration": c.duration}  # noqa: E731
    report = tick.report
    return {
        "/tick": {"time": tick.time, "state": tick.state, "gesture": tick.gesture, "zone": tick.zone,
                  "ai_phase": tick.ai_phase, "goal": tick.goal, "bulb": tick.bulb, "let_go": let_go,
                  "reward": reward, "collisions": tick.collisions},
        "/command/nominal": command(tick.nominal),
        "/command/filtered": command(tick.safe),
        "/safety": {"intervened": report.intervened, "delta_norm": report.delta_norm,
                    "min_clearance": report.min_clearance, "closest_pair": report.closest_pair,
                    "solve_time": report.solve_time, "backup_used": report.backup_used,
                    "infeasible": report.infeasible, "closest_points": report.closest_points},
        "/arm": arm_message(tick.arm, tick.tool),
        scene3d.TOPIC: scene3d.rig_update(tick.arm.q, reading.position if reading else None,
                                          reading.angle if reading else None, int(round(tick.time * 1e9)),
                                          report.closest_points),
        "/lever": {"angle_measured": reading.angle if reading else None,
                   "position_measured": reading.position if reading else None,
                   "angle_estimated": estimate[0] if estimate else None,
                   "position_estimated": estimate[1] if estimate else None,
                   "tip": lever.handle_tip(reading.position, reading.angle) if reading else None,
                   "age": reading.age(tick.time) if reading else None},
    }


def arm_message(arm: ArmState, tool: np.ndarray) -> dict:
    """The /arm record of the arm's state, `tool` its tool point (world)."""
    return {"q": arm.q, "dq": arm.dq, "gripper": arm.gripper, "tool": tool, "pitch": omx.tool_pitch(arm.q)}


def encode(message: dict) -> bytes:
    """A record as its JSON, as the run log and the live view carry it."""
    return json.dumps({k: _plain(v) for k, v in message.items()}, allow_nan=False).encode()


def claim(path: str | Path):
    """The run log's file, opened, locked against every other session (a second `mimir demo` into
    the same folder is refused before it truncates the first's log) and emptied."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    except OSError as error:  # a folder the checks let pass but the system refuses (/proc, a full disk)
        raise InvalidValue(f"cannot write the run log {path} ({error.strerror}); give --run-dir a folder "
                           f"you can write in") from None
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(descriptor)
        raise InvalidValue(f"{path} is the log of a session still running (another mimir writes it); give "
                           f"--run-dir another folder") from None
    os.ftruncate(descriptor, 0)
    return os.fdopen(descriptor, "wb")


def schemas() -> dict[str, tuple[str, dict]]:
    """Each topic's schema, (name, JSON schema), as the run log and the live view (hmi.live) declare it;
    the 3D scene's is Foxglove's own, which its 3D panel draws."""
    ours = {topic: (topic.strip("/").replace("/", "."),
                    {"type": "object", "title": topic.strip("/").replace("/", "_"), "properties": properties})
            for topic, properties in {**TOPICS, SCENE_TOPIC: SCENE, RIG_TOPIC: RIG, OUTCOME_TOPIC: OUTCOME}.items()}
    return {**ours, scene3d.TOPIC: (scene3d.SCHEMA_NAME, scene3d.SCHEMA)}


class RunLog:
    def __init__(self, path: str | Path, scene: dict | None = None, file=None, live=None, variation: dict | None = None):
        """`scene`: the workspace's obstacles (models.workspace.Workspace.table), written first;
        `file`: the log's file if it was claimed already; `live`: a live view (hmi.live.LiveView)
        every record goes to as well; `variation`: how the simulated rig varied (DrawnRig.table())."""
        self.path = Path(path)
        self._file = file or claim(self.path)
        self.live = live
        self.failed: str | None = None  # why a write failed (a full disk): nothing more is written
        self._writer = Writer(self._file, use_chunking=False, compression=CompressionType.NONE)
        self._channels = {}
        with self._writing():
            self._writer.start(profile="", library="mimir")
            for topic, (name, schema) in schemas().items():
                schema_id = self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode())
                self._channels[topic] = self._writer.register_channel(topic, "json", schema_id)
            self._sequence = 0
            scene = {"lever_x": None, "obstacle": [], **(scene or {})}
            self._add(SCENE_TOPIC, scene, 0)
            self._add(RIG_TOPIC, {"variation": variation}, 0)
            self._add(scene3d.TOPIC, scene3d.obstacles_update(scene_from_table(scene, "the run's scene")), 0)

    @contextlib.contextmanager
    def _writing(self):
        """Records written and flushed; a write the system refuses ends the log with one error (every
        record flushed before it stays readable: read_log stops at a torn last one)."""
        if self.failed:
            raise InvalidValue(self.failed)
        try:
            yield
            self._file.flush()
        except OSError as error:
            self.failed = (f"the run log {self.path} could not be written ({error.strerror}); it holds every "
                           f"tick before this one: free some space, then `mimir log recover {self.path}`")
            raise InvalidValue(self.failed) from None

    def write(self, tick: Tick, let_go: bool = False, estimate=None) -> None:
        """One tick; `let_go`: AI control has let go of a lever settled at its goal."""
        stamp = int(round(tick.time * 1e9))
        with self._writing():
            for topic, message in tick_messages(tick, let_go, estimate).items():
                self._add(topic, message, stamp)
        self._sequence += 1

    def write_outcome(self, time: float, final_angle: float, judged_on: str, goal: float, agent: str) -> dict:
        """The run's verdict, by the task's one success rule on the lever's final angle (judged on the
        simulator's true angle, or on the sensor's last reading); the record written."""
        outcome = {"time": time, "final_angle": final_angle, "judged_on": judged_on, "goal": goal,
                   "success": bool(task.is_success(final_angle, goal)), "agent": agent}
        with self._writing():
            self._add(OUTCOME_TOPIC, outcome, int(round(time * 1e9)))
        return outcome

    def _add(self, topic: str, message: dict, stamp: int) -> None:
        data = encode(message)
        self._writer.add_message(self._channels[topic], stamp, data, stamp, self._sequence)
        if self.live is not None:
            self.live.log(topic, data, stamp)

    def close(self) -> None:
        if self._file.closed:
            return
        if self.live is not None:
            self.live.close()
        try:
            if not self.failed:
                with self._writing():
                    self._writer.finish()
        finally:
            try:
                self._file.close()
            except OSError:  # its last bytes did not fit either: the flushed records stand
                pass

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, *_) -> None:
        self.close()


MAX_CHUNK = 64 << 20  # bytes one chunk may expand to (mimir writes none; other MCAP tools write 1-4 MiB)
MAX_EXPANDED = 1 << 30  # bytes all of a log's chunks together may expand to


def _whole_records(path: Path):
    """The file's records, chunks opened, up to a torn last one. A chunk that claims or takes more
    than MAX_CHUNK, or chunks that take more than MAX_EXPANDED together, are refused before they are
    expanded: a small file must not take the machine's memory."""
    expanded = 0
    with open(path, "rb") as file:
        reader = StreamReader(file, emit_chunks=True, record_size_limit=max(Path(path).stat().st_size, 1))
        for record in _until_torn(reader.records):
            if not isinstance(record, Chunk):
                yield record
                continue
            expanded += record.uncompressed_size
            if record.uncompressed_size > MAX_CHUNK or expanded > MAX_EXPANDED:
                raise InvalidValue(f"{path} holds a chunk that would expand to {record.uncompressed_size:,} bytes "
                                   f"({expanded:,} so far): more than a run log's {MAX_CHUNK >> 20} MiB a chunk and "
                                   f"{MAX_EXPANDED >> 30} GiB in all; it is not a run log this reads")
            yield from _until_torn(_chunk_records(path, record))


def _until_torn(records):
    try:
        yield from records
    except (McapError, EOFError, ValueError, struct.error, zstandard.ZstdError, RuntimeError) as error:
        if isinstance(error, InvalidValue):
            raise
        return  # a torn last record: everything before it is whole


def _chunk_records(path: Path, chunk: Chunk):
    """A chunk's records, expanded to at most the size it claims."""
    if chunk.compression == "zstd":
        data = zstandard.ZstdDecompressor().stream_reader(io.BytesIO(chunk.data)).read(chunk.uncompressed_size + 1)
    elif chunk.compression == "lz4":
        data = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=chunk.uncompressed_size + 1)
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise InvalidValue(f"{path} holds a chunk compressed with {chunk.compression!r}, which a run log never "
                           f"is (none, zstd or lz4)")
    if len(data) != chunk.uncompressed_size:
        raise McapError("a chunk expands to another size than it claims")
    yield from breakup_chunk(dataclasses.replace(chunk, compression="", data=data))


def recover(path: str | Path, out: str | Path | None = None) -> tuple[Path, int]:
    """A killed run's log written again as a complete MCAP file (summary, footer) at `out` (default
    NAME.recovered.mcap beside it); (its path, the messages it holds)."""
    path = Path(path)
    out = Path(out) if out is not None else path.with_suffix(".recovered.mcap")
    if out.resolve() == path.resolve():
        raise InvalidValue(f"write the recovered log somewhere else than {path}")
    if not any(isinstance(record, Channel) for record in _whole_records(path)):
        raise InvalidValue(f"{path} is not a run log (no MCAP channel in it); give the run.mcap a mimir run wrote")
    schemas, channels, count = {}, {}, 0
    try:
        file = open(out, "wb")
    except OSError as error:
        raise InvalidValue(f"cannot write {out} ({error.strerror}); give another --out") from None
    with file:
        writer = Writer(file, compression=CompressionType.NONE)
        writer.start(profile="", library="mimir")
        for record in _whole_records(path):
            if isinstance(record, Schema):
                schemas[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel) and record.schema_id in schemas:
                channels[record.id] = writer.register_channel(record.topic, record.message_encoding,
                                                              schemas[record.schema_id], dict(record.metadata))
            elif isinstance(record, Message) and record.channel_id in channels:
                writer.add_message(channels[record.channel_id], record.log_time, record.data, record.publish_time,
                                   record.sequence)
                count += 1
        writer.finish()
    return out, count


def read_log(path: str | Path) -> dict[str, list[dict]]:
    """Every message by topic, in order; a log cut short (a killed writer) reads up to its last
    whole record."""
    topics: dict[int, str] = {}
    messages: dict[str, list[dict]] = {topic: [] for topic in TOPICS}
    try:
        for record in _whole_records(Path(path)):
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in topics:
                messages.setdefault(topics[record.channel_id], []).append(json.loads(record.data))
    except (json.JSONDecodeError, UnicodeDecodeError):
        pass  # a torn last message: everything before it is whole
    return messages
