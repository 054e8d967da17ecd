"""The world model's fast CPU paths compute what torchrl's modules compute, step by step."""

from __future__ import annotations

import platform

import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from anysafe_trl.allocator import reuse_freed_memory
from anysafe_trl.modules import make_constraint_actor, make_constraint_critic
from anysafe_trl.objectives import ReachAvoidDDPGLoss
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel, RSSMWorldModelLoss
from anysafe_trl.world_models.rssm import _stride_two_transposed
from benchmarks.world_model_speed import ReferenceReachAvoidLoss, ReferenceRSSM, cpu_peak

CONFIGS = {
    "gray, 32 px reconstruction": RSSMConfig(
        stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4, grayscale=True, reconstruction_size=32
    ),
    "colour, full-size reconstruction": RSSMConfig(
        stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4, proprio_dim=3, action_dim=2
    ),
}


def _window(config: RSSMConfig, batch: int = 4, steps: int = 6) -> TensorDict:
    generator = torch.Generator().manual_seed(0)
    size = config.image_size
    window = TensorDict(
        pixels=torch.randint(0, 256, (batch, steps, 3, size, size), dtype=torch.uint8),
        prev_action=torch.rand(batch, steps, config.action_dim, generator=generator) * 2 - 1,
        is_init=torch.zeros(batch, steps, 1, dtype=torch.bool),
        batch_size=[batch, steps],
    )
    window["is_init"][1, 3] = True  # one row restarts mid-window
    if config.proprio_dim:
        window["proprio"] = torch.rand(batch, steps, config.proprio_dim, generator=generator)
    return window


def _pair(config: RSSMConfig) -> tuple[RSSMWorldModel, ReferenceRSSM]:
    torch.manual_seed(0)
    model = RSSMWorldModel(config)
    reference = ReferenceRSSM(config)
    reference.load_state_dict(model.state_dict())
    return model, reference


@pytest.mark.parametrize("name", CONFIGS)
def test_observe_and_decode_match_torchrl_stepped_per_time_step(name):
    model, reference = _pair(CONFIGS[name])
    window = _window(model.config)
    start = model.initial_state(torch.Size([4])).apply(torch.randn_like)
    for kwargs in ({}, {"start": start}):
        fast = model.observe(window, sample=False, **kwargs)
        slow = reference.observe(window, sample=False, **kwargs)
        for key in ("state", "belief", "latent", "post_std", "prior_mean", "prior_std"):
            torch.testing.assert_close(fast[key], slow[key], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(
            model.decode(fast)["reco_pixels"], reference.decode(slow)["reco_pixels"]
        )


@pytest.mark.parametrize("name", CONFIGS)
def test_loss_gradients_match_the_reference(name):
    model, reference = _pair(CONFIGS[name])
    window = _window(model.config)
    for network in (model, reference):
        torch.manual_seed(1)  # the same noise: 4 x 4 draws a step, in the same order
        values = RSSMWorldModelLoss(network, foreground_weight=5.0)(window)
        sum(value for key, value in values.items() if key.startswith("loss_")).backward()
    gradients = dict(reference.named_parameters())
    for key, parameter in model.named_parameters():
        torch.testing.assert_close(parameter.grad, gradients[key].grad, rtol=1e-4, atol=1e-5)


def test_the_saturation_penalty_shares_the_actor_pass_with_the_same_gradients():
    gradients = []
    for loss_class in (ReachAvoidDDPGLoss, ReferenceReachAvoidLoss):
        torch.manual_seed(0)
        actor = make_constraint_actor(6, 6, 1, hidden=(16, 16), constraint_embed=8)
        critic = make_constraint_critic(6, 6, 1, hidden=(16, 16), constraint_embed=8)
        loss = loss_class(actor, critic, saturation_penalty=0.5)
        generator = torch.Generator().manual_seed(1)
        flags = torch.zeros(8, 1, dtype=torch.bool)
        batch = TensorDict(
            latent=torch.randn(8, 6, generator=generator),
            constraint=torch.randn(8, 6, generator=generator),
            action=torch.rand(8, 1, generator=generator) * 2 - 1,
            next=TensorDict(
                latent=torch.randn(8, 6, generator=generator),
                constraint=torch.randn(8, 6, generator=generator),
                margin=torch.randn(8, 1, generator=generator),
                done=flags,
                terminated=flags.clone(),
                batch_size=[8],
            ),
            batch_size=[8],
        )
        values = loss(batch)
        assert values["loss_actor_saturation"] > 0
        sum(value for key, value in values.items() if key.startswith("loss_")).backward()
        gradients.append([p.grad for p in loss.actor_network_params.values(True, True)])
    for fast, reference in zip(*gradients, strict=True):
        torch.testing.assert_close(fast, reference)


def test_the_fast_model_keeps_torchrl_parameter_names():
    model, reference = _pair(CONFIGS["colour, full-size reconstruction"])
    assert model.state_dict().keys() == reference.state_dict().keys()
    assert model.image_encoder.encoder[0].weight.is_contiguous(memory_format=torch.channels_last)


@pytest.mark.parametrize("kernel", [5, 6])
@pytest.mark.parametrize("outputs", [1, 3, 8])
def test_stride_two_transposed_is_conv_transpose(kernel, outputs):
    generator = torch.Generator().manual_seed(kernel * outputs)
    inputs = torch.randn(2, 4, 7, 7, generator=generator)
    weight = torch.randn(4, outputs, kernel, kernel, generator=generator)
    bias = torch.randn(outputs, generator=generator)
    expected = F.conv_transpose2d(inputs, weight, bias, stride=2)
    torch.testing.assert_close(_stride_two_transposed(inputs, weight, bias), expected)


def test_cpu_peak_reads_the_family_and_the_flags():
    def info(vendor, family, model, flags, mhz="2000.0"):
        return (
            f"vendor_id\t: {vendor}\ncpu family\t: {family}\nmodel\t\t: {model}\n"
            f"model name\t: X\ncpu MHz\t\t: {mhz}\nflags\t\t: {flags}\n"
        )

    assert cpu_peak(info("AuthenticAMD", 25, 17, "avx2 fma avx512f")).flops_per_cycle == 32
    assert cpu_peak(info("AuthenticAMD", 23, 1, "avx2 fma")).flops_per_cycle == 16
    assert cpu_peak(info("AuthenticAMD", 26, 2, "avx2 fma avx512f")).flops_per_cycle == 64
    assert cpu_peak(info("GenuineIntel", 6, 143, "avx2 fma avx512f")).flops_per_cycle == 64
    assert cpu_peak(info("GenuineIntel", 6, 60, "avx2 fma")).flops_per_cycle == 32
    assert cpu_peak(info("GenuineIntel", 6, 60, "sse4_2", "3000.0")).gflops(2) == 96.0


@pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc", reason="glibc only"
)
def test_reuse_freed_memory_takes_on_glibc():
    assert reuse_freed_memory() is True
