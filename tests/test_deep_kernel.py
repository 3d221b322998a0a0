"""Tests of deep kernel learning (fit_deep_kernel) on synthetic images."""
from __future__ import annotations

import math

import pytest
import torch
from linear_operator.utils.errors import NotPSDError
from tensordict import TensorDict
from torch import nn

import torchrl_devdagger.modules.gp.deep_kernel as dk
from torchrl_devdagger.modules import (
    DeepKernelFit,
    DeepKernelFitResult,
    FeatureScaling,
    GPFitWarning,
    GPPolicy,
    PixelEncoder,
    fit_deep_kernel,
    recompute_batchnorm_statistics,
)
from torchrl_devdagger.modules.gp.deep_kernel_data import temporal_infonce
from torchrl_devdagger.modules.gp.deep_kernel_data import Batches, subset_rows
from torchrl_devdagger.modules.gp.training_set import training_features

S = 16  # small images (6 x 16 x 16, 2 blocks) keep the suite fast


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def _frames(p: torch.Tensor, sq: int = 2) -> torch.Tensor:
    """[n, 3, S, S] frames with a bright sq x sq square at relative positions p [n, 2] (x, y in [0, 1])."""
    ij = (p.clamp(0, 1) * (S - sq)).round().long()
    r = torch.arange(S)
    rows = (r.view(1, S) >= ij[:, 1:2]) & (r.view(1, S) < ij[:, 1:2] + sq)  # [n, S]
    cols = (r.view(1, S) >= ij[:, 0:1]) & (r.view(1, S) < ij[:, 0:1] + sq)
    mask = (rows.unsqueeze(-1) & cols.unsqueeze(-2)).float()  # [n, S, S]
    return (0.1 + 0.8 * mask).unsqueeze(1).expand(-1, 3, S, S)


def _squares(n: int, gen: torch.Generator, xrange=(0.0, 1.0)):
    """Two stacked frames of a moving square: ``X`` [n, 6, S, S], positions [n, 2], velocities [n, 2]."""
    pos = torch.rand(n, 2, generator=gen)
    pos[:, 0] = xrange[0] + (xrange[1] - xrange[0]) * pos[:, 0]
    vel = (torch.rand(n, 2, generator=gen) - 0.5) * 0.1
    X = torch.cat([_frames(pos - vel), _frames(pos)], 1)
    return X, pos, vel


def _pairs(n: int, gen: torch.Generator) -> torch.Tensor:
    """Consecutive observations (o_t, o_t+1) of moving squares: [n, 2, 6, S, S]."""
    X, pos, vel = _squares(n, gen)
    nxt = torch.cat([_frames(pos), _frames(pos + vel)], 1)
    return torch.stack([X, nxt], 1)


def _label(pos: torch.Tensor) -> torch.Tensor:
    return (torch.sin(2 * math.pi * pos[:, 0]) + 0.5 * pos[:, 1]).unsqueeze(-1).double()


def _policy(n=64, latent=4, architecture="plain", gen_seed=0, xrange=(0.0, 1.0), **enc_kwargs):
    gen = torch.Generator().manual_seed(gen_seed)
    X, pos, vel = _squares(n, gen, xrange)
    enc = PixelEncoder(latent, image_size=S, blocks=2, architecture=architecture, **enc_kwargs)
    policy = GPPolicy(latent, feature=enc, capacity=2 * n, in_keys=["pixels"])
    policy.set_data(X, _label(pos))
    return policy, X, pos, gen


def _snapshot(policy):
    return {k: v.detach().clone() for k, v in policy.state_dict().items()}


def _assert_same_state(policy, snap):
    now = policy.state_dict()
    assert set(now) == set(snap)
    for k, v in snap.items():
        assert torch.equal(now[k], v), k


# --------------------------------------------------------------------------------------- joint training
@pytest.mark.parametrize("batch_size", [None, 16])
def test_joint_training_lowers_the_loss_and_changes_the_encoder(batch_size):
    policy, X, pos, gen = _policy()
    gp_only = policy.fit()  # the GP on the random encoder's features
    assert gp_only.success
    Xt, post, _ = _squares(100, gen)
    rmse0 = (policy.predict(Xt)[0].double() - _label(post)).square().mean().sqrt()
    before = {k: v.clone() for k, v in policy.feature.state_dict().items()}
    result = fit_deep_kernel(policy, max_iterations=60, batch_size=batch_size, seed=0)
    assert isinstance(result, DeepKernelFitResult) and result.success, result.message
    assert policy.last_fit is result
    assert result.loss < gp_only.loss - 0.5, (gp_only.loss, result.loss)
    assert result.best_loss < result.initial_loss
    assert 1 <= result.iterations <= 60 and len(result.history) == result.iterations
    changed = [k for k, v in policy.feature.state_dict().items() if k.endswith("weight") and not torch.equal(v, before[k])]
    assert len(changed) >= 4
    rmse = (policy.predict(Xt)[0].double() - _label(post)).square().mean().sqrt()
    assert rmse < 0.9 * rmse0  # held-out frames, too
    assert policy.feature.training  # the encoder's mode is restored


def test_spectral_residual_encoder_trains():
    policy, X, pos, gen = _policy(architecture="spectral_residual")
    first = fit_deep_kernel(policy, iterations=0)  # GP only, on eval-mode latents
    result = fit_deep_kernel(policy, max_iterations=60, batch_size=None)
    assert first.success and result.success, result.message
    assert result.loss < first.loss - 0.3


def test_cached_latents_are_the_eval_mode_latents():
    policy, X, pos, gen = _policy(n=48)
    result = fit_deep_kernel(policy, max_iterations=15, batch_size=16)
    assert result.success, result.message
    Xt = _squares(7, gen)[0]
    rebuilds = policy.cache_rebuilds
    loc, scale, _ = policy.predict(Xt)
    assert policy.cache_rebuilds == rebuilds  # the fit left a valid cache: no rebuild
    # the cached training latents equal eval-mode latents recomputed from scratch
    enc = policy.feature
    enc.eval()
    with torch.no_grad():
        fresh = enc(X).double()
    enc.train()
    torch.testing.assert_close(training_features(policy), fresh, rtol=1e-6, atol=1e-7)
    policy.invalidate_cache()
    loc2, scale2, _ = policy.predict(Xt)
    assert policy.cache_rebuilds == rebuilds + 1
    torch.testing.assert_close(loc2, loc, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(scale2, scale, rtol=1e-5, atol=1e-6)
    # the input standardization is the one of these latents
    torch.testing.assert_close(policy.input_mean, fresh.mean(0))
    torch.testing.assert_close(policy.input_std, fresh.std(0, correction=0))
    # batch norm holds the statistics of the whole training set
    bn = enc.conv[1]
    with torch.no_grad():
        pre = enc.conv[0]((X - enc.pixel_mean) / enc.pixel_scale)  # after the fixed input standardization
    torch.testing.assert_close(bn.running_mean, pre.mean((0, 2, 3)), rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(bn.running_var, pre.var((0, 2, 3)), rtol=1e-3, atol=1e-5)


def test_prediction_of_one_sample_does_not_depend_on_its_batch():
    policy, X, pos, gen = _policy(n=40)
    assert fit_deep_kernel(policy, max_iterations=10, batch_size=16).success
    Xt = _squares(9, gen)[0]
    alone = policy(TensorDict(pixels=Xt[0], batch_size=[]))
    batch = policy(TensorDict(pixels=Xt, batch_size=[9]))
    torch.testing.assert_close(alone["loc"], batch["loc"][0], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(alone["scale"], batch["scale"][0], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("architecture", ["plain", "spectral_residual"])
def test_std_from_pixels_is_higher_on_unfamiliar_frames(architecture):
    policy, X, pos, gen = _policy(architecture=architecture, xrange=(0.0, 0.45))  # squares in the left half
    assert fit_deep_kernel(policy, max_iterations=60, batch_size=None).success
    familiar = _squares(50, gen, (0.0, 0.45))[0]
    right_half = _squares(50, gen, (0.6, 1.0))[0]
    inverted = 1.0 - familiar[:10]
    std = lambda x: policy.predict(x)[1].mean().item()  # noqa: E731
    assert std(right_half) > 1.1 * std(familiar)
    if architecture == "spectral_residual":
        # distance-preserving features put inverted frames far from every training latent: the prior
        # std, on every seed tried (the plain CNN maps them near the training latents on some seeds)
        assert std(inverted) > 2.0 * std(familiar)
        assert std(inverted) > 0.9 * policy.prior_std.item()


def test_repeated_refits_warm_start_after_extend():
    policy, X, pos, gen = _policy(n=40)
    first = fit_deep_kernel(policy, max_iterations=20, batch_size=16)
    Xn, pn, _ = _squares(8, gen)
    policy.extend(Xn, _label(pn))
    second = fit_deep_kernel(policy, max_iterations=20, batch_size=16)
    assert first.success and second.success and second.n_data == 48
    assert int(policy.num_fits) == 2


def test_seeded_fits_are_reproducible():
    results = []
    for _ in range(2):
        torch.manual_seed(3)
        policy, X, pos, gen = _policy(n=40)
        res = fit_deep_kernel(policy, max_iterations=12, batch_size=16, seed=7)
        results.append((res.history, policy.predict(X[:5])[0]))
    assert results[0][0] == pytest.approx(results[1][0], rel=1e-6)
    torch.testing.assert_close(results[0][1], results[1][1])


def test_frozen_parameters_stay_fixed_and_other_feature_modules_work():
    policy, X, pos, gen = _policy(n=32)
    frozen = policy.feature.conv[0].weight
    frozen.requires_grad_(False)
    before = frozen.clone()
    assert fit_deep_kernel(policy, max_iterations=10, batch_size=16).success
    assert torch.equal(frozen, before)
    # any nn.Module feature (here with dropout, no batch norm) trains too
    net = nn.Sequential(nn.Flatten(), nn.Linear(6 * S * S, 16), nn.Tanh(), nn.Dropout(0.1), nn.Linear(16, 3))
    other = GPPolicy(3, feature=net, capacity=64)
    other.set_data(X, _label(pos))
    res = fit_deep_kernel(other, max_iterations=20)
    assert res.success and res.best_loss < res.initial_loss


# --------------------------------------------------------------------------------------- auxiliary losses
def _probe_r2(Z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    A = torch.cat([Z, torch.ones(len(Z), 1, dtype=Z.dtype)], 1)
    w = torch.linalg.lstsq(A, t).solution
    return 1 - (t - A @ w).var(0) / t.var(0)


def test_state_regression_aux_loss_makes_latents_encode_the_state():
    """The label depends on x only; the aux targets (x, y) through a state head make the latents encode both."""
    r2, head_mse = {}, None
    for aux in (False, True):
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(0)
        X, pos, _ = _squares(64, gen)
        Y = torch.sin(2 * math.pi * pos[:, :1]).double()
        enc = PixelEncoder(4, image_size=S, blocks=2, state_head_dim=2)
        policy = GPPolicy(4, feature=enc, capacity=64)
        policy.set_data(X, Y)
        kwargs = dict(aux_targets=pos) if aux else {}
        res = fit_deep_kernel(policy, max_iterations=60, batch_size=None, **kwargs)
        assert res.success, res.message
        assert ("state" in res.aux) == aux
        Xt, post, _ = _squares(100, gen)
        Zt = policy.transform_inputs(Xt)
        r2[aux] = _probe_r2(Zt, post.double()).mean().item()  # linear probe of (x, y) on held-out frames
        if aux:
            enc.eval()
            with torch.no_grad():
                pred = enc.state_head(Zt.float()).double()
            target = (post.double() - pos.double().mean(0)) / pos.double().std(0, correction=0)
            head_mse = (pred - target).square().mean().item()
    assert r2[True] > 0.7 and r2[True] > r2[False] + 0.15, r2
    assert head_mse < 0.3  # the head regresses the (standardized) state of unseen frames


def test_state_regression_without_head_ties_latents_to_the_state():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    X, pos, _ = _squares(64, gen)
    policy = GPPolicy(2, feature=PixelEncoder(2, image_size=S, blocks=2), capacity=64)
    policy.set_data(X, torch.sin(2 * math.pi * pos[:, :1]).double())
    res = fit_deep_kernel(policy, max_iterations=80, batch_size=16, aux_targets=pos, state_weight=2.0)
    assert res.success, res.message
    state = res.term_history["state"]
    assert len(state) == res.iterations and state[res.best_iteration] < 0.5 * state[0]


def test_temporal_contrastive_loss_on_unlabelled_pairs():
    held_out = {}
    for ssl in (False, True):
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(0)
        X, pos, _ = _squares(16, gen)
        pairs, test_pairs = _pairs(64, gen), _pairs(64, gen)
        policy = GPPolicy(4, feature=PixelEncoder(4, image_size=S, blocks=2), capacity=16)
        policy.set_data(X, _label(pos))
        kwargs = dict(unlabelled_pairs=pairs) if ssl else {}
        res = fit_deep_kernel(policy, max_iterations=40, batch_size=None, **kwargs)
        assert res.success, res.message
        za, zb = policy.transform_inputs(test_pairs[:, 0]), policy.transform_inputs(test_pairs[:, 1])
        held_out[ssl] = temporal_infonce(za, zb, 1.0).item()
    # the contrastive objective generalizes to held-out pairs (chance level: log(64) = 4.16)
    assert held_out[True] < held_out[False] - 0.3, held_out


def test_infonce_is_low_for_matching_pairs():
    za = torch.randn(32, 4, dtype=torch.float64)
    zb = za + 0.01 * torch.randn_like(za)
    unrelated = torch.randn(32, 4, dtype=torch.float64)
    assert temporal_infonce(za, zb, 1.0) < 0.5 * temporal_infonce(za, unrelated, 1.0)
    assert temporal_infonce(za, zb, 0.05) < 0.05  # a sharp temperature: each pair identified
    assert temporal_infonce(za, unrelated, 1.0) > math.log(32) - 1  # about chance level
    # invariant to the scale of the latents (standardized over the batch)
    torch.testing.assert_close(temporal_infonce(10 * za, 10 * zb, 1.0), temporal_infonce(za, zb, 1.0))


# --------------------------------------------------------------------------------------- failures
@pytest.mark.parametrize("failure", ["nan", "notpsd", "gp_fit"])
def test_failure_restores_encoder_gp_and_statistics(monkeypatch, failure):
    policy, X, pos, gen = _policy(n=40)
    assert fit_deep_kernel(policy, max_iterations=10, batch_size=16).success
    Xt = _squares(5, gen)[0]
    loc_before, scale_before, _ = policy.predict(Xt)
    snap = _snapshot(policy)
    fits = int(policy.num_fits)
    if failure in ("nan", "notpsd"):
        real = dk.exact_marginal_log_likelihood
        calls = {"n": 0}

        def broken(*args, **kwargs):
            calls["n"] += 1
            if calls["n"] >= 4:
                if failure == "notpsd":
                    raise NotPSDError("forced")
                return real(*args, **kwargs) * float("nan")
            return real(*args, **kwargs)

        monkeypatch.setattr(dk, "exact_marginal_log_likelihood", broken)
    else:
        monkeypatch.setattr(dk, "fit_hyperparameters", lambda *a, **k: (_ for _ in ()).throw(ValueError("forced GP failure")))
    with pytest.warns(GPFitWarning, match="restored"):
        result = fit_deep_kernel(policy, max_iterations=10, batch_size=16)
    assert not result.success and math.isnan(result.loss)
    assert int(policy.num_fits) == fits
    _assert_same_state(policy, snap)
    assert policy.feature.training
    loc, scale, _ = policy.predict(Xt)
    torch.testing.assert_close(loc, loc_before)
    torch.testing.assert_close(scale, scale_before)


def test_collapsed_gp_is_restarted():
    policy, X, pos, gen = _policy(n=40)
    policy.gp.covar_module.outputscale = 1e-7  # everything explained as noise: no gradient to the features
    policy.gp.likelihood.noise = 0.5
    result = fit_deep_kernel(policy, max_iterations=30, batch_size=None)
    assert result.success and "restarted" in result.message
    assert result.best_loss < result.initial_loss
    assert policy.outputscale.item() > 1e-3 * policy.noise.item()


# --------------------------------------------------------------------------------------- batch norm
def test_batchnorm_recompute_is_exact_with_chunks():
    enc = PixelEncoder(4, image_size=S, blocks=2)
    X = torch.rand(50, 6, S, S)
    recompute_batchnorm_statistics(enc, X, batch_size=64)
    single = {k: v.clone() for k, v in enc.state_dict().items() if "running" in k}
    enc.train()
    with torch.no_grad():
        enc(torch.rand(8, 6, S, S) * 3)  # pollute the running statistics
    assert recompute_batchnorm_statistics(enc, X, batch_size=7) == 2
    assert enc.training
    for k, v in single.items():
        torch.testing.assert_close(enc.state_dict()[k], v, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("architecture", ["plain", "spectral_residual"])
def test_save_load_round_trip_after_deep_kernel_fit(tmp_path, architecture):
    policy, X, pos, gen = _policy(n=32, architecture=architecture)
    assert fit_deep_kernel(policy, max_iterations=5, batch_size=16).success
    path = tmp_path / "visual_novice.pt"
    policy.save(path)
    loaded = GPPolicy.load(path, feature=PixelEncoder(**policy.feature.config()))
    Xt = _squares(4, gen)[0]
    for a, b in zip(policy.predict(Xt), loaded.predict(Xt)):
        torch.testing.assert_close(a, b)


def test_minibatches_cover_every_point_each_epoch_without_repeats():
    batches = Batches(10, 4, torch.Generator().manual_seed(0), torch.device("cpu"))
    seen = torch.cat([batches.next() for _ in range(5)])  # 20 draws = 2 epochs
    for k in range(5):
        assert seen[4 * k : 4 * k + 4].unique().numel() == 4  # no repeat inside a batch, across epoch ends too
    assert torch.bincount(seen, minlength=10).tolist() == [2] * 10


# --------------------------------------------------------------------------------------- options
def test_options_and_inputs_are_validated():
    policy, X, pos, gen = _policy(n=20)
    with pytest.raises(ValueError, match="batch_size"):
        DeepKernelFit(batch_size=1)
    with pytest.raises(ValueError, match="feature_lr"):
        DeepKernelFit(feature_lr=0)
    with pytest.raises(ValueError, match="state_weight"):
        DeepKernelFit(state_weight=-1.0)
    with pytest.raises(ValueError, match="unknown option.*'feature_learning_rate'"):
        fit_deep_kernel(policy, feature_learning_rate=1e-3)
    with pytest.raises(ValueError, match=r"unexpected argument.*'feature_lr'.*fit_deep_kernel"):
        policy.fit(feature_lr=1e-3)
    with pytest.raises(ValueError, match=r"aux_targets.*\[n, k\].*n = 20"):
        fit_deep_kernel(policy, aux_targets=torch.zeros(19, 2))
    with pytest.raises(ValueError, match="no state_head.*input_dim=4"):
        fit_deep_kernel(policy, aux_targets=torch.zeros(20, 2))
    with pytest.raises(ValueError, match=r"unlabelled_pairs.*\[n_pairs, 2, 6, 16, 16\]"):
        fit_deep_kernel(policy, unlabelled_pairs=torch.zeros(5, 6, S, S))
    with pytest.raises(NotImplementedError, match="trainable feature module"):
        fit_deep_kernel(GPPolicy(2, feature=FeatureScaling([0, 1])))
    with pytest.raises(RuntimeError, match="no training data"):
        fit_deep_kernel(GPPolicy(4, feature=PixelEncoder(4, image_size=S, blocks=2)))
    # the options object and keyword overrides combine
    res = fit_deep_kernel(policy, options=DeepKernelFit(max_iterations=3, batch_size=None), patience=1)
    assert res.success and res.iterations <= 3


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_deep_kernel_on_cuda():
    policy, X, pos, gen = _policy(n=40, state_head_dim=2)
    policy.to("cuda")
    pairs = _pairs(16, gen)
    res = fit_deep_kernel(policy, max_iterations=10, batch_size=16, aux_targets=pos, unlabelled_pairs=pairs)
    assert res.success, res.message
    assert set(res.aux) == {"nll", "state", "ssl"}
    out = policy(TensorDict(pixels=X[:3].cuda(), batch_size=[3]))
    assert out["loc"].device.type == "cuda" and torch.isfinite(out["scale"]).all()
    policy.invalidate_cache()
    torch.testing.assert_close(policy(TensorDict(pixels=X[:3].cuda(), batch_size=[3]))["loc"], out["loc"])


# --------------------------------------------------------------------------------------- subset-of-data MLL
def _record_mll_sizes(monkeypatch) -> list[int]:
    sizes: list[int] = []
    real = dk.exact_marginal_log_likelihood

    def spy(model, inputs, targets, **kwargs):
        sizes.append(int(inputs.shape[0]))
        return real(model, inputs, targets, **kwargs)

    monkeypatch.setattr(dk, "exact_marginal_log_likelihood", spy)
    return sizes


def test_subset_rows_contain_the_batch_and_no_repeats():
    gen = torch.Generator().manual_seed(0)
    batch = torch.tensor([7, 3, 11])
    rows = subset_rows(20, 8, batch, gen)
    assert rows.shape == (8,) and torch.equal(rows[:3], batch) and rows.unique().numel() == 8
    assert subset_rows(20, 2, batch, gen).tolist() == [7, 3, 11]  # a larger batch is kept whole
    full = subset_rows(20, 8, None, gen)
    assert full.shape == (8,) and full.unique().numel() == 8 and int(full.max()) < 20


def test_mll_subset_joint_loop_lowers_the_loss(monkeypatch):
    policy, X, pos, gen = _policy(n=64)
    gp_only = policy.fit()
    assert gp_only.success
    sizes = _record_mll_sizes(monkeypatch)
    result = fit_deep_kernel(policy, max_iterations=40, batch_size=8, mll_subset=24, seed=0)
    assert result.success, result.message
    assert sizes and set(sizes) == {24}  # every joint step: the batch of 8 plus 16 stale latents
    assert len(sizes) == result.iterations
    assert "MLL of 24 of 64 latents per step" in result.message
    assert result.best_loss < result.initial_loss
    assert result.loss < gp_only.loss - 0.3, (gp_only.loss, result.loss)
    assert result.subset_size is None  # the policy has no fit_subset: the GP-only fit used all 64
    assert policy.predictor.n == 64


def test_policy_fit_subset_governs_the_joint_loop_and_final_fit(monkeypatch, tmp_path):
    gen = torch.Generator().manual_seed(0)
    X, pos, _ = _squares(48, gen)
    enc = PixelEncoder(4, image_size=S, blocks=2)
    policy = GPPolicy(4, feature=enc, capacity=64, fit_subset=20)
    policy.set_data(X, _label(pos))
    sizes = _record_mll_sizes(monkeypatch)
    result = fit_deep_kernel(policy, max_iterations=8, batch_size=None, seed=1)
    assert result.success, result.message
    assert set(sizes) == {20}  # full batch: a random 20 of the 48 encoded latents per step
    assert result.subset_size == 20 and "subset of 20 of 48" in result.message
    path = tmp_path / "visual.pt"
    policy.save(path)
    loaded = GPPolicy.load(path)
    assert loaded.fit_subset == 20
    for a, b in zip(policy.predict(X[:5]), loaded.predict(X[:5])):
        torch.testing.assert_close(a, b)


def test_mll_subset_of_at_least_n_is_identical_to_none():
    states = []
    for kwargs in ({}, {"mll_subset": 40}, {"mll_subset": 100}):
        torch.manual_seed(3)
        policy, X, pos, gen = _policy(n=40)
        res = fit_deep_kernel(policy, max_iterations=8, batch_size=16, seed=7, **kwargs)
        assert res.success, res.message
        states.append((res.history, _snapshot(policy)))
    for history, snap in states[1:]:
        assert history == states[0][0]
        for k, v in snap.items():
            assert torch.equal(v, states[0][1][k]), k


def test_mll_subset_is_validated():
    with pytest.raises(ValueError, match="mll_subset"):
        DeepKernelFit(mll_subset=1)
    with pytest.raises(ValueError, match="mll_subset"):
        DeepKernelFit(mll_subset=2.5)
