"""`--device auto|cpu|cuda` (corr_transfer.model.device): where training and inference run.

This machine has no GPU, so what can be checked here is checked: auto picks the CPU and trains the
very same model as cpu; cuda is refused with one clear line before anything is read or written; and
the network's inference and training paths make every tensor on the device of their inputs, checked
on torch's "meta" device, where a tensor made on the CPU by mistake fails as it would on CUDA.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from corr_transfer.model.batches import DemonstrationTensors
from corr_transfer.model.config import TrainConfig
from corr_transfer.model.device import DeviceError, resolve_device
from corr_transfer.model.methods import blend_weights
from corr_transfer.model.network import CorrespondenceNetwork
from corr_transfer.model.training import fit_normalizers, train

EXE = shutil.which("corr-transfer", path=os.path.dirname(sys.executable)) or "corr-transfer"
SMALL = TrainConfig(steps=60, eval_every=20, encoder_layers=(32, 16), decoder_layers=(32, 32), seed=3)
NO_GPU = not torch.cuda.is_available()


@pytest.mark.skipif(not NO_GPU, reason="checks the refusal where torch sees no GPU")
def test_auto_is_the_cpu_here_and_cuda_is_refused_clearly():
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(DeviceError, match="sees no CUDA device"):
        resolve_device("cuda")
    with pytest.raises(DeviceError, match="unknown device 'tpu'"):
        resolve_device("tpu")
    with pytest.raises(DeviceError, match="sees no CUDA device"):
        train([], None, SMALL.model_copy(update={"device": "cuda"}), progress=False)  # type: ignore[arg-type]


def test_auto_and_cpu_train_the_same_model(synthetic_demos, synthetic_robots):
    torch.set_num_threads(1)
    auto = train(synthetic_demos, synthetic_robots, SMALL, progress=False)
    cpu = train(synthetic_demos, synthetic_robots, SMALL.model_copy(update={"device": "cpu"}), progress=False)
    assert auto.summary["device"] == cpu.summary["device"] == ("cpu" if NO_GPU else "cuda")
    for (name, a), (_, b) in zip(auto.model.network.state_dict().items(), cpu.model.network.state_dict().items()):
        assert a.device.type == "cpu", name  # a model holds CPU tensors whichever device trained it
        if NO_GPU:
            assert torch.equal(a, b), name
        else:
            assert torch.allclose(a, b, atol=1e-4), name
    phases = np.linspace(0.0, 1.0, 20)
    demo = synthetic_demos[0]
    condition = {"base": (phases[:4], demo.trajectories["base"].at_phases(phases[:4]))}
    on_cpu = cpu.model.predict(condition, phases)
    moved = auto.model.to("auto").predict(condition, phases)
    for name in on_cpu:
        np.testing.assert_allclose(moved[name][0], on_cpu[name][0], atol=0 if NO_GPU else 1e-4)


@pytest.mark.parametrize("aggregation, phase_features, linear_paths", [("weighted", 3, 8), ("mean", 2, 0)])
def test_network_paths_make_tensors_on_their_inputs_device(
    synthetic_demos, synthetic_robots, aggregation, phase_features, linear_paths
):
    """Every forward path on "meta": a tensor the code makes on the CPU meets a meta one and fails."""
    names = synthetic_robots.names
    network = CorrespondenceNetwork(
        [r.state_size for r in synthetic_robots], (32, 16), (32, 32), aggregation, phase_features, linear_paths
    )
    config = TrainConfig(normalization="state")
    norms, _ = fit_normalizers(synthetic_demos, names, config)
    data = DemonstrationTensors(synthetic_demos, names, norms, 32, 2)
    batch = data.sample(4, 5, 6, torch.Generator().manual_seed(0), 0.5, 2)
    meta = torch.device("meta")
    network.to(meta)
    batch = batch.to(meta)
    latents = network.encode_all(batch.obs, batch.masks)
    latent = network.blend(latents, blend_weights("blend", batch.size, len(names), torch.Generator()).to(meta))
    for r in range(len(names)):
        mean, std = network.decode(r, latent, batch.target_phases, detach_std=True)
        assert mean.device == std.device == meta
    with torch.inference_mode():  # as CorrespondenceModel.decode runs it
        stacked = network.decoder_stack()(list(range(len(names))), latent.detach(), torch.linspace(1.0, 0.0, 7))
    assert all(m.device == s.device == meta for m, s in stacked)


@pytest.mark.skipif(not NO_GPU, reason="checks the refusal where torch sees no GPU")
def test_the_cli_refuses_cuda_in_one_line_before_writing(tmp_path, synthetic_bags, robots_yaml):
    out = tmp_path / "model.safetensors"
    proc = subprocess.run(
        [EXE, "train", str(synthetic_bags), "--robots", str(robots_yaml), "--out", str(out), "--device", "cuda"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "sees no CUDA device" in lines[0], proc.stderr
    assert not out.exists() and not list(tmp_path.iterdir())
