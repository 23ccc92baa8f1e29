"""`corr-transfer train` and `transfer` as a user runs them: the console script, real bags on disk."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap_ros2.reader import read_ros2_messages

from corr_transfer.data import synthetic
from corr_transfer.data.dataset import write_demonstration

EXE = shutil.which("corr-transfer", path=os.path.dirname(sys.executable)) or "corr-transfer"


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([EXE, *args], capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def trained_model(tmp_path_factory, synthetic_bags, robots_yaml) -> Path:
    out = tmp_path_factory.mktemp("model") / "model.safetensors"
    proc = run(
        "train",
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        "--out",
        str(out),
        "--recipe",
        "defaults",
        "--steps",
        "80",
        "--seed",
        "1",
        "--aggregation",
        "weighted",
        "--phase-features",
        "2",
    )
    assert proc.returncode == 0, proc.stderr
    assert "held-out" in proc.stdout and "kept" in proc.stdout
    return out


def test_train_writes_model_and_loss_curve(trained_model):
    from corr_transfer.model.checkpoint import read_metadata

    meta = read_metadata(trained_model)  # the options reach the model file
    assert meta["aggregation"] == "weighted" and meta["phase_features"] == 2
    curve = trained_model.with_name("model.loss.png")
    assert curve.is_file() and curve.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_training_option_reaches_the_model_file(synthetic_bags, robots_yaml, tmp_path):
    """The options beyond the paper's (experiment A's regime among them) are the command line's too."""
    from corr_transfer.model.checkpoint import read_metadata

    out = tmp_path / "a_regime.safetensors"
    proc = run(
        "train",
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        "--out",
        str(out),
        "--recipe",
        "defaults",
        "--steps",
        "30",
        "--normalization",
        "centred",
        "--mixup",
        "0.5",
        "--mse-warmup",
        "30",
        "--isolate-std",
        "--encoder-layers",
        "16,16,8",
        "--decoder-layers",
        "24,24",
        "--batch-size",
        "4",
        "--learning-rate",
        "0.002",
        "--lr-decay",
        "0.25",
        "--validation-fraction",
        "0",
        "--eval-every",
        "10",
        "--linear-paths",
        "4",
        "--threads",
        "1",
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    assert "kept the final step 30: none held out (validation_fraction 0)" in proc.stdout
    meta = read_metadata(out)
    assert meta["encoder_layers"] == [16, 16, 8] and meta["decoder_layers"] == [24, 24]
    assert meta["linear_paths"] == 4
    hyper = meta["hyperparameters"]
    assert {
        k: hyper[k]
        for k in (
            "normalization",
            "mixup",
            "mse_warmup",
            "isolate_std",
            "batch_size",
            "learning_rate",
            "lr_decay",
            "validation_fraction",
            "eval_every",
        )
    } == {
        "normalization": "centred",
        "mixup": 0.5,
        "mse_warmup": 30,
        "isolate_std": True,
        "batch_size": 4,
        "learning_rate": 0.002,
        "lr_decay": 0.25,
        "validation_fraction": 0.0,
        "eval_every": 10,
    }


def test_a_training_written_as_a_command_line_parses_back_to_itself():
    """train_command (what the demo's report prints) and the parser agree, setting for setting."""
    from corr_transfer import settings
    from corr_transfer.cli.main import build_parser, resolve_settings
    from corr_transfer.model.config import TrainConfig, train_command

    config = TrainConfig(
        method="acnmp",
        steps=123,
        seed=4,
        acnmp_lambda=0.5,
        normalization="task",
        mixup=0.25,
        mixup_neighbours=3,
        mse_warmup=7,
        isolate_std=True,
        aggregation="weighted",
        phase_features=2,
        linear_paths=3,
        encoder_layers=(8, 4),
        decoder_layers=(6,),
        batch_size=5,
        learning_rate=3e-4,
        lr_decay=0.1,
        validation_fraction=0.0,
        eval_every=9,
        refit=False,
        grid_size=64,
        targets_per_sample=3,
    )
    words = train_command(config, "DATA", "r.yaml", "m").split()[2:]
    assert all(
        spec.flag in words or "--no-" + spec.flag[2:] in words
        for spec in settings.specs(TrainConfig)
        if getattr(config, spec.name) != spec.default
    )
    _, parsed, _ = resolve_settings(build_parser().parse_args(["train", *words]))
    assert parsed == config
    _, parsed, _ = resolve_settings(
        build_parser().parse_args(["train", "D", "--robots", "r", "--out", "m", "--recipe", "defaults"])
    )
    assert parsed == TrainConfig()


def test_settings_resolve_defaults_then_recipe_then_file_then_flags(tmp_path):
    """defaults < --recipe < --config FILE < flags and --set; with auto, what the user gave is fixed."""
    from corr_transfer.cli.main import build_parser, resolve_settings
    from corr_transfer.model.presets import load_preset

    file = tmp_path / "mine.yaml"
    file.write_text("steps: 700\nbatch_size: 8\nfolds: 4\nlearning_rate: 0.002\n")

    def resolve(*extra):
        return resolve_settings(build_parser().parse_args(["train", "D", "--robots", "r", "--out", "m", *extra]))

    fixed, config, search = resolve(
        "--recipe", "experiment_b", "--config", str(file), "--batch-size", "16", "--set", "mixup=0.3"
    )
    preset = load_preset("experiment_b")
    assert config.normalization == preset["normalization"] == "task"  # from the recipe
    assert config.steps == 700 and config.learning_rate == 0.002  # the file over the recipe
    assert config.batch_size == 16 and config.mixup == 0.3  # flags and --set over the file
    assert search.folds == 4 and fixed == {"steps": 700, "batch_size": 16, "learning_rate": 0.002, "mixup": 0.3}
    fixed, config, _ = resolve("--config", str(file), "--steps", "50")
    assert config is None and fixed == {"steps": 50, "batch_size": 8, "learning_rate": 0.002}


@pytest.mark.parametrize(
    "words, says",
    [
        (["--set", "stepz=3"], "unknown setting 'stepz'"),
        (["--set", "mixup=2"], "mixup: Input should be less than or equal to 1"),
        (["--recipe", "nonesuch"], "unknown recipe 'nonesuch'"),
        (["--set", "steps"], "write KEY=VALUE"),
        (["--set", "encoder_layers=8,x"], "encoder_layers: '8,x' is not a comma-separated list"),
    ],
)
def test_a_bad_setting_is_named_before_anything_is_read(synthetic_bags, robots_yaml, tmp_path, words, says):
    out = tmp_path / "m.safetensors"
    proc = run("train", str(tmp_path / "no_such_folder"), "--robots", str(robots_yaml), "--out", str(out), *words)
    assert proc.returncode == 2 and says in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()


def test_a_bad_settings_file_names_the_key(robots_yaml, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: 10\nlearnig_rate: 0.1\n")
    proc = run("train", str(tmp_path), "--robots", str(robots_yaml), "--out", str(tmp_path / "m"), "--config", str(bad))
    assert proc.returncode == 2 and "unknown setting learnig_rate" in proc.stderr, proc.stderr


def test_trainer_node_config_lists_every_setting_at_its_default():
    """config/trainer_node.yaml, which the package installs, sets each setting to its default (the CLI's),
    so copying it changes nothing until the user edits a value."""
    import yaml

    from corr_transfer import settings
    from corr_transfer.model.config import SearchConfig, TrainConfig

    shipped = yaml.safe_load((Path(__file__).resolve().parents[2] / "config" / "trainer_node.yaml").read_text())
    params = shipped["trainer_node"]["ros__parameters"]
    specs = settings.specs(TrainConfig) + settings.specs(SearchConfig)
    assert {s.name: params.get(s.name, "(missing)") for s in specs} == {
        s.name: list(s.default) if s.kind is tuple else s.default for s in specs
    }
    assert params["recipe"] == "auto"


@pytest.fixture(scope="module")
def source_bag(tmp_path_factory, synthetic_robots) -> Path:
    task = synthetic.tasks(1, seed=99)[0]
    demo = synthetic.demonstrate(task, start_time=500.0)
    return write_demonstration(
        tmp_path_factory.mktemp("src") / "arm2_only",
        demo,
        synthetic_robots,
        names=["arm2"],
        joint_orders={"arm2": ["elbow", "shoulder"]},
    )


def test_transfer_writes_one_timed_command_per_other_robot(trained_model, source_bag, tmp_path):
    out = tmp_path / "out_bag"
    proc = run(
        "transfer",
        str(trained_model),
        "--source",
        "arm2",
        "--bag",
        str(source_bag),
        "--times",
        "0,0.3,0.6,1",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    assert "conditioned on 4 of 201" in proc.stdout
    msgs = [m for m in read_ros2_messages(str(next(out.glob("*.mcap"))))]
    by_topic = {m.channel.topic: m.ros_msg for m in msgs}
    commands = ["/arm3/joint_trajectory", "/base/plan"]
    assert sorted(by_topic) == sorted([*commands, *STD_TOPICS.values()]) and len(msgs) == 4
    jt = by_topic["/arm3/joint_trajectory"]
    tfs = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in jt.points])
    assert np.all(np.diff(tfs) > 0) and tfs[0] == 0 and tfs[-1] == pytest.approx(synthetic.TIMING["arm3"][1])
    stamps = [p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in by_topic["/base/plan"].poses]
    assert np.all(np.diff(stamps) > 0) and stamps[0] == pytest.approx(500.0)
    assert stamps[-1] - stamps[0] == pytest.approx(synthetic.TIMING["base"][1])
    # Default: condition on all messages.
    proc = run(
        "transfer", str(trained_model), "--source", "arm2", "--bag", str(source_bag), "--out", str(tmp_path / "b2")
    )
    assert proc.returncode == 0 and "conditioned on 201 of 201" in proc.stdout


STD_TOPICS = {"arm3": "/transfer_node/arm3/std", "base": "/transfer_node/base/std"}


def bag_messages(bag: Path) -> dict[str, list]:
    """Every message of a bag by topic, read with rosbags (deserialised by the Jazzy type store)."""
    from rosbags.rosbag2 import Reader

    from corr_transfer.data.bags import TYPESTORE

    out: dict[str, list] = {}
    with Reader(bag) as reader:
        for connection, _, data in reader.messages():
            out.setdefault(connection.topic, []).append(
                (connection.msgtype, TYPESTORE.deserialize_cdr(data, connection.msgtype))
            )
    return out


def transfer_and_check_std(model_path: Path, source_bag: Path, out: Path) -> None:
    """`transfer` from arm2 at three phases; beside each command, its std on the node's resolved ~/<robot>/std
    (Float64MultiArray, latched): what model.predict gives for the same observations, read back with rosbags
    and cross-checked with mcap."""
    from corr_transfer.data.conditioning import nearest_indices
    from corr_transfer.data.dataset import read_robot
    from corr_transfer.model.checkpoint import load_model

    args = ("transfer", str(model_path), "--source", "arm2", "--bag", str(source_bag), "--times", "0,0.5,1")
    proc = run(*args, "--points", "40", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "on /transfer_node/arm3/std" in proc.stdout and "on /transfer_node/base/std" in proc.stdout
    model = load_model(model_path)
    recording = read_robot(source_bag, model.robots["arm2"]).trajectory
    idx = nearest_indices(recording.phases, [0.0, 0.5, 1.0])
    predicted = model.predict({"arm2": (recording.phases[idx], recording.states[idx])}, np.linspace(0, 1, 40))
    read = bag_messages(out)
    by_mcap = {m.channel.topic: m for m in read_ros2_messages(str(next(out.glob("*.mcap"))))}
    for robot, topic in STD_TOPICS.items():
        [(msgtype, msg)] = read[topic]
        assert msgtype == "std_msgs/msg/Float64MultiArray"
        dims = [(d.label, d.size, d.stride) for d in msg.layout.dim]
        names = ",".join(model.robots[robot].dimensions)
        assert dims == [("points", 40, 40 * len(model.robots[robot].dimensions)), (names, *dims[1][1:])]
        std = np.asarray(msg.data).reshape(40, -1)
        np.testing.assert_allclose(std, predicted[robot][1], rtol=1e-6, atol=1e-9)
        assert np.all(std > 0)
        cross = by_mcap[topic]  # the same message through the mcap library's own decoder
        assert list(cross.ros_msg.data) == list(msg.data) and cross.ros_msg.layout.dim[1].label == names
        assert cross.log_time_ns == by_mcap[model.robots[robot].command_topic].log_time_ns
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    topics = {t["topic_metadata"]["name"]: t["topic_metadata"] for t in meta["topics_with_message_count"]}
    for topic in STD_TOPICS.values():  # latched, as the node's publisher: a late subscriber of a replay gets it
        assert topics[topic]["offered_qos_profiles"][0]["durability"] == "transient_local"


def test_transfer_writes_each_targets_std_as_transfer_node_publishes_it(trained_model, source_bag, tmp_path):
    transfer_and_check_std(trained_model, source_bag, tmp_path / "with_std")


def test_a_head_model_is_inspected_and_transfers_with_its_std(synthetic_bags, robots_yaml, source_bag, tmp_path):
    """`train --predictor head`: inspect names the head and says the network is unused; transfer writes the
    head's std (a closed-form posterior, through the same predict)."""
    model = tmp_path / "head.safetensors"
    proc = run(
        "train",
        str(synthetic_bags),
        "--robots",
        str(robots_yaml),
        "--out",
        str(model),
        "--predictor",
        "head",
        "--recipe",
        "defaults",
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    shown = run("inspect", str(model))
    assert shown.returncode == 0, shown.stderr
    line = next(x for x in shown.stdout.splitlines() if x.startswith("predictor"))
    assert "linear-Gaussian head:" in line and "basis" in line and "the network is not used" in line, line
    assert "over 8 demonstrations" in line and "* predictor                  head" in shown.stdout
    transfer_and_check_std(model, source_bag, tmp_path / "head_std")


def test_transfer_with_several_models_writes_their_average(
    trained_model, limited_model, source_bag, synthetic_bags, robots_yaml, tmp_path
):
    """Several MODEL files (one per training seed, say): the commands are the average of what each writes."""
    second = tmp_path / "seed2.safetensors"
    assert (
        run(
            "train",
            str(synthetic_bags),
            "--robots",
            str(robots_yaml),
            "--out",
            str(second),
            "--recipe",
            "defaults",
            "--steps",
            "40",
            "--seed",
            "2",
            "--aggregation",
            "weighted",
            "--phase-features",
            "2",
        ).returncode
        == 0
    )

    def positions(*models: Path) -> np.ndarray:
        out = tmp_path / f"out_{len(list(tmp_path.iterdir()))}"
        proc = run(
            "transfer",
            *map(str, models),
            "--source",
            "arm2",
            "--bag",
            str(source_bag),
            "--times",
            "0,0.3,0.6,1",
            "--out",
            str(out),
        )
        assert proc.returncode == 0, proc.stderr
        msg = next(
            m.ros_msg
            for m in read_ros2_messages(str(next(out.glob("*.mcap"))))
            if m.channel.topic == "/arm3/joint_trajectory"
        )
        return np.array([p.positions for p in msg.points])

    alone = [positions(trained_model), positions(second)]
    assert not np.allclose(alone[0], alone[1])
    np.testing.assert_allclose(positions(trained_model, second), (alone[0] + alone[1]) / 2, rtol=1e-9, atol=1e-12)
    proc = run(
        "transfer",
        str(trained_model),
        str(limited_model),
        "--source",
        "arm2",
        "--bag",
        str(source_bag),
        "--out",
        str(tmp_path / "refused"),
    )
    assert proc.returncode != 0 and "another robot set" in proc.stderr and str(limited_model) in proc.stderr
    assert not (tmp_path / "refused").exists()


def test_transfer_checks_joint_limits(limited_model, source_bag, tmp_path):
    """What goes into OUT_BAG is checked as transfer_node checks what it publishes."""
    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.model.checkpoint import load_model

    common = (str(limited_model), "--source", "arm2", "--bag", str(source_bag))
    proc = run("transfer", *common, "--out", str(tmp_path / "clipped"))
    assert proc.returncode == 0, proc.stderr
    assert "arm3: clipped to limits: j1 by up to" in proc.stderr
    bag_file = next((tmp_path / "clipped").glob("*.mcap"))
    by_topic = {m.channel.topic: m.ros_msg for m in read_ros2_messages(str(bag_file))}
    _, values = command_to_arrays(load_model(limited_model).robots["arm3"], by_topic["/arm3/joint_trajectory"])
    assert values[:, 0].min() >= -0.05 and values[:, 0].max() <= 0.05
    proc = run("transfer", *common, "--out", str(tmp_path / "refused"), "--limits", "refuse")
    assert proc.returncode == 0, proc.stderr
    assert "arm3: refused: j1 by up to" in proc.stderr
    topics = {m.channel.topic for m in read_ros2_messages(str(next((tmp_path / "refused").glob("*.mcap"))))}
    assert topics == {"/base/plan", "/transfer_node/base/std"}  # a refused robot gets neither command nor std


@pytest.fixture(scope="module")
def two_source_bag(tmp_path_factory, synthetic_robots) -> Path:
    """The task of source_bag, recorded by arm2 and the base together (one bag)."""
    demo = synthetic.demonstrate(synthetic.tasks(1, seed=99)[0], start_time=500.0)
    return write_demonstration(
        tmp_path_factory.mktemp("src2") / "arm2_and_base", demo, synthetic_robots, names=["arm2", "base"]
    )


def test_transfer_from_two_sources_writes_the_remaining_robot(trained_model, two_source_bag, tmp_path):
    """--source arm2,base: their latents blend, by observation counts or by --weights, and only arm3's
    command is written, as the model predicts it from both; a bad weight is one line, exit status 2."""
    from corr_transfer.data.conditioning import nearest_indices
    from corr_transfer.data.dataset import read_robot
    from corr_transfer.data.trajectory import command_to_arrays
    from corr_transfer.model.checkpoint import load_model

    model = load_model(trained_model)
    times = [0.0, 0.3, 0.6, 1.0]
    observed = {}
    for name in ("arm2", "base"):
        recording = read_robot(two_source_bag, model.robots[name]).trajectory
        idx = nearest_indices(recording.phases, np.array(times))
        observed[name] = (recording.phases[idx], recording.states[idx])
    common = ("transfer", str(trained_model), "--source", "arm2,base", "--bag", str(two_source_bag))
    common += ("--times", ",".join(map(str, times)))
    for flags, blend, says in (
        ((), None, "observation counts: arm2 0.5, base 0.5"),
        (("--weights", "arm2=3,base=1"), {"arm2": 3.0, "base": 1.0}, "--weights: arm2 0.75, base 0.25"),
    ):
        out = tmp_path / f"out_{len(flags)}"
        proc = run(*common, *flags, "--out", str(out))
        assert proc.returncode == 0, proc.stderr
        assert "conditioned on 4 of 201 'arm2' and 4 of 161 'base' messages (latents blended by " + says in proc.stdout
        by_topic = {m.channel.topic: m.ros_msg for m in read_ros2_messages(str(next(out.glob("*.mcap"))))}
        assert sorted(by_topic) == ["/arm3/joint_trajectory", "/transfer_node/arm3/std"]  # the sources get nothing
        expected = model.predict(observed, np.linspace(0, 1, 100), weights=blend, robots=["arm3"])["arm3"][0]
        _, values = command_to_arrays(model.robots["arm3"], by_topic["/arm3/joint_trajectory"])
        np.testing.assert_allclose(values, expected, atol=1e-5)
    for weights, words in (
        ("arm2=0,base=1", ("--weights", "'arm2'", "positive number")),
        ("arm2=1", ("--weights", "no weight for 'base'")),
        ("arm2=1,base=1,arm3=1", ("--weights", "'arm3', which is not a source")),
    ):
        proc = run(*common, "--weights", weights, "--out", str(tmp_path / "bad"))
        one_line_error(proc, *words)
        assert proc.returncode == 2
    every = ("transfer", str(trained_model), "--source", "arm2,base,arm3", "--bag", str(two_source_bag))
    one_line_error(run(*every, "--out", str(tmp_path / "bad")), "--source names every robot", "none is left")
    assert not (tmp_path / "bad").exists()


def one_line_error(proc: subprocess.CompletedProcess, *words: str) -> None:
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    for word in words:
        assert word in lines[0], lines[0]


def run_together(*commands: tuple[str, ...]) -> list[subprocess.CompletedProcess]:
    """Each command as `run` runs it, all started at once: an early error is mostly the import, so they
    share the cores instead of queueing."""
    procs = [subprocess.Popen([EXE, *c], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for c in commands]
    done = []
    for proc in procs:
        out, err = proc.communicate(timeout=600)
        done.append(subprocess.CompletedProcess(proc.args, proc.returncode, out, err))
    return done


def test_bad_inputs_give_one_clear_line(tmp_path, trained_model, source_bag, robots_yaml, synthetic_bags):
    out = str(tmp_path / "o")
    train = ("train", str(synthetic_bags), "--robots", str(robots_yaml), "--out", out)
    transfer = ("transfer", str(trained_model), "--bag", str(source_bag), "--out", out)
    # A model for another robot set, used with this robot set's data.
    other = tmp_path / "other.yaml"
    other.write_text(robots_yaml.read_text().replace("j3", "j4"))
    cases: list[tuple[tuple[str, ...], tuple[str, ...]]] = [
        (("train", str(tmp_path / "nope"), "--robots", str(robots_yaml), "--out", out), ("dataset folder not found",)),
        (
            ("train", str(synthetic_bags), "--robots", str(tmp_path / "r.yaml"), "--out", out),
            ("robot-set file not found",),
        ),
        ((*train, "--mixup-neighbours", "-1"), ("mixup_neighbours", "greater than or equal to 0")),
        ((*train, "--learning-rate", "0"), ("learning_rate", "greater than 0")),
        ((*train, "--threads", "0"), ("--threads must be at least 1",)),
        ((*transfer, "--source", "drone"), ("unknown source robot 'drone'",)),
        ((*transfer, "--source", "base"), ("'base'", "/base/odom")),
        (
            (
                "transfer",
                str(tmp_path / "missing.safetensors"),
                "--source",
                "arm2",
                "--bag",
                str(source_bag),
                "--out",
                out,
            ),
            ("model file not found",),
        ),
        ((*transfer, "--source", "arm2", "--times", "0,2"), ("--times",)),
        ((*transfer, "--robots", str(other), "--source", "arm2"), ("another robot set", "arm3.joints")),
        (("demo", "--jobs", "0", "--out", out), ("--jobs must be at least 1",)),
        (("demo", "--experiments", "A,Z", "--out", out), ("--experiments", "'Z'")),
        (("demo", "--seed", "1", "--seeds", "0,1", "--out", out), ("--seed or --seeds",)),
        (("demo", "--seeds", "0,x", "--out", out), ("--seeds", "'0,x'")),
    ]
    # argparse's own refusals come with the usage line, and name the option and what is wrong with it.
    argparse_refusal = (*train, "--encoder-layers", "64,x")
    *procs, refused = run_together(*(command for command, _ in cases), argparse_refusal)
    for (_, words), proc in zip(cases, procs, strict=True):
        one_line_error(proc, *words)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr
    assert "--encoder-layers: encoder_layers: '64,x' is not a comma-separated list" in refused.stderr
    # Nothing was written by the failures.
    assert not (tmp_path / "o").exists()


# The CLI's main in a fresh interpreter, then the heavy libraries it loaded, one per line on stdout.
LOADED = """
import sys
from corr_transfer.cli.main import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(*(m for m in ("torch", "rosbags", "optuna") if m in sys.modules), sep="\\n")
sys.exit(code)
"""


def test_argument_and_file_errors_are_answered_before_torch_loads(tmp_path, robots_yaml, synthetic_bags, source_bag):
    out = str(tmp_path / "o")
    cases = [
        (("--help",), 0),
        (("train", str(synthetic_bags), "--robots", str(robots_yaml), "--out", out, "--set", "no_such=1"), 2),
        (("train", str(synthetic_bags), "--robots", str(robots_yaml), "--out", out, "--learning-rate", "0"), 2),
        (("train", str(synthetic_bags), "--robots", str(tmp_path / "r.yaml"), "--out", out), 2),
        (("train", str(tmp_path / "nope"), "--robots", str(robots_yaml), "--out", out), 2),
        (("transfer", str(tmp_path / "m.safetensors"), "--source", "arm2", "--bag", str(source_bag), "--out", out), 2),
        (("inspect", str(tmp_path / "m.safetensors")), 2),
    ]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", LOADED, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for args, _ in cases
    ]
    for (args, code), proc in zip(cases, procs, strict=True):
        stdout, stderr = proc.communicate(timeout=120)
        assert proc.returncode == code, (args, stderr)
        assert "torch" not in stdout.split(), f"{args} imported torch before answering: {stderr}"
    assert not (tmp_path / "o").exists()
