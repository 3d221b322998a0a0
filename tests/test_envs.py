"""Cart-pole envs, the pixel pipeline and the random-action transform."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import CatFrames, Compose, EnvBase, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from torchrl_devdagger.envs import (
    CART_CROP,
    RandomActionTransform,
    ResizeFrames,
    make_cartpole_env,
    make_env,
)

CONFIGS = {
    "state": dict(),
    "state-paper": dict(max_steps=100, random_action_prob=0.2),
    "pixels": dict(from_pixels=True),
    "pixels-crop-3frames": dict(from_pixels=True, crop="cart", frames=3, frame_size=32),
    "pixels-1frame": dict(from_pixels=True, frames=1, frame_size=16),
    "pixels-noise": dict(from_pixels=True, random_action_prob=0.5),
    "continuous": dict(continuous=True),
    "continuous-pixels-noise": dict(continuous=True, from_pixels=True, random_action_prob=0.3),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_check_env_specs(name):
    env = make_cartpole_env(seed=0, **CONFIGS[name])
    check_env_specs(env, seed=0)


@pytest.mark.parametrize("frames,frame_size,crop", [(2, 64, None), (3, 32, "cart"), (1, 8, (0, 0, 400, 600))])
def test_pixels_shape_dtype_range(frames, frame_size, crop):
    env = make_cartpole_env(from_pixels=True, frames=frames, frame_size=frame_size, crop=crop, seed=1)
    data = env.rollout(30)
    pixels = data["pixels"]
    assert pixels.shape == (data.shape[0], 3 * frames, frame_size, frame_size)
    assert pixels.dtype == torch.float32
    assert pixels.min() >= 0.0 and pixels.max() <= 1.0
    # A cart-pole frame is white with a dark cart and track: not a constant image.
    assert pixels.max() > 0.9 and pixels.min() < pixels.max() - 0.1
    assert env.observation_spec["pixels"].is_in(pixels[0])
    # The ground truth stays available for the experts.
    assert data["observation"].shape == (data.shape[0], 4)


def test_crop_keeps_the_cart_band_at_more_rows():
    full = make_cartpole_env(from_pixels=True, frames=1, seed=3).reset()["pixels"]
    cropped = make_cartpole_env(from_pixels=True, frames=1, crop="cart", seed=3).reset()["pixels"]
    # Fraction of non-white pixels: the crop drops the empty sky, so the objects fill more of it.
    def ink(img):
        return (img.mean(0) < 0.9).float().mean()

    assert ink(cropped) > 1.5 * ink(full)
    top, left, height, width = CART_CROP
    assert top + height <= 400 and left + width <= 600


class _CountingFrameEnv(EnvBase):
    """Renders a frame whose every pixel equals the step count (mod 256): frame order is visible."""

    def __init__(self, episode_length: int = 7):
        super().__init__(batch_size=torch.Size([]))
        self.episode_length = episode_length
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(12, 16, 3), dtype=torch.uint8),
            observation=Unbounded(shape=(1,)),
        )
        self.action_spec = Categorical(2, shape=())
        self.reward_spec = Unbounded(shape=(1,))
        self._t = 0

    def _frame(self):
        return TensorDict(
            pixels=torch.full((12, 16, 3), self._t * 10 % 256, dtype=torch.uint8),
            observation=torch.tensor([float(self._t)]),
        )

    def _reset(self, tensordict=None):
        self._t = 0
        out = self._frame()
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict):
        self._t += 1
        out = self._frame()
        done = torch.tensor([self._t >= self.episode_length])
        out.set("reward", torch.ones(1))
        out.set("done", done)
        out.set("terminated", done.clone())
        return out

    def _set_seed(self, seed):
        return seed


@pytest.mark.parametrize("frames", [2, 3])
def test_frame_order_and_reset(frames):
    env = TransformedEnv(
        _CountingFrameEnv(episode_length=5),
        Compose(ResizeFrames(8), CatFrames(N=frames, dim=-3, in_keys=["pixels"])),
    )
    check_env_specs(env)
    data = env.rollout(12, break_when_any_done=False)
    for t in range(data.shape[0]):
        step = int(data["observation"][t, 0])
        stacked = data["pixels"][t].reshape(frames, 3, 8, 8)
        # Oldest first; at an episode start the first frame is repeated (no frame of the old episode).
        expected = [max(step - (frames - 1 - i), 0) * 10 / 255 for i in range(frames)]
        got = [float(stacked[i].mean()) for i in range(frames)]
        np.testing.assert_allclose(got, expected, atol=1e-5, err_msg=f"row {t}, episode step {step}")
    # The rollout crossed at least one episode boundary.
    assert (data["observation"][:, 0] == 0).sum() >= 2


def test_resize_accepts_batched_frames():
    frames = torch.randint(0, 256, (5, 2, 40, 60, 3), dtype=torch.uint8)
    out = ResizeFrames(16)._apply_transform(frames)
    assert out.shape == (5, 2, 3, 16, 16)
    # Antialiased downsampling of a constant image is that constant.
    const = torch.full((1, 40, 60, 3), 128, dtype=torch.uint8)
    assert torch.allclose(ResizeFrames(16)._apply_transform(const), torch.full((1, 3, 16, 16), 128 / 255))


@pytest.mark.parametrize(
    "option,value",
    [("frame_size", 7), ("frames", 0), ("random_action_prob", 1.5), ("random_action_prob", -0.1),
     ("max_steps", 0), ("crop", "pole"), ("frame_size", 8.5)],
)
def test_invalid_options_fail_early_naming_the_option(option, value, monkeypatch):
    built = []
    monkeypatch.setattr("torchrl_devdagger.envs.cartpole.GymEnv", lambda *a, **k: built.append(1))
    with pytest.raises(ValueError, match=option):
        make_cartpole_env(**{option: value})
    assert not built, "the env was built before the option was checked"


def test_unknown_option_and_name():
    with pytest.raises(ValueError, match="framesize"):
        make_cartpole_env(framesize=64)
    with pytest.raises(ValueError, match="MountainCar"):
        make_env("MountainCar-v0")
    assert make_env("continuous_cartpole").action_spec.shape == (1,)


def test_random_action_transform_rate_and_record():
    env = make_cartpole_env(random_action_prob=0.3, max_steps=500, seed=4)
    data = env.rollout(400, lambda td: td.set("action", torch.zeros((), dtype=torch.long)), break_when_any_done=False)
    replaced = data["next", "random_action"].squeeze(-1)
    rate = replaced.float().mean().item()
    assert 0.22 < rate < 0.38
    executed, chosen = data["next", "executed_action"], data["action"]
    assert (chosen == 0).all(), "the policy's own action must stay in the data"
    assert (executed[~replaced] == 0).all()
    # Uniform over {0, 1}: about half of the replacements push right.
    assert 0.3 < executed[replaced].float().mean().item() < 0.7


def test_random_action_transform_is_seeded_and_extreme_probabilities():
    def flags(prob, seed):
        env = make_cartpole_env(random_action_prob=prob, seed=seed)
        policy = lambda td: td.set("action", torch.ones((), dtype=torch.long))  # noqa: E731
        return env.rollout(60, policy, break_when_any_done=False)["next", "random_action"]

    assert torch.equal(flags(0.5, 7), flags(0.5, 7))
    assert not torch.equal(flags(0.5, 7), flags(0.5, 8))
    assert flags(1.0, 0).all()
    env = make_cartpole_env(seed=0)
    assert "random_action" not in env.rollout(5).keys(), "no noise transform when prob is 0"
    with pytest.raises(ValueError, match="random_action_prob"):
        RandomActionTransform(2.0)


def test_continuous_variant_matches_discrete_dynamics():
    discrete = make_cartpole_env(seed=11)
    continuous = make_cartpole_env(seed=11, continuous=True)
    assert continuous.action_spec.shape == (1,)
    assert float(continuous.action_spec.space.low) == -1 and float(continuous.action_spec.space.high) == 1
    pushes = torch.tensor([1, 0, 0, 1, 1, 1, 0, 1, 0, 0])
    d = discrete.rollout(10, _replay(pushes.long()))
    c = continuous.rollout(10, _replay(pushes.float().mul(2).sub(1).unsqueeze(-1)))
    torch.testing.assert_close(d["next", "observation"], c["next", "observation"])
    # Half force moves the cart less than full force.
    half = make_cartpole_env(seed=11, continuous=True).rollout(10, _replay(torch.full((10, 1), 0.5)))
    assert half["next", "observation"][-1, 1] < c["next", "observation"][-1, 1] + 1.0


def _replay(actions):
    it = iter(actions)
    return lambda td: td.set("action", next(it))


@pytest.mark.slow
def test_serial_and_parallel_envs():
    factory = functools.partial(make_cartpole_env, from_pixels=True, frame_size=16, max_steps=20)
    serial = SerialEnv(2, factory)
    serial.set_seed(0)
    check_env_specs(serial)
    parallel = ParallelEnv(2, factory, mp_start_method="spawn")
    try:
        parallel.set_seed(0)
        check_env_specs(parallel)
        data = parallel.rollout(25, break_when_any_done=False)
        assert data.shape == (2, 25)
        assert data["pixels"].shape == (2, 25, 6, 16, 16)
        # Truncation at 20 steps resets each worker's step counter.
        assert int(data["step_count"].max()) <= 20
    finally:
        parallel.close()
        serial.close()
