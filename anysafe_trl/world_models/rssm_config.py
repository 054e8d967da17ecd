"""The sizes of an RSSM world model and the image sizes its decoder supports."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["RSSMConfig"]

# Transposed-conv kernel sizes that take torchrl's ObsDecoder from 1x1 to each image size (and,
# with as many stride-2 convolutions, ObsEncoder from that size down to 2x2).
_DECODER_KERNELS = {32: [5, 6, 6], 64: [5, 5, 6, 6], 128: [5, 5, 5, 6, 6]}


@dataclass(frozen=True)
class RSSMConfig:
    """Sizes of an [`RSSMWorldModel`][].

    Args:
        image_size: side of the square input images (32, 64 or 128).
        reconstruction_size: side of the reconstructed images, at most ``image_size``; targets
            are area-downsampled inputs. A smaller one makes the decoder much cheaper while
            anti-aliased images keep sub-pixel positions in their gray levels. ``None``: as the
            input.
        proprio_dim: size of the proprioception vector (0 for none).
        auxiliary_dim: size of a vector the model learns to predict from its latent but never
            reads (0 for none): privileged training labels, such as object positions, that
            make the latent hold what small objects would otherwise not buy in reconstruction
            error. Only images and proprioception are encoded, at training and at runtime.
            The head predicts in units of the target's spread
            ([`RSSMWorldModel.set_auxiliary_statistics`][]).
        action_dim: size of the action.
        stoch_dim: size of the continuous stochastic state.
        deter_dim: size of the deterministic GRU state.
        hidden_dim: width of the prior, posterior and proprioception networks.
        channels: channels of the first encoder layer (doubled at each layer).
        grayscale: encode and reconstruct the mean of the colour channels only (for images that
            are gray anyway, such as the Dubins car's: a third of the cost).
        min_std: lower bound of the stochastic state's standard deviation.

    Examples:
        >>> RSSMConfig(stoch_dim=32, deter_dim=512).latent_dim
        544
    """

    image_size: int = 64
    reconstruction_size: int | None = None
    proprio_dim: int = 2
    auxiliary_dim: int = 0
    action_dim: int = 1
    stoch_dim: int = 32
    deter_dim: int = 512
    hidden_dim: int = 512
    channels: int = 32
    grayscale: bool = False
    min_std: float = 0.1

    def __post_init__(self) -> None:
        if self.image_size not in _DECODER_KERNELS:
            raise ValueError(
                f"RSSMConfig: image_size must be one of {sorted(_DECODER_KERNELS)}, "
                f"got {self.image_size}."
            )
        size = self.reconstruction_size
        if size is not None and (size not in _DECODER_KERNELS or size > self.image_size):
            raise ValueError(
                f"RSSMConfig: reconstruction_size must be one of {sorted(_DECODER_KERNELS)} and at "
                f"most image_size ({self.image_size}), got {size}."
            )
        for name in ("action_dim", "stoch_dim", "deter_dim", "hidden_dim", "channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"RSSMConfig: {name} must be >= 1, got {getattr(self, name)}.")
        for name in ("proprio_dim", "auxiliary_dim"):
            if getattr(self, name) < 0:
                raise ValueError(f"RSSMConfig: {name} must be >= 0, got {getattr(self, name)}.")

    @property
    def latent_dim(self) -> int:
        """Size of the latent feature ``z = [stoch | deter]``."""
        return self.stoch_dim + self.deter_dim

    @property
    def encoder_layers(self) -> int:
        """Number of stride-2 convolutions: the image shrinks to 2 x 2."""
        return len(_DECODER_KERNELS[self.image_size])

    @property
    def target_size(self) -> int:
        """Side of the reconstructed images."""
        return self.reconstruction_size or self.image_size
