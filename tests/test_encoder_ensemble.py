"""An ensemble of state estimators (``encoder.members``): the GP's mixture over the members, their bootstrap fits."""
from __future__ import annotations

import copy
import os

import pytest
import torch
from tensordict import TensorDict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from builders import compose, paper_feature, run_recipe
from torchrl_devdagger.config import EncoderConfig
from torchrl_devdagger.dagger import StateEstimateLearner
from torchrl_devdagger.dagger.stats import TrainResult
from torchrl_devdagger.modules import EncoderEnsemble, GPPolicy, PixelEncoder, make_encoder
from torchrl_devdagger.modules.gp.prediction import mixture_moments


def _ensemble(members: int = 3, seed: int = 0) -> EncoderEnsemble:
    torch.manual_seed(seed)
    return EncoderEnsemble([PixelEncoder(2, image_size=16, blocks=2) for _ in range(members)]).eval()


def _gp(feature) -> GPPolicy:
    return GPPolicy(2, 1, in_keys=["pixels"], feature=feature, obs_shape=(6, 16, 16), capacity=64, mean="linear",
                    mean_bias=False, input_normalization="none")


def _frames(n: int, seed: int) -> torch.Tensor:
    return torch.rand(n, 6, 16, 16, generator=torch.Generator().manual_seed(seed))


def test_the_prediction_is_the_mixture_of_the_gp_at_each_members_estimate():
    ensemble = _ensemble()
    policy = _gp(ensemble)
    X, Y = _frames(30, 1), torch.randn(30, 1, generator=torch.Generator().manual_seed(2))
    policy.set_data(X, Y)
    x = _frames(7, 3)
    # the GP's training inputs are the members' mean estimate
    torch.testing.assert_close(policy.transform_inputs(X[:5]), ensemble(X[:5]).double())
    loc, scale, latent = policy.predict(x)
    with torch.no_grad():
        per_member = torch.stack([policy.predictor.stacked_rows(m(x).double()) for m in ensemble.members], 1)
    torch.testing.assert_close(loc.double(), per_member[0].mean(0), rtol=1e-5, atol=1e-7)
    spread = per_member[0].var(0, unbiased=False)
    torch.testing.assert_close(scale.double().square(), per_member[1].square().mean(0) + spread, rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(latent.double().square(), per_member[2].square().mean(0) + spread, rtol=1e-5, atol=1e-9)
    assert (spread > 0).all() and (latent.double().square() > per_member[2].square().mean(0)).all()
    # the TensorDict call writes the same figures
    td = policy(TensorDict(pixels=x, batch_size=[7]))
    torch.testing.assert_close(td["scale"], scale)
    # identical members: no spread, the prediction of one encoder's GP
    single = make_encoder(ensemble.members[0].config())
    single.load_state_dict(ensemble.members[0].state_dict())
    twins = EncoderEnsemble([copy.deepcopy(single), copy.deepcopy(single)]).eval()
    one, pair = _gp(single.eval()), _gp(twins)
    for p in (one, pair):
        p.set_data(X, Y)
    for a, b in zip(one.predict(x), pair.predict(x)):
        torch.testing.assert_close(a, b)


def test_mixture_moments_of_a_two_member_mixture():
    out = torch.tensor([[[[1.0, 0.0]], [[3.0, 0.0]]], [[[1.0, 2.0]], [[1.0, 2.0]]], [[[0.5, 1.0]], [[0.5, 1.0]]]])
    loc, scale, latent = mixture_moments(out)  # members disagree on the first output only
    torch.testing.assert_close(loc, torch.tensor([[2.0, 0.0]]))
    torch.testing.assert_close(scale, torch.tensor([[2.0**0.5, 2.0]]))
    torch.testing.assert_close(latent, torch.tensor([[1.25**0.5, 1.0]]))


def test_an_ensemble_novice_saves_and_loads_without_code(tmp_path):
    policy = _gp(_ensemble(seed=4))
    policy.set_data(_frames(20, 5), torch.randn(20, 1, generator=torch.Generator().manual_seed(6)))
    x = _frames(4, 7)
    expected = policy.predict(x)
    policy.save(tmp_path / "novice.pt")
    loaded = GPPolicy.load(tmp_path / "novice.pt")
    assert isinstance(loaded.feature, EncoderEnsemble) and len(loaded.feature) == 3
    for a, b in zip(expected, loaded.predict(x)):
        torch.testing.assert_close(a, b)
    assert not torch.allclose(expected[1], _gp(loaded.feature.members[0]).predict(x)[1])  # not one member alone


def test_the_ensemble_refuses_bad_members_and_configs():
    encoder = PixelEncoder(2, image_size=16, blocks=2)
    with pytest.raises(ValueError, match="number of members=1"):
        EncoderEnsemble([encoder])
    with pytest.raises(ValueError, match="member 1's config"):
        EncoderEnsemble([encoder, PixelEncoder(3, image_size=16, blocks=2)])
    with pytest.raises(ValueError, match="member 1 is a Linear"):
        EncoderEnsemble([encoder, torch.nn.Linear(2, 2)])
    with pytest.raises(ValueError, match="expected the keys 'members' and 'member'"):
        EncoderEnsemble.from_config({"type": "EncoderEnsemble", "members": 2, "weights": "x"})
    with pytest.raises(ValueError, match=r"encoder.members=0 is not allowed: it must be an integer in \[1, 16\]"):
        EncoderConfig.from_dict({"objective": "state_estimate", "members": 0})
    with pytest.raises(ValueError, match="encoder.members=3 with encoder.objective='marginal_likelihood'"):
        EncoderConfig.from_dict({"members": 3})
    with pytest.raises(ValueError, match="encoder.bootstrap"):
        EncoderConfig.from_dict({"objective": "state_estimate", "members": 2, "bootstrap": "yes"})


def _learner(bootstrap: bool = True, seed: int = 0, members: int = 3) -> StateEstimateLearner:
    gp = GPPolicy(2, 1, in_keys=["pixels"], feature=_ensemble(members, seed=11), obs_shape=(6, 16, 16), capacity=400,
                  mean="linear", mean_bias=False, target_scale=0.004, action_mapping="discrete", input_normalization="none")
    return StateEstimateLearner(gp, state_transform=paper_feature(), estimator_options={"steps": 15, "batch_size": 16},
                                bootstrap=bootstrap, seed=seed)


def _steps(n: int, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    state = torch.zeros(n, 4)
    state[:, 2:] = torch.randn(n, 2, generator=g) * torch.tensor([0.02, 0.2])
    frames = torch.rand(n, 6, 16, 16, generator=g) * 0.1
    frames[:, :, :4] += state[:, 2].view(n, 1, 1, 1) * 20  # a band whose brightness is theta
    return TensorDict(pixels=frames.clamp(0, 1), observation=state, batch_size=[n])


def _fitted(learner: StateEstimateLearner) -> list[torch.Tensor]:
    steps = _steps(60, seed=1)
    learner.observe(steps)
    info = learner.refit(steps["pixels"][:10], torch.randn(10, 1, generator=torch.Generator().manual_seed(3)) * 0.004)
    assert info["estimator_fit"] == 1.0 and info["estimator_ok"] == 1.0
    assert info["estimator_spread_0"] > 0 and info["estimator_spread_1"] > 0
    assert learner.last_estimator_fit.spread == [info["estimator_spread_0"], info["estimator_spread_1"]]
    return [torch.cat([p.detach().flatten() for p in m.parameters()]) for m in learner.module.feature.members]


def test_each_member_is_fitted_on_its_own_bootstrap_resample_seeded_by_the_run():
    weights = _fitted(_learner())
    assert not torch.allclose(weights[0], weights[1])
    again = _fitted(_learner())  # the same seed and initial weights: the same fit
    for a, b in zip(weights, again):
        torch.testing.assert_close(a, b)
    other_seed = _fitted(_learner(seed=1))
    assert not torch.allclose(other_seed[0], weights[0])
    # the same frames for every member (bootstrap=false): another fit from the same initial weights
    assert not torch.allclose(_fitted(_learner(bootstrap=False))[0], weights[0])
    with pytest.raises(ValueError, match="bootstrap"):
        _learner(bootstrap="no")


def test_the_refit_log_keeps_the_estimators_rmse_and_spread():
    result = TrainResult()
    result.record_refit(10, {"fit_ok": 1.0, "estimator_rmse_0": 0.5, "estimator_rmse_1": 2.0,
                             "estimator_spread_0": 0.1, "estimator_spread_1": 0.3}, {"outputscale": [1.0]})
    result.record_refit(10, {"fit_ok": 1.0}, {"outputscale": [1.0]})  # no estimator fit at this refit
    first, second = result.refit_log
    assert first["estimator_rmse"] == [0.5, 2.0] and first["estimator_spread"] == [0.1, 0.3]
    assert "estimator_rmse" not in second and "estimator_spread" not in second


def test_encoder_members_builds_an_ensemble_novice():
    from torchrl_devdagger.factories import make_learner

    cfg = compose("devdagger", ["env.from_pixels=true", "encoder.members=3", "encoder.bootstrap=false"])
    learner = make_learner(cfg["novice"], env=cfg["env"], encoder=cfg["encoder"], task=cfg["task"])
    feature = learner.module.feature
    assert isinstance(feature, EncoderEnsemble) and len(feature) == 3 and learner.bootstrap is False
    assert feature.latent_dim == 2 and learner.module.input_dim == 2
    default = compose("devdagger", ["env.from_pixels=true"])
    assert isinstance(make_learner(default["novice"], env=default["env"], encoder=default["encoder"],
                                   task=default["task"]).module.feature, PixelEncoder)


@pytest.mark.slow
def test_a_recipe_run_with_an_ensemble_logs_its_spread_and_saves_a_loadable_novice(tmp_path):
    overrides = [
        "protocol=paper", "env.from_pixels=true", "env.frame_size=16", "encoder.blocks=2", "encoder.members=2",
        "encoder.estimator_steps=5", "novice.pixels.capacity=200", "collector.total_frames=40",
        "collector.refit_every=20", "gate.warmup_steps=10", "protocol.eval_episodes=1", "diagnostics.episodes=1",
        "progress=false", "logger=none", "evaluation.curve_points=[]", "evaluation.baselines=false",
    ]
    torch.manual_seed(0)
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    first = results["train"]["refit_log"][0]
    assert len(first["estimator_spread"]) == 2 and all(v > 0 for v in first["estimator_spread"])
    novice = GPPolicy.load(tmp_path / "novice.pt")
    assert isinstance(novice.feature, EncoderEnsemble) and len(novice.feature) == 2
    loc, scale, _ = novice.predict(novice.get_data()[0][:3])
    assert loc.shape == (3, 1) and torch.isfinite(scale).all()
