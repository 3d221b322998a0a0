"""Tests of torchrl_devdagger.modules.GPPolicy (exact-GP novice as a TensorDict module)."""
from __future__ import annotations

import copy
import math
import pickle
import warnings

import gpytorch
import pytest
import torch
from linear_operator.utils.errors import NotPSDError
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn

import torchrl_devdagger.modules.gp.fitting as gp_fitting_mod
import torchrl_devdagger.modules.gp.model as gp_model_mod
from torchrl_devdagger.modules.gp.fitting import collapsed_outputs
from torchrl_devdagger.modules.gp.predictor_base import MIN_VARIANCE
from torchrl_devdagger.modules.gp.standardization import rescale_hyperparameters
from torchrl_devdagger.modules.gp.training_set import training_features
from torchrl_devdagger.modules import (
    BatchIndependentExactGP,
    FeatureScaling,
    FitResult,
    GPFitWarning,
    GPPolicy,
    exact_marginal_log_likelihood,
)

F64 = torch.float64


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def _targets(X: torch.Tensor, m: int = 1) -> torch.Tensor:
    X = X.to(F64)
    cols = [torch.sin(2.0 * X[:, 0]) + 0.5 * X[:, 1], torch.cos(X[:, 0]) * X[:, 1] - 0.3][:m]
    return torch.stack(cols, -1)


def _fitted(n=40, d=2, m=1, mean="constant", capacity=None, **kwargs) -> tuple[GPPolicy, torch.Tensor, torch.Tensor]:
    X = torch.rand(n, d) * 2 - 1
    Y = _targets(X, m)
    policy = GPPolicy(d, m, mean=mean, capacity=capacity or max(n, 10) + 10, **kwargs)
    policy.set_data(X, Y)
    result = policy.fit()
    assert result.success, result.message
    return policy, X, Y


def _gpytorch_reference(policy: GPPolicy, x: torch.Tensor):
    """GPyTorch's exact posterior (fresh model, no caches) in output units at observations x."""
    X, Y = policy.get_data()
    F = training_features(policy)
    Z = (F - policy.input_mean) / policy.input_std
    Yt = ((Y - policy.target_mean) / policy.target_std).T.contiguous()
    lik = gpytorch.likelihoods.GaussianLikelihood(
        batch_shape=torch.Size([policy.action_dim]),
        noise_constraint=gpytorch.constraints.GreaterThan(policy.config()["noise_lower_bound"]),
    ).to(F64)
    model = BatchIndependentExactGP(policy.input_dim, policy.action_dim, lik, mean=policy.mean, train_inputs=Z, train_targets=Yt).to(F64)
    model.load_state_dict(policy.gp.state_dict())
    model.eval()
    lik.eval()
    zt = policy.transform_inputs(x.reshape(-1, *x.shape[policy_ndim(policy, x):]))
    with torch.no_grad(), gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(100000):
        latent = model(zt)
        pred = lik(latent)
        loc = pred.mean.T * policy.target_std + policy.target_mean
        scale = pred.variance.sqrt().T * policy.target_std
        latent_scale = latent.variance.sqrt().T * policy.target_std
    return loc, scale, latent_scale


def policy_ndim(policy, x):
    return x.ndim - len(policy.obs_shape)


# --------------------------------------------------------------------------------------- exactness
@pytest.mark.parametrize("mean", ["constant", "linear"])
@pytest.mark.parametrize("m", [1, 2])
def test_matches_gpytorch_exact_posterior(mean, m):
    policy, X, _ = _fitted(n=50, d=3, m=m, mean=mean)
    xt = torch.cat([X[:5].to(F64), torch.randn(20, 3, dtype=F64), 4 * torch.randn(5, 3, dtype=F64)])
    loc, scale, latent = policy.predict(xt)
    ref_loc, ref_scale, ref_latent = _gpytorch_reference(policy, xt)
    assert loc.dtype == F64 and loc.shape == (30, m)
    torch.testing.assert_close(loc, ref_loc, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(scale, ref_scale, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(latent, ref_latent, atol=1e-6, rtol=1e-6)
    assert (scale > latent).all()


def test_matches_gpytorch_beyond_800_points_exact_variance():
    """Above 800 points GPyTorch's fast_pred_var defaults to LOVE; GPPolicy stays exact."""
    X = torch.rand(900, 2) * 2 - 1
    policy = GPPolicy(2, 1, capacity=900, fit_iterations=3)
    policy.set_data(X, _targets(X))
    assert policy.fit().success
    xt = torch.randn(16, 2, dtype=F64) * 1.5
    loc, scale, latent = policy.predict(xt)
    ref_loc, ref_scale, ref_latent = _gpytorch_reference(policy, xt)
    torch.testing.assert_close(loc, ref_loc, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(scale, ref_scale, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(latent, ref_latent, atol=1e-6, rtol=1e-6)


@pytest.mark.parametrize("mean", ["constant", "linear"])
def test_fast_objective_equals_gpytorch_mll(mean):
    n, d, m = 30, 3, 2
    Z = torch.randn(n, d, dtype=F64)
    Y = torch.randn(m, n, dtype=F64)
    lik = gp_model_mod.make_likelihood(m).to(F64)
    model = BatchIndependentExactGP(d, m, lik, mean=mean, train_inputs=Z, train_targets=Y).to(F64)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    model.train()
    Z.requires_grad_(True)  # the input gradient is the hook for joint (deep-kernel) feature training
    ref = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)(model(Z), Y)
    ref.sum().backward()
    ref_grads = [p.grad.clone() for p in model.parameters()] + [Z.grad.clone()]
    model.zero_grad()
    Z.grad = None
    fast = exact_marginal_log_likelihood(model, Z, Y)
    fast.sum().backward()
    torch.testing.assert_close(fast, ref, atol=1e-10, rtol=1e-10)
    for g, r in zip([p.grad for p in model.parameters()] + [Z.grad], ref_grads):
        torch.testing.assert_close(g, r, atol=1e-9, rtol=1e-9)


def test_fit_objectives_reach_same_optimum():
    X = torch.rand(30, 2) * 2 - 1
    Y = _targets(X)
    a, b = GPPolicy(2, objective="fast"), GPPolicy(2, objective="gpytorch")
    for p in (a, b):
        p.set_data(X, Y)
        assert p.fit().success
    torch.testing.assert_close(a.prior_std, b.prior_std, rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(a.lengthscale, b.lengthscale, rtol=1e-2, atol=1e-4)


# --------------------------------------------------------------------------------------- behaviour
def test_std_grows_away_from_data_and_tends_to_prior_std():
    X = torch.rand(30, 1) * 2 - 1
    policy = GPPolicy(1, 1)
    policy.set_data(X, torch.sin(3 * X))
    policy.fit()
    r = torch.tensor([0.0, 1.5, 2.0, 3.0, 5.0, 10.0, 1e3, 1e5], dtype=F64).unsqueeze(-1)
    loc, scale, latent = policy.predict(r)
    s = scale.squeeze(-1)
    assert (s[2:6].diff() > 0).all(), s  # grows beyond the data
    assert s[1] > s[0]
    prior = policy.prior_std.to(F64)
    torch.testing.assert_close(scale[-1], prior, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(latent[-1], policy.latent_prior_std, rtol=1e-9, atol=1e-12)
    assert (scale[:-1] <= prior + 1e-12).all()
    # far away the mean returns to the (constant) prior mean, not to the boundary value: no input clamping
    const = policy.gp.mean_module.constant.detach() * policy.target_std + policy.target_mean
    torch.testing.assert_close(loc[-1], const, rtol=1e-9, atol=1e-9)
    assert not torch.allclose(loc[-1], policy.predict(torch.tensor([[1.0]], dtype=F64))[0][0], atol=1e-3)


def test_prior_std_is_in_output_units():
    X = torch.rand(30, 2) * 2 - 1
    Y = _targets(X)
    a, b = GPPolicy(2), GPPolicy(2)
    a.set_data(X, Y)
    b.set_data(X, 10.0 * Y + 3.0)
    a.fit(), b.fit()
    torch.testing.assert_close(b.prior_std, 10.0 * a.prior_std, rtol=1e-5, atol=0)
    torch.testing.assert_close(b.latent_prior_std, 10.0 * a.latent_prior_std, rtol=1e-5, atol=0)
    torch.testing.assert_close(a.prior_std, (a.outputscale + a.noise).sqrt())
    assert a.prior_std.shape == (1,) and a.noise.shape == (1,) and a.outputscale.shape == (1,)
    # standardized noise respects the lower bound of 1e-4 (deterministic expert)
    assert float(a.noise / a.target_std.square()) >= 1e-4 * (1 - 1e-9)


@pytest.mark.parametrize("mean", ["constant", "linear"])
def test_warm_start_keeps_the_function_when_statistics_change(mean):
    """fit() re-expresses the previous hyperparameters for the new standardization (same GP in output units)."""
    policy, X, Y = _fitted(n=30, d=2, m=2, mean=mean)
    xt = torch.randn(8, 2, dtype=F64) * 2
    before = policy.predict(xt)
    names = ("input_mean", "input_std", "target_mean", "target_std")
    old = [getattr(policy, k).clone() for k in names]
    new = [old[0] + 0.3, old[1] * 1.7, old[2] - 2.0, old[3] * 0.4]
    with torch.no_grad():
        rescale_hyperparameters(policy.gp, policy.options, old, new)
        for k, v in zip(names, new):
            getattr(policy, k).copy_(v)
    for a, b in zip(policy.predict(xt), before):
        torch.testing.assert_close(a, b, atol=1e-8, rtol=1e-8)
    torch.testing.assert_close(policy.prior_std, (policy.outputscale + policy.noise).sqrt())


def test_multi_output():
    policy, X, Y = _fitted(n=60, d=2, m=2)
    loc, scale, latent = policy.predict(X[:10])
    assert loc.shape == scale.shape == latent.shape == (10, 2)
    assert loc.dtype == torch.float32
    torch.testing.assert_close(loc.to(F64), Y[:10], atol=5e-2, rtol=0)
    assert policy.prior_std.shape == (2,)
    # the outputs are independent GPs with their own hyperparameters, in one batched model
    assert policy.gp.covar_module.base_kernel.lengthscale.shape == (2, 1, 2)
    assert not torch.allclose(policy.lengthscale[0], policy.lengthscale[1])
    # each output equals a single-output GP with the same hyperparameters
    single = GPPolicy(2, 1, capacity=policy.capacity)
    single.set_data(X, Y[:, 1:])
    with torch.no_grad():
        for name, p in single.gp.named_parameters():
            p.copy_(dict(policy.gp.named_parameters())[name][1:])
        single.input_mean.copy_(policy.input_mean), single.input_std.copy_(policy.input_std)
        single.target_mean.copy_(policy.target_mean[1:]), single.target_std.copy_(policy.target_std[1:])
    xt = torch.randn(7, 2, dtype=F64)
    torch.testing.assert_close(single.predict(xt)[1][:, 0], policy.predict(xt)[1][:, 1], atol=1e-10, rtol=1e-10)


def test_cold_start_and_single_point():
    policy = GPPolicy(3, 2)
    td = policy(TensorDict(observation=torch.randn(4, 3), batch_size=[4]))
    assert torch.equal(td["loc"], torch.zeros(4, 2))
    torch.testing.assert_close(td["scale"], policy.prior_std.float().expand(4, 2))
    torch.testing.assert_close(policy.prior_std, torch.full((2,), math.sqrt(1.0 + 1e-2), dtype=F64))
    assert (td["scale"] > 0.9 * policy.prior_std).all()  # any uncertainty gate with alpha < 1 queries
    with pytest.raises(RuntimeError, match="no training data"):
        policy.fit()
    x0 = torch.tensor([[0.3, -0.2, 0.1]])
    policy.extend(x0, torch.tensor([[1.5, -2.0]]))
    result = policy.fit()
    assert result.success and result.n_data == 1
    loc, scale, _ = policy.predict(x0)
    torch.testing.assert_close(loc, torch.tensor([[1.5, -2.0]]), atol=1e-2, rtol=0)
    assert torch.isfinite(scale).all() and (scale < policy.prior_std).all()
    far_loc, far_scale, _ = policy.predict(torch.full((1, 3), 1e4))
    torch.testing.assert_close(far_scale[0], policy.prior_std.float())


def test_duplicated_and_near_duplicated_points_fit():
    X = torch.rand(20, 2)
    X = torch.cat([X, X, X, X + 1e-7, X + 1e-9 * torch.randn_like(X)])
    Y = _targets(X)  # deterministic expert: duplicates agree
    policy = GPPolicy(2, capacity=200)
    policy.set_data(X, Y)
    with warnings.catch_warnings():
        warnings.simplefilter("error", GPFitWarning)
        result = policy.fit()
    assert result.success
    loc, scale, latent = policy.predict(X)
    assert torch.isfinite(loc).all() and torch.isfinite(scale).all() and torch.isfinite(latent).all()
    torch.testing.assert_close(loc.to(F64), Y, atol=1e-2, rtol=0)
    # contradicting duplicates (noisy expert) also fit
    policy.set_data(torch.cat([X[:20], X[:20]]), torch.cat([Y[:20], Y[:20] + 0.1]))
    assert policy.fit().success


def test_batch_dims_and_discrete_mapping():
    policy, X, _ = _fitted(n=30, d=2, m=1)
    obs = torch.randn(3, 5, 2)
    td = policy(TensorDict(observation=obs, batch_size=[3, 5]))
    assert td["loc"].shape == (3, 5, 1) and td["scale"].shape == (3, 5, 1) and td["latent_scale"].shape == (3, 5, 1)
    flat = policy.predict(obs.reshape(15, 2))
    torch.testing.assert_close(td["loc"].reshape(15, 1), flat[0])
    torch.testing.assert_close(td["scale"].reshape(15, 1), flat[1])
    assert torch.equal(td["action"], td["loc"])
    # a single unbatched observation
    td1 = policy(TensorDict(observation=obs[0, 0], batch_size=[]))
    assert td1["loc"].shape == (1,)
    torch.testing.assert_close(td1["loc"], flat[0][0])

    disc = GPPolicy(2, 1, action_mapping="discrete", action_key="act")
    disc.set_data(X, torch.where(X[:, :1] > 0, 1.0, -1.0))
    disc.fit()
    out = disc(TensorDict(observation=obs, batch_size=[3, 5]))
    assert out["act"].shape == (3, 5) and out["act"].dtype == torch.long
    assert set(out["act"].unique().tolist()) <= {0, 1}
    assert torch.equal(out["act"], (out["loc"] > 0).long().squeeze(-1))


def test_custom_keys_and_nested_in_key():
    X = torch.rand(20, 2)
    policy = GPPolicy(2, in_keys=[("agent", "obs")], loc_key="mu", scale_key="sigma", latent_scale_key="sigma_f",
                      action_key=("agent", "act"), prior_std_key=("agent", "prior"), latent_prior_std_key=None)
    policy.set_data(X, _targets(X))
    policy.fit()
    td = policy(TensorDict({"agent": {"obs": torch.rand(4, 2)}}, batch_size=[4]))
    for key in ("mu", "sigma", "sigma_f", ("agent", "act"), ("agent", "prior")):
        assert td.get(key).shape == (4, 1)
    torch.testing.assert_close(td["agent", "prior"], policy.prior_std.float().expand(4, 1))
    assert "latent_prior_std" not in td.keys()
    assert policy.out_keys == ["mu", "sigma", "sigma_f", ("agent", "act"), ("agent", "prior")]


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_output_dtype_follows_input(dtype):
    policy, _, _ = _fitted(n=20)
    loc, scale, latent = policy.predict(torch.rand(3, 2, dtype=dtype))
    assert loc.dtype == scale.dtype == latent.dtype == dtype
    assert policy.train_inputs.dtype == torch.float32 and policy.train_targets.dtype == F64


def test_linear_mean_extrapolates_linear_function():
    X = torch.rand(40, 2) * 2 - 1
    Y = (2.0 * X[:, :1] - X[:, 1:] + 0.5).to(F64)
    lin, const = GPPolicy(2, mean="linear"), GPPolicy(2, mean="constant")
    for p in (lin, const):
        p.set_data(X, Y)
        assert p.fit().success
    far = torch.tensor([[10.0, -10.0], [-30.0, 5.0]], dtype=F64)
    truth = 2.0 * far[:, :1] - far[:, 1:] + 0.5
    torch.testing.assert_close(lin.predict(far)[0], truth, rtol=2e-2, atol=0.0)
    assert (const.predict(far)[0] - truth).abs().min() > 5.0
    # with identical kernel/noise hyperparameters the std does not depend on the mean function
    with torch.no_grad():
        for name in ("covar_module.raw_outputscale", "covar_module.base_kernel.raw_lengthscale", "likelihood.noise_covar.raw_noise"):
            dict(const.gp.named_parameters())[name].copy_(dict(lin.gp.named_parameters())[name])
        for name in ("input_mean", "input_std", "target_mean", "target_std"):
            getattr(const, name).copy_(getattr(lin, name))
    xt = torch.cat([X.to(F64), far])
    torch.testing.assert_close(lin.predict(xt)[1], const.predict(xt)[1], atol=1e-12, rtol=1e-12)
    torch.testing.assert_close(lin.predict(xt)[2], const.predict(xt)[2], atol=1e-12, rtol=1e-12)


def test_an_outputscale_that_underflowed_to_zero_predicts_the_mean_function_not_nan():
    # a fit can leave the raw outputscale so low that its softplus is exactly 0 (seen from pixels on a mirror pair of
    # labels); the predictors divide by the outputscale, so they folded it to nan
    X = torch.tensor([[-0.06, 2.66], [0.07, -2.58]], dtype=F64)
    Y = torch.tensor([[0.0028], [-0.0028]], dtype=F64)
    for kind in ("exact", "sparse"):
        policy = GPPolicy(2, mean="linear", capacity=8, **({"max_exact_points": 1, "inducing_points": 1} if kind == "sparse" else {}))
        policy.set_data(X, Y)
        with torch.no_grad():
            policy.gp.covar_module.raw_outputscale.fill_(-1e4)
        assert float(policy.gp.covar_module.outputscale.detach()) == 0.0
        far = torch.tensor([[8.5, 17.3], [0.0, 0.0]], dtype=F64)
        loc, scale, latent = policy.predict(far)
        assert torch.isfinite(loc).all() and torch.isfinite(scale).all() and torch.isfinite(latent).all(), kind
        h = policy.gp.hyperparameters()
        w = h["weights"][0] / policy.input_std  # the linear mean in raw units
        mean = policy.target_mean + policy.target_std * (h["bias"][0] + ((far - policy.input_mean) * w).sum(-1, keepdim=True))
        torch.testing.assert_close(loc, mean.to(loc.dtype), rtol=1e-6, atol=1e-9)
        floor = math.sqrt(MIN_VARIANCE) * float(policy.target_std)  # the latent variance's lower clamp
        assert (latent <= 1.01 * floor).all(), f"no signal variance: the latent std at its floor {floor}, got {latent}"


def test_an_outputscale_floor_keeps_the_latent_std_where_a_linear_mean_explains_the_labels(tmp_path):
    X = torch.rand(6, 2) * 2 - 1
    Y = (2.0 * X[:, :1] - X[:, 1:]).to(F64)
    free = GPPolicy(2, mean="linear", capacity=20)
    floored = GPPolicy(2, mean="linear", capacity=20, outputscale_lower_bound=0.5)
    for p in (free, floored):
        p.set_data(X, Y)
        assert p.fit().success
    unit = floored.target_std.square().reshape(-1)
    assert (floored.outputscale / unit >= 0.5).all()
    assert (free.outputscale / unit < 0.05).all()  # the mean explains the labels: without a floor the signal goes
    far = torch.tensor([[20.0, -20.0]], dtype=F64)
    assert floored.predict(far)[2].item() > 0.9 * math.sqrt(0.5) * floored.target_std.item()
    assert free.predict(far)[2].item() < 0.3 * floored.predict(far)[2].item()
    floored.save(tmp_path / "novice.pt")
    loaded = GPPolicy.load(tmp_path / "novice.pt")
    assert loaded.config()["outputscale_lower_bound"] == 0.5
    for a, b in zip(floored.predict(far), loaded.predict(far)):
        torch.testing.assert_close(a, b)
    for bad in (1.0, 0.0, -1.0):
        with pytest.raises(ValueError, match="outputscale_lower_bound"):
            GPPolicy(2, outputscale_lower_bound=bad)


def _collapsing_data():
    """Three points a linear mean explains, then 300 of a curved output 0 and a linear output 1."""
    g = torch.Generator().manual_seed(0)
    X = (torch.rand(300, 3, generator=g, dtype=F64) * 4 - 2)
    Y = torch.stack([torch.sin(3 * X[:, 0]) + X[:, 1], 0.5 * X[:, 2]], -1)
    return X, Y


def test_restart_collapsed_re_fits_an_output_a_warm_start_left_explaining_everything_as_noise():
    X, Y = _collapsing_data()
    fits = {}
    for restart in (False, True):
        p = GPPolicy(3, 2, mean="linear", restart_collapsed=restart)
        p.set_data(X[:3], Y[:3])
        assert p.fit().success
        assert collapsed_outputs(p.gp).all()  # three points: the linear mean explains them, the signal goes
        p.set_data(X, Y)
        fits[restart] = (p, p.fit())
    (warm, warm_fit), (fresh, fresh_fit) = fits[False], fits[True]
    assert collapsed_outputs(warm.gp).tolist() == [True, True]  # the warm start stays in the collapsed optimum
    # output 0 (a sine) takes the fresh fit; output 1 is linear: its collapse is the better optimum and stays
    assert collapsed_outputs(fresh.gp).tolist() == [False, True]
    assert "fresh fit kept for [0]" in fresh_fit.message
    assert fresh_fit.loss < warm_fit.loss - 100
    torch.testing.assert_close(fresh.outputscale[1], warm.outputscale[1])  # the output kept warm is the warm fit
    x = X[:50]
    assert (fresh.predict(x)[0][:, 0] - Y[:50, 0]).abs().mean() < 0.1 * (warm.predict(x)[0][:, 0] - Y[:50, 0]).abs().mean()
    # where no output has collapsed, the option changes nothing
    same = [GPPolicy(3, 1, mean="linear", restart_collapsed=r) for r in (False, True)]
    for q in same:
        q.set_data(X[:100], Y[:100, :1])
        q.fit()
        q.set_data(X, Y[:, :1])
        q.fit()
    assert not collapsed_outputs(same[1].gp).any()
    for a, b in zip(same[0].gp.parameters(), same[1].gp.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="restart_collapsed"):
        GPPolicy(3, restart_collapsed="sometimes")


def _count_optimize(monkeypatch, fail_at: int | None = None) -> list:
    """Counts the fit's optimizer calls (raising OptimizerFailed at call ``fail_at``); returns the list of calls."""
    calls = []
    real = gp_fitting_mod.optimize

    def counting(*args, **kwargs):
        calls.append(1)
        if len(calls) == fail_at:
            raise gp_fitting_mod.OptimizerFailed("no progress")
        return real(*args, **kwargs)

    monkeypatch.setattr(gp_fitting_mod, "optimize", counting)
    return calls


def test_restart_collapsed_keeps_the_warm_fit_when_the_restart_fails(monkeypatch):
    X, Y = _collapsing_data()
    p = GPPolicy(3, 2, mean="linear", restart_collapsed=True)
    p.set_data(X[:3], Y[:3])
    p.fit()
    p.set_data(X, Y)
    calls = _count_optimize(monkeypatch, fail_at=2)  # the restart's optimizer fails
    r = p.fit()
    assert len(calls) == 2 and r.success and "restart of collapsed output(s) [0, 1] failed" in r.message
    assert collapsed_outputs(p.gp).all()  # the warm fit, restored


def test_restart_collapsed_leaves_an_output_with_constant_targets_alone(monkeypatch):
    # mountain car's idle action: every label 0; a fresh fit of it collapses again, so none is tried
    X, Y = _collapsing_data()
    Y = torch.stack([Y[:, 0], torch.zeros_like(Y[:, 0])], -1)
    p = GPPolicy(3, 2, mean="linear", restart_collapsed=True)
    p.set_data(X[:3], Y[:3])
    p.fit()
    p.set_data(X, Y)
    calls = _count_optimize(monkeypatch)
    r = p.fit()
    assert len(calls) == 2 and "re-fitted" in r.message and "[0]" in r.message and "[0, 1]" not in r.message
    assert collapsed_outputs(p.gp).tolist() == [False, True]
    # with only the constant output collapsed, no restart is run at all
    q = GPPolicy(3, 1, mean="linear", restart_collapsed=True)
    q.set_data(X[:3], Y[:3, 1:])
    q.fit()
    q.set_data(X, Y[:, 1:])
    calls.clear()
    r = q.fit()
    assert len(calls) == 1 and "re-fitted" not in r.message


def test_constant_outputs_prior_keeps_the_std_of_an_output_whose_labels_never_vary():
    # mountain car's warm-up: every label is one action, so every output of the one-hot is constant
    torch.manual_seed(0)
    X = 0.1 * torch.randn(12, 2)
    Y = torch.zeros(12, 3)
    Y[:, 2] = 1.0
    Y[:6, 0] = torch.linspace(0.0, 1.0, 6)  # output 0 varies: it is fitted either way
    near, far = torch.zeros(1, 2), torch.full((1, 2), 5.0)
    stds = {}
    for mode in ("fit", "prior"):
        p = GPPolicy(2, 3, mean="linear", action_mapping="argmax", constant_outputs=mode)
        p.set_data(X, Y)
        r = p.fit()
        assert r.success and (("[1, 2] with all-equal labels" in r.message) == (mode == "prior"))
        out = {k: p(TensorDict(observation=x, batch_size=[1])) for k, x in (("near", near), ("far", far))}
        assert torch.allclose(out["far"]["loc"][0, 1:], torch.tensor([0.0, 1.0]), atol=1e-6)  # the mean is fitted
        stds[mode] = {k: v["latent_scale"][0] for k, v in out.items()}
        p.fit()  # a warm refit keeps it so
        assert torch.allclose(p(TensorDict(observation=far, batch_size=[1]))["latent_scale"][0], stds[mode]["far"], rtol=1e-4)
    # fitted, the constant outputs' std is ~0 everywhere; with the prior it is the prior's far from the labels
    assert (stds["fit"]["far"][1:] < 1e-3).all()
    assert (stds["prior"]["far"][1:] > 0.9).all() and (stds["prior"]["near"][1:] < 0.5).all()
    assert torch.allclose(stds["prior"]["far"][0], stds["fit"]["far"][0])  # a varying output is untouched
    with pytest.raises(ValueError, match=r"constant_outputs.*'sometimes'.*'fit', 'prior'"):
        GPPolicy(2, constant_outputs="sometimes")


def test_constant_outputs_prior_an_output_that_starts_to_vary_starts_from_the_prior(monkeypatch):
    # its labels' std is 0.2 now: the prior re-expressed in the new units would start at outputscale 25
    torch.manual_seed(0)
    X = 0.1 * torch.randn(20, 2)
    Y = torch.zeros(20, 2)
    Y[:, 0] = torch.linspace(0.0, 1.0, 20)
    p = GPPolicy(2, 2, mean="linear", action_mapping="argmax", constant_outputs="prior")
    p.set_data(X[:10], Y[:10])
    p.fit()
    prior_scale = float(p.gp.hyperparameters()["outputscale"][1].detach())
    Y[18:, 1] = 1.0
    p.set_data(X, Y)
    starts = []

    def recording(loss, params, **kwargs):  # the starting point of the fit, not optimized
        starts.append(p.gp.hyperparameters()["outputscale"].detach().clone())
        return float(loss()), 0

    monkeypatch.setattr(gp_fitting_mod, "optimize", recording)
    p.fit()
    assert len(starts) == 1 and starts[0][1] == pytest.approx(prior_scale)
    assert starts[0][0] != pytest.approx(prior_scale)  # a fitted output keeps its warm start


# --------------------------------------------------------------------------------------- errors
def test_non_finite_input_raises_naming_the_key():
    policy, _, _ = _fitted(n=10)
    for bad in (float("nan"), float("inf"), -float("inf")):
        obs = torch.zeros(3, 2)
        obs[1, 0] = bad
        with pytest.raises(ValueError, match="'observation'.*non-finite"):
            policy(TensorDict(observation=obs, batch_size=[3]))
        with pytest.raises(ValueError, match="non-finite"):
            policy.predict(obs)
    with pytest.raises(ValueError, match="X contains non-finite"):
        policy.extend(torch.tensor([[float("nan"), 0.0]]), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="Y contains non-finite"):
        policy.extend(torch.zeros(1, 2), torch.tensor([[float("inf")]]))
    assert policy.n_data == 10


def test_shape_errors_are_explicit():
    policy = GPPolicy(3, 2, capacity=10)
    with pytest.raises(ValueError, match=r"input_dim=3.*expects shape \[\.\.\., 3\]"):
        policy(TensorDict(observation=torch.zeros(4, 2), batch_size=[4]))
    with pytest.raises(ValueError, match="X and Y disagree.*5 points.*4 points"):
        policy.set_data(torch.zeros(5, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match=r"Y must have shape \[n, action_dim\] = \[n, 2\]"):
        policy.set_data(torch.zeros(5, 3), torch.zeros(5))
    with pytest.raises(ValueError, match=r"expects X of shape \[n, 3\]"):
        policy.set_data(torch.zeros(5, 4), torch.zeros(5, 2))
    policy.set_data(torch.zeros(8, 3), torch.zeros(8, 2))
    with pytest.raises(ValueError, match="capacity=10.*capacity="):
        policy.extend(torch.zeros(3, 3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="exceed capacity=10"):
        policy.set_data(torch.zeros(11, 3), torch.zeros(11, 2))
    assert policy.n_data == 8
    with pytest.raises(ValueError, match="set input_dim=2"):
        GPPolicy(3, feature=FeatureScaling([0, 1], [1.0, 2.0]))
    bad_feature = GPPolicy(3, feature=nn.Linear(5, 4))
    with pytest.raises(ValueError, match="input_dim=3"):
        bad_feature.set_data(torch.zeros(4, 5), torch.zeros(4, 1))
    with pytest.raises(ValueError, match=r"unexpected argument.*'train_feature'.*fit_deep_kernel"):
        policy.fit(train_feature=True)
    with pytest.raises(ValueError, match="action_mapping"):
        GPPolicy(2, action_mapping="softmax")


# --------------------------------------------------------------------------------------- fit failures
def _hyper(policy):
    return {k: v.detach().clone() for k, v in policy.gp.named_parameters()}


def _stats(policy):
    return [getattr(policy, k).clone() for k in ("input_mean", "input_std", "target_mean", "target_std")]


def _assert_restored(policy, hyper, stats, loc_before, xt):
    for k, v in policy.gp.named_parameters():
        assert torch.equal(v.detach(), hyper[k]), k
    for a, b in zip(_stats(policy), stats):
        assert torch.equal(a, b)
    loc, scale, _ = policy.predict(xt)
    assert torch.isfinite(loc).all() and torch.isfinite(scale).all()
    if loc_before is not None:
        torch.testing.assert_close(loc, loc_before)


@pytest.fixture
def fitted_with_new_data():
    policy, X, Y = _fitted(n=30)
    Xn = torch.rand(5, 2) * 3
    policy.extend(Xn, _targets(Xn))  # the failing fit would also change the statistics
    xt = torch.randn(6, 2)
    return policy, xt, policy.predict(xt)[0]


def test_fit_not_psd_restores_and_warns(monkeypatch, fitted_with_new_data):
    policy, xt, loc_before = fitted_with_new_data
    hyper, stats = _hyper(policy), _stats(policy)

    def raise_not_psd(*args, **kwargs):
        raise NotPSDError("forced by test")

    monkeypatch.setattr(gp_model_mod, "psd_safe_cholesky", raise_not_psd)
    with pytest.warns(GPFitWarning, match="not positive definite"):
        result = policy.fit()
    assert isinstance(result, FitResult) and not result.success and math.isnan(result.loss)
    assert "restored" in result.message
    _assert_restored(policy, hyper, stats, loc_before, xt)
    monkeypatch.undo()
    assert policy.fit().success  # the next fit tries again


def test_fit_not_psd_escalates_jitter(monkeypatch, fitted_with_new_data):
    policy, _, _ = fitted_with_new_data
    real = gp_model_mod.psd_safe_cholesky

    def fails_at_small_jitter(A, *args, jitter=None, **kwargs):
        if jitter is None or jitter < 1e-6:
            raise NotPSDError("forced by test at small jitter")
        return real(A, *args, jitter=jitter, **kwargs)

    monkeypatch.setattr(gp_model_mod, "psd_safe_cholesky", fails_at_small_jitter)
    with pytest.warns(GPFitWarning, match="jitter 1e-08"):
        result = policy.fit()
    assert result.success and result.optimizer == "lbfgs" and result.jitter == 1e-6


def test_fit_nan_loss_restores_and_warns(monkeypatch, fitted_with_new_data):
    policy, xt, loc_before = fitted_with_new_data
    hyper, stats = _hyper(policy), _stats(policy)
    real = gp_fitting_mod.exact_marginal_log_likelihood
    monkeypatch.setattr(gp_fitting_mod, "exact_marginal_log_likelihood", lambda *a, **k: real(*a, **k) * float("nan"))
    with pytest.warns(GPFitWarning, match="non-finite loss"):
        result = policy.fit()
    assert not result.success
    _assert_restored(policy, hyper, stats, loc_before, xt)


def test_fit_lbfgs_failure_falls_back_to_adam(monkeypatch, fitted_with_new_data):
    policy, xt, _ = fitted_with_new_data

    def broken_step(self, closure):
        closure()
        raise RuntimeError("line search failed (forced by test)")

    monkeypatch.setattr(torch.optim.LBFGS, "step", broken_step)
    with pytest.warns(GPFitWarning, match="lbfgs.*line search failed.*adam"):
        result = policy.fit()
    assert result.success and result.optimizer == "adam"
    assert torch.isfinite(policy.predict(xt)[0]).all()


def test_fit_line_search_without_progress_is_a_failure(monkeypatch, fitted_with_new_data):
    policy, xt, loc_before = fitted_with_new_data
    hyper, stats = _hyper(policy), _stats(policy)

    def stuck_step(self, closure):  # evaluates, never moves (what a failed line search looks like)
        return closure()

    monkeypatch.setattr(torch.optim.LBFGS, "step", stuck_step)
    monkeypatch.setattr(torch.optim.Adam, "step", lambda self, closure=None: (_ for _ in ()).throw(RuntimeError("adam broken too")))
    with pytest.warns(GPFitWarning, match="no progress"):
        result = policy.fit()
    assert not result.success and "adam broken too" in result.message
    _assert_restored(policy, hyper, stats, loc_before, xt)


def test_fit_non_finite_parameters_restored(monkeypatch, fitted_with_new_data):
    policy, xt, loc_before = fitted_with_new_data
    hyper, stats = _hyper(policy), _stats(policy)

    def nan_step(self, closure=None):
        with torch.no_grad():
            for group in self.param_groups:
                for p in group["params"]:
                    p.fill_(float("nan"))

    monkeypatch.setattr(torch.optim.LBFGS, "step", nan_step)
    monkeypatch.setattr(torch.optim.Adam, "step", nan_step)
    with pytest.warns(GPFitWarning, match="non-finite"):
        assert not policy.fit().success
    _assert_restored(policy, hyper, stats, loc_before, xt)


# --------------------------------------------------------------------------------------- caching
class _Encoder(nn.Module):
    """A tiny trainable feature module on 'images' [C, H, W] (stands in for a CNN)."""

    def __init__(self, out=3):
        super().__init__()
        self.net = nn.Sequential(nn.Flatten(), nn.Linear(16, 8), nn.Tanh(), nn.Dropout(0.5), nn.Linear(8, out))
        self.seen_training = []

    def forward(self, x):
        self.seen_training.append(self.training)
        return self.net(x.float())


def _in_place(t, delta):
    with torch.no_grad():
        t.add_(delta)


def test_cache_rebuilt_once_after_every_change():
    policy, X, Y = _fitted(n=20)
    td = TensorDict(observation=torch.randn(2), batch_size=[])

    def calls_rebuild_once(change=None):
        before = policy.cache_rebuilds
        loc0 = policy(td.clone())["loc"]
        if change is not None:
            change()
        loc1 = policy(td.clone())["loc"]
        loc2 = policy(td.clone())["loc"]
        assert policy.cache_rebuilds - before == 1, change
        assert torch.equal(loc1, loc2)
        return loc0, loc1

    policy(td.clone())
    start = policy.cache_rebuilds
    policy(td.clone()), policy.predict(torch.randn(5, 2))
    assert policy.cache_rebuilds == start  # nothing changed: no rebuild

    def check(change):
        loc0, loc1 = calls_rebuild_once(change)
        assert not torch.equal(loc0, loc1), "the prediction should change"

    x_new = torch.tensor([[0.5, -0.5]])
    td = TensorDict(observation=x_new[0] + 0.05, batch_size=[])
    check(lambda: policy.extend(x_new, _targets(x_new) + 0.3))
    check(lambda: policy.fit())  # hyperparameters and statistics change with the new point
    check(lambda: policy.set_data(X, Y))
    check(lambda: _in_place(policy.gp.covar_module.base_kernel.raw_lengthscale, 0.3))  # in-place op
    check(lambda: setattr(policy.gp.covar_module.base_kernel, "lengthscale", 0.2))  # GPyTorch setter (.data write)
    check(lambda: setattr(policy.gp.likelihood, "noise", 0.3))
    check(lambda: _in_place(policy.target_mean, 1.0))
    fresh = GPPolicy(2, 1, capacity=policy.capacity)
    fresh.set_data(X[:5], Y[:5])
    fresh.fit()
    check(lambda: policy.load_state_dict(fresh.state_dict()))
    # a load_state_dict round trip reproduces the fresh module exactly
    torch.testing.assert_close(policy(td.clone())["scale"], fresh(td.clone())["scale"], rtol=0, atol=0)


@pytest.mark.parametrize("mean,m", [("constant", 1), ("linear", 2)])
def test_extend_updates_the_cache_incrementally_and_exactly(mean, m):
    policy, X, Y = _fitted(n=30, d=3, m=m, mean=mean, capacity=64)
    xt = torch.randn(12, 3, dtype=F64)
    policy.predict(xt)
    rebuilds, appends = policy.cache_rebuilds, policy.cache_appends
    for k in (1, 3, 2):  # several extends between calls are merged into one update
        Xn = torch.rand(k, 3) * 2 - 1
        policy.extend(Xn, _targets(Xn, m) + 0.1)
    Xn = torch.rand(4, 3) * 2 - 1
    policy.extend(Xn, _targets(Xn, m))
    incremental = policy.predict(xt)
    assert policy.cache_rebuilds == rebuilds + 1 and policy.cache_appends == appends + 1
    policy.extend(Xn[:1] + 1e-3, _targets(Xn[:1], m))
    incremental2 = policy.predict(xt)
    assert policy.cache_appends == appends + 2
    policy.invalidate_cache()
    full = policy.predict(xt)
    assert policy.cache_appends == appends + 2  # a full rebuild
    for a, b in zip(incremental2, full):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-9)
    for a, b in zip(full, _gpytorch_reference(policy, xt)):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-6)
    assert not torch.allclose(incremental[1], incremental2[1])
    # any other change in between forces a full rebuild
    policy.extend(Xn[:1] - 1e-3, _targets(Xn[:1], m))
    _in_place(policy.gp.covar_module.base_kernel.raw_lengthscale, 0.1)
    policy.predict(xt)
    assert policy.cache_appends == appends + 2


def test_cache_tracks_trainable_feature_module():
    enc = _Encoder()
    policy = GPPolicy(3, 1, feature=enc, capacity=64, in_keys=["pixels"])
    X = torch.randint(0, 255, (40, 1, 4, 4), dtype=torch.uint8)
    Y = torch.randn(40, 1)
    policy.set_data(X, Y)
    assert policy.train_inputs.dtype == torch.uint8 and policy.train_inputs.shape == (64, 1, 4, 4)
    assert policy.fit().success
    obs = torch.randint(0, 255, (2, 1, 4, 4), dtype=torch.uint8)
    td = TensorDict(pixels=obs, batch_size=[2])
    enc.train()
    enc.seen_training.clear()
    out = policy(td.clone())
    assert out["loc"].shape == (2, 1) and out["loc"].dtype == torch.float32
    assert enc.seen_training and not any(enc.seen_training)  # eval mode for prediction (dropout off)
    assert enc.training  # restored afterwards
    # dataset latents are computed at cache-build time, only the new input is encoded per call
    enc.seen_training.clear()
    policy(td.clone())
    assert len(enc.seen_training) == 1
    rebuilds = policy.cache_rebuilds
    # an optimizer step on the feature module invalidates the cache (exactly one rebuild)
    opt = torch.optim.SGD(enc.parameters(), lr=0.1)
    enc(X[:4]).sum().backward()
    opt.step()
    loc1 = policy(td.clone())["loc"]
    policy(td.clone())
    assert policy.cache_rebuilds == rebuilds + 1
    assert not torch.equal(loc1, out["loc"])
    # the same numbers as a feature-free GP on the precomputed features
    enc.eval()
    with torch.no_grad():
        feats = enc(X).to(F64)
    plain = GPPolicy(3, 1, capacity=64, obs_dtype=F64)
    plain.set_data(feats, Y)
    plain.load_state_dict({k: v for k, v in policy.state_dict().items() if not k.startswith(("feature.", "train_inputs"))}, strict=False)
    with torch.no_grad():
        test_feats = enc(obs).to(F64)
    torch.testing.assert_close(plain.predict(test_feats)[1], policy.predict(obs)[1].to(F64), atol=1e-6, rtol=1e-5)


# --------------------------------------------------------------------------------------- state dict / save / load
def test_state_dict_round_trip_into_fresh_module():
    policy, X, _ = _fitted(n=25, d=2, m=2, mean="linear")
    fresh = GPPolicy(2, 2, mean="linear", capacity=policy.capacity)
    fresh.load_state_dict(policy.state_dict())
    assert fresh.n_data == policy.n_data == 25
    xt = torch.randn(9, 2)
    for a, b in zip(policy.predict(xt), fresh.predict(xt)):
        assert torch.equal(a, b)
    torch.testing.assert_close(fresh.prior_std, policy.prior_std, rtol=0, atol=0)
    # the structure is fixed: the same keys and shapes with or without data
    empty = GPPolicy(2, 2, mean="linear", capacity=policy.capacity).state_dict()
    assert {k: v.shape for k, v in empty.items()} == {k: v.shape for k, v in policy.state_dict().items()}


def test_fixed_shape_weight_sync_with_tensordict():
    """TorchRL-style weight sync (TensorDict.from_module / to_module / update_) carries data and hyperparameters."""
    src, X, _ = _fitted(n=25, d=2)
    dst = GPPolicy(2, 1, capacity=src.capacity)
    xt = torch.randn(4, 2)
    dst.predict(xt)  # builds a (prior) cache that must be invalidated
    weights = TensorDict.from_module(src)
    assert weights.shape == () and weights["train_inputs"].shape == (src.capacity, 2)
    with torch.no_grad():
        TensorDict.from_module(dst).update_(weights)  # in place, as a collector's weight update does
    assert dst.n_data == 25
    for a, b in zip(src.predict(xt), dst.predict(xt)):
        assert torch.equal(a, b)
    src.extend(torch.rand(3, 2), torch.rand(3, 1))
    src.fit()
    TensorDict.from_module(src).to_module(dst)  # swaps the tensors themselves
    assert dst.n_data == 28
    for a, b in zip(src.predict(xt), dst.predict(xt)):
        assert torch.equal(a, b)


def test_state_dict_round_trip_with_lazy_observation_buffer():
    feat = FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])
    policy = GPPolicy(2, feature=feat, capacity=50)
    X = torch.randn(30, 4) * 0.05
    policy.set_data(X, X[:, 2:3] * 3 + X[:, 3:4])
    policy.fit()
    fresh = GPPolicy(2, feature=FeatureScaling(indices=[2, 3], scales=[100.0, 10.0]), capacity=50)
    assert fresh.obs_shape is None
    fresh.load_state_dict(policy.state_dict())
    assert fresh.obs_shape == (4,)
    xt = torch.randn(5, 4) * 0.05
    assert torch.equal(policy.predict(xt)[0], fresh.predict(xt)[0])


def test_save_load_round_trip_feature_scaling(tmp_path):
    feat = FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])
    policy = GPPolicy(2, feature=feat, mean="linear", capacity=40, in_keys=[("next", "observation")])
    X = torch.randn(30, 4) * 0.05
    policy.set_data(X, X[:, 2:3] * 3 + X[:, 3:4])
    policy.fit()
    path = tmp_path / "novice.pt"
    policy.save(path)
    raw = torch.load(path, weights_only=True)  # plain tensors and Python values only
    assert raw["feature"] == feat.to_config()
    loaded = GPPolicy.load(path)
    assert isinstance(loaded.feature, FeatureScaling) and loaded.feature.to_config() == feat.to_config()
    assert loaded.in_keys == [("next", "observation")] and loaded.mean == "linear"
    xt = torch.randn(6, 4) * 0.05
    for a, b in zip(policy.predict(xt), loaded.predict(xt)):
        assert torch.equal(a, b)


def test_save_load_custom_feature_module(tmp_path):
    enc = _Encoder()
    policy = GPPolicy(3, feature=enc, capacity=32)
    X = torch.randint(0, 255, (20, 1, 4, 4), dtype=torch.uint8)
    policy.set_data(X, torch.randn(20, 1))
    policy.fit()
    path = tmp_path / "cnn_novice.pt"
    policy.save(path)
    with pytest.raises(ValueError, match="feature="):
        GPPolicy.load(path)
    other = _Encoder()  # different random weights, restored from the file
    loaded = GPPolicy.load(path, feature=other)
    for p, q in zip(enc.parameters(), other.parameters()):
        assert torch.equal(p, q)
    assert torch.equal(loaded.predict(X[:3])[1], policy.predict(X[:3])[1])


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_load_rejects_malicious_pickle(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pt"
    torch.save({"format": "torchrl_devdagger.GPPolicy", "config": _Evil(str(marker))}, path)
    with pytest.raises(ValueError, match="refusing to load"):
        GPPolicy.load(path)
    assert not marker.exists()
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump(_Evil(str(marker)), f)
    with pytest.raises((ValueError, RuntimeError, pickle.UnpicklingError)):
        GPPolicy.load(tmp_path / "evil.pkl")
    assert not marker.exists()


# --------------------------------------------------------------------------------------- TorchRL integration
def test_inside_tensordict_sequential():
    policy, _, _ = _fitted(n=20)
    seq = TensorDictSequential(
        TensorDictModule(lambda o: o * 0.5, in_keys=["raw"], out_keys=["observation"]),
        policy,
        TensorDictModule(lambda loc, scale: loc + 2 * scale, in_keys=["loc", "scale"], out_keys=["upper"]),
    )
    raw = torch.randn(7, 2)
    td = seq(TensorDict(raw=raw, batch_size=[7]))
    loc, scale, _ = policy.predict(raw * 0.5)
    torch.testing.assert_close(td["upper"], loc + 2 * scale)


@pytest.mark.parametrize("dist", ["normal", "torchrl_normal", "tanh_normal"])
def test_backbone_of_probabilistic_actor(dist):
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import ProbabilisticActor, TanhNormal
    from torchrl.modules.distributions import IndependentNormal

    policy, _, _ = _fitted(n=20, action_key="novice_action")
    dist_class, kwargs = {
        "normal": (torch.distributions.Normal, {}),
        "torchrl_normal": (IndependentNormal, {}),
        "tanh_normal": (TanhNormal, {"low": -1.0, "high": 1.0}),
    }[dist]
    actor = ProbabilisticActor(policy, in_keys=["loc", "scale"], distribution_class=dist_class, distribution_kwargs=kwargs, return_log_prob=True)
    td = TensorDict(observation=torch.randn(5, 2), batch_size=[5])
    out = actor(td.clone())
    assert out["action"].shape == (5, 1)
    assert any("log_prob" in str(k) for k in out.keys())
    d = actor.get_dist(td.clone())
    loc, scale, _ = policy.predict(td["observation"])
    base = d
    while not isinstance(base, torch.distributions.Normal):
        base = base.root_dist if hasattr(base, "root_dist") else base.base_dist
    torch.testing.assert_close(base.loc, loc)
    torch.testing.assert_close(base.scale, scale)
    if dist != "tanh_normal":
        torch.testing.assert_close(d.mean, loc)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            torch.testing.assert_close(actor(td.clone())["action"], loc)


# --------------------------------------------------------------------------------------- features
def test_feature_scaling_config_and_forward():
    feat = FeatureScaling(indices=[2, 3], scales=[100.0, 10.0])
    x = torch.tensor([[0.0, 1.0, 0.02, -0.5], [1.0, 2.0, -0.01, 0.3]])
    torch.testing.assert_close(feat(x), torch.stack([x[:, 2] * 100, x[:, 3] * 10], -1))
    again = FeatureScaling.from_config(copy.deepcopy(feat.to_config()))
    assert again.to_config() == feat.to_config() == {"type": "FeatureScaling", "indices": [2, 3], "scales": [100.0, 10.0]}
    assert feat(x.double()).dtype == F64
    with pytest.raises(ValueError, match="at least 4 entries"):
        feat(torch.zeros(3, 3))
    with pytest.raises(ValueError, match="one scale per index"):
        FeatureScaling([0, 1], [1.0])
    # inside the policy (the paper's cart-pole features)
    policy = GPPolicy(2, feature=feat)
    X = torch.randn(20, 4) * 0.05
    policy.set_data(X, X[:, 2:3] * 5)
    policy.fit()
    torch.testing.assert_close(policy.input_mean, feat(X.double()).mean(0))
    assert policy.predict(torch.randn(3, 5, 4))[0].shape == (3, 5, 1)


# ---------------------------------------------------------------- fixed normalization options
def test_fixed_normalization_options_keep_units():
    torch.manual_seed(0)
    X = torch.randn(12, 2)
    Y = 0.3 * X[:, :1] - 0.2 * X[:, 1:] + 0.01 * torch.randn(12, 1)
    policy = GPPolicy(2, mean="linear", input_normalization="none", target_scale=0.5,
                      initial_lengthscale=[2.0, 3.0], lengthscale_prior=None)
    torch.testing.assert_close(policy.lengthscale, torch.tensor([[2.0, 3.0]], dtype=torch.float64))
    # Before any fit the prior is on the fixed target scale.
    assert policy.prior_std.item() == pytest.approx(0.5 * (1.0 + 1e-2) ** 0.5, rel=1e-6)
    policy.set_data(X, Y)
    assert policy.fit().success
    assert torch.equal(policy.input_mean, torch.zeros(2, dtype=torch.float64))
    assert torch.equal(policy.input_std, torch.ones(2, dtype=torch.float64))
    assert torch.equal(policy.target_std, torch.full((1,), 0.5, dtype=torch.float64))


def test_linear_mean_without_bias_passes_through_the_origin():
    torch.manual_seed(1)
    X = torch.randn(15, 2) + 3.0  # data far from the origin, and not centred
    Y = 0.5 * X[:, :1] + 0.1 * X[:, 1:] + 2.0

    def offset(policy):
        """The mean function's value at the origin, in output units."""
        w = policy.gp.mean_module.weights.reshape(-1) * policy.target_std / policy.input_std
        b = policy.gp.mean_module.bias.reshape(-1)
        return (policy.target_mean + policy.target_std * b - (w * policy.input_mean).sum()).item()

    for normalization in ("data", "none"):
        policy = GPPolicy(2, mean="linear", mean_bias=False, input_normalization=normalization)
        policy.set_data(X, Y)
        assert policy.fit().success
        assert abs(offset(policy)) < 1e-12
        with_bias = GPPolicy(2, mean="linear", input_normalization=normalization)
        with_bias.set_data(X, Y)
        assert with_bias.fit().success
        assert abs(offset(with_bias)) > 0.5


@pytest.mark.parametrize("kwargs,match", [
    ({"input_normalization": "minmax"}, "input_normalization"),
    ({"target_scale": 0.0}, "target_scale"),
    ({"target_scale": float("nan")}, "target_scale"),
    ({"initial_lengthscale": [1.0, 2.0, 3.0]}, "initial_lengthscale"),
    ({"initial_lengthscale": -1.0}, "initial_lengthscale"),
    # on a bound the constraint's raw parameter is infinite: every fit would fail (found on the visual IL novice)
    ({"initial_lengthscale": [20.0, 30.0], "lengthscale_lower_bound": 20.0}, "strictly between"),
    ({"initial_lengthscale": [2.0, 5.0], "lengthscale_upper_bound": 5.0}, "strictly between"),
])
def test_normalization_options_are_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GPPolicy(2, **kwargs)


# --------------------------------------------------------------------------------------- subset-of-data fits
def _subset_problem(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=gen) * 2 - 1
    Y = torch.sin(3 * X[:, :1]) + torch.cos(2 * X[:, 1:]) + 0.1 * torch.randn(n, 1, generator=gen)
    return X, Y.to(F64)


def test_fit_subset_of_at_least_n_is_identical_to_none():
    X, Y = _subset_problem(60)
    policies = [GPPolicy(2, capacity=80, fit_subset=s) for s in (None, 60, 75)]
    results = []
    for p in policies:
        p.set_data(X, Y)
        results.append(p.fit())
        p.extend(X[:5] + 0.01, Y[:5])  # 65 points: still <= 75, but > 60
    assert all(r.success and r.subset_size is None for r in results)
    assert results[0].loss == results[1].loss == results[2].loss
    ref = policies[0].state_dict()
    for p in policies[1:]:
        for k, v in p.state_dict().items():
            assert torch.equal(v, ref[k]), k
    assert policies[2].fit_subset_indices() is None and policies[1].fit_subset_indices().numel() == 60
    assert policies[1].fit().subset_size == 60 and policies[2].fit().subset_size is None


def test_fit_subset_hyperparameters_close_to_full_fit_and_predictions_use_all_points():
    X, Y = _subset_problem(1200)
    full = GPPolicy(2, capacity=1200)
    sub = GPPolicy(2, capacity=1200, fit_subset=400)
    for p in (full, sub):
        p.set_data(X, Y)
    res_full, res_sub = full.fit(), sub.fit()
    assert res_full.success and res_sub.success, (res_full.message, res_sub.message)
    assert res_full.subset_size is None and res_sub.subset_size == 400 and res_sub.n_data == 1200
    assert "subset of 400 of 1200" in res_sub.message
    ratio_ls = sub.lengthscale / full.lengthscale
    ratio_noise = sub.noise / full.noise
    assert ((ratio_ls > 1 / 1.5) & (ratio_ls < 1.5)).all(), (sub.lengthscale, full.lengthscale)
    assert ((ratio_noise > 1 / 1.5) & (ratio_noise < 1.5)).all(), (sub.noise, full.noise)
    assert 0.005 < float(sub.noise) < 0.02  # the true noise variance is 0.01
    # the posterior is exact on all 1200 points at the fitted hyperparameters
    rows = sub.fit_subset_indices(1200)  # num_fits moved on: a new draw; take rows outside the fitted one
    xt = torch.cat([X[:20].to(F64), torch.rand(10, 2, dtype=F64) * 2 - 1])
    loc, scale, latent = sub.predict(xt)
    ref_loc, ref_scale, ref_latent = _gpytorch_reference(sub, xt)
    torch.testing.assert_close(loc, ref_loc, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(scale, ref_scale, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(latent, ref_latent, atol=1e-6, rtol=1e-6)
    assert sub.predictor.n == 1200
    assert rows is not None and not torch.equal(rows, torch.arange(400))
    # ... and not the posterior of a subset: conditioning on 400 points predicts the training points worse
    small = GPPolicy(2, capacity=1200)
    small.set_data(X[:400], Y[:400])
    small.load_state_dict({k: v for k, v in sub.state_dict().items() if k.startswith("gp.") or k.endswith(("_mean", "_std"))}, strict=False)
    err_all = (sub.predict(X[400:])[0] - Y[400:]).square().mean()
    err_small = (small.predict(X[400:])[0] - Y[400:]).square().mean()
    assert err_all < 0.9 * err_small


def test_fit_subset_draw_is_deterministic_and_survives_state_dict_and_save(tmp_path):
    X, Y = _subset_problem(300)

    def make():
        p = GPPolicy(2, capacity=320, fit_subset=64)
        p.set_data(X, Y)
        return p

    a, b = make(), make()
    first = a.fit_subset_indices()
    assert first.shape == (64,) and first.unique().numel() == 64 and torch.equal(first, b.fit_subset_indices())
    assert a.fit().success and b.fit().success
    for k, v in a.state_dict().items():
        assert torch.equal(v, b.state_dict()[k]), k
    assert not torch.equal(a.fit_subset_indices(), first)  # the next fit draws another subset
    # resume: a fresh module loaded from the state_dict (or the file) draws what the original draws next
    fresh = GPPolicy(2, capacity=320, fit_subset=64)
    fresh.load_state_dict(a.state_dict())
    path = tmp_path / "novice.pt"
    a.save(path)
    loaded = GPPolicy.load(path)
    assert loaded.fit_subset == 64 and loaded.config()["fit_subset"] == 64
    expected = a.fit_subset_indices()
    for p in (a, fresh, loaded):
        assert torch.equal(p.fit_subset_indices(), expected)
        p.extend(X[:10] * 0.5, Y[:10])
        assert p.fit().success
    for p in (fresh, loaded):
        for k, v in a.state_dict().items():
            assert torch.equal(p.state_dict()[k], v), k


@pytest.mark.parametrize("value", [1, 0, -5, 2.5, True, "100"])
def test_fit_subset_is_validated(value):
    with pytest.raises(ValueError, match="fit_subset"):
        GPPolicy(2, fit_subset=value)


def test_save_writes_only_the_filled_rows_of_the_training_buffers(tmp_path):
    """A 5000-row buffer holding 10 points is saved as 10 rows and loads back to full capacity."""
    from torchrl_devdagger.modules import GPPolicy

    torch.manual_seed(0)
    policy = GPPolicy(input_dim=2, action_dim=1, capacity=5000, obs_shape=(2,))
    X = torch.rand(10, 2)
    policy.set_data(X, X.sum(-1, keepdim=True))
    policy.save(tmp_path / "p.pt")
    payload = torch.load(tmp_path / "p.pt", weights_only=True)
    assert payload["state_dict"]["train_inputs"].shape == (10, 2) and payload["data_rows"] == 10
    loaded = GPPolicy.load(tmp_path / "p.pt")
    assert loaded.train_inputs.shape == (5000, 2) and loaded.n_data == 10
    probe = torch.rand(5, 2)
    torch.testing.assert_close(loaded.predict(probe)[0], policy.predict(probe)[0])
    loaded.extend(torch.rand(3, 2), torch.rand(3, 1))  # room for more, as before saving
    assert loaded.n_data == 13
