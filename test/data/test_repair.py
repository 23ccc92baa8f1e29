"""`corr-transfer repair`: crashed recordings made readable by rosbags and by mcap's default reader.

Unit tests damage bags by hand (a partial cut mid-chunk, a bag whose metadata.yaml is gone, a bag
cut short under its final name); the node test SIGKILLs a real recorder_node process mid-recording,
runs `corr-transfer repair` as its own process, and reads the result with rosbags and with mcap's
default (indexed) reader. Expected counts come from what was sent or from mcap's own reading.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.rosbag2 import Reader, ReaderError

from corr_transfer.data import synthetic
from corr_transfer.data.bag_reader import bag_task
from corr_transfer.data.bag_writer import BagWriter
from corr_transfer.data.bags import PARTIAL_SUFFIX, BagError
from corr_transfer.data.dataset import read_robot, state_message, write_demonstration
from corr_transfer.data.repair import COMPLETE, EMPTY, IN_USE, REPAIRED, bag_problem, repair, repair_bag

ROBOTS = synthetic.robot_set()
ARM, BASE = ROBOTS["arm2"], ROBOTS["base"]
REPO = Path(__file__).resolve().parents[2]


def rosbags_count(bag: Path) -> dict[str, int]:
    with Reader(bag) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


def mcap_default(bag: Path) -> dict[str, list]:
    """Decoded messages by topic through mcap's default reader (make_reader: the summary and index)."""
    (file,) = bag.glob("*.mcap")
    out: dict[str, list] = {}
    with open(file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        for _, channel, _, msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append(msg)
    return out


def readable_both_ways(bag: Path) -> dict[str, int]:
    counts = rosbags_count(bag)
    assert {t: len(m) for t, m in mcap_default(bag).items()} == counts
    assert bag_problem(bag) is None
    return counts


# What the readers raise for a crashed bag: rosbags (no metadata.yaml, or a cut .mcap), mcap.
UNREADABLE = (OSError, ReaderError, McapError)


def unreadable(bag: Path) -> None:
    """Neither reader opens it (what a crash leaves)."""
    with pytest.raises(UNREADABLE):
        with Reader(bag) as reader:
            list(reader.messages())
    (file,) = bag.glob("*.mcap")
    with open(file, "rb") as f, pytest.raises(UNREADABLE):
        list(make_reader(f).iter_messages())


def partial_bag(folder: Path, name: str = "rec", messages: int = 42, cut: bool = False) -> tuple[Path, int]:
    """A `.partial` bag as a killed writer leaves it: flushed every 4 messages, the last 2 never written;
    with `cut`, the file ends in the middle of its last chunk. Returns it and the number of messages in
    its complete chunks (counted from the writes, not by repair)."""
    w = BagWriter(folder / name, task="repair me")
    w.add_topic(ARM.state_topic, ARM.state_type)
    file = w.staging / f"{name}.mcap"
    sizes = []
    for i in range(messages):
        w.write(ARM.state_topic, state_message(ARM, 1.0 + 0.01 * i, np.array([0.01 * i, 0.0])), 10**9 + 10**7 * i)
        if i % 4 == 3:
            sizes.append(file.stat().st_size)
            w.flush()
    flushed = 4 * (messages // 4)
    w._file.close()  # the writer "dies": its lock goes, the file stays as it is
    if cut:
        with open(file, "r+b") as f:
            f.truncate((sizes[-1] + file.stat().st_size) // 2)
        flushed -= 4
    return w.staging, flushed


def test_a_cut_partial_is_repaired_and_both_readers_open_it(tmp_path):
    partial, flushed = partial_bag(tmp_path, cut=True)
    assert not (partial / "metadata.yaml").exists()
    with pytest.raises(UNREADABLE):
        Reader(partial).open()
    outcome = repair_bag(partial)
    assert outcome.status == REPAIRED and outcome.bag == tmp_path / "rec", outcome
    assert not partial.exists()
    assert readable_both_ways(outcome.bag) == {ARM.state_topic: flushed}
    assert bag_task(outcome.bag) == "repair me"
    assert len(read_robot(outcome.bag, ARM).trajectory.stamps) == flushed


def test_bags_under_their_final_name_cut_short_or_without_metadata_are_repaired_in_place(tmp_path):
    demo = synthetic.demonstrate(synthetic.tasks(1, seed=2)[0])
    whole = write_demonstration(tmp_path / "whole", demo, ROBOTS)
    counts = readable_both_ways(whole)
    assert repair_bag(whole).status == COMPLETE  # nothing to do: left byte for byte
    # 1. metadata.yaml lost (an .mcap copied alone, or a recorder killed before writing it)
    no_meta = tmp_path / "no_meta"
    shutil.copytree(whole, no_meta)
    (no_meta / "whole.mcap").rename(no_meta / "no_meta.mcap")
    (no_meta / "metadata.yaml").unlink()
    # 2. the .mcap cut short (summary and last chunks gone), metadata.yaml still there with the task label
    partial, _ = partial_bag(tmp_path / "src")
    shutil.move(partial, tmp_path / "cut")  # a bag in chunks under its final name...
    cut = tmp_path / "cut"
    (cut / "rec.mcap").rename(cut / "cut.mcap")
    shutil.copy(whole / "metadata.yaml", cut / "metadata.yaml")  # ...with a metadata.yaml, task label and all
    file = cut / "cut.mcap"
    file.write_bytes(file.read_bytes()[: int(file.stat().st_size * 0.8)])
    unreadable(cut)
    shutil.rmtree(tmp_path / "src")
    # 3. cut inside its only chunk: nothing can be read, and nothing is deleted either
    nothing = tmp_path / "nothing"
    shutil.copytree(whole, nothing)
    (nothing / "whole.mcap").write_bytes((whole / "whole.mcap").read_bytes()[:5000])
    before = {f.name: f.read_bytes() for f in nothing.iterdir()}
    with pytest.raises(BagError, match="no complete message"):
        repair_bag(nothing, force=True)
    assert {f.name: f.read_bytes() for f in nothing.iterdir()} == before
    shutil.rmtree(nothing)
    for bag in (no_meta, cut):
        old = time.time() - 60
        for f in bag.iterdir():
            os.utime(f, (old, old))  # not written just now (see RECENT_WRITE)
        outcome = repair_bag(bag)
        assert outcome.status == REPAIRED and outcome.bag == bag, outcome
        got = readable_both_ways(bag)
        if bag is no_meta:
            assert got == counts
            assert bag_task(bag) == demo.task  # from the .mcap's own record of it
        else:
            assert 0 < got[ARM.state_topic] < 40
            assert bag_task(bag) == demo.task  # the old metadata.yaml's label wins over the .mcap's ("repair me")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut", "no_meta", "whole"]


def test_a_bag_written_just_now_is_left_alone_unless_forced(tmp_path):
    demo = synthetic.demonstrate(synthetic.tasks(1, seed=3)[0])
    bag = write_demonstration(tmp_path / "fresh", demo, ROBOTS)
    (bag / "metadata.yaml").unlink()
    outcomes = repair(bag)
    assert [o.status for o in outcomes] == [IN_USE] and "may still be writing" in outcomes[0].text
    assert not (bag / "metadata.yaml").exists()
    assert repair(bag, force=True)[0].status == REPAIRED
    readable_both_ways(bag)


def test_a_folder_repairs_each_damaged_bag_and_leaves_live_and_complete_ones(tmp_path):
    data = tmp_path / "data"
    write_demonstration(data / "done", synthetic.demonstrate(synthetic.tasks(1, seed=4)[0]), ROBOTS)
    partial_bag(data, "dead_a", cut=True)
    partial_bag(data, "dead_b")
    empty = data / ("empty" + PARTIAL_SUFFIX)
    empty.mkdir()
    (empty / "empty.mcap").write_bytes(b"\x89MCAP0\r")  # killed before the first record
    live = BagWriter(data / "live", flush_period=0.0)  # a recorder still writing (holds its lock)
    live.add_topic(ARM.state_topic, ARM.state_type)
    live.write(ARM.state_topic, state_message(ARM, 1.0, np.array([0.0, 0.0])), 10**9)
    try:
        by_path = {o.path.name: o.status for o in repair(data)}
        assert by_path == {
            "done": COMPLETE,
            "dead_a.partial": REPAIRED,
            "dead_b.partial": REPAIRED,
            "empty.partial": EMPTY,
            "live.partial": IN_USE,
        }
        assert sorted(p.name for p in data.iterdir()) == ["dead_a", "dead_b", "done", "live.partial"]
        for name in ("dead_a", "dead_b", "done"):
            readable_both_ways(data / name)
    finally:
        live.close()


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "corr_transfer.cli.main", *args],
        capture_output=True,
        text=True,
        env=env,
        cwd=cwd,
        timeout=120,
    )


def test_cli_says_what_it_did_and_exits_by_the_outcome(tmp_path, capsys):
    from corr_transfer.cli.main import main

    def run(*args):
        code = main(list(args))
        out, err = capsys.readouterr()
        return code, out, err

    partial, flushed = partial_bag(tmp_path, cut=True)
    code, out, err = run("repair", str(partial))
    assert code == 0, err
    assert out.startswith("repaired: ") and f"{ARM.state_topic} {flushed} messages" in out
    assert "(task 'repair me')" in out and "dropped" in out
    code, out, _ = run("repair", str(tmp_path / "rec"))
    assert code == 0 and out.startswith("complete: ")
    code, _, err = run("repair", str(tmp_path / "nope"))
    assert code == 2 and "corr-transfer repair: error: " in err and "no such bag folder" in err
    garbage = tmp_path / "g.partial"
    garbage.mkdir()
    (garbage / "g.mcap").write_bytes(b"not an mcap file")
    code, _, err = run("repair", str(garbage))
    assert code == 1 and err.startswith("failed: ") and "not an MCAP file" in err
    assert (garbage / "g.mcap").read_bytes() == b"not an mcap file"  # left as it was
    (tmp_path / "plain").mkdir()
    code, _, err = run("repair", str(tmp_path / "plain"))
    assert code == 2 and "neither a bag nor a folder of bags" in err


# ---------------------------------------------------------------------------------- node test


@pytest.fixture(scope="module")
def client():
    from ros_helpers import RosClient, pick_domain_id

    pick_domain_id()
    c = RosClient("repair_test_client")
    yield c
    c.close()


def test_sigkilled_recorder_then_cli_repair_reads_with_rosbags_and_mcap(tmp_path, client, robots_yaml):
    """A real recorder_node, SIGKILLed 2 s into a 100 Hz recording with a 0.1 s flush period: what it
    flushed is readable after `corr-transfer repair` by both readers, and only the last moment is lost."""
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from ros_helpers import NodeProcess, joint_state, write_params

    flush = 0.1
    deep = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
    pub = client.publisher(ARM.state_topic, JointState, deep)
    out = tmp_path / "data"
    params = write_params(
        tmp_path / "rec.yaml",
        "rec_repair",
        {"robots": str(robots_yaml), "output": str(out), "record": "arm2", "task": "crash", "flush_period": flush},
    )
    proc = NodeProcess.module("recorder_node", tmp_path / "rec.log", params_file=params, name="rec_repair")
    sent: list[tuple[float, float]] = []
    try:
        assert proc.wait_for_log(f"subscribed to {ARM.state_topic}"), proc.log()
        time.sleep(0.5)
        r = client.trigger("/rec_repair/start")
        assert r.success, r.message
        begin = time.monotonic()
        k = 0
        killed_at = None
        while time.monotonic() - begin < 2.3:
            stamp = 500.0 + k / 100.0
            pub.publish(joint_state(ARM.joints, [0.001 * k, 0.0], stamp))
            sent.append((time.time(), stamp))
            k += 1
            if killed_at is None and time.monotonic() - begin >= 2.0:
                proc.proc.kill()
                killed_at = time.time()
            time.sleep(max(0.0, begin + k / 100.0 - time.monotonic()))
        assert proc.proc.wait(10) == -signal.SIGKILL
    finally:
        proc.stop()
    partial = out / ("crash_arm2_000" + PARTIAL_SUFFIX)
    assert sorted(p.name for p in out.iterdir()) == [partial.name]
    unreadable(partial)

    done = cli("repair", str(out))  # the folder, as a user would after a crash
    assert done.returncode == 0, done.stdout + done.stderr
    bag = out / "crash_arm2_000"
    assert sorted(p.name for p in out.iterdir()) == [bag.name]
    counts = readable_both_ways(bag)
    stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in mcap_default(bag)[ARM.state_topic]]
    assert np.allclose(stamps, [s for _, s in sent[: len(stamps)]])  # a prefix of what was sent, in order
    assert bag_task(bag) == "crash" and counts == {ARM.state_topic: len(stamps)}
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == len(stamps)
    due = [s for t, s in sent if t < killed_at - (flush + 0.1 + 0.3)]  # flush period + timer + delivery slack
    assert len(stamps) >= len(due) > 100
    lost = killed_at - max(t for t, s in sent if s <= stamps[-1])
    before = sum(1 for t, _ in sent if t < killed_at)
    print(
        f"\nSIGKILL after 2 s at 100 Hz, flush_period {flush} s: sent before the kill {before}, "
        f"readable after repair {len(stamps)}, the last {lost:.3f} s lost"
    )
    assert lost < flush + 0.1 + 0.3
