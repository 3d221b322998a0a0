"""The linear mean's weight variance (``GPConfig.mean_weight_prior_std``): exact, cached, on the policy's std."""
from __future__ import annotations

import pytest
import torch

from torchrl_devdagger.modules import ExactGPPredictor, GPPolicy

F64 = torch.float64


def _hyperparameters(m: int, d: int, generator: torch.Generator) -> dict:
    def r(*shape, low=0.5):
        return torch.rand(*shape, generator=generator, dtype=F64) + low

    return dict(
        input_mean=torch.randn(d, generator=generator, dtype=F64), input_std=r(d),
        target_mean=torch.randn(m, generator=generator, dtype=F64), target_std=r(m),
        lengthscale=r(m, d), outputscale=r(m, low=0.3), noise=r(m, low=0.01) * 0.1,
        weights=torch.randn(m, d, generator=generator, dtype=F64), bias=torch.randn(m, generator=generator, dtype=F64),
    )


def _brute_force_latent_variance(X, Xs, hp, j, prior_std, with_bias):
    """The latent variance of output j under the GP whose covariance adds h(x)^T B h(x') (R&W eq. 2.40), in output units."""
    im, isd, tsd = hp["input_mean"], hp["input_std"], hp["target_std"][j]

    def rbf(A, B):
        za, zb = (A - im) / isd / hp["lengthscale"][j], (B - im) / isd / hp["lengthscale"][j]
        return tsd**2 * hp["outputscale"][j] * torch.exp(-0.5 * torch.cdist(za, zb).square())

    def basis(A):
        return torch.cat((A, torch.ones(A.shape[0], 1, dtype=F64)), 1) if with_bias else A

    w_std = prior_std * tsd / isd
    B = torch.diag(torch.cat((w_std, (prior_std * tsd).view(1))) if with_bias else w_std).square()

    def k(A, C):
        return rbf(A, C) + basis(A) @ B @ basis(C).T

    K = k(X, X) + tsd**2 * hp["noise"][j] * torch.eye(X.shape[0], dtype=F64)
    ks = k(X, Xs)
    return torch.diag(k(Xs, Xs)) - (ks * torch.linalg.solve(K, ks)).sum(0)


@pytest.mark.parametrize("with_bias", [False, True])
@pytest.mark.parametrize("m", [1, 2])
def test_weight_variance_equals_the_gp_with_the_weights_integrated_out(m, with_bias):
    g = torch.Generator().manual_seed(m + 2 * with_bias)
    X, Y = torch.randn(9, 2, generator=g, dtype=F64) * 3, torch.randn(9, m, generator=g, dtype=F64)
    Xs = torch.randn(6, 2, generator=g, dtype=F64) * 3
    hp = _hyperparameters(m, 2, g)
    plain = ExactGPPredictor(X, Y, **hp)
    weighted = ExactGPPredictor(X, Y, **hp, weight_prior_std=0.7, basis_bias=with_bias)
    loc0, scale0, latent0 = plain(Xs)
    loc, scale, latent = weighted(Xs)
    torch.testing.assert_close(loc, loc0)  # the mean stays the fitted one
    assert (latent > latent0).all()
    for j in range(m):
        torch.testing.assert_close(latent[:, j].square(), _brute_force_latent_variance(X, Xs, hp, j, 0.7, with_bias))
    noise = (hp["noise"] * hp["target_std"].square()).unsqueeze(0)
    torch.testing.assert_close(scale.square(), latent.square() + noise)
    # the per-step path (one query, one output) and the batch path agree
    one = torch.cat([weighted(Xs[i : i + 1])[2] for i in range(Xs.shape[0])])
    torch.testing.assert_close(one, latent)
    # conditioning by blocks equals a rebuild; with no data the variance is the prior's h^T B h on top
    grown = ExactGPPredictor(X[:5], Y[:5], **hp, weight_prior_std=0.7, basis_bias=with_bias)
    assert grown.append(X[5:], Y[5:])
    for a, b in zip(grown(Xs), weighted(Xs)):
        torch.testing.assert_close(a, b)
    empty = ExactGPPredictor(X[:0], Y[:0], **hp, weight_prior_std=0.7, basis_bias=with_bias)
    assert (empty(Xs)[2] > ExactGPPredictor(X[:0], Y[:0], **hp)(Xs)[2]).all()


def test_one_mirrored_label_leaves_the_unlabelled_direction_uncertain(tmp_path):
    """A linear mean through the origin explains a label and its mirror: without the weights' variance the std is
    ~0 everywhere; with it, ~0 along the labelled direction and large across it."""
    x = torch.tensor([[1.0, 0.5]])
    X = torch.cat((x, -x))
    Y = torch.cat((0.3 * x[:, :1], -0.3 * x[:, :1])).to(F64)
    opts = dict(mean="linear", mean_bias=False, input_normalization="none", target_scale=1.0, capacity=8)
    exact = GPPolicy(2, **opts)
    weighted = GPPolicy(2, **opts, mean_weight_prior_std=1.0)
    exact.set_data(X, Y)
    assert exact.fit().success
    weighted.load_state_dict(exact.state_dict())  # the same data and fitted weights
    along, across = torch.tensor([[2.0, 1.0]], dtype=F64), torch.tensor([[-1.0, 2.0]], dtype=F64)
    noise_std = exact.predict(along)[1].item()
    assert exact.predict(across)[2].item() < 0.1 * noise_std
    assert weighted.predict(along)[2].item() < 2.0 * noise_std
    assert weighted.predict(across)[2].item() > 0.5  # the prior std of the weight across, 1, times |across| ~ 2.2
    torch.testing.assert_close(weighted.predict(across)[0], exact.predict(across)[0])
    weighted.save(tmp_path / "novice.pt")
    loaded = GPPolicy.load(tmp_path / "novice.pt")
    assert loaded.config()["mean_weight_prior_std"] == 1.0
    for a, b in zip(weighted.predict(across), loaded.predict(across)):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(mean="constant", mean_weight_prior_std=1.0), r"mean_weight_prior_std.*\(mean\)='constant'"),
        (dict(mean="linear", mean_weight_prior_std=0.0), "mean_weight_prior_std"),
        (dict(mean="linear", mean_weight_prior_std=float("nan")), "mean_weight_prior_std"),
        (dict(mean="linear", mean_weight_prior_std=1.0, max_exact_points=10, inducing_points=5), "max_exact_points"),
    ],
)
def test_mean_weight_prior_std_is_checked(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GPPolicy(2, **kwargs)
