"""The batched torch renderer against gymnasium's renderer, and its env path (renderer="fast")."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_devdagger.envs import (
    CART_CROP,
    RenderFrames,
    ResizeFrames,
    make_cartpole_env,
    render_cartpole,
)

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

N_STATES = 20
# Mean absolute pixel difference (per frame, over 3 x 64 x 64 values in [0, 1]) between
# render_cartpole and gymnasium's render + ResizeFrames. Measured on the 20 seeded states below:
# worst frame 2.8e-4 (mean 1.9e-4) for the whole frame, 5.5e-4 (mean 3.6e-4) with crop="cart"
# (the crop has twice the output rows per canvas row, so every edge weighs twice as much). The
# tolerances are 2x the worst frame. A different state differs from these frames by 1.6e-2
# (whole frame) and 3.2e-2 (crop) in the median, 27x the tolerance, and by at least 4.5x it for
# the closest pair of these states; a 2 canvas pixel shift of the same state is over it too.
MAD_TOL = {None: 6e-4, "cart": 1.1e-3}


@pytest.fixture(scope="module")
def states() -> torch.Tensor:
    generator = torch.Generator().manual_seed(0)
    states = torch.randn(N_STATES, 4, generator=generator)
    states[:, 0] = (torch.rand(N_STATES, generator=generator) * 2 - 1) * 2.39  # |x| < 2.4
    states[:, 2] = (torch.rand(N_STATES, generator=generator) * 2 - 1) * 0.209  # |theta| < 0.21
    return states


@pytest.fixture(scope="module")
def gymnasium_frames(states) -> torch.Tensor:
    """[N, 400, 600, 3] uint8 frames of gymnasium's own renderer for ``states``."""
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    env = CartPoleEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frames = []
    for state in states:
        env.state = state.double().numpy()
        frames.append(torch.from_numpy(np.ascontiguousarray(env.render())))
    env.close()
    return torch.stack(frames)


@pytest.mark.parametrize("crop", [None, "cart"])
def test_matches_gymnasium_render_then_resize(states, gymnasium_frames, crop):
    box = CART_CROP if crop == "cart" else None
    reference = ResizeFrames(64, crop=box)._apply_transform(gymnasium_frames)
    frames = render_cartpole(states, 64, crop)
    assert frames.shape == reference.shape == (N_STATES, 3, 64, 64)
    mad = (frames - reference).abs().mean((1, 2, 3))
    print(f"crop={crop}: MAD to gymnasium mean {mad.mean():.2e}, worst {mad.max():.2e}")
    assert mad.max() < MAD_TOL[crop], mad
    # The tolerance is far below what a different state changes: the test can fail.
    between_states = (reference - reference.roll(1, 0)).abs().mean((1, 2, 3))
    assert between_states.median() > 20 * MAD_TOL[crop] and between_states.min() > 4 * MAD_TOL[crop], between_states
    # And the same picture drawn two canvas pixels (a fifth of an output column) off is over it.
    shifted = (render_cartpole(states + torch.tensor([2 * 1.0 / 125, 0, 0, 0]), 64, crop) - reference).abs()
    assert shifted.mean((1, 2, 3)).min() > MAD_TOL[crop]


@pytest.mark.parametrize("crop", [None, "cart", (100, 150, 250, 300)])
def test_mirrored_state_gives_mirrored_frame(states, crop):
    frames = render_cartpole(states, 64, crop)
    if isinstance(crop, tuple):  # a box centred on the canvas's vertical axis is mirrored into itself
        assert crop[1] + crop[3] / 2 == 300
    mirrored = render_cartpole(-states, 64, crop).flip(-1)
    torch.testing.assert_close(frames, mirrored, atol=1e-4, rtol=0)
    assert (frames - render_cartpole(states, 64, crop).flip(-1)).abs().max() > 0.5  # not trivially symmetric


def test_batch_shapes_range_and_batch_independence(states):
    frames = render_cartpole(states, 32)
    assert frames.shape == (N_STATES, 3, 32, 32) and frames.dtype == torch.float32
    assert frames.min() >= 0.0 and frames.max() <= 1.0
    # Each frame only depends on its own state, whatever else is in the batch (and calls do not
    # change the cached tables).
    one_by_one = torch.stack([render_cartpole(state, 32) for state in states])
    torch.testing.assert_close(frames, one_by_one, atol=1e-5, rtol=0)
    torch.testing.assert_close(render_cartpole(states, 32), frames, atol=0, rtol=0)
    assert render_cartpole(states.view(4, 5, 4).double(), 16).shape == (4, 5, 3, 16, 16)
    assert render_cartpole(torch.zeros(0, 4)).shape == (0, 3, 64, 64)
    # Any state is drawn: a fallen pole, a cart off the canvas.
    extreme = render_cartpole(torch.tensor([[0.0, 0, 3.0, 0], [1.0, 0, -1.6, 0], [5.0, 0, 0.1, 0]]))
    assert extreme.min() >= 0.0 and extreme.max() <= 1.0
    # The zero state: the cart is the darkest spot, in the middle columns.
    dark = render_cartpole(torch.zeros(4)).mean(0).amin(0)
    assert dark[30:34].max() < 0.1 and dark[:20].min() > 0.7


def test_render_cartpole_bad_arguments():
    with pytest.raises(ValueError, match=r"states of shape \(3,\)"):
        render_cartpole(torch.zeros(3))
    with pytest.raises(ValueError, match="states with a NaN"):
        render_cartpole(torch.tensor([0.0, 0.0, float("nan"), 0.0]))
    with pytest.raises(ValueError, match="frame_size=4"):
        render_cartpole(torch.zeros(4), frame_size=4)
    with pytest.raises(ValueError, match=r"crop=\(0, 0, 500, 600\).*inside"):
        render_cartpole(torch.zeros(4), crop=(0, 0, 500, 600))
    with pytest.raises(ValueError, match="crop='pole'"):
        RenderFrames(64, crop="pole")


FAST_CONFIGS = {
    "pixels": dict(from_pixels=True),
    "pixels-crop-3frames": dict(from_pixels=True, crop="cart", frames=3, frame_size=32),
    "pixels-1frame": dict(from_pixels=True, frames=1, frame_size=16),
    "continuous-pixels-noise": dict(continuous=True, from_pixels=True, random_action_prob=0.3),
}


@pytest.mark.parametrize("name", list(FAST_CONFIGS))
def test_fast_env_has_the_gymnasium_spec_and_passes_check_env_specs(name):
    fast = make_cartpole_env(seed=0, renderer="fast", **FAST_CONFIGS[name])
    slow = make_cartpole_env(seed=0, **FAST_CONFIGS[name])
    assert fast.observation_spec["pixels"] == slow.observation_spec["pixels"]
    assert set(fast.observation_spec.keys(True)) == set(slow.observation_spec.keys(True))
    check_env_specs(fast, seed=0)


def test_fast_env_pixels_match_the_gymnasium_env_without_rendering(monkeypatch):
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv

    actions = torch.tensor([0, 1, 1, 0, 1, 1, 1, 0, 0, 1, 0, 0])

    def rollout(env):
        td = env.reset()
        pixels, states = [td["pixels"]], [td["observation"]]
        for action in actions:
            td["action"] = action
            td = env.step(td)["next"]
            pixels.append(td["pixels"])
            states.append(td["observation"])
        return torch.stack(pixels), torch.stack(states)

    slow_pixels, slow_states = rollout(make_cartpole_env(from_pixels=True, crop="cart", seed=3))

    def no_render(self):
        raise AssertionError("renderer='fast' must not call gymnasium's render")

    monkeypatch.setattr(CartPoleEnv, "render", no_render)
    fast_pixels, fast_states = rollout(make_cartpole_env(from_pixels=True, crop="cart", renderer="fast", seed=3))
    torch.testing.assert_close(fast_states, slow_states)
    assert fast_pixels.shape == slow_pixels.shape == (len(actions) + 1, 6, 64, 64)
    # Stacked frames, oldest first, on reset too: both halves of every stack match.
    mad = (fast_pixels - slow_pixels).abs().view(-1, 2, 3, 64, 64).mean((2, 3, 4))
    assert mad.max() < MAD_TOL["cart"], mad
    torch.testing.assert_close(fast_pixels[1:, :3], fast_pixels[:-1, 3:])
    torch.testing.assert_close(fast_pixels[0, :3], fast_pixels[0, 3:])


def test_fast_env_in_serial_env():
    env = SerialEnv(2, lambda: make_cartpole_env(from_pixels=True, frame_size=16, renderer="fast"))
    env.set_seed(0)
    check_env_specs(env, seed=0)
    data = env.rollout(5, break_when_any_done=False)
    assert data["pixels"].shape == (2, 5, 6, 16, 16)
    assert data["pixels"].min() >= 0.0 and data["pixels"].max() <= 1.0
    env.close()


def test_render_frames_transform_spec_and_keys():
    transform = RenderFrames(8, crop="cart")
    assert transform.in_keys == ["observation"] and transform.out_keys == ["pixels"]
    assert "RenderFrames(size=8" in repr(transform)
    with pytest.raises(ValueError, match="out_keys"):
        RenderFrames(8, in_keys=["a", "b"])


def test_bad_renderer_raises_before_building():
    with pytest.raises(ValueError, match=r"renderer='pygame' is not allowed: choose one of 'gymnasium', 'fast'"):
        make_cartpole_env(from_pixels=True, renderer="pygame")
    with pytest.raises(ValueError, match="renderer=None"):
        make_cartpole_env(renderer=None)
    with pytest.raises(ValueError, match=r"crop=\(0, 0, 401, 600\)"):
        make_cartpole_env(from_pixels=True, renderer="fast", crop=(0, 0, 401, 600))
