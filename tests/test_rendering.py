import pytest
import torch

from anysafe_trl.tasks.dubins import DubinsCarSprite, render_dubins


@pytest.mark.parametrize("size", [64, 128])
def test_shape_dtype_and_batch_dims(size):
    images = render_dubins(torch.zeros(2, 3, 3), size)
    assert images.shape == (2, 3, 3, size, size)
    assert images.dtype == torch.uint8


def test_white_background_black_car_identical_channels():
    image = render_dubins(torch.zeros(3), 64)
    assert torch.equal(image[0], image[1]) and torch.equal(image[1], image[2])
    assert image[0, 31:33, 31:33].max() == 0
    assert image[0, :5, :5].min() == 255


def test_half_pixel_move_changes_the_image():
    pixel = 3.0 / 64
    states = torch.tensor(
        [[0.1, 0.2, 0.3], [0.1 + pixel / 2, 0.2, 0.3], [0.1, 0.2 + pixel / 2, 0.3]]
    )
    images = render_dubins(states, 64)
    assert not torch.equal(images[0], images[1])
    assert not torch.equal(images[0], images[2])


def test_small_turn_changes_the_image():
    images = render_dubins(torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.05]]), 64)
    assert not torch.equal(images[0], images[1])


def pixel_of(x, y, size=64, half_width=1.5):
    scale = size / (2 * half_width)
    return int((half_width - y) * scale), int((x + half_width) * scale)


def test_arrow_points_along_the_heading_and_y_points_up():
    image = render_dubins(torch.tensor([0.0, 0.5, 0.0]), 64)[0]
    ahead, behind = pixel_of(0.27, 0.5), pixel_of(-0.27, 0.5)
    assert image[ahead] < 128 and image[behind] == 255
    assert image[pixel_of(0.0, 0.5)] == 0 and image[pixel_of(0.0, -0.5)] == 255
    up = render_dubins(torch.tensor([0.0, 0.0, torch.pi / 2]), 64)[0]
    assert up[pixel_of(0.0, 0.27)] < 128 and up[pixel_of(0.0, -0.27)] == 255


def full_grid_reference(states, size, half_width=1.5):
    """Shade every pixel of the image: slow, obviously complete."""
    sprite = DubinsCarSprite()
    pixel = 2 * half_width / size
    centres = -half_width + pixel * (torch.arange(size) + 0.5)
    gx, gy = centres.view(1, 1, size), centres.flip(0).view(1, size, 1)
    x, y, theta = (c.view(-1, 1, 1) for c in states.unbind(-1))
    dx, dy = gx - x, gy - y
    u, v = dx * theta.cos() + dy * theta.sin(), dy * theta.cos() - dx * theta.sin()
    coverage = (0.5 - sprite.signed_distance(u, v) / pixel).clamp(0, 1)
    return (255 * (1 - coverage)).round().to(torch.uint8)


@pytest.mark.parametrize("size", [16, 64, 128])
def test_patch_renderer_matches_shading_every_pixel(size):
    generator = torch.Generator().manual_seed(0)
    inside = (torch.rand(200, 3, generator=generator) * 2 - 1) * torch.tensor([1.5, 1.5, 3.2])
    near_border = torch.tensor(
        [[1.45, 0.3, 0.0], [-1.6, -1.4, 0.5], [0.2, 1.7, -1.6], [3.0, 3.0, 1.0]]
    )
    states = torch.cat((inside, near_border))
    ours = render_dubins(states, size)[:, 0].int()
    assert (ours - full_grid_reference(states, size).int()).abs().max() <= 1


def test_large_batches_are_rendered_in_chunks_identically(monkeypatch):
    from anysafe_trl.tasks.dubins import rendering

    states = torch.rand(40, 3) * 2 - 1
    together = render_dubins(states, 64)
    monkeypatch.setattr(rendering, "_PIXELS_PER_CHUNK", 3 * 24 * 24)  # a few cars per chunk
    assert torch.equal(render_dubins(states, 64), together)


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: render_dubins(torch.zeros(4, 2)), "shape"),
        (lambda: render_dubins(torch.zeros(4, 3), image_size=4), "image_size"),
        (lambda: render_dubins(torch.zeros(4, 3), half_width=0.0), "half_width"),
        (lambda: render_dubins(torch.full((4, 3), float("nan"))), "NaN"),
        (lambda: DubinsCarSprite(dot_radius=-1.0), "dot_radius"),
        (lambda: DubinsCarSprite(head_length=0.5), "head_length"),
    ],
)
def test_bad_arguments_raise(call, message):
    with pytest.raises(ValueError, match=message):
        call()
