"""trainer_node over real DDS: background training, progress, cancel, atomic model, announcement."""

from __future__ import annotations

import json
import signal

import pytest

from corr_transfer.model.checkpoint import load_model

from ros_helpers import NodeProcess, RosClient, pick_domain_id, write_params

NODE = "trainer_node"
SMALL = {"encoder_layers": [32, 64, 64], "decoder_layers": [64, 64], "batch_size": 8, "eval_every": 10}


@pytest.fixture(scope="module")
def client():
    pick_domain_id()
    c = RosClient("trainer_test_client")
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    c.subscribe(f"/{NODE}/progress", String, RELIABLE)
    c.subscribe(f"/{NODE}/model", String)
    yield c
    c.close()


@pytest.fixture(scope="module")
def trainer(tmp_path_factory, dataset, client):
    folder = tmp_path_factory.mktemp("trainer")
    params = write_params(
        folder / "params.yaml",
        NODE,
        {
            "dataset": str(dataset[0]),
            "robots": str(dataset[1]),
            "recipe": "defaults",
            "output": str(folder / "out" / "model.safetensors"),
            "steps": 40,
            "phase_features": 2,
            "isolate_std": True,
            "normalization": "centred",
            **SMALL,
        },
    )
    proc = NodeProcess.module(NODE, folder / "node.log", params_file=params)
    assert proc.wait_for_log("ready"), proc.log()
    yield proc, folder / "out" / "model.safetensors"
    assert proc.stop(signal.SIGTERM) == 0, proc.log()


def progress(client, state=None):
    return [
        json.loads(m.data)
        for m in client.wait_for(f"/{NODE}/progress", 0)
        if state is None or json.loads(m.data)["state"] == state
    ]


def wait_state(client, state, timeout=90.0):
    topic = f"/{NODE}/progress"
    client.wait_for(topic, 1, timeout, predicate=lambda m: json.loads(m.data)["state"] == state)
    return progress(client, state)[-1]


def test_train_in_background_then_announce(client, trainer, tmp_path):
    proc, model_path = trainer
    # A transfer node that follows the trainer's announcements picks the model up by itself.
    params = write_params(tmp_path / "t.yaml", "transfer_node", {"source": "arm2", "model_topic": f"/{NODE}/model"})
    transfer = NodeProcess.module("transfer_node", tmp_path / "transfer.log", params_file=params)
    try:
        client.clear(f"/{NODE}/progress")
        r = client.trigger(f"/{NODE}/train")
        assert r.success, r.message
        again = client.trigger(f"/{NODE}/train")  # the node answers while training, and refuses a second one
        assert not again.success and "already" in again.message
        done = wait_state(client, "done")
        assert done["model"] == str(model_path) and done["step"] == 40
        training = [p for p in progress(client, "training") if "loss" in p]
        steps = [p["step"] for p in training if p["stage"] == "select"]
        assert steps == sorted(steps) and steps[-1] == 40
        refit = [p["step"] for p in training if p["stage"] == "refit"]  # then the same on all bags
        assert refit == sorted(refit)
        model = load_model(model_path)
        assert model.robots.names == ["base", "arm2", "arm3"]
        # The node's parameters reach the model.
        assert model.network.phase_features == 2 and model.hyperparameters["isolate_std"] is True
        assert model.hyperparameters["normalization"] == "centred"
        assert {k: model.hyperparameters[k] for k in SMALL} == SMALL  # layer lists too (tuples in TrainConfig)
        assert [p.name for p in model_path.parent.iterdir()] == ["model.safetensors"]  # no temporary left over
        assert client.wait_for(f"/{NODE}/model")[-1].data == str(model_path)
        assert transfer.wait_for_log(f"model {model_path}"), transfer.log()
        r = client.trigger("/transfer_node/condition")
        assert not r.success and "no observations" in r.message
    finally:
        transfer.stop()


def test_cancel_stops_training_and_writes_nothing(client, trainer, tmp_path):
    proc, _ = trainer
    out = tmp_path / "cancelled.safetensors"
    assert all(r.successful for r in client.set_parameters(NODE, steps=200000, output=str(out)))
    client.clear(f"/{NODE}/progress")
    assert client.trigger(f"/{NODE}/train").success
    client.wait_for(f"/{NODE}/progress", 1, 60, predicate=lambda m: '"loss"' in m.data)
    r = client.trigger(f"/{NODE}/cancel")
    assert r.success, r.message
    last = wait_state(client, "cancelled")
    assert last["step"] < 200000
    assert not out.exists()
    assert not client.trigger(f"/{NODE}/cancel").success  # nothing left to cancel


def test_bad_dataset_fails_with_a_reason(client, trainer, tmp_path):
    proc, _ = trainer
    assert all(r.successful for r in client.set_parameters(NODE, dataset=str(tmp_path / "missing"), steps=10))
    client.clear(f"/{NODE}/progress")
    assert client.trigger(f"/{NODE}/train").success
    failed = wait_state(client, "failed")
    assert "not found" in failed["message"]
    assert proc.alive()
    assert all(r.successful for r in client.set_parameters(NODE, method="nonsense"))
    r = client.trigger(f"/{NODE}/train")
    assert not r.success and "method" in r.message and "'nonsense'" in r.message


def test_recipe_auto_searches_reports_each_fold_and_keeps_what_was_set(tmp_path, dataset, client):
    """recipe auto (the node's default): ~/train runs the cross-validated search, publishes each fold's
    score as "searching", and writes a model whose metadata holds the search record; the parameters
    set away from their defaults are kept in every trial."""
    from std_msgs.msg import String

    from corr_transfer.nodes.common import RELIABLE

    name, out = "trainer_auto", tmp_path / "auto.safetensors"
    params = write_params(
        tmp_path / "params.yaml",
        name,
        {
            "dataset": str(dataset[0]),
            "robots": str(dataset[1]),
            "output": str(out),
            "steps": 40,
            "eval_every": 20,
            "targets_per_sample": 4,
            "search_trials": 6,
            "folds": 2,
        },
    )
    topic = f"/{name}/progress"
    client.subscribe(topic, String, RELIABLE)
    proc = NodeProcess.module(NODE, tmp_path / "node.log", params_file=params, name=name)
    try:
        assert proc.wait_for_log("ready"), proc.log()
        r = client.trigger(f"/{name}/train")
        assert r.success and "cross-validation" in r.message, r.message
        client.wait_for(topic, 1, 600, predicate=lambda m: json.loads(m.data)["state"] in ("done", "failed"))
        messages = [json.loads(m.data) for m in client.wait_for(topic, 0)]
        done = messages[-1]
        assert done["state"] == "done", done
        folds = [p for p in messages if p["state"] == "searching" and "fold" in p]
        assert {p["fold"] for p in folds} == {1, 2} and all(p["best"] <= p["score"] + 1e-12 for p in folds)
        assert "cross-validation" in done["message"]
        model = load_model(out)
        record = model.info["search"]
        assert len(record["trials"]) == 6 and all(t["settings"]["steps"] == 40 for t in record["trials"])
        assert model.hyperparameters["eval_every"] == 20
    finally:
        assert proc.stop(signal.SIGTERM) == 0, proc.log()


def test_diagnostics_report_the_training_state(client, trainer):
    """/diagnostics carries the trainer's state (idle after its trainings, with the last record's fields)."""
    from diagnostic_msgs.msg import DiagnosticArray

    from corr_transfer.nodes.common import RELIABLE

    client.subscribe("/diagnostics", DiagnosticArray, RELIABLE)
    mine = client.wait_for(
        "/diagnostics", 1, 30, predicate=lambda m: any(s.name == f"{NODE}: training" for s in m.status)
    )
    status = next(s for s in mine[-1].status if s.name == f"{NODE}: training")
    values = {kv.key: kv.value for kv in status.values}
    assert values["running"] in ("true", "false") and "state" in values
