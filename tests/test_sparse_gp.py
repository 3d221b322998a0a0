"""Large datasets: the exact GP at 5000 points and the sparse (SGPR) GP past ``max_exact_points``."""
from __future__ import annotations

import gpytorch
import pytest
import torch
from tensordict import TensorDict

from torchrl_devdagger.config import GPNoviceConfig
from torchrl_devdagger.modules import GPPolicy
from torchrl_devdagger.modules.gp import ExactGPPredictor, SparseGPPredictor
from torchrl_devdagger.modules.gp.sparse_predictor import kmeanspp_indices
from torchrl_devdagger.modules.gp.model import BatchIndependentExactGP, make_likelihood, sgpr_collapsed_bound

F64 = torch.float64


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def _problem_1d(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 1, generator=gen, dtype=F64) * 4 - 2
    Y = torch.sin(3 * X) + 0.05 * torch.randn(n, 1, generator=gen, dtype=F64)
    return X, Y


def _problem_2d(n: int, m: int = 1, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    X = torch.rand(n, 2, generator=gen) * 4 - 2
    cols = [torch.sin(1.5 * X[:, 0]) * torch.cos(X[:, 1]) + 0.5 * X[:, 1], torch.cos(X[:, 0]) - 0.3 * X[:, 1]][:m]
    return X, torch.stack(cols, -1).to(F64)


def test_exact_gp_at_5000_points_fits_and_predicts():
    X, Y = _problem_2d(5000)
    policy = GPPolicy(2, 1, capacity=5000, fit_subset=400)  # hyperparameters on 400 points; posterior on all 5000
    policy.set_data(X, Y)
    result = policy.fit()
    assert result.success, result.message
    xt = torch.rand(64, 2) * 4 - 2
    loc, scale, latent = policy.predict(xt)
    assert isinstance(policy.predictor, ExactGPPredictor) and policy.predictor.n == 5000
    assert not policy.sparse
    for t in (loc, scale, latent):
        assert torch.isfinite(t).all()
    assert (scale > 0).all() and (latent > 0).all() and (scale > latent).all()
    ref = (torch.sin(1.5 * xt[:, 0]) * torch.cos(xt[:, 1]) + 0.5 * xt[:, 1]).unsqueeze(-1)
    assert (loc - ref).abs().max() < 0.05


def test_sparse_mean_and_std_close_to_exact_and_grow_away_from_data():
    X, Y = _problem_1d(1500)
    exact = GPPolicy(1, 1, capacity=1500, fit_subset=500)
    exact.set_data(X, Y)
    assert exact.fit().success
    sparse = GPPolicy(1, 1, capacity=1500, max_exact_points=1000, inducing_points=200)
    sparse.set_data(X, Y)
    result = sparse.fit()
    assert result.success and "sparse GP" in result.message, result.message
    assert sparse.sparse and int(sparse.num_inducing) == 200

    dense = torch.linspace(-1.8, 1.8, 50, dtype=F64).unsqueeze(-1)
    far = torch.tensor([[-6.0], [6.0]], dtype=F64)
    le, se, fe = exact.predict(dense)
    ls, ss, fs = sparse.predict(dense)
    assert isinstance(sparse.predictor, SparseGPPredictor)
    label_scale = float(Y.std())
    assert (le - ls).abs().max() < 0.02 * label_scale
    assert ((ss - se).abs() / se).max() < 0.15
    assert ((fs - fe).abs() / fe).max() < 0.2
    # far from the data both tend to their prior std, and are much larger than where data is dense
    _, se_far, fe_far = exact.predict(far)
    _, ss_far, fs_far = sparse.predict(far)
    assert (ss_far > 5 * ss.max()).all() and (se_far > 5 * se.max()).all()
    assert (fs_far > 10 * fs.max()).all() and (fe_far > 10 * fe.max()).all()
    assert ((ss_far - se_far).abs() / se_far).max() < 0.15
    assert torch.allclose(ss_far, sparse.prior_std.expand_as(ss_far), rtol=0.05)
    # the fitted hyperparameters agree
    assert torch.allclose(sparse.noise, exact.noise, rtol=0.2)
    assert torch.allclose(sparse.lengthscale, exact.lengthscale, rtol=0.2)


def test_sparse_posterior_with_shared_hyperparameters_matches_exact_closely():
    # same hyperparameters and statistics: only the SGPR approximation differs
    X, Y = _problem_1d(1200, seed=1)
    exact = GPPolicy(1, 1, capacity=1200, fit_subset=400)
    exact.set_data(X, Y)
    assert exact.fit().success
    sparse = GPPolicy(1, 1, capacity=1200, max_exact_points=1000, inducing_points=200)
    sparse.load_state_dict(exact.state_dict())  # no inducing inputs in an exact state_dict: chosen on the first build
    xt = torch.linspace(-1.9, 1.9, 40, dtype=F64).unsqueeze(-1)
    le, se, fe = exact.predict(xt)
    ls, ss, fs = sparse.predict(xt)  # inducing inputs chosen by k-means++ on the first cache build
    assert int(sparse.num_inducing) == 200
    assert (le - ls).abs().max() < 0.01 * float(Y.std())
    assert ((ss - se).abs() / se).max() < 0.05


def test_keys_and_shapes_identical_between_exact_and_sparse():
    X, Y = _problem_2d(120, m=2)
    outs = {}
    for name, kwargs in {"exact": {}, "sparse": {"max_exact_points": 60, "inducing_points": 30}}.items():
        policy = GPPolicy(2, 2, capacity=200, mean="linear", **kwargs)
        policy.set_data(X, Y)
        assert policy.fit(iterations=20).success
        assert policy.sparse == (name == "sparse")
        for batch in ([], [7], [3, 4]):
            td = policy(TensorDict(observation=torch.rand(*batch, 2), batch_size=batch))
            outs.setdefault(tuple(batch), []).append(
                {k: (v.shape, v.dtype) for k, v in td.items(include_nested=True, leaves_only=True)}
            )
        loc, scale, latent = policy.predict(torch.rand(5, 2))
        assert loc.shape == scale.shape == latent.shape == (5, 2)
        assert (scale > latent).all()
    for batch, (a, b) in outs.items():
        assert a == b, batch
        assert set(a) == {"observation", "loc", "scale", "latent_scale", "action", "prior_std", "latent_prior_std"}


def test_switch_happens_exactly_past_max_exact_points_and_extend_appends():
    X, Y = _problem_2d(80)
    policy = GPPolicy(2, 1, capacity=100, max_exact_points=50, inducing_points=20)
    policy.set_data(X[:50], Y[:50])
    result = policy.fit(iterations=10)
    assert "sparse" not in result.message and not policy.sparse
    policy.predict(X[:3])
    assert isinstance(policy.predictor, ExactGPPredictor) and int(policy.num_inducing) == 0
    policy.extend(X[50:51], Y[50:51])  # 51 points: sparse, inducing inputs chosen at the cache build
    assert policy.sparse
    policy.predict(X[:3])
    assert isinstance(policy.predictor, SparseGPPredictor) and policy.predictor.n == 51
    assert int(policy.num_inducing) == 20
    result = policy.fit(iterations=10)
    assert result.success and "sparse GP" in result.message
    xt = torch.rand(16, 2) * 4 - 2
    policy.predict(xt)
    appends = policy.cache_appends
    policy.extend(X[51:80], Y[51:80])  # above the switch: O(k M^2 + M^3) update of the sparse cache
    inc = policy.predict(xt)
    assert policy.cache_appends == appends + 1 and policy.predictor.n == 80
    policy.invalidate_cache()
    full = policy.predict(xt)
    for a, b in zip(inc, full):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)
    # back below the switch: exact again
    policy.set_data(X[:40], Y[:40])
    policy.predict(xt)
    assert isinstance(policy.predictor, ExactGPPredictor) and not policy.sparse


def test_below_the_switch_bit_identical_to_no_switch():
    X, Y = _problem_2d(90)
    a = GPPolicy(2, 1, capacity=200)
    b = GPPolicy(2, 1, capacity=200, max_exact_points=100, inducing_points=50)
    xt = torch.rand(9, 2)
    for p in (a, b):
        p.set_data(X[:60], Y[:60])
        p.fit()
        p.extend(X[60:], Y[60:])
    ra, rb = a.predict(xt), b.predict(xt)
    for u, v in zip(ra, rb):
        assert torch.equal(u, v)
    for (ka, va), (kb, vb) in zip(a.gp.state_dict().items(), b.gp.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)


def test_sparse_state_dict_and_save_load_round_trip(tmp_path):
    X, Y = _problem_2d(150, m=2)
    policy = GPPolicy(2, 2, capacity=200, max_exact_points=100, inducing_points=40)
    policy.set_data(X, Y)
    assert policy.fit(iterations=15).success
    xt = torch.rand(11, 2) * 4 - 2
    ref = policy.predict(xt)
    assert policy.state_dict()["inducing_inputs"].shape == (40, 2)

    fresh = GPPolicy(2, 2, capacity=200, max_exact_points=100, inducing_points=40)
    fresh.load_state_dict(policy.state_dict())
    for u, v in zip(ref, fresh.predict(xt)):
        assert torch.equal(u, v)

    path = tmp_path / "sparse.pt"
    policy.save(path)
    loaded = GPPolicy.load(path)
    assert loaded.config()["max_exact_points"] == 100 and loaded.config()["inducing_points"] == 40
    assert loaded.sparse
    for u, v in zip(ref, loaded.predict(xt)):
        assert torch.equal(u, v)
    # a warm refit continues from the stored inducing inputs
    assert loaded.fit(iterations=3).success


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"max_exact_points": 0}, "max_exact_points"),
        ({"max_exact_points": -5}, "max_exact_points"),
        ({"max_exact_points": True}, "max_exact_points"),
        ({"max_exact_points": 100.0}, "max_exact_points"),
        ({"inducing_points": 0}, "inducing_points"),
        ({"inducing_points": False}, "inducing_points"),
        ({"inducing_points": 2.5}, "inducing_points"),
        ({"max_exact_points": 100, "inducing_points": 200}, "inducing_points"),
    ],
)
def test_bad_sparse_arguments_raise_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        GPPolicy(2, 1, **kwargs)


def test_factory_options_pass_through_and_are_checked():
    opts = GPNoviceConfig.from_dict({"max_exact_points": 3000, "inducing_points": 256}).gp_options()
    assert opts.max_exact_points == 3000 and opts.inducing_points == 256
    opts = GPNoviceConfig.from_dict({}).gp_options()
    assert opts.max_exact_points is None and opts.inducing_points == 512
    with pytest.raises(ValueError, match="novice.max_exact_points"):
        GPNoviceConfig.from_dict({"max_exact_points": 0})
    with pytest.raises(ValueError, match="novice.inducing_points"):
        GPNoviceConfig.from_dict({"inducing_points": "many"})


def test_sgpr_bound_equals_gpytorch_inducing_point_kernel():
    gen = torch.Generator().manual_seed(3)
    n, M, d, m = 150, 25, 2, 1
    x = torch.rand(n, d, generator=gen, dtype=F64) * 2 - 1
    y = torch.sin(3 * x[:, :1]).T.contiguous() + 0.1 * torch.randn(m, n, generator=gen, dtype=F64)
    Z = x[kmeanspp_indices(x, M, seed=0)].clone()
    lik = make_likelihood(m).double()
    model = BatchIndependentExactGP(d, m, lik, train_inputs=x, train_targets=y).double().train()
    model.covar_module.base_kernel.lengthscale = torch.tensor([[[0.4, 0.7]]], dtype=F64)
    ours = sgpr_collapsed_bound(model, x, y, Z, inducing_jitter=0.0)

    class SGPR(gpytorch.models.ExactGP):
        def __init__(self):
            super().__init__(x, y, lik)
            self.mean_module = model.mean_module
            self.covar_module = gpytorch.kernels.InducingPointKernel(model.covar_module, Z.clone(), lik)

        def forward(self, z):
            return gpytorch.distributions.MultivariateNormal(self.mean_module(z), self.covar_module(z))

    ref_model = SGPR().double().train()
    mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, ref_model)
    with gpytorch.settings.max_cholesky_size(10**6):
        ref = mll(ref_model(x), y)
    torch.testing.assert_close(ours, ref.reshape(m), rtol=1e-6, atol=1e-6)


def test_kmeanspp_indices_deterministic_and_distinct():
    Z = torch.randn(300, 3, dtype=F64)
    a, b = kmeanspp_indices(Z, 50, seed=7), kmeanspp_indices(Z, 50, seed=7)
    assert torch.equal(a, b) and a.unique().numel() == 50
    dup = torch.cat([Z[:10]] * 5)  # 10 distinct points, 50 rows
    idx = kmeanspp_indices(dup, 20, seed=1)
    assert idx.unique().numel() == 20 and dup[idx].unique(dim=0).shape[0] == 10
