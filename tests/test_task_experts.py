"""The experts of the pendulum, mountain-car and lunar-lander tasks: they solve their envs, on batches too."""
from __future__ import annotations

import math
import sys
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import GymEnv

from torchrl_devdagger.experts import LunarLanderHeuristicExpert, MountainCarExpert, PendulumSwingUpExpert


def _act(expert, observation: torch.Tensor) -> TensorDict:
    """The expert on observations ``[*batch, obs_dim]``."""
    return expert(TensorDict({"observation": observation}, batch_size=observation.shape[:-1]))


def _assert_batch_equals_rows(expert, observations: torch.Tensor) -> TensorDict:
    """The expert on a batch ``[B, d]`` gives what it gives on each row ``[d]`` alone; returns the batch's output."""
    batched = _act(expert, observations)
    for i, observation in enumerate(observations):
        single = _act(expert, observation)
        assert single["action"].shape == batched["action"].shape[1:]
        assert single["expert_action"].shape == batched["expert_action"].shape[1:]
        assert torch.equal(single["action"], batched["action"][i])
        assert torch.equal(single["expert_action"], batched["expert_action"][i])
    nested = _act(expert, observations.reshape(2, -1, observations.shape[-1]))
    assert torch.equal(nested["action"].flatten(0, 1), batched["action"])
    return batched


# ---------------------------------------------------------------- pendulum
def _pendulum_from(theta: float, theta_dot: float, steps: int = 200) -> tuple[float, np.ndarray]:
    """Gymnasium's Pendulum-v1 started at ``(theta, theta_dot)`` and driven by the expert: (return, cos th)."""
    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    env.unwrapped.state = np.array([theta, theta_dot], dtype=np.float64)
    observation = env.unwrapped._get_obs()
    expert, total, cosines = PendulumSwingUpExpert(), 0.0, []
    for _ in range(steps):
        action = _act(expert, torch.as_tensor(observation))["action"].numpy()
        observation, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        cosines.append(observation[0])
    env.close()
    return total, np.array(cosines)


def test_pendulum_swings_up_and_holds_from_random_states_and_hanging_down():
    gen = torch.Generator().manual_seed(0)
    starts = [(math.pi, 0.0), (math.pi - 1e-3, 0.0), (-math.pi + 0.05, 0.3), (math.pi, -1.0), (0.0, 0.0), (0.6, -2.0)]
    starts += [
        ((2 * float(torch.rand((), generator=gen)) - 1) * math.pi, 2 * float(torch.rand((), generator=gen)) - 1)
        for _ in range(6)
    ]
    for theta, theta_dot in starts:
        total, cosines = _pendulum_from(theta, theta_dot)
        assert (cosines[-50:] > 0.95).all(), f"not upright at the end from ({theta:.3f}, {theta_dot:.3f})"
        assert total > -500, f"return {total:.1f} from ({theta:.3f}, {theta_dot:.3f})"
    hanging, _ = _pendulum_from(math.pi, 0.0)
    upright, _ = _pendulum_from(0.0, 0.0)
    assert upright > -1.0 and hanging < upright  # at rest upright it stays (no torque, no cost)


@pytest.mark.parametrize("seed", [1, 2])
def test_pendulum_expert_rollout_on_torchrl_env(seed):
    env = GymEnv("Pendulum-v1")
    env.set_seed(seed)
    data = env.rollout(200, PendulumSwingUpExpert())
    assert data.shape == (200,)
    assert data["expert_action"].shape == (200, 1) and data["expert_action"].dtype == torch.float32
    assert data["action"].dtype == torch.float32 and env.action_spec.is_in(data["action"][0])
    assert (data["next", "observation"][-50:, 0] > 0.95).all()
    assert data["next", "reward"].sum() > -500  # random torques score about -1200


def test_pendulum_expert_batches_and_torque_law():
    gen = torch.Generator().manual_seed(1)
    theta = (2 * torch.rand(64, generator=gen) - 1) * math.pi
    theta_dot = (2 * torch.rand(64, generator=gen) - 1) * 8
    theta_dot[:4] = 0.0  # the kick at rest
    observations = torch.stack([theta.cos(), theta.sin(), theta_dot], -1)
    expert = PendulumSwingUpExpert()
    out = _assert_batch_equals_rows(expert, observations)
    assert out["expert_action"].shape == (64, 1) and out["expert_action"].dtype == torch.float32
    assert out["action"].shape == (64, 1) and out["action"].abs().max() <= 2.0
    torque = out["expert_action"][:, 0]
    energy = 0.5 * theta_dot**2 + 15 * (theta.cos() - 1)
    swing = theta.cos() <= 0.7
    # Away from the top the pump never works against the energy target: dE/dt = 3 u th_dot >= 0 below it.
    assert (torque[swing] * theta_dot[swing] * -energy[swing] >= 0).all()
    assert (torque[:4][swing[:4]].abs() == 2.0).all()  # at rest it kicks with the full torque
    # Near the top, a small tilt with no speed is pushed back.
    tilt = torch.tensor([[math.cos(0.1), math.sin(0.1), 0.0], [math.cos(-0.1), math.sin(-0.1), 0.0]])
    pushed_back = _act(expert, tilt)["expert_action"][:, 0]
    assert pushed_back[0] < 0 < pushed_back[1]
    with pytest.raises(ValueError):
        PendulumSwingUpExpert(switch_cos=1.5)


# ---------------------------------------------------------------- mountain car
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mountain_car_expert_reaches_goal(seed):
    env = GymEnv("MountainCar-v0", categorical_action_encoding=True)
    env.set_seed(seed)
    data = env.rollout(200, MountainCarExpert())
    assert data.shape[0] < 200 and data["next", "terminated"][-1].item(), f"no goal in 200 steps (seed {seed})"
    assert data["next", "observation"][-1, 0] >= 0.5
    assert data["action"].dtype == torch.int64 and data["action"].shape == data.shape
    assert torch.equal(data["expert_action"].argmax(-1), data["action"])


def test_mountain_car_expert_action_is_one_hot_of_action():
    gen = torch.Generator().manual_seed(2)
    position = -1.2 + 1.8 * torch.rand(40, generator=gen)
    velocity = (2 * torch.rand(40, generator=gen) - 1) * 0.07
    velocity[:6] = 0.0  # ties on both sides of the valley bottom
    observations = torch.stack([position, velocity], -1)
    out = _assert_batch_equals_rows(MountainCarExpert(), observations)
    action, one_hot = out["action"], out["expert_action"]
    assert action.shape == (40,) and action.dtype == torch.int64
    assert one_hot.shape == (40, 3) and one_hot.dtype == torch.float32
    assert torch.equal(one_hot, torch.nn.functional.one_hot(action, 3).float())
    moving = velocity != 0
    assert torch.equal(action[moving], torch.where(velocity[moving] > 0, 2, 0))
    # At rest it pushes down the slope, towards the valley bottom x = -pi / 6.
    assert torch.equal(action[~moving], torch.where(position[~moving] < -math.pi / 6, 2, 0))


# ---------------------------------------------------------------- lunar lander
def _gym_heuristic():
    pytest.importorskip("Box2D")
    from torchrl_devdagger.experts.lunar_lander import gymnasium_lunar_lander_heuristic

    return gymnasium_lunar_lander_heuristic()


def test_lunar_lander_expert_equals_gymnasium_heuristic_on_random_observations():
    heuristic = _gym_heuristic()
    continuous_env = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))
    gen = torch.Generator().manual_seed(3)
    n = 3000
    scale = torch.tensor([1.0, 1.5, 2.0, 2.0, 1.0, 2.0]) * torch.where(torch.rand(n, 1, generator=gen) < 0.5, 0.1, 1.0)
    kinematics = (2 * torch.rand(n, 6, generator=gen) - 1) * scale  # small values reach the unclipped range
    legs = torch.randint(2, (n, 2), generator=gen).float()
    observations = torch.cat([kinematics, legs], -1)
    out = _assert_batch_equals_rows(LunarLanderHeuristicExpert(), observations[:64])
    assert out["action"].shape == (64, 2) and out["action"].dtype == torch.float32
    ours = LunarLanderHeuristicExpert.heuristic(observations).numpy()
    reference = np.stack([heuristic(continuous_env, s) for s in observations.numpy()])
    np.testing.assert_allclose(ours, reference, rtol=1e-6, atol=1e-6)
    # The cases were all there: leg contact, either leg, clipped and unclipped actions of both engines.
    for leg6, leg7 in ((0, 0), (0, 1), (1, 0), (1, 1)):
        assert ((legs[:, 0] == leg6) & (legs[:, 1] == leg7)).sum() > 100
    for column in range(2):
        assert (np.abs(reference[:, column]) < 1).mean() > 0.1 and (np.abs(reference[:, column]) == 1).mean() > 0.1


@pytest.mark.parametrize("seed", [0, 1])
def test_lunar_lander_expert_lands_and_matches_gymnasium_along_the_way(seed):
    heuristic = _gym_heuristic()
    env = GymEnv("LunarLander-v3", continuous=True)
    env.set_seed(seed)
    data = env.rollout(1000, LunarLanderHeuristicExpert())
    assert data["next", "reward"].sum() >= 200, f"no landing (seed {seed})"
    assert data["next", "terminated"][-1].item()
    continuous_env = SimpleNamespace(unwrapped=SimpleNamespace(continuous=True))
    reference = np.stack([heuristic(continuous_env, s) for s in data["observation"].numpy()])
    np.testing.assert_allclose(data["action"].numpy(), reference, rtol=1e-6, atol=1e-6)
    assert torch.equal(data["expert_action"], data["action"])


def test_lunar_lander_import_error_names_the_extra(monkeypatch):
    from torchrl_devdagger.experts.lunar_lander import gymnasium_lunar_lander_heuristic

    monkeypatch.setitem(sys.modules, "Box2D", None)  # "import Box2D" now raises ImportError
    for name in [m for m in sys.modules if m.startswith("gymnasium.envs.box2d")]:
        monkeypatch.delitem(sys.modules, name)
    with pytest.raises(ImportError, match=r'pip install "torchrl-devdagger\[box2d\]"'):
        gymnasium_lunar_lander_heuristic()
    # The expert itself needs no Box2D.
    assert LunarLanderHeuristicExpert().heuristic(torch.zeros(8)).shape == (2,)
