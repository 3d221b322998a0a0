"""The previous action as image planes: the env transform, its mirror, and the visual novice that reads it."""
from __future__ import annotations

import os

import pytest
import torch
from torchrl.envs.utils import check_env_specs

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from builders import compose, run_recipe
from torchrl_devdagger.config import EnvConfig
from torchrl_devdagger.dagger import StateEstimateLearner, flip_width
from torchrl_devdagger.envs import PreviousActionPlanes, make_cartpole_env, mirror_action_planes
from torchrl_devdagger.envs.task_env import make_gym_env


def test_the_planes_hold_the_action_the_env_executed_after_the_noise():
    check_env_specs(make_cartpole_env(from_pixels=True, previous_action=True, renderer="fast", seed=0))
    env = make_cartpole_env(from_pixels=True, previous_action=True, renderer="fast", random_action_prob=0.5, seed=0)
    assert env.observation_spec["pixels"].shape == (7, 64, 64)
    data = env.rollout(40, lambda td: td.set("action", torch.ones((), dtype=torch.int64)))  # the policy always pushes right
    executed = data["next", "executed_action"].float().reshape(-1)
    assert (executed == 0).any(), "the noise replaced no action: the test would not tell the two apart"
    planes = data["next", "pixels"][:, -1]
    assert (planes == executed.view(-1, 1, 1)).all()  # constant planes of the executed action, not the policy's
    assert (data["pixels"][0, -1] == 0.5).all()  # a reset: no action yet
    # the frames themselves are those of the same env without planes
    plain = make_cartpole_env(from_pixels=True, renderer="fast", random_action_prob=0.5, seed=0)
    reference = plain.rollout(40, lambda td: td.set("action", torch.ones((), dtype=torch.int64)))
    torch.testing.assert_close(data["next", "pixels"][:, :6], reference["next", "pixels"])


def test_a_box_action_is_scaled_onto_its_range_one_plane_per_entry():
    env = make_gym_env("Pendulum-v1", from_pixels=True, previous_action=True, frame_size=16, max_steps=20, seed=0,
                       gym_kwargs={"render_mode": "rgb_array"})
    assert env.observation_spec["pixels"].shape == (7, 16, 16)
    data = env.rollout(5, lambda td: td.set("action", torch.tensor([1.0])))  # Pendulum's torque is in [-2, 2]
    assert torch.allclose(data["next", "pixels"][:, -1], torch.full((5, 16, 16), 0.75))
    assert isinstance(env.transform[-1], PreviousActionPlanes)


def test_the_mirror_flips_the_frames_and_negates_the_planes_action():
    frames = torch.rand(3, 7, 8, 8)
    frames[:, -1] = torch.tensor([0.0, 0.25, 1.0]).view(3, 1, 1)
    mirrored = mirror_action_planes(1)(frames)
    torch.testing.assert_close(mirrored[:, :6], flip_width(frames[:, :6]))
    torch.testing.assert_close(mirrored[:, -1, 0, 0], torch.tensor([1.0, 0.75, 0.0]))
    stored = (frames * 255).round().to(torch.uint8)  # the state-estimate novice's frame store
    assert (mirror_action_planes(1)(stored)[:, -1] == 255 - stored[:, -1]).all()
    torch.testing.assert_close(mirror_action_planes(1)(mirrored), frames)  # an involution
    with pytest.raises(ValueError, match="planes=0"):
        mirror_action_planes(0)


def test_env_previous_action_builds_a_novice_for_the_wider_frames():
    from torchrl_devdagger.factories import make_learner, make_task_env

    with pytest.raises(ValueError, match="env.previous_action"):
        EnvConfig.from_dict({"previous_action": "sometimes"})
    cfg = compose("devdagger", ["env.from_pixels=true", "env.previous_action=true", "env.renderer=fast", "env.crop=null"])
    learner = make_learner(cfg["novice"], env=cfg["env"], encoder=cfg["encoder"], task=cfg["task"])
    assert isinstance(learner, StateEstimateLearner)
    assert isinstance(learner.mirror_inputs, mirror_action_planes) and learner.mirror_inputs.planes == 1
    assert learner.module.feature.in_channels == 7 and learner.module.obs_shape == (7, 64, 64)
    env = make_task_env(cfg["task"], cfg["env"], seed=0, max_steps=10)
    td = learner.module(env.reset())  # the novice reads the env's frames as they are
    assert td["loc"].shape == (1,) and env.reset()["pixels"].shape == (7, 64, 64)
    off = compose("devdagger", ["env.from_pixels=true"])
    assert make_learner(off["novice"], env=off["env"], encoder=off["encoder"], task=off["task"]).module.obs_shape == (6, 64, 64)


@pytest.mark.slow
def test_a_visual_run_with_action_planes_trains_its_estimator_on_them(tmp_path):
    overrides = [
        "protocol=paper", "env.from_pixels=true", "env.previous_action=true", "env.renderer=fast", "env.crop=null",
        "env.frame_size=32", "encoder.blocks=3", "encoder.estimator_steps=20", "collector.total_frames=60",
        "collector.refit_every=20", "gate=never", "gate.warmup_steps=10", "protocol.eval_episodes=1",
        "diagnostics.episodes=1", "progress=false", "logger=none", "evaluation.curve_points=[]",
    ]
    torch.manual_seed(0)
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    assert results["expert_labels"] == 10 and results["config"]["env"]["previous_action"] is True
    assert len(results["calibration"]["state_estimate_rmse"]) == 2
    from torchrl_devdagger.modules import GPPolicy

    novice = GPPolicy.load(tmp_path / "novice.pt")
    frames = novice.get_data()[0]
    assert frames.shape[1] == 7
    # every stored label has its mirror image: the plane of a mirrored label is the other action
    half = frames.shape[0] // 2
    torch.testing.assert_close(frames[half:, -1], 1 - frames[:half, -1])
