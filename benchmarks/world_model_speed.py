"""World-model training and the filter update against the CPU's fp32 peak; batched imagination.

Run from the repository root: ``python -m benchmarks.world_model_speed``. For the Dubins and
Franka ``quick`` world models (one training step on a fixed random window batch) and for the
filter stage's reach-avoid update (`benchmarks.reach_avoid_update`'s networks and batches), at
one and two torch threads, it prints the FLOPs of one step, the steps per second, the FLOP/s
achieved and their share of the CPU's fp32 peak.

- FLOPs are those of the matrix products and convolutions of the reference step, counted with
  the formulas of torch's ``FlopCounterMode`` ([`FlopCount`][]): elementwise work and the
  optimiser are not counted, and a faster step that computes the same thing is credited with
  the same FLOPs.
- The peak is cores x fp32 FLOPs per cycle and core x the clock ``/proc/cpuinfo`` reports,
  with FLOPs per cycle from the CPU's family ([`cpu_peak`][]).
- ``--compare`` times the *reference* step against today's in fresh processes, alternating
  for ``--rounds`` rounds, and prints the ratio of the medians. The reference is the step as
  the library computed it before its CPU work: torchrl's prior and posterior stepped once per
  time step, contiguous convolutions, torchrl's ``ObsDecoder``, unfused Adam and glibc's default
  allocator ([`ReferenceRSSM`][]); for the filter update, a second actor pass for the
  saturation penalty and unfused Adam ([`ReferenceReachAvoidLoss`][]). Today's step is the same
  model, loss and batch.
- ``--profile`` prints where one step of each world model goes, by kind of operation.
- ``--imagination`` steps 256 imagined envs in one batch against a loop over single envs, both
  with the same model in this process.

Each timing runs in its own process, so the allocator setting of one cannot reach another.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from tensordict import TensorDict
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry
from torchrl.envs import StepCounter, TransformedEnv
from torchrl.modules import ObsDecoder
from torchrl.objectives import DDPGLoss

from anysafe_trl.allocator import reuse_freed_memory
from anysafe_trl.envs import LatentImaginationEnv
from anysafe_trl.objectives import ReachAvoidDDPGLoss
from anysafe_trl.world_models import RSSMConfig, RSSMWorldModel, RSSMWorldModelLoss

# The world models measured, each at its recipe's quick sizes and batch.
WORKLOADS = ("dubins", "franka_sweep", "filter_update")
VARIANTS = ("reference", "current")
# A filter update is ~20x shorter than a world-model step: time that many more of them.
FILTER_UPDATES_PER_STEP = 20


class ReferenceRSSM(RSSMWorldModel):
    """The RSSM as the library computed it before its CPU work; the same parameters.

    torchrl's `RSSMPrior` and `RSSMPosterior` run once per time step, whole; the encoder and
    decoder run on contiguous memory, the decoder through torchrl's own ``ObsDecoder.forward``;
    pixels are scaled with a division. It computes what [`RSSMWorldModel`][] computes up to
    rounding, which `tests/test_world_model_speed.py` checks.

    Args:
        config: the sizes.
    """

    def __init__(self, config: RSSMConfig) -> None:
        super().__init__(config)
        self.image_encoder.to(memory_format=torch.contiguous_format)

    def image_inputs(self, pixels: torch.Tensor) -> torch.Tensor:
        self._check_pixels(pixels)
        images = pixels.float() / 255.0 - 0.5
        return images.mean(-3, keepdim=True) if self.config.grayscale else images

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        return self.image_encoder(images)

    def decode_images(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        return ObsDecoder.forward(self.image_decoder, state, belief)

    def observe(self, window, start=None, *, sample: bool = True) -> TensorDict:
        *batch, steps = window.batch_size
        embedding = self.embed(window)
        actions, restart = window["prev_action"], window.get("is_init", None)
        carry = start if start is not None else self.initial_state(torch.Size(batch))
        state, belief = carry["state"], carry["belief"]
        outputs = []
        for t in range(steps):
            action = actions[..., t, :]
            if t == 0 and start is None:
                action = torch.zeros_like(action)
            if restart is not None:
                keep = (~restart[..., t, :]).to(state.dtype)
                state, belief, action = state * keep, belief * keep, action * keep
            prior_mean, prior_std, _, belief = self.prior(
                state, belief, action, noise=torch.zeros_like(state)
            )
            noise = None if sample else torch.zeros_like(state)
            post_mean, post_std, state = self.posterior(belief, embedding[..., t, :], noise=noise)
            outputs.append((state, belief, post_mean, post_std, prior_mean, prior_std))
        names = ("state", "belief", "post_mean", "post_std", "prior_mean", "prior_std")
        columns = zip(*outputs, strict=True)
        out = TensorDict(
            {name: torch.stack(values, -2) for name, values in zip(names, columns, strict=True)},
            batch_size=window.batch_size,
        )
        out["latent"] = torch.cat((out["post_mean"], out["belief"]), -1)
        return out


class ReferenceReachAvoidLoss(ReachAvoidDDPGLoss):
    """The reach-avoid loss as the library computed it before: the penalty's own actor pass.

    torchrl's actor loss runs as it is, and the saturation penalty runs the actor a second
    time on the same inputs; the values are the same as [`ReachAvoidDDPGLoss`][]'s.
    """

    def loss_actor(self, tensordict):
        return DDPGLoss.loss_actor(self, tensordict)

    def forward(self, tensordict):
        losses = super().forward(tensordict)
        inputs = tensordict.select(*self.actor_network.in_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network):
            pre_squash = self.actor_network(inputs).get(self.pre_squash_key)
        losses["loss_actor_saturation"] = self.saturation_penalty * pre_squash.pow(2).sum(-1).mean()
        return losses


def quick_world_model(recipe: str, variant: str = "current") -> tuple[RSSMWorldModel, int, int]:
    """A recipe's quick world model (seeded, untrained), its batch size and window length."""
    if recipe == "dubins":
        from recipes.dubins import PRESETS
    else:
        from recipes.franka_sweep import PRESETS
    stage = PRESETS["quick"][1].world_model
    config = replace(stage.model, image_size=64)
    torch.manual_seed(0)
    model = (ReferenceRSSM if variant == "reference" else RSSMWorldModel)(config)
    return model, stage.training.batch_size, stage.training.slice_len


def training_step(model: RSSMWorldModel, batch: int, length: int, *, fused: bool = True):
    """One training step of ``model`` on a fixed random window batch, as a callable.

    Args:
        model: the world model.
        batch: windows per step.
        length: rows per window.
        fused: use Adam's fused implementation, as `train_world_model` does.
    """
    size, config = model.config.image_size, model.config
    generator = torch.Generator().manual_seed(0)
    window = TensorDict(
        pixels=torch.randint(
            0, 256, (batch, length, 3, size, size), dtype=torch.uint8, generator=generator
        ),
        proprio=torch.rand(batch, length, config.proprio_dim, generator=generator),
        prev_action=torch.rand(batch, length, config.action_dim, generator=generator) * 2 - 1,
        batch_size=[batch, length],
    )
    loss = RSSMWorldModelLoss(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, fused=fused)

    def step() -> None:
        values = loss(window)
        optimizer.zero_grad()
        sum(value for key, value in values.items() if key.startswith("loss_")).backward()
        optimizer.step()

    return step


def training_steps_per_second(model: RSSMWorldModel, batch: int, length: int, steps: int) -> float:
    """Training steps per second of ``model`` after one warm-up step."""
    step = training_step(model, batch, length)
    step()
    start = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - start)


def filter_update(variant: str = "current"):
    """One reach-avoid update at the quick sizes (`benchmarks.reach_avoid_update`), a callable.

    The loss has the recipes' saturation penalty; the reference variant is
    [`ReferenceReachAvoidLoss`][] with unfused Adam.
    """
    from benchmarks.reach_avoid_update import apply_update, batch, make_loss
    from recipes.dubins.config import SATURATION_PENALTY

    loss, updater, optimisers = make_loss(
        "reach_avoid",
        fused=variant == "current",
        saturation_penalty=SATURATION_PENALTY,
        reach_avoid_loss=ReferenceReachAvoidLoss if variant == "reference" else ReachAvoidDDPGLoss,
    )
    samples = [batch(torch.Generator().manual_seed(i)) for i in range(4)]
    count = iter(range(10**9))
    return lambda: apply_update(loss, optimisers, updater, samples[next(count) % len(samples)])


def workload_step(workload: str, variant: str):
    """The step of a workload (see ``WORKLOADS``) in one variant, as a callable."""
    if workload == "filter_update":
        return filter_update(variant)
    model, batch, length = quick_world_model(workload, variant)
    return training_step(model, batch, length, fused=variant == "current")


class FlopCount(TorchDispatchMode):
    """Counts the FLOPs of the operators torch has a formula for (``flop_registry``).

    ``FlopCounterMode`` counts the same, but it also tracks modules, which fails on the
    parameter tensordicts a torchrl loss swaps into its networks.
    """

    def __init__(self) -> None:
        super().__init__()
        self.flops = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.flops += formula(*args, **kwargs, out_val=out)
        return out


def flops_per_step(workload: str) -> int:
    """Matrix-product and convolution FLOPs of the reference step of ``workload``."""
    step = workload_step(workload, "reference")
    with FlopCount() as counter:
        step()
    return counter.flops


def seconds_per_step(workload: str, variant: str, threads: int, steps: int) -> dict[str, float]:
    """Median seconds of a step after two warm-up steps, and the page faults of a step.

    Filter updates are timed in runs of ``FILTER_UPDATES_PER_STEP``. ``"faults"`` counts the
    minor page faults: pages the kernel had to map and zero for memory the step touched.
    """
    torch.set_num_threads(threads)
    if variant == "current":
        reuse_freed_memory()
    step = workload_step(workload, variant)
    repeats = FILTER_UPDATES_PER_STEP if workload == "filter_update" else 1
    for _ in range(2 * repeats):
        step()
    times = []
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(steps):
        start = time.perf_counter()
        for _ in range(repeats):
            step()
        times.append((time.perf_counter() - start) / repeats)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    return {"seconds": statistics.median(times), "faults": faults / (steps * repeats)}


def timed_in_child(workload: str, variant: str, threads: int, steps: int) -> dict[str, float]:
    """[`seconds_per_step`][] in a fresh Python process."""
    command = [sys.executable, "-m", "benchmarks.world_model_speed", "--child"]
    command += [workload, variant, str(threads), str(steps)]
    root = Path(__file__).resolve().parent.parent
    result = subprocess.run(command, capture_output=True, text=True, check=True, cwd=root)
    return json.loads(result.stdout.strip().splitlines()[-1])


@dataclass(frozen=True)
class CpuPeak:
    """A CPU's fp32 peak, from what it reports.

    Args:
        model: the CPU's model name.
        flops_per_cycle: fp32 FLOPs one core can finish per cycle.
        ghz: the clock, in GHz.
        basis: where ``flops_per_cycle`` comes from.
    """

    model: str
    flops_per_cycle: int
    ghz: float
    basis: str

    def gflops(self, cores: int) -> float:
        """Peak fp32 GFLOP/s of ``cores`` cores."""
        return cores * self.flops_per_cycle * self.ghz


def cpu_peak(cpuinfo: str | None = None) -> CpuPeak:
    """The fp32 peak of this machine's CPU from ``/proc/cpuinfo`` (or its text).

    FLOPs per cycle and core are FMA units x vector lanes x 2: AMD Zen 2, 3 and 4 (family 23
    from model 0x30, family 25) finish two 256-bit FMAs a cycle (Zen 4 splits 512-bit ones), so
    32; Zen 5 (family 26) 64; earlier Zen 16. Other CPUs are judged by their flags: AVX-512 64
    (two 512-bit FMA units), AVX2 with FMA 32, else 16.

    Args:
        cpuinfo: the text of ``/proc/cpuinfo``; read from the file when ``None``.

    Returns:
        The peak, with the basis it was judged on.

    Examples:
        >>> text = "vendor_id : AuthenticAMD\\ncpu family : 25\\nmodel : 1\\n"
        >>> text += "model name : AMD EPYC\\ncpu MHz : 2450.0\\nflags : fma avx2\\n"
        >>> peak = cpu_peak(text)
        >>> peak.flops_per_cycle, round(peak.gflops(2), 1)
        (32, 156.8)
    """
    if cpuinfo is None:
        cpuinfo = Path("/proc/cpuinfo").read_text()
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    family, model = int(fields.get("cpu family", "0")), int(fields.get("model", "0"))
    if fields.get("vendor_id") == "AuthenticAMD" and family in (23, 25, 26):
        per_cycle = {23: 32 if model >= 0x30 else 16, 25: 32, 26: 64}[family]
        basis = f"AMD family {family} model {model}"
    elif "avx512f" in flags:
        per_cycle, basis = 64, "AVX-512 flags, two FMA units assumed"
    elif {"avx2", "fma"} <= flags:
        per_cycle, basis = 32, "AVX2 and FMA flags"
    else:
        per_cycle, basis = 16, "no AVX2 flags"
    ghz = float(fields.get("cpu MHz", "0")) / 1000
    return CpuPeak(fields.get("model name", "unknown"), per_cycle, ghz, basis)


@torch.no_grad()
def imagined_steps_per_second(model: RSSMWorldModel, num_envs: int, horizon: int, batched: bool):
    """Imagined env steps per second, ``num_envs`` in one env or as single envs in a loop."""
    bank = model.initial_state(torch.Size([1024]))
    bank["state"].normal_()
    sizes = [num_envs] if batched else [1] * num_envs
    envs = [
        TransformedEnv(
            LatentImaginationEnv(model, bank, num_envs=size, seed=i), StepCounter(max_steps=horizon)
        )
        for i, size in enumerate(sizes)
    ]
    for env in envs:
        env.rollout(2)
    start = time.perf_counter()
    for env in envs:
        env.rollout(horizon)
    return num_envs * horizon / (time.perf_counter() - start)


# Operation kinds of the profile, by the aten operator's name.
_KINDS = {
    "convolutions": ("conv", "pixel_shuffle", "pixel_unshuffle"),
    "matrix products": ("aten::mm", "aten::addmm", "aten::bmm", "aten::linear", "aten::matmul"),
    "optimiser": ("_fused_adam", "_foreach"),
}


def profile_kinds(workload: str, threads: int) -> dict[str, float]:
    """Milliseconds of one step of ``workload`` by kind of operation, with the rest as overhead.

    Each aten operator's own time goes to its kind; what the step's wall time holds beyond
    all operators' own time is Python, autograd and tensordict work between them.
    """
    torch.set_num_threads(threads)
    reuse_freed_memory()
    step = workload_step(workload, "current")
    step()
    step()
    start = time.perf_counter()
    with torch.profiler.profile() as profiler:
        step()
    wall = (time.perf_counter() - start) * 1e3
    kinds = dict.fromkeys([*_KINDS, "elementwise, reductions and copies"], 0.0)
    for event in profiler.key_averages():
        if not event.key.startswith("aten::"):
            continue
        kind = next(
            (kind for kind, names in _KINDS.items() if any(n in event.key for n in names)),
            "elementwise, reductions and copies",
        )
        kinds[kind] += event.self_cpu_time_total / 1e3
    kinds["Python, autograd and tensordict"] = wall - sum(kinds.values())
    return kinds


def _print_speeds(workloads: list[str], threads: list[int], steps: int) -> None:
    peak = cpu_peak()
    print(f"CPU: {peak.model}, {peak.ghz:.2f} GHz, {peak.flops_per_cycle} fp32 FLOPs per cycle")
    print(f"  and core ({peak.basis}); torch {torch.__version__}")
    print("| workload | threads | GFLOP per step | steps/s | GFLOP/s | peak GFLOP/s | share |")
    print("|---|---|---|---|---|---|---|")
    for workload in workloads:
        flops = flops_per_step(workload)
        for count in threads:
            seconds = timed_in_child(workload, "current", count, steps)["seconds"]
            achieved = flops / seconds / 1e9
            print(
                f"| {workload} | {count} | {flops / 1e9:.2f} | {1 / seconds:.2f} | "
                f"{achieved:.1f} | {peak.gflops(count):.1f} | {achieved / peak.gflops(count):.0%} |"
            )


def _print_comparison(workloads: list[str], threads: list[int], steps: int, rounds: int) -> None:
    print(
        "| workload | threads | reference s/step | current s/step | speed-up | rounds "
        "| page faults per step, reference and current |"
    )
    print("|---|---|---|---|---|---|---|")
    for workload in workloads:
        for count in threads:
            runs = {variant: [] for variant in VARIANTS}
            for _ in range(rounds):
                for variant in VARIANTS:
                    runs[variant].append(timed_in_child(workload, variant, count, steps))
            times = {v: [run["seconds"] for run in runs[v]] for v in VARIANTS}
            ratios = [r / c for r, c in zip(times["reference"], times["current"], strict=True)]
            reference, current = (statistics.median(times[v]) for v in VARIANTS)
            faults = [statistics.median(run["faults"] for run in runs[v]) for v in VARIANTS]
            each = ", ".join(f"{ratio:.2f}" for ratio in ratios)
            print(
                f"| {workload} | {count} | {reference:.3f} | {current:.3f} | "
                f"{reference / current:.2f} | {each} | {faults[0]:,.0f}, {faults[1]:,.0f} |"
            )


def _print_profiles(workloads: list[str], threads: int) -> None:
    rows = {workload: profile_kinds(workload, threads) for workload in workloads}
    print(f"| kind ({threads} threads, ms of one step) | " + " | ".join(workloads) + " |")
    print("|---|" + "---|" * len(workloads))
    for kind in rows[workloads[0]]:
        cells = []
        for workload in workloads:
            total = sum(rows[workload].values())
            cells.append(f"{rows[workload][kind]:.1f} ({rows[workload][kind] / total:.0%})")
        print(f"| {kind} | " + " | ".join(cells) + " |")


def _print_imagination(num_envs: int, horizon: int) -> None:
    model, _, _ = quick_world_model("dubins")
    model.eval()
    batched = imagined_steps_per_second(model, num_envs, horizon, batched=True)
    looped = imagined_steps_per_second(model, num_envs, horizon, batched=False)
    print(f"imagination, {num_envs} envs in one batch: {batched:.0f} env steps/s")
    print(f"imagination, {num_envs} single envs in a loop: {looped:.0f} env steps/s")
    print(f"batched / looped: {batched / looped:.0f}x")


def main() -> None:
    """Print the table each option asks for."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS), choices=WORKLOADS)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--steps", type=int, default=8, help="timed steps per process")
    parser.add_argument("--compare", action="store_true")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--profile", action="store_true")
    parser.add_argument("--imagination", action="store_true")
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--child", nargs=4, metavar=("WORKLOAD", "VARIANT", "THREADS", "STEPS"))
    args = parser.parse_args()
    if args.child:
        workload, variant, count, steps = args.child
        print(json.dumps(seconds_per_step(workload, variant, int(count), int(steps))))
        return
    if args.imagination:
        _print_imagination(args.num_envs, args.horizon)
    elif args.profile:
        _print_profiles(args.workloads, max(args.threads))
    elif args.compare:
        _print_comparison(args.workloads, args.threads, args.steps, args.rounds)
    else:
        _print_speeds(args.workloads, args.threads, args.steps)


if __name__ == "__main__":
    main()
