"""The Dubins car benchmark as a batched TorchRL environment."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from anysafe_trl.tasks.dubins.rendering import render_dubins

__all__ = ["DubinsCarEnv", "DubinsCarParams", "dubins_step"]


@dataclass(frozen=True)
class DubinsCarParams:
    """Physical, rendering and reset parameters of the Dubins car benchmark.

    Args:
        speed: constant forward speed ``v`` in m/s.
        dt: Euler time step in seconds.
        max_turn_rate: turn rate in rad/s reached at action ``+-1``.
        half_width: the arena is ``[-half_width, half_width]^2``; leaving it terminates the
            episode (it is not a failure). The image shows exactly this square.
        image_size: side ``H = W`` of the rendered RGB image.
        max_steps: an episode is truncated after this many steps.
        start_half_width: reset positions are drawn from ``U[-start_half_width,
            start_half_width]^2``.
        heading_noise_std: reset headings are ``atan2(-y, -x) + N(0, heading_noise_std^2)``,
            roughly toward the centre.

    Examples:
        >>> params = DubinsCarParams(image_size=128)
        >>> params.image_size, params.speed
        (128, 1.0)
        >>> DubinsCarParams(dt=0.0)
        Traceback (most recent call last):
        ...
        ValueError: DubinsCarParams: dt must be positive, got 0.0.
    """

    speed: float = 1.0
    dt: float = 0.05
    max_turn_rate: float = 1.25
    half_width: float = 1.5
    image_size: int = 64
    max_steps: int = 100
    start_half_width: float = 1.4
    heading_noise_std: float = 1.0

    def __post_init__(self) -> None:
        for name in ("speed", "dt", "max_turn_rate", "half_width", "start_half_width"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"DubinsCarParams: {name} must be positive, got {value}.")
        if self.start_half_width > self.half_width:
            raise ValueError(
                f"DubinsCarParams: start_half_width ({self.start_half_width}) must not exceed "
                f"half_width ({self.half_width}), or episodes would start outside the arena."
            )
        if not (math.isfinite(self.heading_noise_std) and self.heading_noise_std >= 0):
            raise ValueError(
                "DubinsCarParams: heading_noise_std must be finite and >= 0, "
                f"got {self.heading_noise_std}."
            )
        if not isinstance(self.image_size, int) or not 8 <= self.image_size <= 1024:
            raise ValueError(
                f"DubinsCarParams: image_size must be an int in [8, 1024], got {self.image_size!r}."
            )
        if not isinstance(self.max_steps, int) or self.max_steps < 1:
            raise ValueError(
                f"DubinsCarParams: max_steps must be an int >= 1, got {self.max_steps!r}."
            )


def dubins_step(state: torch.Tensor, action: torch.Tensor, params: DubinsCarParams) -> torch.Tensor:
    """One Euler step of the Dubins car, using the heading before the step.

    Args:
        state: ``(x, y, theta)`` of shape ``[*batch, 3]``.
        action: normalised turn command in ``[-1, 1]`` of shape ``[*batch, 1]``; values outside
            are clipped.
        params: the car's parameters.

    Returns:
        The next state, with the heading wrapped to ``[-pi, pi)``.

    Examples:
        >>> import torch
        >>> dubins_step(torch.zeros(1, 3), torch.ones(1, 1), DubinsCarParams())
        tensor([[0.0500, 0.0000, 0.0625]])
    """
    x, y, theta = state.unbind(-1)
    turn = params.max_turn_rate * action.clamp(-1.0, 1.0).squeeze(-1)
    distance = params.dt * params.speed
    next_theta = torch.remainder(theta + params.dt * turn + math.pi, 2 * math.pi) - math.pi
    return torch.stack((x + distance * theta.cos(), y + distance * theta.sin(), next_theta), -1)


class DubinsCarEnv(EnvBase):
    """Many Dubins cars stepped as one tensor, observed through rendered images.

    The state ``(x, y, theta)`` follows [`dubins_step`][]. The action is a turn command in
    ``[-1, 1]`` scaled to ``max_turn_rate``. Leaving the arena sets ``terminated`` (the car is
    gone, not failed); reaching ``max_steps`` sets ``truncated``.

    Observations:

    - ``"pixels"``: ``uint8 [3, H, W]`` image from
      [`render_dubins`][anysafe_trl.tasks.dubins.render_dubins] (only when ``from_pixels=True``);
    - ``"proprio"``: ``(cos theta, sin theta)``;
    - ``"state"``: the privileged ``(x, y, theta)``, for labels and evaluation only;
    - ``"step_count"``: steps since the last reset.

    The environment is stateless between calls: ``"state"`` and ``"step_count"`` are read
    from the input tensordict, so ``env.reset(td, set_state=True)`` starts episodes from the
    states given in ``td["state"]``. There is no reward: safety margins are written by
    transforms.

    Args:
        num_envs: number of cars in the batch.
        from_pixels: render ``"pixels"`` at every step; turn off for fast state-only rollouts.
        device: device of the simulation.
        seed: seed of the environment's random generator (reset states).
        **params: fields of [`DubinsCarParams`][].

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = DubinsCarEnv(num_envs=4, image_size=32, seed=0)
        >>> check_env_specs(env)
        >>> rollout = env.rollout(5)
        >>> rollout["pixels"].shape
        torch.Size([4, 5, 3, 32, 32])
        >>> rollout["next", "state"].shape
        torch.Size([4, 5, 3])
    """

    _supports_set_state = True

    def __init__(
        self,
        num_envs: int = 1,
        *,
        from_pixels: bool = True,
        device: torch.device | str | None = None,
        seed: int | None = None,
        **params: float | int,
    ) -> None:
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"DubinsCarEnv: num_envs must be an int >= 1, got {num_envs!r}.")
        self.params = DubinsCarParams(**params)
        self.from_pixels = from_pixels
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self._make_specs()
        self._generator = torch.Generator(device=self.device)
        self.set_seed(
            seed if seed is not None else int(torch.empty((), dtype=torch.int64).random_())
        )

    def _make_specs(self) -> None:
        shape = self.batch_size
        size = self.params.image_size
        observations = Composite(
            proprio=Bounded(-1.0, 1.0, (*shape, 2), device=self.device),
            state=Unbounded((*shape, 3), device=self.device),
            step_count=Bounded(
                0, self.params.max_steps, (*shape, 1), dtype=torch.int64, device=self.device
            ),
            shape=shape,
            device=self.device,
        )
        if self.from_pixels:
            observations["pixels"] = Bounded(
                0, 255, (*shape, 3, size, size), dtype=torch.uint8, device=self.device
            )
        self.observation_spec = observations
        self.state_spec = Composite(
            state=observations["state"].clone(),
            step_count=observations["step_count"].clone(),
            shape=shape,
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 1), device=self.device)
        self.reward_spec = Composite(shape=shape, device=self.device)
        flag = Categorical(2, (*shape, 1), dtype=torch.bool, device=self.device)
        self.full_done_spec = Composite(
            done=flag,
            terminated=flag.clone(),
            truncated=flag.clone(),
            shape=shape,
            device=self.device,
        )

    def render(self, state: torch.Tensor) -> torch.Tensor:
        """Render any batch of ``(x, y, theta)`` states with this environment's settings.

        Args:
            state: states of shape ``[*batch, 3]``.

        Returns:
            ``uint8`` images of shape ``[*batch, 3, H, W]``.
        """
        return render_dubins(state, self.params.image_size, self.params.half_width)

    def _observe(self, state: torch.Tensor, step_count: torch.Tensor) -> TensorDict:
        out = TensorDict(
            proprio=torch.stack((state[..., 2].cos(), state[..., 2].sin()), -1),
            state=state,
            step_count=step_count,
            batch_size=self.batch_size,
            device=self.device,
        )
        if self.from_pixels:
            out["pixels"] = self.render(state)
        return out

    def _sample_states(self) -> torch.Tensor:
        n, p = self.batch_size.numel(), self.params
        uniform = torch.rand((n, 2), generator=self._generator, device=self.device)
        xy = (2.0 * uniform - 1.0) * p.start_half_width
        noise = torch.randn((n,), generator=self._generator, device=self.device)
        theta = torch.atan2(-xy[:, 1], -xy[:, 0]) + p.heading_noise_std * noise
        theta = torch.remainder(theta + math.pi, 2 * math.pi) - math.pi
        return torch.cat((xy, theta.unsqueeze(-1)), -1).reshape(*self.batch_size, 3)

    def _given_states(self, tensordict: TensorDictBase) -> torch.Tensor:
        state = tensordict.get("state", None)
        if state is None:
            raise KeyError('DubinsCarEnv.reset(set_state=True) needs a "state" entry.')
        if state.shape != (*self.batch_size, 3):
            raise ValueError(
                f"DubinsCarEnv.reset: state must have shape {(*self.batch_size, 3)}, "
                f"got {tuple(state.shape)}."
            )
        if not torch.isfinite(state).all():
            raise ValueError("DubinsCarEnv.reset: state contains NaN or inf.")
        return state.to(self.device, torch.float32)

    def _reset(
        self, tensordict: TensorDictBase | None, set_state: bool = False, **kwargs
    ) -> TensorDict:
        if set_state:
            state = self._given_states(tensordict)
        else:
            state = self._sample_states()
        step_count = torch.zeros((*self.batch_size, 1), dtype=torch.int64, device=self.device)
        out = self._observe(state, step_count)
        flag = torch.zeros((*self.batch_size, 1), dtype=torch.bool, device=self.device)
        out.update(done=flag, terminated=flag.clone(), truncated=flag.clone())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        state = dubins_step(tensordict["state"], tensordict["action"], self.params)
        step_count = tensordict["step_count"] + 1
        terminated = (state[..., :2].abs() > self.params.half_width).any(-1, keepdim=True)
        truncated = step_count >= self.params.max_steps
        out = self._observe(state, step_count)
        out.update(done=terminated | truncated, terminated=terminated, truncated=truncated)
        return out

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(int(seed) % (2**63))
