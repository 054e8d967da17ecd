"""A recurrent state-space world model (RSSM) built from torchrl's model-based modules."""

from __future__ import annotations

from dataclasses import asdict

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Unbounded
from torchrl.modules import MLP, ObsDecoder, ObsEncoder, RSSMPosterior, RSSMPrior

from anysafe_trl.world_models.rssm_config import _DECODER_KERNELS, RSSMConfig

__all__ = ["RSSMConfig", "RSSMImagination", "RSSMWorldModel"]


class RSSMWorldModel(nn.Module):
    """World model with a continuous stochastic latent and a deterministic GRU state.

    Built from torchrl's `ObsEncoder`,
    `ObsDecoder` (with as many layers as the image size needs),
    `RSSMPrior` and `RSSMPosterior`, plus MLPs
    that encode and decode proprioception. Everything is TensorDict in, TensorDict out:

    - [`observe`][]: posterior latents of ``[B, T]`` windows. The latent at ``t`` has seen the
      observation at ``t`` and ``"prev_action"``, the action taken just before it (``a_{t-1}``);
      rows with ``"is_init"`` restart from a zero state.
    - [`imagine`][]: one prior step from a latent and an action.
    - [`encode_single`][]: the latent of single observations with no history (constraint
      images, grid states).
    - [`decode`][]: reconstructions of images and proprioception.

    Keys: ``"state"`` (stochastic state), ``"belief"`` (deterministic state) and ``"latent"``,
    the feature ``z = [state mean | belief]`` that downstream modules condition on.

    Args:
        config: the sizes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> window = TensorDict(
        ...     pixels=torch.randint(0, 256, (2, 5, 3, 64, 64), dtype=torch.uint8),
        ...     proprio=torch.rand(2, 5, 2), prev_action=torch.rand(2, 5, 1), batch_size=[2, 5])
        >>> model.observe(window)["latent"].shape
        torch.Size([2, 5, 12])
        >>> step = model.imagine(model.observe(window)[:, -1].set("action", torch.zeros(2, 1)))
        >>> step["latent"].shape
        torch.Size([2, 12])
    """

    def __init__(self, config: RSSMConfig) -> None:
        super().__init__()
        self.config = config
        colours = 1 if config.grayscale else 3
        self.image_encoder = ObsEncoder(
            channels=config.channels, num_layers=config.encoder_layers, in_channels=colours
        ).to(memory_format=torch.channels_last)
        image_embed = config.channels * 2 ** (config.encoder_layers - 1) * 4
        proprio_embed = config.hidden_dim // 4 if config.proprio_dim else 0
        self.proprio_encoder = (
            MLP(config.proprio_dim, proprio_embed, depth=1, num_cells=config.hidden_dim // 4)
            if config.proprio_dim
            else None
        )
        self.prior = RSSMPrior(
            Unbounded(config.action_dim),
            hidden_dim=config.hidden_dim,
            rnn_hidden_dim=config.deter_dim,
            state_dim=config.stoch_dim,
            scale_lb=config.min_std,
            action_dim=config.action_dim,
        )
        # torchrl's RSSMPrior sizes the first layer after the GRU by hidden_dim, but it reads the
        # belief, which has deter_dim entries: resize it so the two sizes can differ.
        self.prior.rnn_to_prior_projector[0] = nn.Linear(config.deter_dim, config.hidden_dim)
        self.posterior = RSSMPosterior(
            hidden_dim=config.hidden_dim,
            state_dim=config.stoch_dim,
            scale_lb=config.min_std,
            rnn_hidden_dim=config.deter_dim,
            obs_embed_dim=image_embed + proprio_embed,
        )
        self.image_decoder = _ObsDecoderFromVector(
            channels=config.channels,
            num_layers=len(_DECODER_KERNELS[config.target_size]),
            kernel_sizes=_DECODER_KERNELS[config.target_size],
            latent_dim=config.latent_dim,
            out_channels=colours,
        )
        self.proprio_decoder = (
            MLP(config.latent_dim, config.proprio_dim, depth=2, num_cells=config.hidden_dim)
            if config.proprio_dim
            else None
        )
        self.auxiliary_decoder = None
        if config.auxiliary_dim:
            self.auxiliary_decoder = MLP(
                config.latent_dim, config.auxiliary_dim, depth=2, num_cells=config.hidden_dim
            )
            self.register_buffer("auxiliary_mean", torch.zeros(config.auxiliary_dim))
            self.register_buffer("auxiliary_std", torch.ones(config.auxiliary_dim))

    @property
    def latent_dim(self) -> int:
        """Size of ``"latent"``."""
        return self.config.latent_dim

    @torch.no_grad()
    def set_auxiliary_statistics(self, targets: torch.Tensor) -> None:
        """Set the auxiliary head's output scale from training targets, ``[N, ...]`` per row.

        The head predicts ``(target - mean) / std`` of each entry, so that targets of any unit
        train alike; [`decode`][] returns predictions in the targets' units.
        """
        if self.auxiliary_decoder is None:
            raise ValueError("RSSMWorldModel: this model has no auxiliary head (auxiliary_dim 0).")
        targets = targets.flatten(1).float()
        if targets.shape[-1] != self.config.auxiliary_dim or len(targets) < 2:
            raise ValueError(
                f"RSSMWorldModel: auxiliary statistics need N >= 2 rows of "
                f"{self.config.auxiliary_dim} entries, got {tuple(targets.shape)}."
            )
        self.auxiliary_mean.copy_(targets.mean(0))
        self.auxiliary_std.copy_(targets.std(0).clamp(min=1e-6))

    def image_inputs(self, pixels: torch.Tensor) -> torch.Tensor:
        """What the image encoder reads: pixels scaled to ``[-0.5, 0.5]`` (gray if configured)."""
        self._check_pixels(pixels)
        if self.config.grayscale:
            return pixels.sum(-3, keepdim=True, dtype=torch.float32).mul_(1 / 765).sub_(0.5)
        return pixels.to(torch.float32).mul_(1 / 255).sub_(0.5)

    def image_targets(self, pixels: torch.Tensor) -> torch.Tensor:
        """What the image decoder reconstructs: the inputs, area-downsampled if configured."""
        images = self.image_inputs(pixels)
        size = self.config.target_size
        if size == self.config.image_size:
            return images
        flat = images.flatten(0, -4)
        return F.interpolate(flat, size=(size, size), mode="area").reshape(
            *images.shape[:-2], size, size
        )

    def _check_pixels(self, pixels: torch.Tensor) -> None:
        size = self.config.image_size
        if pixels.dtype != torch.uint8 or pixels.shape[-3:] != (3, size, size):
            raise ValueError(
                f"RSSMWorldModel: pixels must be uint8 [..., 3, {size}, {size}], "
                f"got {pixels.dtype} {tuple(pixels.shape)}."
            )

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Embeddings of ``[..., C, H, W]`` encoder inputs ([`image_inputs`][]), ``[..., E]``."""
        flat = images.reshape(-1, *images.shape[-3:]).contiguous(memory_format=torch.channels_last)
        return self.image_encoder(flat).reshape(*images.shape[:-3], -1)

    def embed(self, observations: TensorDictBase) -> torch.Tensor:
        """Embeddings of observations (``"pixels"`` and, if configured, ``"proprio"``)."""
        parts = [self.encode_images(self.image_inputs(_get(observations, "pixels")))]
        if self.proprio_encoder is not None:
            proprio = _get(observations, "proprio")
            if proprio.shape[-1] != self.config.proprio_dim:
                raise ValueError(
                    f"RSSMWorldModel: proprio must have {self.config.proprio_dim} entries, "
                    f"got shape {tuple(proprio.shape)}."
                )
            parts.append(self.proprio_encoder(proprio))
        embedding = torch.cat(parts, -1)
        # An exported program cannot raise on values: there a NaN latent makes a filter stop.
        if not torch.compiler.is_exporting() and not torch.isfinite(embedding).all():
            raise ValueError("RSSMWorldModel: observations contain NaN or inf.")
        return embedding

    def initial_state(
        self, batch_shape: torch.Size, device: torch.device | None = None
    ) -> TensorDict:
        """Zero ``"state"`` and ``"belief"`` for a batch."""
        device = device if device is not None else next(self.parameters()).device
        return TensorDict(
            state=torch.zeros(*batch_shape, self.config.stoch_dim, device=device),
            belief=torch.zeros(*batch_shape, self.config.deter_dim, device=device),
            batch_size=batch_shape,
            device=device,
        )

    def observe(
        self, window: TensorDictBase, start: TensorDictBase | None = None, *, sample: bool = True
    ) -> TensorDict:
        """Posterior latents of a ``[*batch, T]`` window of observations.

        Args:
            window: ``"pixels"``, ``"proprio"`` (if configured), ``"prev_action"`` and
                optionally ``"is_init"`` (restart from a zero state on those rows).
            start: ``"state"`` and ``"belief"`` before the window's first row. If ``None``, the
                window starts from a zero state and its first row is filtered as an episode's
                first row: its ``"prev_action"``, which acted on a state the window does not
                hold, is ignored (so training windows match [`encode_single`][]).
            sample: sample the stochastic states (training); ``False`` uses their means.

        Returns:
            A ``[*batch, T]`` tensordict with ``"state"``, ``"belief"``, ``"latent"``,
            ``"post_mean"``, ``"post_std"``, ``"prior_mean"`` and ``"prior_std"``.
        """
        *batch, steps = window.batch_size
        embedding = self.embed(window)
        actions = _get(window, "prev_action")
        if actions.shape[-1] != self.config.action_dim:
            raise ValueError(
                f"RSSMWorldModel: prev_action must have {self.config.action_dim} entries, "
                f"got shape {tuple(actions.shape)}."
            )
        restart = window.get("is_init", None)
        carry = (
            start if start is not None else self.initial_state(torch.Size(batch), embedding.device)
        )
        state, belief = carry["state"], carry["belief"]
        # Only the GRU and the posterior depend on the previous step. The posterior's first layer
        # reads [belief | embedding]: its embedding half, and the prior's head (which nothing in
        # the recursion reads), run once over the whole window instead of once per step.
        posterior_first, *posterior_rest = self.posterior.obs_rnn_to_post_projector
        belief_weight, embedding_weight = posterior_first.weight.split(
            [self.config.deter_dim, embedding.shape[-1]], dim=-1
        )
        embedded = F.linear(embedding, embedding_weight, posterior_first.bias)
        noise = (
            torch.randn(steps, *batch, self.config.stoch_dim, device=embedding.device)
            if sample
            else None
        )
        beliefs, states, post_means, post_stds = [], [], [], []
        for t in range(steps):
            action = actions[..., t, :]
            if t == 0 and start is None:
                action = torch.zeros_like(action)
            if restart is not None:
                keep = (~restart[..., t, :]).to(state.dtype)
                state, belief, action = state * keep, belief * keep, action * keep
            projected = self.prior.action_state_projector(torch.cat((state, action), -1))
            belief = self.prior.rnn(projected, belief)
            hidden = F.linear(belief, belief_weight) + embedded[..., t, :]
            for layer in posterior_rest:
                hidden = layer(hidden)
            post_mean, post_std = hidden
            state = post_mean if noise is None else post_mean + noise[t] * post_std
            beliefs.append(belief)
            states.append(state)
            post_means.append(post_mean)
            post_stds.append(post_std)
        out = TensorDict(
            state=torch.stack(states, -2),
            belief=torch.stack(beliefs, -2),
            post_mean=torch.stack(post_means, -2),
            post_std=torch.stack(post_stds, -2),
            batch_size=window.batch_size,
            device=embedding.device,
        )
        out["prior_mean"], out["prior_std"] = self.prior.rnn_to_prior_projector(out["belief"])
        out["latent"] = torch.cat((out["post_mean"], out["belief"]), -1)
        return out

    def imagine(self, tensordict: TensorDictBase, *, sample: bool = True) -> TensorDict:
        """One prior step: the next latent from ``"state"``, ``"belief"`` and ``"action"``.

        Args:
            tensordict: the current ``"state"``, ``"belief"`` and the ``"action"`` taken.
            sample: sample the next stochastic state; ``False`` uses the prior mean.

        Returns:
            The next ``"state"``, ``"belief"``, ``"latent"``, ``"prior_mean"`` and ``"prior_std"``.
        """
        action = _get(tensordict, "action")
        if action.shape[-1] != self.config.action_dim:
            raise ValueError(
                f"RSSMWorldModel: action must have {self.config.action_dim} entries, "
                f"got shape {tuple(action.shape)}."
            )
        state = _get(tensordict, "state")
        noise = None if sample else self._no_noise(state)
        prior_mean, prior_std, next_state, belief = self.prior(
            state, _get(tensordict, "belief"), action, noise=noise
        )
        return TensorDict(
            state=next_state,
            belief=belief,
            latent=torch.cat((prior_mean, belief), -1),
            prior_mean=prior_mean,
            prior_std=prior_std,
            batch_size=tensordict.batch_size,
            device=belief.device,
        )

    def encode_single(self, observations: TensorDictBase) -> TensorDict:
        """Latents of single observations with no history (deterministic).

        Each observation is filtered from a zero state with a zero previous action, as the first
        row of an episode is.

        Args:
            observations: ``"pixels"`` (and ``"proprio"`` if configured) of any batch shape.

        Returns:
            ``"state"``, ``"belief"`` and ``"latent"`` with the observations' batch shape.
        """
        window = observations.select(*self._observation_keys()).unsqueeze(-1)
        window["prev_action"] = torch.zeros(
            *window.batch_size, self.config.action_dim, device=window.device
        )
        return self.observe(window, sample=False).select("state", "belief", "latent").squeeze(-1)

    def decode(self, tensordict: TensorDictBase) -> TensorDict:
        """Reconstructions from ``"state"`` and ``"belief"``.

        Returns:
            ``"reco_pixels"`` (in the scale of [`image_targets`][]) and, if configured,
            ``"reco_proprio"`` and ``"reco_auxiliary"``.
        """
        state, belief = _get(tensordict, "state"), _get(tensordict, "belief")
        out = TensorDict(
            reco_pixels=self.decode_images(state, belief), batch_size=tensordict.batch_size
        )
        if self.proprio_decoder is not None:
            out["reco_proprio"] = self.proprio_decoder(torch.cat((state, belief), -1))
        if self.auxiliary_decoder is not None:
            standardised = self.auxiliary_decoder(torch.cat((state, belief), -1))
            out["reco_auxiliary"] = self.auxiliary_mean + self.auxiliary_std * standardised
        return out

    def decode_images(self, state: torch.Tensor, belief: torch.Tensor) -> torch.Tensor:
        """Reconstructed images ``[..., C, S, S]`` of ``[..., stoch]`` states and beliefs."""
        return self.image_decoder(state, belief)

    @torch.no_grad()
    def observe_episodes(self, rows: TensorDictBase, *, episodes_per_chunk: int = 64) -> TensorDict:
        """Deterministic posterior latents of every row of whole episodes, with their history.

        Args:
            rows: one row per observation, episodes contiguous (an ``"episode"`` entry), with
                the keys [`observe`][] reads.
            episodes_per_chunk: episodes filtered at once (memory against speed).

        Returns:
            ``"state"``, ``"belief"`` and ``"latent"`` for each row, in the rows' order.
        """
        lengths = torch.unique_consecutive(rows["episode"], return_counts=True)[1].tolist()
        keys = [*self._observation_keys(), "prev_action"]
        device = next(self.parameters()).device
        episodes = rows.select(*keys).split(lengths)
        pieces = []
        for first in range(0, len(episodes), episodes_per_chunk):
            chunk = episodes[first : first + episodes_per_chunk]
            longest = max(episode.shape[0] for episode in chunk)
            padded = torch.stack([_pad_rows(episode.to_tensordict(), longest) for episode in chunk])
            latents = self.observe(padded.to(device), sample=False)
            latents = latents.select("state", "belief", "latent")
            pieces.extend(latents[i, : episode.shape[0]] for i, episode in enumerate(chunk))
        return torch.cat(pieces)

    @staticmethod
    def _no_noise(state: torch.Tensor) -> torch.Tensor:
        """Zero noise: torchrl's prior and posterior then return their means and draw nothing."""
        return torch.zeros_like(state)

    def _observation_keys(self) -> list[str]:
        return ["pixels", "proprio"] if self.config.proprio_dim else ["pixels"]

    def extra_repr(self) -> str:
        """The configuration, shown by ``print(model)``."""
        return ", ".join(f"{key}={value}" for key, value in asdict(self.config).items())


class RSSMImagination(TensorDictModuleBase):
    """[`RSSMWorldModel.imagine`][] as a TensorDict module (for model-based environments).

    Reads ``"state"``, ``"belief"`` and ``"action"``; writes the next ``"state"``, ``"belief"``
    and ``"latent"`` in place.

    Args:
        world_model: the model.
        sample: sample the next stochastic state; ``False`` uses the prior mean.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = RSSMWorldModel(RSSMConfig(stoch_dim=4, deter_dim=8, hidden_dim=16, channels=4))
        >>> step = RSSMImagination(model, sample=False)
        >>> td = model.initial_state(torch.Size([3])).set("action", torch.zeros(3, 1))
        >>> step(td)["latent"].shape
        torch.Size([3, 12])
    """

    in_keys = ["state", "belief", "action"]
    out_keys = ["state", "belief", "latent"]

    def __init__(self, world_model: RSSMWorldModel, *, sample: bool = True) -> None:
        super().__init__()
        self.world_model = world_model
        self.sample = sample

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Advance ``tensordict`` by one imagined step."""
        step = self.world_model.imagine(tensordict, sample=self.sample)
        return tensordict.update(step.select(*self.out_keys))


class _ObsDecoderFromVector(ObsDecoder):
    """torchrl's `ObsDecoder` with the same parameters, computed faster on the CPU.

    - The first transposed convolution reads a 1 x 1 input: it is one matrix product of the
      input with the kernel.
    - The middle ones run on channels-last memory, where oneDNN's convolutions are fastest.
    - The last one has as many output channels as the image (1 or 3), which oneDNN computes
      slowly: it runs as a 3 x 3 convolution with four times as many outputs, one per phase of
      the stride, and a pixel shuffle ([`_stride_two_transposed`][]).
    """

    def forward(self, state: torch.Tensor, rnn_hidden: torch.Tensor) -> torch.Tensor:
        hidden = self.state_to_latent(torch.cat((state, rnn_hidden), -1))
        first, *middle, last = self.decoder
        images = hidden.reshape(-1, hidden.shape[-1]) @ first.weight.flatten(1)
        images = images.view(-1, *first.weight.shape[1:]) + first.bias.view(-1, 1, 1)
        images = images.contiguous(memory_format=torch.channels_last)
        for layer in middle:
            images = layer(images)
        images = _stride_two_transposed(images, last.weight, last.bias)
        return images.reshape(*hidden.shape[:-1], *images.shape[1:])


def _stride_two_transposed(
    inputs: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor
) -> torch.Tensor:
    """``F.conv_transpose2d(inputs, weight, bias, stride=2)`` as a convolution and a shuffle.

    Output pixel ``(2i + a, 2j + b)`` sums the inputs at ``(i - u, j - v)`` weighted by
    ``weight[..., 2u + a, 2v + b]``: for each phase ``(a, b)`` that is a correlation with the
    flipped sub-kernel, padded by its size minus one. An odd kernel is padded by a zero row and
    column, and the extra output row and column are cut off.
    """
    inputs_channels, outputs, size, _ = weight.shape
    odd = size % 2
    weight = F.pad(weight, (0, odd, 0, odd))
    half = (size + odd) // 2
    phases = (
        weight.view(inputs_channels, outputs, half, 2, half, 2)
        .permute(1, 3, 5, 0, 2, 4)
        .flip(-2, -1)
        .reshape(4 * outputs, inputs_channels, half, half)
    )
    images = F.pixel_shuffle(
        F.conv2d(inputs, phases, bias.repeat_interleave(4), padding=half - 1), 2
    )
    return images[..., : images.shape[-2] - odd, : images.shape[-1] - odd]


def _pad_rows(rows: TensorDictBase, length: int) -> TensorDictBase:
    """Repeat an episode's last row so that it has ``length`` rows (outputs there are dropped)."""
    missing = length - rows.shape[0]
    return rows if missing == 0 else torch.cat((rows, rows[-1:].expand(missing)))


def _get(tensordict: TensorDictBase, key: str) -> torch.Tensor:
    value = tensordict.get(key, None)
    if value is None:
        raise KeyError(
            f"RSSMWorldModel: the input has no {key!r} entry (it has {list(tensordict.keys())})."
        )
    return value
