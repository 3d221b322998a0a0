"""The ``task`` group: shipped tasks beyond cart-pole, a user's own env and expert, and the checks around them."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest
import torch

from builders import REPO, recipe_cfg, run_recipe
from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.config.task import TaskConfig
from torchrl_devdagger.envs.interface import probe_task
from torchrl_devdagger.factories import make_expert, make_learner, make_task_env, probe
from torchrl_devdagger.modules import GPPolicy

# A user's own task, in a module of their own: a point on a line pushed towards 0 (continuous action),
# an expert written as a stock TorchRL actor (it writes "action" only), and no StepCounter.
USER_MODULE = textwrap.dedent('''
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs import EnvBase


    class LineEnv(EnvBase):
        def __init__(self, start=1.0):
            super().__init__(batch_size=torch.Size([]))
            self.start = float(start)
            self.observation_spec = Composite(observation=Unbounded(shape=(1,)))
            self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
            self.reward_spec = Unbounded(shape=(1,))
            self._generator = torch.Generator().manual_seed(0)

        def _reset(self, tensordict=None):
            x = self.start * (2 * torch.rand(1, generator=self._generator) - 1)
            self._x = x
            return TensorDict(observation=x.clone(), batch_size=[])

        def _step(self, tensordict):
            self._x = self._x + 0.2 * tensordict["action"].clamp(-1, 1)
            reward = -self._x.abs()
            done = torch.zeros(1, dtype=torch.bool)
            return TensorDict(observation=self._x.clone(), reward=reward, done=done, terminated=done, batch_size=[])

        def _set_seed(self, seed):
            self._generator.manual_seed(int(seed))


    def make_env(start=1.0):
        return LineEnv(start)


    def make_expert(gain=4.0):
        return TensorDictModule(lambda x: (-gain * x).clamp(-1, 1), in_keys=["observation"], out_keys=["action"])
''')


@pytest.fixture()
def user_module(tmp_path, monkeypatch):
    (tmp_path / "my_line_task.py").write_text(USER_MODULE)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield "my_line_task"
    sys.modules.pop("my_line_task", None)


def _custom(module: str) -> dict:
    return {"name": "line", "env": {"_target_": f"{module}.make_env", "start": 2.0},
            "expert": {"_target_": f"{module}.make_expert"}, "features": None, "symmetry": None, "metric": "return"}


def test_a_users_env_gets_a_step_counter_and_its_actor_style_expert_labels_with_its_action(user_module):
    task = TaskConfig.from_dict(_custom(user_module))
    env = make_task_env(task, seed=3, max_steps=7)
    data = env.rollout(20, break_when_any_done=False)
    assert data["next", "step_count"].max() == 7, "the added StepCounter caps the episodes at max_steps"
    interface = probe(task)
    assert (interface.action_mapping, interface.action_dim, interface.label_shape, interface.expert_key) == ("identity", 1, (1,), "action")
    assert make_expert(None, task)(env.reset())["action"].shape == (1,)


def test_probe_reads_k_way_and_binary_actions_and_refuses_what_does_not_fit():
    pendulum = probe(recipe_cfg("task=pendulum_swingup")["task"])
    assert (pendulum.action_mapping, pendulum.action_dim, pendulum.obs_shape) == ("identity", 1, (3,))
    car = probe(recipe_cfg("task=mountain_car")["task"])
    assert (car.action_mapping, car.action_dim, car.num_actions, car.label_shape) == ("argmax", 3, 3, (3,))
    cartpole = probe(None)
    assert (cartpole.action_mapping, cartpole.action_dim, cartpole.label_shape) == ("discrete", 1, (1,))
    env = make_task_env(TaskConfig.from_dict(recipe_cfg("task=mountain_car")["task"]), max_steps=5)
    silent = lambda td: td  # noqa: E731  an "expert" that writes nothing
    with pytest.raises(ValueError, match=r"neither 'expert_action'.*nor 'action'"):
        probe_task(env, silent)
    two = lambda td: td.set("expert_action", torch.zeros(2))  # noqa: E731
    with pytest.raises(ValueError, match=r"shape \(2,\).*3 discrete actions"):
        probe_task(env, two)


def test_task_checks_name_the_field_before_any_work():
    with pytest.raises(ValueError, match="expert.name='pid' is not allowed with task='pendulum_swingup'"):
        RecipeConfig.from_dict(recipe_cfg("task=pendulum_swingup", "expert.name=pid"))
    with pytest.raises(ValueError, match="novice.features='paper' is not allowed with task='mountain_car'"):
        RecipeConfig.from_dict(recipe_cfg("task=mountain_car", "novice=gp"))
    with pytest.raises(ValueError, match="novice.mirror=true is not allowed"):
        RecipeConfig.from_dict(recipe_cfg("task=pendulum_swingup", "novice.mirror=true"))
    with pytest.raises(ValueError, match=r"task.env._target_='\?\?\?' is not allowed"):
        RecipeConfig.from_dict(recipe_cfg("task=custom"))
    with pytest.raises(ValueError, match="task.in_keys"):
        TaskConfig.from_dict({"in_keys": ["a", "b"]})
    with pytest.raises(ValueError, match="task.success"):
        TaskConfig.from_dict({"success": "landed"})


def test_the_k_way_novice_of_mountain_car_acts_with_every_action_it_learned():
    cfg = RecipeConfig.from_dict(recipe_cfg("task=mountain_car"))
    learner = make_learner(cfg.novice, env=cfg.env, task=cfg.task, seed=0)
    gp = learner.module
    assert isinstance(gp, GPPolicy) and gp.action_dim == 3 and gp.action_mapping == "argmax"
    x = torch.tensor([[-0.5, 0.03], [-0.5, -0.03], [0.2, 0.02], [-1.0, -0.01]] * 5, dtype=torch.float32)
    y = torch.nn.functional.one_hot(torch.where(x[:, 1] > 0, 2, 0), 3).double()
    gp.set_data(x, y)
    gp.fit()
    from tensordict import TensorDict

    out = gp(TensorDict(observation=x[:4], batch_size=[4]))
    assert out["action"].tolist() == [2, 0, 2, 0]
    assert out["scale"].shape == (4, 3)


@pytest.mark.slow
@pytest.mark.parametrize("task,extra", [
    ("pendulum_swingup", ()), ("mountain_car", ()), ("continuous_cartpole", ()),
    ("pendulum_swingup", ("env.from_pixels=true", "encoder=state_aux", "encoder.max_iterations=2", "env.frame_size=32",
                          "encoder.blocks=2")),
    # the default visual novice: a GP on the CNN's estimate of [cos, sin, theta_dot] (the task has no feature step)
    ("pendulum_swingup", ("env.from_pixels=true", "encoder.estimator_steps=5", "env.frame_size=32", "encoder.blocks=2")),
])
def test_each_shipped_task_runs_the_recipe_and_reports_its_metric(tmp_path, task, extra):
    cfg = recipe_cfg(f"task={task}", "collector.total_frames=60", "collector.refit_every=30", "protocol.max_steps=30",
                     "protocol.eval_episodes=2", *extra, base=("diagnostics.episodes=1", "logger=none", "progress=false"))
    results = run_recipe(cfg, tmp_path)
    assert results["task"] == task
    for name in ("novice", "expert", "random"):
        assert len(results[name]["returns"]) == 2
    assert results["expert"]["mean_return"] >= results["random"]["mean_return"]
    assert (tmp_path / "curves.png").stat().st_size > 0 and (tmp_path / "queries.png").stat().st_size > 0
    novice = GPPolicy.load(tmp_path / "novice.pt")
    mirrored = 2 if task == "continuous_cartpole" else 1  # cart-pole's symmetry: each label and its mirror image
    assert novice.n_data == mirrored * results["expert_labels"]


@pytest.mark.slow
def test_a_custom_task_from_the_users_own_file_through_the_hydra_cli(tmp_path):
    (tmp_path / "my_line_task.py").write_text(USER_MODULE)
    cmd = [sys.executable, str(REPO / "recipes" / "devdagger" / "devdagger.py"), "task=custom",
           "task.env._target_=my_line_task.make_env", "+task.env.start=2.0", "task.expert._target_=my_line_task.make_expert",
           "protocol.max_steps=40", "protocol.eval_episodes=2", "collector.total_frames=80", "collector.refit_every=40",
           "diagnostics.episodes=1", "logger=none", "progress=false", f"hydra.run.dir={tmp_path / 'run'}"]
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "SDL_VIDEODRIVER": "dummy"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "run" / "results.json").read_text())
    assert results["task"] == "custom" and results["expert_labels"] > 0
    # the expert drives the point to 0 and holds it there: a far better return than random pushes
    assert results["expert"]["mean_return"] > results["random"]["mean_return"]
    novice = GPPolicy.load(tmp_path / "run" / "novice.pt")
    assert novice.action_mapping == "identity" and novice.n_data == results["expert_labels"]
