"""The visual recipe plumbing: env options, budgets, the frame mirror, the encoder-fit schedule, a tiny run."""
from __future__ import annotations

import os

import pytest
import torch

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from torchrl_devdagger.dagger import GPLearner, flip_width
from builders import compose, run_recipe
from torchrl_devdagger.config import EnvConfig, RecipeConfig
from torchrl_devdagger.factories import make_dataset


PAPER = {"name": "paper", "max_steps": 100, "eval_random_action_prob": 0.2, "eval_episodes": 10,
         "train_frames": 1000, "bc_demo_steps": 200, "visual_bc_demo_steps": 1000}


def test_env_config_reads_the_pixel_fields_and_refuses_unknown_ones():
    assert EnvConfig.from_dict(None).env_kwargs() == {"from_pixels": False, "on_nonfinite": "raise"}
    opts = EnvConfig.from_dict({"from_pixels": True, "frame_size": 32, "frames": 3, "crop": [140, 0, 200, 600]}).env_kwargs()
    assert opts == {"from_pixels": True, "frame_size": 32, "frames": 3, "crop": (140, 0, 200, 600),
                    "renderer": "gymnasium", "previous_action": False, "on_nonfinite": "raise"}
    assert EnvConfig.from_dict({"from_pixels": True, "frames": 3}).pixel_shape == (9, 64, 64)
    planes = EnvConfig.from_dict({"from_pixels": True, "frames": 3, "previous_action": True})
    assert planes.novice_pixel_shape(2) == (11, 64, 64) and planes.pixel_shape == (9, 64, 64)
    assert EnvConfig.from_dict({"from_pixels": True}).novice_pixel_shape(2) == (6, 64, 64)
    with pytest.raises(ValueError, match="env.name.*task"):  # the env is the task's now
        EnvConfig.from_dict({"name": "CartPole-v1"})
    assert EnvConfig.from_dict({"from_pixels": True, "renderer": "fast"}).env_kwargs()["renderer"] == "fast"
    with pytest.raises(ValueError, match="env.renderer"):
        EnvConfig.from_dict({"from_pixels": True, "renderer": "pygame"})
    with pytest.raises(ValueError, match="frame_sise"):
        EnvConfig.from_dict({"frame_sise": 64})
    with pytest.raises(ValueError, match="env.frame_size"):
        EnvConfig.from_dict({"from_pixels": True, "frame_size": 4})


def test_bc_demo_budget_depends_on_the_observation():
    def budget(**groups):
        run = RecipeConfig.from_dict({"protocol": PAPER, **groups})
        return run.total_frames, run.refit_every

    bc = {"total_frames": "bc_demo", "refit_every": "bc_demo"}
    assert budget(collector=bc) == (200, 200)
    assert budget(collector=bc, env={"from_pixels": True}) == (1000, 1000)
    assert budget(collector={"total_frames": None}) == (1000, 30)
    with pytest.raises(ValueError, match="collector.total_frames"):
        budget(collector={"total_frames": "demo"})


def test_visual_dataset_keeps_the_state_beside_the_frames_and_is_sized_to_the_run():
    data = make_dataset({"max_size": None}, input_key="pixels", total_frames=120)
    assert data.input_keys == ["pixels", "observation"] and data.max_size == 120
    assert make_dataset({}, input_key="observation").input_keys == ["observation"]


def test_flip_width_is_the_mirror_of_a_rendered_state():
    from torchrl_devdagger.envs import make_cartpole_env

    env = make_cartpole_env(from_pixels=True, frames=1, max_steps=10, seed=0)
    env.reset()
    gym_env = env.base_env._env.unwrapped

    def frame(state):
        gym_env.state = torch.tensor(state, dtype=torch.float64).numpy()
        return env.transform[1]._apply_transform(torch.as_tensor(gym_env.render().copy()))

    state = [0.3, 0.0, 0.04, 0.0]
    mirrored = frame([-v for v in state])
    other = frame([0.3, 0.0, -0.04, 0.0])
    err = (flip_width(frame(state)) - mirrored).abs().mean()
    assert err < 0.1 * (frame(state) - other).abs().mean()
    env.close()


class _FakeGP(torch.nn.Module):
    """Records what GPLearner asks of a GP."""

    def __init__(self):
        super().__init__()
        self.feature = torch.nn.Linear(1, 1)
        self.calls = []

    def set_data(self, X, Y):
        self.X, self.Y = X, Y

    def extend(self, X, Y):
        pass

    def fit(self, train_feature=False, **options):
        self.calls.append((train_feature, options))
        return {"success": True}


def _fake_deep_kernel_fit(gp, **options):
    return gp.fit(train_feature=True, **options)


def test_encoder_fit_schedule_and_mirrored_auxiliary_targets():
    gp = _FakeGP()
    learner = GPLearner(gp, mirror=True, mirror_inputs=flip_width, train_feature="growth", feature_growth=2.0,
                        aux_key="observation", feature_fit_options={"state_weight": 1.0}, feature_fit=_fake_deep_kernel_fit)
    from tensordict import TensorDict

    def refit(n):
        x = torch.arange(n * 2 * 3, dtype=torch.float32).reshape(n, 1, 2, 3)
        rows = TensorDict({"observation": torch.randn(n, 4)}, batch_size=[n])
        learner.refit(x, torch.ones(n, 1), rows=rows)
        return x, rows

    x, rows = refit(10)
    assert gp.X.shape[0] == 20 and torch.equal(gp.X[10:], x.flip(-1)) and torch.equal(gp.Y[10:], -torch.ones(10, 1))
    trained, options = gp.calls[-1]
    assert trained and options["state_weight"] == 1.0
    assert torch.equal(options["aux_targets"], torch.cat([rows["observation"], -rows["observation"]]).double())
    refit(15)
    assert gp.calls[-1][0] is False  # grew by 1.5 < 2: GP hyperparameters only
    refit(20)
    assert gp.calls[-1][0] is True
    state = learner.state_dict()
    fresh = GPLearner(_FakeGP(), train_feature="growth", feature_growth=2.0, feature_fit=_fake_deep_kernel_fit)
    fresh.module.load_state_dict = lambda s: None
    fresh.load_state_dict(state)
    assert fresh._feature_fit_size == 20
    with pytest.raises(ValueError, match="train_feature"):
        GPLearner(_FakeGP(), train_feature="sometimes")
    with pytest.raises(ValueError, match="feature_growth"):
        GPLearner(_FakeGP(), feature_growth=1.0)


@pytest.mark.slow
def test_visual_devdagger_recipe_end_to_end(tmp_path):
    """A tiny visual DevDAgger run through the recipe: pixels in, encoder trained, calibration out."""
    from torchrl_devdagger.modules import GPPolicy
    from torchrl_devdagger.modules.encoders import make_encoder

    overrides = [
        "protocol=paper", "env.from_pixels=true", "encoder=state_aux", "collector.total_frames=40", "collector.refit_every=20",
        "encoder.max_iterations=4", "protocol.eval_episodes=1", "diagnostics.episodes=1", "diagnostics.figures=true",
        "progress=false", "logger=none", "gate.warmup_steps=10", "evaluation.curve_points=[]",
    ]
    torch.manual_seed(0)
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    assert results["train"]["frames"] == 40
    # warm-up steps the gate would have queried anyway are not counted as forced
    assert 0 < results["forced_labels"] <= 10 and 10 <= results["expert_labels"] <= 40
    cal = results["calibration"]
    assert cal["n"] > 0 and 0.0 <= cal["coverage_1sigma"] <= cal["coverage_2sigma"] <= 1.0
    assert (tmp_path / "latent_space.png").stat().st_size > 0
    # the saved novice rebuilds its encoder from the file (weights only) and reads frames
    novice = GPPolicy.load(tmp_path / "novice.pt")
    assert novice.n_data == 2 * results["expert_labels"]  # mirror: the flipped frames too
    assert bool(novice.feature.input_statistics_set) and novice.feature.state_head is not None
    frames = novice.get_data()[0][:3]
    loc, scale, _ = novice.predict(frames)
    assert loc.shape == (3, 1) and torch.isfinite(scale).all() and (scale > 0).all()
    again = GPPolicy.load(tmp_path / "novice.pt", feature=make_encoder("plain", state_head_dim=2))
    torch.testing.assert_close(again.predict(frames)[0], loc)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_visual_recipe_runs_its_novice_on_cuda(tmp_path):
    overrides = ["protocol=paper", "env.from_pixels=true", "encoder=state_aux", "device=cuda", "collector.total_frames=40",
                 "collector.refit_every=20", "encoder.max_iterations=4", "protocol.eval_episodes=1",
                 "diagnostics.episodes=1", "progress=false", "logger=none", "gate.warmup_steps=10"]
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    assert results["train"]["frames"] == 40 and results["expert_labels"] >= 10


def test_tables_reuse_finished_runs_and_summarize_them(tmp_path):
    import json

    from tables import Row, format_table_markdown, run_table

    rows = {"dev": Row("DevDAgger", "devdagger", ("env.from_pixels=true",)),
            "rand": Row("random gate", "devdagger", ("gate=random",), copy_query_rate=True)}

    def fake(run_dir, lengths, labels, rate, spearman):
        run_dir.mkdir(parents=True)
        (run_dir / "results.json").write_text(json.dumps({
            "expert_labels": labels, "forced_labels": 1, "novice": {"episode_lengths": lengths},
            "expert": {"episode_lengths": [100, 100]}, "random": {"episode_lengths": [20, 22]},
            "train": {"frames": 1000, "query_rate": rate, "wall_seconds": 60.0},
            "calibration": {"spearman_std_error": spearman, "auroc_far_near": 0.5, "coverage_1sigma": 0.6, "coverage_2sigma": 0.9},
        }))

    base = tmp_path / "paper"
    for seed, lengths in ((0, [50, 70]), (1, [90, 90])):
        fake(base / f"devdagger_protocol-paper_env.from_pixels-true_seed{seed}", lengths, 10 + seed, 0.1, 0.2 * (seed + 1))
    with pytest.raises(ValueError, match="copies a DevDAgger row"):
        run_table(rows, ["rand"], protocol="paper", seeds=range(2), runs=tmp_path, progress=False)
    (result,) = run_table(rows, ["dev"], protocol="paper", seeds=range(2), runs=tmp_path, progress=False)
    assert result.stats.mean_balanced_duration == 75.0 and result.labels == 10.5
    assert result.calibration["spearman_std_error"] == pytest.approx(0.3)
    text = format_table_markdown([result], header="h", calibration=True)
    assert "| DevDAgger | 75.0 +-" in text and "0.30" in text and "PID expert" in text
    with pytest.raises(ValueError, match="unknown row"):
        run_table(rows, ["nope"], protocol="paper", seeds=range(1), runs=tmp_path, progress=False)


def test_visual_config_errors_name_the_field():
    cfg = {"protocol": PAPER, "env": {"from_pixels": True}, "encoder": {"feature_lrr": 1e-3}}
    with pytest.raises(ValueError, match="feature_lrr"):
        RecipeConfig.from_dict(cfg)
    with pytest.raises(ValueError, match="encoder.train_feature"):
        RecipeConfig.from_dict({**cfg, "encoder": {"train_feature": "often"}})
