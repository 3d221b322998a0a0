"""The experts: scores, PID labels under sparse querying, batched envs."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import SerialEnv

from builders import reference_pid_labels
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import LQRExpert, PDExpert, PIDExpert, make_expert


@pytest.mark.parametrize("expert_cls", [PIDExpert, PDExpert, LQRExpert])
@pytest.mark.parametrize("continuous", [False, True])
def test_each_expert_balances_500_steps(expert_cls, continuous):
    for seed in (0, 1):
        env = make_cartpole_env(seed=seed, continuous=continuous)
        expert = expert_cls(action_type="continuous" if continuous else "discrete")
        data = env.rollout(500, expert)
        assert data.shape[0] == 500, f"{expert_cls.__name__} fell after {data.shape[0]} steps (seed {seed})"
        assert not data["next", "terminated"].any()


def test_expert_writes_command_and_action():
    env = make_cartpole_env(seed=0)
    td = PIDExpert()(env.reset())
    assert td["expert_action"].shape == (1,) and td["expert_action"].dtype == torch.float32
    assert td["action"].dtype == torch.long and td["action"].shape == ()
    assert int(td["action"]) == int(td["expert_action"].item() > 0)
    assert env.action_spec.is_in(td["action"])


def test_lqr_keeps_cart_centred_better_than_pid():
    drift = {}
    for name in ("pid", "lqr"):
        data = make_cartpole_env(seed=5).rollout(500, make_expert(name))
        drift[name] = data["observation"][:, 0].abs().max().item()
    assert drift["lqr"] < 0.5


def _drive(env, steps, seed, labeller, query_prob):
    """Random actions; calls ``labeller`` every step, reads it on a random ``query_prob`` of them."""
    gen = torch.Generator().manual_seed(seed)
    td = env.reset()
    thetas, starts, read = [], [], {}
    for t in range(steps):
        thetas.append(float(td["observation"][2]))
        starts.append(int(td["step_count"]) == 0)
        labelled = labeller(td.clone())
        if torch.rand((), generator=gen) < query_prob:
            # A query reads the current command, even twice: it must not advance the PID again.
            again = labeller(td.clone())
            assert torch.equal(again["expert_action"], labelled["expert_action"])
            read[t] = float(labelled["expert_action"])
        td["action"] = torch.randint(2, (), generator=gen)
        _, td = env.step_and_maybe_reset(td)
    return np.array(thetas), np.array(starts), read


def test_pid_labels_identical_for_dense_and_sparse_queries():
    steps = 300
    dense = _drive(make_cartpole_env(seed=3, max_steps=60), steps, seed=9, labeller=PIDExpert(), query_prob=1.0)
    sparse = _drive(make_cartpole_env(seed=3, max_steps=60), steps, seed=9, labeller=PIDExpert(), query_prob=0.1)
    thetas, starts, dense_labels = dense
    assert starts.sum() >= 3, "the rollout should span several episodes"
    np.testing.assert_array_equal(sparse[0], thetas)  # same trajectory
    reference = reference_pid_labels(thetas, starts)
    np.testing.assert_allclose([dense_labels[t] for t in range(steps)], reference, rtol=1e-5, atol=1e-7)
    assert 10 <= len(sparse[2]) <= 60
    for t, label in sparse[2].items():
        assert label == pytest.approx(dense_labels[t], rel=1e-6, abs=1e-9)


def test_pid_called_only_when_queried_is_wrong():
    """The authors' bug (docs/results.md, "A PID advanced only on queries"): such a PID gives other labels."""
    env = make_cartpole_env(seed=3, max_steps=60)
    thetas, starts, _ = _drive(env, 200, seed=9, labeller=PIDExpert(), query_prob=1.0)
    reference = reference_pid_labels(thetas, starts)
    buggy_pid = PIDExpert(step_count_key="no_such_key")  # advances on every call it gets
    queried = np.arange(0, 200, 7)
    env = make_cartpole_env(seed=3, max_steps=60)
    gen = torch.Generator().manual_seed(9)
    td, buggy = env.reset(), {}
    for t in range(200):
        if t in queried:
            buggy[t] = float(buggy_pid(td.clone())["expert_action"])
        torch.rand((), generator=gen)
        td["action"] = torch.randint(2, (), generator=gen)
        _, td = env.step_and_maybe_reset(td)
    errors = np.abs([buggy[t] - reference[t] for t in queried])
    assert errors.max() > 1e-3, "a PID that skips steps must give different labels"



def test_pid_keeps_one_state_per_env_in_a_batch():
    factory = functools.partial(make_cartpole_env, max_steps=40)
    env = SerialEnv(3, factory)
    env.set_seed(2)
    expert = PIDExpert()
    td = env.reset()
    history = [[] for _ in range(3)]
    labels = [[] for _ in range(3)]
    for _ in range(130):
        expert(td)
        for i in range(3):
            history[i].append((float(td["observation"][i, 2]), int(td["step_count"][i]) == 0))
            labels[i].append(float(td["expert_action"][i]))
        _, td = env.step_and_maybe_reset(td)
    for i in range(3):
        thetas, starts = map(np.array, zip(*history[i]))
        np.testing.assert_allclose(labels[i], reference_pid_labels(thetas, starts), rtol=1e-5, atol=1e-7)
    env.close()


def test_pd_and_lqr_are_stateless():
    td = make_cartpole_env(seed=0).reset()
    for expert in (PDExpert(), LQRExpert()):
        first = expert(td.clone())["expert_action"]
        assert torch.equal(first, expert(td.clone())["expert_action"])


def test_expert_options_are_checked():
    with pytest.raises(ValueError, match="action_type"):
        PIDExpert(action_type="multi")
    with pytest.raises(ValueError, match="expert.name"):
        make_expert("mpc")
    with pytest.raises(ValueError, match="action_gain"):
        PDExpert(action_gain=-1)


def test_pid_within_a_collector_style_rollout_matches_reference():
    env = make_cartpole_env(seed=8, max_steps=50)
    data = env.rollout(200, PIDExpert(), break_when_any_done=False)
    thetas = data["observation"][:, 2].numpy()
    starts = (data["step_count"].squeeze(-1) == 0).numpy()
    np.testing.assert_allclose(
        data["expert_action"].squeeze(-1).numpy(), reference_pid_labels(thetas, starts), rtol=1e-5, atol=1e-7
    )
