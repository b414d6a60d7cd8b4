import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader

from hmi.report import FIGURES, load, report, summary
from hmi.runlog import OUTCOME_TOPIC, SCENE_TOPIC, TOPICS, read_log, recover
from mimir.session import SessionOptions, run_demo

WRITER = """
import sys
from hmi.ai import AiControl
from hmi.loop import CooperationLoop, HandFrame
from hmi.runlog import RunLog
from models import LeverSource, omx
from safety.filter import SafetyFilter
from sim.arm import SimArm

class Idle:
    def reset(self, obs):
        pass

    def act(self, obs):
        return [0.0, 0.0, 0.0, 0.0]

    def applied(self, action):
        pass

arm = SimArm()
arm.reset(omx.HOME, omx.GRIPPER_RANGE[1], 0.0)
x = float(arm.lever_base[0])
loop = CooperationLoop(arm, lambda: arm.lever_reading(LeverSource.MEASURED), AiControl(Idle()),
                       SafetyFilter(lever_base_x=x), SafetyFilter(lever_base_x=x, movable=(False, True, True, True)),
                       clock=lambda: arm.time, wait=arm.advance)
log = RunLog(sys.argv[1])
while True:
    log.write(loop.tick(HandFrame(None, arm.time, 640, 480)))
    print("tick", flush=True)
"""


@pytest.fixture(scope="module")
def expert_demo(tmp_path_factory):
    """One demo with the scripted expert: (its summary, its run folder)."""
    folder = tmp_path_factory.mktemp("demo")
    return run_demo(SessionOptions(agent="expert", run_dir=folder)), folder


def test_a_demo_run_logs_every_tick_and_the_report_draws_every_figure(expert_demo, tmp_path):
    demo, run_dir = expert_demo
    log = read_log(run_dir / "run.mcap")
    from hmi import scene3d

    assert set(log) == set(TOPICS) | {OUTCOME_TOPIC, SCENE_TOPIC, scene3d.TOPIC, "/rig"}
    assert log[SCENE_TOPIC] == [{"lever_x": None, "obstacle": []}]  # the rig as it is: no scene
    assert all(len(log[topic]) == demo["ticks"] for topic in TOPICS)
    # the rig in 3D: no obstacles first, then each tick the arm through its five frames and the lever
    obstacles, *ticks3d = log[scene3d.TOPIC]
    assert obstacles["entities"] == [] and len(ticks3d) == demo["ticks"]
    arm, lever_line = ticks3d[-1]["entities"]
    assert arm["id"] == "arm" and len(arm["lines"][0]["points"]) == 5 and lever_line["id"] == "lever"
    tool = arm["lines"][0]["points"][-1]
    assert [tool[k] for k in "xyz"] == pytest.approx(log["/arm"][-1]["tool"], abs=0.05)
    # and the filter's closest pair, where one is near, as a line as long as its clearance
    near = [(update, safety) for update, safety in zip(ticks3d, log["/safety"]) if safety["closest_points"]]
    assert near
    for update, safety in near[:20]:
        [line] = next(e for e in update["entities"] if e["id"] == "closest pair")["lines"]
        ends = np.array([[p[k] for k in "xyz"] for p in line["points"]])
        if safety["min_clearance"] > 0:
            assert np.linalg.norm(ends[0] - ends[1]) == pytest.approx(safety["min_clearance"], abs=1e-6)
    assert log["/tick"][-1]["let_go"] is True
    [outcome] = log[OUTCOME_TOPIC]
    assert outcome["success"] and outcome["judged_on"] == "the simulator's true lever angle"
    states = [m["state"] for m in log["/tick"]]
    assert "ai_control" in states and "tilt_down" in states
    page = report(run_dir / "run.mcap", tmp_path / "report")
    for name in FIGURES:
        figure = tmp_path / "report" / name
        assert figure.read_bytes()[:4] == b"\x89PNG" and figure.stat().st_size > 10_000
        assert name in page.read_text()
    facts = json.loads((tmp_path / "report" / "summary.json").read_text())
    # one summary: the demo's is the report's of the same log, plus the time it took and where the log is
    assert facts == {k: v for k, v in demo.items() if k not in ("wall_time_s", "run_log")}
    assert facts["rig_variation"] is None  # the model's rig
    assert facts["success"] and facts["final_angle_deg"] == round(math.degrees(outcome["final_angle"]), 2)


def test_a_log_cut_short_is_judged_by_the_same_rule_on_its_last_reading(expert_demo):
    log = load(expert_demo[1] / "run.mcap")
    log[OUTCOME_TOPIC] = []  # as a killed run leaves it
    cut = summary(log)
    last = [m["angle_measured"] for m in log["/lever"]][-1]
    assert cut["judged_on"].startswith("the last lever reading")
    assert cut["final_angle_deg"] == round(math.degrees(last), 2) and cut["success"]
    log["/lever"][-1] = {**log["/lever"][-1], "angle_measured": log["/tick"][-1]["goal"] + 0.05}
    assert not summary(log)["success"]  # 0.05 rad off the goal: outside the band


def test_a_killed_writer_loses_at_most_the_tick_it_was_writing(tmp_path):
    path = tmp_path / "killed.mcap"
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                              cwd=Path(__file__).resolve().parents[2])
    written = 0
    deadline = time.monotonic() + 120
    while written < 30 and time.monotonic() < deadline:
        if writer.stdout.readline().startswith("tick"):
            written += 1
    writer.send_signal(signal.SIGKILL)
    writer.wait()
    assert written == 30
    log = load(path)  # cut to the ticks every topic has
    assert len(log["/tick"]) >= written  # every tick reported as written is whole in the file
    times = [m["time"] for m in log["/tick"]]
    assert times == sorted(times) and len(set(times)) == len(times)
    report(path, tmp_path / "report")
    assert (tmp_path / "report" / "index.html").exists()
    with open(path, "rb") as file, pytest.raises(Exception):
        list(make_reader(file).iter_messages())  # the mcap library's own reader wants the summary
    recovered, count = recover(path)
    with open(recovered, "rb") as file:
        seeking = [m for _, _, m in make_reader(file).iter_messages()]
    with open(recovered, "rb") as file:
        streaming = [m for _, _, m in NonSeekingReader(file).iter_messages()]
    assert len(seeking) == len(streaming) == count >= len(TOPICS) * written
    assert [m.data for m in streaming] == [m.data for m in seeking]
    assert read_log(recovered) == read_log(path)  # nothing lost, nothing added


def test_a_run_log_where_the_system_refuses_a_file_is_one_clear_error():
    # the CLI fuzz found `bench hmi --run-dir /proc/x` ending in FileNotFoundError (root may "write" /proc)
    from hmi.runlog import RunLog
    from models.errors import InvalidValue

    with pytest.raises(InvalidValue, match="cannot write the run log /proc/x/run.mcap"):
        RunLog("/proc/x/run.mcap")


@pytest.mark.parametrize("content", [b"", b"not an mcap file\n", b"\x89MCAP0\r\n"])
def test_recovering_a_file_that_is_no_run_log_says_so(tmp_path, content):
    from models.errors import InvalidValue

    path = tmp_path / "x.mcap"
    path.write_bytes(content)
    with pytest.raises(InvalidValue, match="is not a run log"):
        recover(path)
    assert not (tmp_path / "x.recovered.mcap").exists()


def _log_of_one_chunk(path: Path, compression: str, size: int, claimed: int | None = None) -> Path:
    """A small MCAP file whose one chunk is `size` zero bytes compressed (a chunk bomb), claiming
    `claimed` bytes expanded (default: the truth)."""
    import lz4.frame
    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.records import Chunk, Footer

    block = bytes(1 << 20)
    packer = zstandard.ZstdCompressor().compressobj() if compression == "zstd" else lz4.frame.LZ4FrameCompressor()
    data = b"" if compression == "zstd" else packer.begin()
    for _ in range(size // len(block)):  # a MiB at a time: the test itself never holds the expanded bytes
        data += packer.compress(block)
    data += packer.flush()
    builder = RecordBuilder()
    Chunk(compression=compression, data=data, message_start_time=0, message_end_time=0, uncompressed_crc=0,
          uncompressed_size=size if claimed is None else claimed).write(builder)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(builder)
    path.write_bytes(b"\x89MCAP0\r\n" + builder.end() + b"\x89MCAP0\r\n")
    return path


@pytest.mark.parametrize("compression, size, claimed", [("zstd", 1 << 30, None), ("zstd", 1 << 24, 1 << 40),
                                                        ("lz4", 1 << 30, None)])
def test_a_small_log_whose_chunk_expands_to_gigabytes_is_refused_before_it_is_expanded(tmp_path, compression, size,
                                                                                       claimed):
    from models.errors import InvalidValue

    path = _log_of_one_chunk(tmp_path / "bomb.mcap", compression, size, claimed)
    assert path.stat().st_size < 8 << 20
    for read in (read_log, recover, load):
        with pytest.raises(InvalidValue, match="would expand to .* bytes"):
            read(path)


def test_a_chunk_that_expands_past_the_size_it_claims_is_read_as_torn(tmp_path):
    path = _log_of_one_chunk(tmp_path / "liar.mcap", "zstd", 10 << 20, claimed=1000)
    assert read_log(path) == {topic: [] for topic in TOPICS}


def test_a_chunked_compressed_log_reads_as_the_plain_one(expert_demo, tmp_path):
    from mcap.writer import CompressionType, Writer

    plain = expert_demo[1] / "run.mcap"
    whole, _ = recover(plain, tmp_path / "whole.mcap")
    chunked = tmp_path / "chunked.mcap"
    with open(chunked, "wb") as file, open(whole, "rb") as source:
        writer = Writer(file, compression=CompressionType.ZSTD, chunk_size=4096)
        writer.start()
        channels = {}
        for schema, channel, message in make_reader(source).iter_messages():
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding,
                    writer.register_schema(schema.name, schema.encoding, schema.data), dict(channel.metadata))
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    assert read_log(chunked) == read_log(plain) and sum(map(len, read_log(plain).values())) > 10


class FillingFile:
    """A file on a disk that fills after `room` bytes: writes past it fail with ENOSPC, as a full disk's."""

    def __init__(self, path: Path, room: int):
        self._file, self.room = open(path, "wb"), room

    def write(self, data) -> int:
        if self._file.tell() + len(data) > self.room:
            import errno
            import os
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._file.write(data)

    def __getattr__(self, name):
        return getattr(self._file, name)


def test_a_full_disk_ends_the_demo_in_one_error_and_the_log_keeps_every_tick_written_before(tmp_path, monkeypatch):
    import mimir.session
    from models.errors import InvalidValue

    path = tmp_path / "run.mcap"
    monkeypatch.setattr(mimir.session, "claim", lambda _: FillingFile(path, 150_000))
    with pytest.raises(InvalidValue, match="run log .* could not be written .* holds every tick before this one"):
        run_demo(SessionOptions(agent="expert", run_dir=tmp_path))
    ticks = read_log(path)["/tick"]
    assert len(ticks) > 20 and ticks[-1]["time"] > ticks[0]["time"]
    assert not (tmp_path / "report").exists()
