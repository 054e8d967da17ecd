"""Vectorised, anti-aliased torch renderer for the Dubins car picture."""

from __future__ import annotations

import math

import torch

__all__ = ["DubinsCarSprite", "render_dubins"]

# Shading needs a few float tensors of ``batch * patch**2`` elements; batches are split so that
# one chunk stays near this many pixels.
_PIXELS_PER_CHUNK = 1 << 23


class DubinsCarSprite:
    """Geometry of the car picture, in metres.

    The car is a filled dot at its position plus an arrow along its heading whose tip lies
    ``arrow_length`` metres from the centre.

    Args:
        dot_radius: radius of the dot.
        arrow_length: distance from the car's centre to the arrow tip.
        shaft_half_width: half width of the arrow shaft.
        head_length: length of the arrow head along the heading.
        head_half_width: half width of the arrow head at its base.

    Examples:
        >>> sprite = DubinsCarSprite()
        >>> sprite.arrow_length
        0.33
    """

    def __init__(
        self,
        dot_radius: float = 0.1,
        arrow_length: float = 0.33,
        shaft_half_width: float = 0.03,
        head_length: float = 0.13,
        head_half_width: float = 0.09,
    ) -> None:
        sizes = dict(
            dot_radius=dot_radius,
            arrow_length=arrow_length,
            shaft_half_width=shaft_half_width,
            head_length=head_length,
            head_half_width=head_half_width,
        )
        for name, value in sizes.items():
            if not value > 0:
                raise ValueError(f"DubinsCarSprite: {name} must be positive, got {value}.")
        if head_length >= arrow_length:
            raise ValueError(
                f"DubinsCarSprite: head_length ({head_length}) must be shorter than "
                f"arrow_length ({arrow_length})."
            )
        self.dot_radius = dot_radius
        self.arrow_length = arrow_length
        self.shaft_half_width = shaft_half_width
        self.head_length = head_length
        self.head_half_width = head_half_width

    @property
    def extent(self) -> float:
        """Radius of the smallest disk around the car's centre that holds the whole sprite."""
        head_corner = math.hypot(self.arrow_length - self.head_length, self.head_half_width)
        return max(self.dot_radius, self.arrow_length, head_corner)

    def signed_distance(self, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Signed distance (metres, negative inside) to the sprite in the car's frame.

        Args:
            u: coordinate along the heading, relative to the car's centre.
            v: coordinate to the left of the heading.

        Returns:
            The distance to the union of dot, shaft and head, shaped like ``u``.
        """
        dot = torch.hypot(u, v) - self.dot_radius
        head_base = self.arrow_length - self.head_length
        along_shaft = u.clamp(0.0, head_base)
        shaft = torch.hypot(u - along_shaft, v) - self.shaft_half_width
        # The head is the triangle tip (L, 0), base (L - h, +-w): inside all three half-planes.
        side_norm = math.hypot(self.head_half_width, self.head_length)
        tip_offset = self.head_half_width * (u - self.arrow_length)
        head = torch.maximum(
            head_base - u,
            (tip_offset + self.head_length * v.abs()) / side_norm,
        )
        return torch.minimum(torch.minimum(dot, shaft), head)


def render_dubins(
    states: torch.Tensor,
    image_size: int = 64,
    half_width: float = 1.5,
    sprite: DubinsCarSprite | None = None,
) -> torch.Tensor:
    """Render Dubins car states as RGB images: a black car on a white background.

    The image covers the square ``[-half_width, half_width]^2``, with ``+y`` pointing up.
    Edges are anti-aliased with a one-pixel linear ramp of the signed distance, so that a
    sub-pixel move of the car changes the image.

    Args:
        states: ``(x, y, theta)`` states of shape ``[*batch, 3]``.
        image_size: side ``H = W`` of the square image in pixels.
        half_width: half side of the rendered square, in metres.
        sprite: car geometry; the default [`DubinsCarSprite`][] when ``None``.

    Returns:
        A ``uint8`` tensor of shape ``[*batch, 3, H, W]`` on the device of ``states``.

    Examples:
        >>> import torch
        >>> images = render_dubins(torch.tensor([[0.0, 0.0, 0.0], [1.0, -0.5, 1.57]]), 32)
        >>> images.shape, images.dtype
        (torch.Size([2, 3, 32, 32]), torch.uint8)
        >>> bool(images[0, 0, 16, 16] < 64)  # the first car darkens the middle of its image
        True
    """
    if states.shape[-1:] != (3,):
        raise ValueError(
            "render_dubins: states must have shape [..., 3] (x, y, theta), "
            f"got {tuple(states.shape)}."
        )
    if not isinstance(image_size, int) or image_size < 8:
        raise ValueError(f"render_dubins: image_size must be an int >= 8, got {image_size!r}.")
    if not half_width > 0:
        raise ValueError(f"render_dubins: half_width must be positive, got {half_width}.")
    if not torch.isfinite(states).all():
        raise ValueError("render_dubins: states contain NaN or inf.")
    sprite = sprite if sprite is not None else DubinsCarSprite()
    batch_shape = states.shape[:-1]
    flat = states.reshape(-1, 3).to(torch.float32)
    pixel = 2.0 * half_width / image_size
    # Only a square patch around each car can be dark: shade it, then scatter it into a white
    # canvas. Patches are kept inside the image; for a car near or past the border they still
    # cover every image pixel the sprite can reach, since the sprite fits in half a patch.
    patch = min(image_size, math.ceil(2 * sprite.extent / pixel) + 4)
    offsets = torch.arange(patch, device=states.device)
    canvas = torch.full(
        (flat.shape[0], image_size * image_size), 255, dtype=torch.uint8, device=states.device
    )
    chunk = max(1, _PIXELS_PER_CHUNK // (patch * patch))
    for start in range(0, flat.shape[0], chunk):
        x, y, theta = flat[start : start + chunk].unbind(-1)
        first_col = ((x + half_width) / pixel - 0.5 - patch // 2).round()
        first_row = ((half_width - y) / pixel - 0.5 - patch // 2).round()
        cols = first_col.clamp(0, image_size - patch).long()[:, None] + offsets  # [n, patch]
        rows = first_row.clamp(0, image_size - patch).long()[:, None] + offsets
        dx = (-half_width + pixel * (cols + 0.5) - x[:, None])[:, None, :]  # [n, 1, patch]
        dy = (half_width - pixel * (rows + 0.5) - y[:, None])[:, :, None]  # [n, patch, 1]
        cos, sin = theta.cos()[:, None, None], theta.sin()[:, None, None]
        coverage = 0.5 - sprite.signed_distance(dx * cos + dy * sin, dy * cos - dx * sin) / pixel
        shade = (255.0 * (1.0 - coverage.clamp_(0.0, 1.0))).round_().to(torch.uint8)
        index = (rows[:, :, None] * image_size + cols[:, None, :]).flatten(1)
        canvas[start : start + chunk].scatter_(1, index, shade.flatten(1))
    rgb = canvas.view(-1, 1, image_size, image_size).expand(-1, 3, -1, -1).contiguous()
    return rgb.reshape(*batch_shape, 3, image_size, image_size)
