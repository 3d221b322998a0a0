"""FollowCartCrop: a window of the cart-pole frame centred on the cart, found in the pixels."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from torchrl_devdagger.config import EnvConfig
from torchrl_devdagger.envs import FollowCartCrop, make_cartpole_env
from torchrl_devdagger.envs.follow_crop import find_cart_columns


def _white_with_block(first: int, last: int, width: int = 600) -> torch.Tensor:
    frame = torch.full((400, width, 3), 255, dtype=torch.uint8)
    frame[303:314, first : last + 1] = 0
    return frame


def test_find_cart_columns_takes_the_middle_and_the_visible_edge_of_a_cart_half_out():
    frames = torch.stack([
        _white_with_block(100, 150),  # whole: the middle, 125
        _white_with_block(0, 20),     # out on the left: 24.5 left of its right edge
        _white_with_block(570, 599),  # out on the right: 24.5 right of its left edge
        torch.full((400, 600, 3), 255, dtype=torch.uint8),  # no cart: the frame's middle
    ])
    frames[0, 200:210, 300:400] = 0  # dark outside the search rows is not the cart
    centre = find_cart_columns(frames, (303, 314), object_width=50)
    torch.testing.assert_close(centre, torch.tensor([125.0, 20 - 24.5, 570 + 24.5, 299.5]))


def _render(x: float, theta: float = 0.05) -> torch.Tensor:
    import gymnasium as gym

    env = gym.make("CartPole-v1", render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.state = np.array([x, 0.0, theta, 0.0])
    frame = torch.from_numpy(env.render().copy())
    env.close()
    return frame


def test_the_window_does_not_move_with_the_cart_but_shows_the_pole():
    crop = FollowCartCrop()
    frames = torch.stack([_render(x) for x in (-1.0, 0.0, 1.0)])  # cart centres at columns 175, 300, 425
    assert not torch.equal(frames[0], frames[2])
    windows = crop._apply_transform(frames)
    assert windows.shape == (3, 200, 200, 3) and windows.dtype == torch.uint8
    assert torch.equal(windows[0], windows[1]) and torch.equal(windows[1], windows[2])
    assert torch.equal(crop._apply_transform(frames[1]), windows[1])  # one frame (a view of it) as in a batch
    tilted = crop._apply_transform(_render(0.0, theta=-0.05))
    assert (tilted.int() - windows[1].int()).abs().amax() > 100  # the pole's angle is in the window
    # the cart half out on the right (centre at column 587.5 of 600): its left edge where a whole cart's
    # would be (75 in the window), its columns beyond the frame white, like everything else beyond it
    edge = crop._apply_transform(_render(2.3))
    dark = (edge[163:174].amax(-1) < 80).any(0).nonzero().flatten()
    assert abs(int(dark.min()) - 75) <= 1 and int(dark.max()) < 120
    assert bool((edge[:, 120:] == 255).all())


def test_make_cartpole_env_follow_cart_and_its_refusals():
    from torchrl.envs import SerialEnv
    from torchrl.envs.utils import check_env_specs

    env = make_cartpole_env(from_pixels=True, crop="follow_cart", max_steps=20, seed=0)
    check_env_specs(env, seed=0)
    data = env.rollout(5)
    assert data["pixels"].shape == (5, 6, 64, 64) and env.observation_spec["pixels"].shape == (6, 64, 64)
    env.close()
    serial = SerialEnv(2, lambda: make_cartpole_env(from_pixels=True, crop="follow_cart", max_steps=20))
    check_env_specs(serial, seed=0)  # in a SerialEnv, as the collectors batch envs
    serial.close()
    with pytest.raises(ValueError, match="renderer='fast' is not allowed"):
        make_cartpole_env(from_pixels=True, crop="follow_cart", renderer="fast")
    with pytest.raises(ValueError, match=r"env.crop=follow_cart with env.renderer=fast"):
        EnvConfig.from_dict({"from_pixels": True, "crop": "follow_cart", "renderer": "fast"})
    with pytest.raises(ValueError, match="'follow_cart'"):
        EnvConfig.from_dict({"from_pixels": True, "crop": "follow"})
    with pytest.raises(ValueError, match="search_rows"):
        FollowCartCrop(search_rows=(10, 5))
    with pytest.raises(ValueError, match="too short"):
        FollowCartCrop()._apply_transform(torch.zeros(100, 600, 3, dtype=torch.uint8))


def test_the_recipes_take_the_tasks_window_unless_the_command_line_sets_one():
    from builders import compose

    from torchrl_devdagger.config import RecipeConfig

    assert compose("devdagger", ["env.from_pixels=true"])["env"]["crop"] == "follow_cart"  # task/cartpole.yaml
    assert compose("devdagger", ["env.from_pixels=true", "env.crop=null"])["env"]["crop"] is None
    assert compose("bc", ["env.from_pixels=true", "env.crop=cart"])["env"]["crop"] == "cart"
    assert compose("devdagger", ["task=pendulum_swingup", "env.from_pixels=true"])["env"]["crop"] is None
    # the fast renderer cannot follow the cart: refused, naming both fields, unless the crop is set too
    with pytest.raises(ValueError, match=r"env.crop=follow_cart with env.renderer=fast"):
        RecipeConfig.from_dict(compose("devdagger", ["env.from_pixels=true", "env.renderer=fast"]))
    RecipeConfig.from_dict(compose("devdagger", ["env.from_pixels=true", "env.renderer=fast", "env.crop=null"]))
    RecipeConfig.from_dict(compose("devdagger", ["env.renderer=fast"]))  # from states the crop is not used
    with pytest.raises(ValueError, match="task.pixel_crop"):
        RecipeConfig.from_dict(compose("devdagger", ["task.pixel_crop=3"]))
    with pytest.raises(ValueError, match="task.pixel_crop=.follow. is not allowed"):
        RecipeConfig.from_dict(compose("devdagger", ["task.pixel_crop=follow"]))
