"""Every stage on a CUDA device: these run wherever a GPU is present and skip elsewhere.

Run them alone with ``pytest -m cuda``.
"""

import dataclasses
import json
import math

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.transforms import Compose, StepCounter

from anysafe_trl.checkpoints import load_checkpoint
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.modules import CosineMargin
from anysafe_trl.objectives import load_safety_networks, train_reach_avoid
from anysafe_trl.pipeline.runs import SMOKE_REACH_AVOID
from anysafe_trl.tasks.dubins import DubinsCarParams, collect_dubins_dataset
from anysafe_trl.transforms import ConstraintRelabel
from anysafe_trl.world_models import (
    RSSMConfig,
    RSSMWorldModel,
    WorldModelTrainingConfig,
    load_world_model,
    train_world_model,
)
from anysafe_trl.world_models.loss import RSSMWorldModelLoss
from recipes.dubins import PRESETS
from recipes.dubins.pipeline import RECIPE

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

SMALL = RSSMConfig(image_size=32, stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4)
TRAINING = WorldModelTrainingConfig(
    steps=6, batch_size=4, slice_len=8, checkpoint_every=2, log_every=2, image_every=100
)


def cuda_imagination_env() -> TransformedEnv:
    """Imagined rollouts of a small world model on the GPU, constraints relabelled there."""
    torch.manual_seed(0)
    model = RSSMWorldModel(SMALL).to("cuda")
    starts = model.initial_state(torch.Size([20])).apply(torch.randn_like)
    relabel = ConstraintRelabel(
        torch.randn(30, SMALL.latent_dim, device="cuda"), CosineMargin(torch.nn.Identity())
    )
    return TransformedEnv(
        LatentImaginationEnv(model, starts, num_envs=8, seed=0),
        Compose(StepCounter(max_steps=4), relabel),
    )


def test_the_dubins_smoke_recipe_runs_every_stage_on_cuda_and_a_rerun_reuses_them(tmp_path, capsys):
    config = dataclasses.replace(
        PRESETS["smoke"][1], run_dir=tmp_path, device="cuda", progress=False
    )
    RECIPE.run(config)
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    anysafe = metrics["test"]["variants"]["anysafe"]
    assert all(math.isfinite(anysafe[key]) for key in ("fpr", "recall", "safe_rate"))
    assert next(load_world_model(tmp_path / "world_model.pt", "cuda").parameters()).is_cuda
    capsys.readouterr()
    RECIPE.run(config)
    out = capsys.readouterr().out
    assert "[world_model]" in out and "[filter] reusing" in out


def test_an_interrupted_cuda_world_model_training_resumes_to_the_end(tmp_path, monkeypatch):
    dataset = collect_dubins_dataset(
        tmp_path / "data", {"train": 8}, DubinsCarParams(image_size=32), seed=1, progress=False
    )
    calls = {"n": 0}
    original = RSSMWorldModelLoss.forward

    def interrupt_at_third_step(self, window):
        assert window.device.type == "cuda"
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return original(self, window)

    path = tmp_path / "wm.pt"
    with monkeypatch.context() as patch:
        patch.setattr(RSSMWorldModelLoss, "forward", interrupt_at_third_step)
        with pytest.raises(KeyboardInterrupt):
            train_world_model(dataset, SMALL, TRAINING, path, device="cuda", progress=False)
    assert load_checkpoint(path, "rssm_world_model")["step"] == 2
    model = train_world_model(dataset, SMALL, TRAINING, path, device="cuda", progress=False)
    assert load_checkpoint(path, "rssm_world_model")["step"] == TRAINING.steps
    assert all(parameter.is_cuda for parameter in model.parameters())


def test_reach_avoid_training_in_imagination_runs_on_cuda(tmp_path):
    env = cuda_imagination_env()
    networks = train_reach_avoid(env, SMOKE_REACH_AVOID, tmp_path / "f.pt", progress=False)
    td = env.reset()
    assert td.device.type == "cuda"
    assert torch.isfinite(networks.value(td)).all()
    loaded = load_safety_networks(tmp_path / "f.pt", device="cuda")
    torch.testing.assert_close(loaded.value(td), networks.value(td))
