"""Recorder reliability: a recorder killed mid-demonstration loses only its last flush period.

Unit tests cut MCAP files by hand and recover them; node tests SIGKILL a real recorder_node
process while it records over DDS, read what it left independently with the mcap library,
restart it on the same folder and check the recovered bag, then stop recorders with SIGINT
and SIGTERM. Expected message counts always come from what was sent or from the mcap
library's own reading, never from corr_transfer's recovery code.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import signal
import struct
import time
from collections import defaultdict
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader

from corr_transfer.data import bag_recovery, bags, synthetic
from corr_transfer.data.bag_reader import bag_task, read_messages
from corr_transfer.data.bag_recovery import RECOVERED_FROM_KEY, recover_bag
from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import PARTIAL_SUFFIX, BagError, BagInUseError, qos_profile
from corr_transfer.data.dataset import read_dataset, read_robot, state_message, write_demonstration

ROBOTS = synthetic.robot_set()
ARM, BASE, ARM3 = ROBOTS["arm2"], ROBOTS["base"], ROBOTS["arm3"]


# --------------------------------------------------------------------- independent readers


def mcap_tolerant(path: Path) -> dict[str, list]:
    """Decoded messages by topic of a possibly truncated MCAP file, read with mcap + mcap_ros2 only.

    The stream reader checks chunk CRCs, so a chunk cut by the kill raises; everything
    before it is what a reader of the file can have.
    """
    factory = DecoderFactory()
    schemas, channels, decoders = {}, {}, {}
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message):
                    channel = channels[record.channel_id]
                    if channel.id not in decoders:
                        decoders[channel.id] = factory.decoder_for(channel.message_encoding, schemas[channel.schema_id])
                    out[channel.topic].append(decoders[channel.id](record.data))
        except (McapError, ValueError, struct.error):
            pass  # the tail the kill cut
    return dict(out)


def mcap_complete(path: Path) -> dict[str, list]:
    """Decoded messages by topic of a finished bag (folder) or MCAP file, through its summary (indexed reader)."""
    if path.is_dir():
        (path,) = path.glob("*.mcap")
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None, f"{path}: no summary (not finished)"
        for _, channel, _, msg in reader.iter_decoded_messages(log_time_order=False):
            out[channel.topic].append(msg)
    return dict(out)


def rosbags_raw(bag: Path) -> list[tuple[str, int, bytes]]:
    with Reader(bag) as reader:
        return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]


def stamp_of(msg) -> float:
    return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9


def digest(folder: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


# -------------------------------------------------------------------------- unit tests


def write_partial(folder: Path, name: str = "rec") -> tuple[bytes, Path, list[tuple[str, int, bytes]]]:
    """A bag written in small flushed chunks; returns (the .mcap as a killed writer leaves it, the finished
    bag, every message as (topic, time, cdr) in write order)."""
    sent = []
    w = BagWriter(folder / name, task="cut task")
    w.add_topic(ARM.state_topic, ARM.state_type, qos_profile(reliable=True))
    w.add_topic(BASE.state_topic, BASE.state_type)
    for i in range(60):
        t = 10.0 + 0.01 * i
        robot = ARM if i % 3 else BASE
        if i == 25:  # a topic that appears mid-recording: its channel lives in a later chunk
            w.add_topic(ARM3.state_topic, ARM3.state_type)
        if i > 25 and i % 7 == 0:
            robot = ARM3
        state = np.array([0.01 * i, -0.02 * i, 0.1][: robot.state_size])
        msg = state_message(robot, t, state)
        w.write(robot.state_topic, msg, int(t * 1e9))
        sent.append((robot.state_topic, int(t * 1e9), bytes(bags.TYPESTORE.serialize_cdr(msg, robot.state_type))))
        if i % 4 == 3:
            w.flush()
    w.flush()
    snapshot = (w.staging / f"{name}.mcap").read_bytes()
    return snapshot, w.close(), sent


def chunk_ends(finished: Path) -> list[tuple[int, int]]:
    """(end offset, messages) of each chunk, from the finished file's index, counted by mcap itself."""
    data = (finished / f"{finished.name}.mcap").read_bytes()
    with open(finished / f"{finished.name}.mcap", "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    ends = []
    for index in sorted(indexes, key=lambda i: i.chunk_start_offset):
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        records = breakup_chunk(Chunk.read(ReadDataStream(BytesIO(data[start + 9 : end]))), validate_crc=True)
        ends.append((end, sum(isinstance(r, Message) for r in records)))
    return ends


def test_recover_bag_at_many_cuts(tmp_path):
    snapshot, finished, sent = write_partial(tmp_path / "src")
    full = (finished / "rec.mcap").read_bytes()
    assert full.startswith(snapshot)  # the writer only appends: a kill leaves a prefix of the finished file
    ends = chunk_ends(finished)
    assert sum(n for _, n in ends) == len(sent) and len(ends) > 10
    cuts = {0, 1, 7, 8, 9, 30, len(snapshot), len(full)}
    for end, _ in ends:
        cuts |= {end - 1, end, end + 1, end + 20}
    cuts = sorted(c for c in cuts if 0 <= c <= len(full))
    for cut in cuts:
        partial = tmp_path / f"cut{cut:06d}" / ("rec" + PARTIAL_SUFFIX)
        partial.mkdir(parents=True)
        (partial / "rec.mcap").write_bytes(full[:cut])
        result = recover_bag(partial)
        expected = sent[: sum(n for end, n in ends if end <= cut)]
        assert not partial.exists(), cut  # recovered (or empty): the partial is gone only after the bag is made
        if not expected:
            assert result.path is None, (cut, result)
            assert list(partial.parent.iterdir()) == []
            continue
        assert result.path == partial.parent / "rec", cut
        assert sum(result.counts.values()) == len(expected), (cut, result)
        assert 0 <= result.dropped_bytes <= cut - max(e for e, _ in ends if e <= cut), cut
        # Read back three ways: rosbags (metadata + summary), the project reader, mcap's indexed reader.
        assert rosbags_raw(result.path) == expected, cut
        meta = yaml.safe_load((result.path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
        want = defaultdict(int)
        for topic, _, _ in expected:
            want[topic] += 1
        assert counts == dict(want) and meta["message_count"] == len(expected), cut
        assert bag_task(result.path) == "cut task"
        assert meta["custom_data"][RECOVERED_FROM_KEY] == "rec.partial"
        qos = {
            t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
            for t in meta["topics_with_message_count"]
        }
        assert qos[ARM.state_topic][0]["reliability"] == "reliable", cut  # the offered QoS survives
        if ARM.state_topic in want:
            assert len(list(read_messages(result.path, [ARM.state_topic]))) == want[ARM.state_topic]
        decoded = mcap_complete(result.path)
        assert {t: len(m) for t, m in decoded.items()} == dict(want), cut


def test_recovery_that_crashes_loses_nothing(tmp_path, monkeypatch):
    snapshot, _, sent = write_partial(tmp_path / "src")
    partial = tmp_path / "data" / ("rec" + PARTIAL_SUFFIX)
    partial.mkdir(parents=True)
    (partial / "rec.mcap").write_bytes(snapshot[:-5])
    before = digest(partial)

    # 1. The copy fails half-way: the partial is untouched, the half copy removed.
    real_write = BagWriter.write_raw
    calls = []

    def failing_write(self, *args, **kwargs):
        calls.append(1)
        if len(calls) > 10:
            raise OSError(28, "No space left on device")
        return real_write(self, *args, **kwargs)

    monkeypatch.setattr(BagWriter, "write_raw", failing_write)
    with pytest.raises(OSError, match="No space"):
        recover_bag(partial)
    monkeypatch.setattr(BagWriter, "write_raw", real_write)
    assert digest(partial) == before
    assert sorted(p.name for p in partial.parent.iterdir()) == ["rec.partial"]

    # 2. A recovery killed outright leaves a stale .recovering copy: the next one replaces it.
    monkeypatch.setattr(BagWriter, "abort", lambda self: self._file.close())
    monkeypatch.setattr(BagWriter, "write_raw", failing_write)
    calls.clear()
    with pytest.raises(OSError):
        recover_bag(partial)
    monkeypatch.undo()
    assert (partial.parent / "rec.recovering").is_dir() and digest(partial) == before

    # 3. Killed after the bag was complete but before the partial went: the re-run finishes the job
    # without making a second copy.
    real_remove = bag_recovery._remove_partial
    monkeypatch.setattr(bag_recovery, "_remove_partial", lambda *a: (_ for _ in ()).throw(OSError(5, "I/O error")))
    with pytest.raises(OSError, match="I/O error"):
        recover_bag(partial)
    monkeypatch.setattr(bag_recovery, "_remove_partial", real_remove)
    assert digest(partial) == before and (partial.parent / "rec" / "metadata.yaml").is_file()
    first = digest(partial.parent / "rec")
    again = recover_bag(partial)
    assert again.already and again.path == partial.parent / "rec"
    assert sorted(p.name for p in partial.parent.iterdir()) == ["rec"]
    assert digest(partial.parent / "rec") == first
    assert len(rosbags_raw(partial.parent / "rec")) == sum(again.counts.values()) > 0


def test_recovered_bag_never_overwrites_an_existing_bag(tmp_path):
    snapshot, _, sent = write_partial(tmp_path / "src")
    data = tmp_path / "data"
    write_demonstration(data / "rec", synthetic.demonstrate(synthetic.tasks(1, 3)[0]), ROBOTS)
    kept = digest(data / "rec")
    partial = data / ("rec" + PARTIAL_SUFFIX)
    partial.mkdir()
    (partial / "rec.mcap").write_bytes(snapshot)
    result = recover_bag(partial)
    assert result.path == data / "rec_recovered" and digest(data / "rec") == kept
    assert rosbags_raw(result.path) == sent
    with pytest.raises(BagError, match="already exists"):
        partial.mkdir()
        (partial / "rec.mcap").write_bytes(snapshot)
        recover_bag(partial, dest=data / "rec")
    assert digest(partial) and digest(data / "rec") == kept  # refused: nothing touched


def test_live_partial_is_left_alone_and_not_read(tmp_path, caplog):
    data = tmp_path / "data"
    write_demonstration(data / "done", synthetic.demonstrate(synthetic.tasks(1, 4)[0]), ROBOTS)
    w = BagWriter(data / "live", task="x", flush_period=0.0)
    w.add_topic(ARM.state_topic, ARM.state_type)
    for i in range(5):
        w.write(ARM.state_topic, state_message(ARM, 1.0 + i, np.array([0.0, 0.0])), 10**9 * (1 + i))
    with pytest.raises(BagInUseError):
        recover_bag(w.staging)  # another process would see the same lock
    with pytest.raises(BagInUseError):
        BagWriter(data / "live")
    with caplog.at_level(logging.WARNING, logger="corr_transfer.data.bag_reader"):
        demos = read_dataset(data, ROBOTS)
    assert [d.sources for d in demos] == [[str(data / "done")]]
    assert "live.partial" in caplog.text and "unfinished" in caplog.text
    with pytest.raises(BagError, match="unfinished bag"):
        list(read_messages(w.staging, [ARM.state_topic]))
    # The writer died (its lock went with it): now the partial is recoverable, and a new writer for that
    # name refuses to delete it.
    w._file.close()
    with pytest.raises(BagError, match="unfinished earlier recording"):
        BagWriter(data / "live")
    result = recover_bag(w.staging)
    assert result.counts == {ARM.state_topic: 5} and result.task == "x"
    assert len(read_robot(data / "live", ARM).trajectory.stamps) == 5


def test_bad_input_gets_a_specific_error(tmp_path):
    with pytest.raises(BagError, match="no such bag folder"):
        recover_bag(tmp_path / "missing.partial")
    (tmp_path / "plain").mkdir()
    with pytest.raises(BagError, match="does not end in .partial"):
        recover_bag(tmp_path / "plain")
    garbage = tmp_path / "g.partial"
    garbage.mkdir()
    (garbage / "g.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(BagError, match="not an MCAP file"):
        recover_bag(garbage)
    assert (garbage / "g.mcap").read_bytes() == b"not an mcap file at all"  # left as it was
    two = tmp_path / "two.partial"
    two.mkdir()
    (two / "a.mcap").write_bytes(b"")
    (two / "b.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="holds 2 .mcap files"):
        recover_bag(two)
    for bad in (-1.0, float("nan"), "0.5"):
        with pytest.raises(BagError, match="flush_period"):
            BagWriter(tmp_path / "x", flush_period=bad)
    assert not (tmp_path / "x.partial").exists()
    with BagWriter(tmp_path / "y") as w:
        with pytest.raises(BagError, match="unknown message type 'foo_msgs/msg/Nope'"):
            w.add_topic("/foo", "foo_msgs/msg/Nope")
        with pytest.raises(BagError, match="/bar was not added"):
            w.write_raw("/bar", b"\x00\x01\x00\x00", 1)
        w.add_topic(ARM.state_topic, ARM.state_type)
        with pytest.raises(BagError, match="already sensor_msgs/msg/JointState"):
            w.add_topic(ARM.state_topic, BASE.state_type)
    # Killed right after creating the folder: nothing to keep.
    empty = tmp_path / "e.partial"
    empty.mkdir()
    (empty / "e.mcap").write_bytes(b"\x89MCAP0\r\n\x01\x05")
    assert recover_bag(empty).path is None and not empty.exists()


def test_flush_period_bounds_what_is_on_disk(tmp_path):
    w = BagWriter(tmp_path / "b", flush_period=0.3)
    w.add_topic(ARM.state_topic, ARM.state_type)
    file = w.staging / "b.mcap"
    msg = state_message(ARM, 1.0, np.array([0.0, 0.0]))
    w.write(ARM.state_topic, msg, 1)
    size = file.stat().st_size
    assert w.pending == 1
    assert not w.flush_if_due()  # too early
    time.sleep(0.35)
    assert w.flush_if_due() and w.pending == 0 and file.stat().st_size > size
    assert sum(len(m) for m in mcap_tolerant(file).values()) == 1
    for i in range(3):  # while messages flow, a write past the period flushes by itself
        w.write(ARM.state_topic, msg, 2 + i)
    time.sleep(0.35)
    w.write(ARM.state_topic, msg, 10)
    assert w.pending == 0 and sum(len(m) for m in mcap_tolerant(file).values()) == 5
    w.close()


# -------------------------------------------------------------------------- node tests

NODE = "recorder_node"


@pytest.fixture(scope="module")
def client():
    from ros_helpers import RosClient, pick_domain_id

    pick_domain_id()
    c = RosClient("reliability_recorder_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def publishers(client):
    """Reliable publishers for both robots: this is about what the recorder keeps, not what DDS drops."""
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    deep = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    return {
        "arm2": client.publisher(ARM.state_topic, JointState, deep),
        "base": client.publisher(BASE.state_topic, Odometry, deep),
    }


def start_recorder(tmp_path, name, robots_yaml, out, wait_topics=(ARM.state_topic, BASE.state_topic), **params):
    from ros_helpers import NodeProcess, write_params

    params = {"robots": str(robots_yaml), "output": str(out), "record": "arm2,base", **params}
    file = write_params(tmp_path / f"{name}.yaml", name, params)
    proc = NodeProcess.module(NODE, tmp_path / f"{name}_{time.monotonic_ns()}.log", params_file=file, name=name)
    try:
        for topic in wait_topics:
            assert proc.wait_for_log(f"subscribed to {topic}"), proc.log()
    except AssertionError:
        proc.stop()
        raise
    time.sleep(0.5)  # let our side match its readers too
    return proc


def publish(pubs, rate: float, seconds: float, t0: float, sent: dict, kill=None) -> float | None:
    """arm2 at `rate` Hz and base at half of it, stamped t0 + i / rate; logs (send time, stamp) in `sent`.

    `kill` = (after seconds, callable): called mid-stream, and publishing goes on 0.3 s more
    (messages the dead recorder never gets). Returns the kill time (time.time()).
    """
    from ros_helpers import joint_state, odometry

    begin = time.monotonic()
    killed_at = None
    sent.setdefault("arm2", [])
    sent.setdefault("base", [])
    end = seconds + (0.3 if kill else 0.0)
    k = 0
    while time.monotonic() - begin < end:
        stamp = t0 + k / rate
        pubs["arm2"].publish(joint_state(ARM.joints, [0.001 * k, -0.001 * k], stamp))
        sent["arm2"].append((time.time(), stamp))
        if k % 2 == 0:
            pubs["base"].publish(odometry(0.01 * k, 0.0, 0.001 * k, stamp))
            sent["base"].append((time.time(), stamp))
        k += 1
        if kill and killed_at is None and time.monotonic() - begin >= kill[0]:
            kill[1]()
            killed_at = time.time()
        time.sleep(max(0.0, begin + k / rate - time.monotonic()))  # on schedule, catching up after a stall
    return killed_at


def test_sigkill_mid_demonstration_then_restart(tmp_path, client, publishers, robots_yaml):
    out = tmp_path / "data"
    flush = 0.5
    proc = start_recorder(tmp_path, "rec_kill", robots_yaml, out, task="killed", flush_period=flush)
    sent: dict[str, list[tuple[float, float]]] = {}
    try:
        r = client.trigger("/rec_kill/start")
        assert r.success, r.message
        killed_at = publish(publishers, 100.0, 3.0, 1000.0, sent, kill=(3.0, proc.proc.kill))
        assert proc.proc.wait(10) == -signal.SIGKILL
    finally:
        proc.stop()
    assert killed_at is not None
    partial = out / ("killed_arm2+base_000" + PARTIAL_SUFFIX)
    assert sorted(p.name for p in out.iterdir()) == [partial.name]  # no complete bag: it died recording
    kept = shutil.copy(partial / "killed_arm2+base_000.mcap", tmp_path / "killed.mcap")

    # (a) Read the partial independently (mcap + mcap_ros2): everything sent more than the flush period
    # (plus the 0.1 s flush timer and some delivery slack) before the kill is there, in order.
    on_disk = mcap_tolerant(partial / "killed_arm2+base_000.mcap")
    figures = {}
    for name, robot in (("arm2", ARM), ("base", BASE)):
        got = [stamp_of(m) for m in on_disk.get(robot.state_topic, [])]
        stamps = [s for _, s in sent[name]]
        assert np.allclose(got, stamps[: len(got)]), name  # a prefix of what was sent: nothing reordered or lost
        due = [s for t, s in sent[name] if t < killed_at - (flush + 0.1 + 0.3)]
        assert len(got) >= len(due) > 100, (name, len(got), len(due))
        sent_before_kill = sum(1 for t, _ in sent[name] if t < killed_at)
        lost_window = killed_at - max((t for t, s in sent[name] if s <= got[-1]), default=killed_at)
        figures[name] = (sent_before_kill, len(got), round(lost_window, 3))
    print(
        f"\nSIGKILL after 3 s at 100 Hz (arm2) / 50 Hz (base), flush_period {flush} s: "
        + "; ".join(
            f"{n}: sent before kill {s}, readable after kill {g}, last {w} s lost" for n, (s, g, w) in figures.items()
        )
    )

    # (b) Restart on the same folder: the partial becomes a complete bag, read back by the project reader
    # and mcap's indexed reader; a new ~/start writes a new bag and the recovered one stays as it is.
    proc = start_recorder(tmp_path, "rec_kill", robots_yaml, out, task="killed", flush_period=flush)
    try:
        assert proc.wait_for_log("recovered an unfinished recording"), proc.log()
        bag = out / "killed_arm2+base_000"
        assert sorted(p.name for p in out.iterdir()) == [bag.name]
        log = proc.log()
        for robot in (ARM, BASE):
            assert f"{robot.state_topic} {len(on_disk[robot.state_topic])} messages" in log, log
        assert bag_task(bag) == "killed"
        for robot in (ARM, BASE):
            trajectory = read_robot(bag, robot).trajectory
            assert np.allclose(trajectory.stamps, [stamp_of(m) for m in on_disk[robot.state_topic]])
        assert {t: len(m) for t, m in mcap_complete(bag).items()} == {t: len(m) for t, m in on_disk.items()}
        meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        qos = {
            t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"][0]["reliability"]
            for t in meta["topics_with_message_count"]
        }
        assert qos == {ARM.state_topic: "reliable", BASE.state_topic: "reliable"}
        recovered = digest(bag)

        # A partial that appears while the recorder runs (another recorder died) is recovered on ~/start.
        other = out / ("other" + PARTIAL_SUFFIX)
        other.mkdir()
        shutil.copy(kept, other / "other.mcap")
        r = client.trigger("/rec_kill/start")
        assert r.success and "killed_arm2+base_001" in r.message, r.message
        assert proc.wait_for_log("other.partial -> "), proc.log()
        sent2: dict[str, list] = {}
        publish(publishers, 100.0, 1.0, 2000.0, sent2)
        r = client.trigger("/rec_kill/stop")
        assert r.success and f"arm2 {len(sent2['arm2'])} messages" in r.message, r.message
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()
    assert sorted(p.name for p in out.iterdir()) == ["killed_arm2+base_000", "killed_arm2+base_001", "other"]
    assert digest(bag) == recovered  # untouched by the new recording
    assert len(read_robot(out / "killed_arm2+base_001", ARM).trajectory.stamps) == len(sent2["arm2"])
    assert len(read_robot(out / "other", BASE).trajectory.stamps) == len(on_disk[BASE.state_topic])
    assert "Traceback" not in proc.log()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_while_recording_closes_the_bag(tmp_path, client, publishers, robots_yaml, sig):
    out = tmp_path / "data"
    name = f"rec_{sig.name.lower()}"
    proc = start_recorder(tmp_path, name, robots_yaml, out, task="signalled")
    sent: dict[str, list] = {}
    try:
        assert client.trigger(f"/{name}/start").success
        publish(publishers, 100.0, 1.0, 3000.0, sent)
        time.sleep(0.5)  # all delivered; then the signal, still recording
    finally:
        code = proc.stop(sig)
    log = proc.log()
    assert code == 0, log
    assert "Traceback" not in log, log
    assert "stopped while recording: wrote" in log, log
    bag = out / "signalled_arm2+base_000"
    assert sorted(p.name for p in out.iterdir()) == [bag.name]
    assert {t: len(m) for t, m in mcap_complete(bag).items()} == {
        ARM.state_topic: len(sent["arm2"]),
        BASE.state_topic: len(sent["base"]),
    }
    assert len(read_robot(bag, ARM).trajectory.stamps) == len(sent["arm2"])


def test_second_recorder_leaves_a_live_partial_alone(tmp_path, client, publishers, robots_yaml):
    out = tmp_path / "data"
    first = start_recorder(tmp_path, "rec_first", robots_yaml, out, task="live")
    second = None
    sent: dict[str, list] = {}
    try:
        assert client.trigger("/rec_first/start").success
        publish(publishers, 100.0, 0.5, 4000.0, sent)
        # Another recorder starts on the same folder while the first one records.
        second = start_recorder(tmp_path, "rec_second", robots_yaml, out, task="live")
        assert second.wait_for_log("another recorder is writing it"), second.log()
        publish(publishers, 100.0, 0.5, 5000.0, sent)
        r = client.trigger("/rec_first/stop")
        assert r.success and f"arm2 {len(sent['arm2'])} messages" in r.message, r.message
    finally:
        assert first.stop() == 0, first.log()
        if second is not None:
            assert second.stop() == 0, second.log()
    assert sorted(p.name for p in out.iterdir()) == ["live_arm2+base_000"]
    assert "recovered" not in second.log()


def test_bad_odometry_flood_is_left_out_and_counted_by_kind(tmp_path, client, publishers, robots_yaml):
    """Issue 28's flood: Odometry whose quaternion is zero, infinite or scaled by 2, among good ones. The
    recorder writes only the good ones, warns once per kind (throttled, each under its own text) and
    ~/stop counts each kind; `skip_bad: false` records everything as received."""
    from ros_helpers import odometry

    out = tmp_path / "data"
    proc = start_recorder(tmp_path, "rec_flood", robots_yaml, out, task="flood")
    bad = {
        "zero quaternion": (0.0, 0.0, 0.0, 0.0),
        "non-finite quaternion": (0.0, 0.0, float("inf"), float("inf")),
        "non-unit quaternion": (0.0, 0.0, 2 * np.sin(np.pi / 4), 2 * np.cos(np.pi / 4)),
    }
    sent_good, sent_bad = [], {k: 0 for k in bad}
    try:
        r = client.trigger("/rec_flood/start")
        assert r.success, r.message
        for i in range(400):
            stamp = 7000.0 + 0.01 * i
            msg = odometry(0.01 * i, 0.0, 0.002 * i, stamp)
            if i % 4:  # three of four bad
                kind = list(bad)[i % 3]
                o = msg.pose.pose.orientation
                o.x, o.y, o.z, o.w = bad[kind]
                sent_bad[kind] += 1
            else:
                sent_good.append(stamp)
            publishers["base"].publish(msg)
            publishers["arm2"].publish(joint_state_msg(stamp))
            time.sleep(0.002)
        r = client.trigger("/rec_flood/stop")
        assert r.success, r.message
        assert "left out as unusable: /base/odom: " in r.message, r.message
        for kind, n in sent_bad.items():
            assert f"{n} {kind}" in r.message, r.message
        assert f"base {len(sent_good)} messages" in r.message and "arm2 400 messages" in r.message, r.message
        log = proc.log()
        assert "zero orientation quaternion" in log and "non-finite orientation quaternion" in log, log
        assert "has norm 2; a rotation has norm 1" in log, log
        # Throttled per kind: a few reports each, not one per message.
        assert log.count("not recording a message on /base/odom") <= 3 * 3, log
        # With skip_bad off, the same flood is recorded as received.
        assert client.set_parameters("rec_flood", skip_bad=False)[0].successful
        assert client.trigger("/rec_flood/start").success
        for i in range(40):
            msg = odometry(0.0, 0.0, 0.0, 7100.0 + 0.01 * i)
            msg.pose.pose.orientation.w = 0.0
            publishers["base"].publish(msg)
            time.sleep(0.002)
        r = client.trigger("/rec_flood/stop")
        assert r.success and "base 40 messages" in r.message and "unusable" not in r.message, r.message
    finally:
        assert proc.stop() == 0, proc.log()
    bag = out / "flood_arm2+base_000"
    stamps = [stamp_of(m) for m in mcap_complete(bag)[BASE.state_topic]]
    assert np.allclose(stamps, sent_good)
    assert len(read_robot(bag, BASE).trajectory.stamps) == len(sent_good)


def joint_state_msg(stamp: float):
    from ros_helpers import joint_state

    return joint_state(ARM.joints, [0.0, 0.0], stamp)
