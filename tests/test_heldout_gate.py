"""The held-out reference std and ``gate.prior=heldout``: a threshold calibrated on the novice's own held-out errors."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_devdagger.factories import make_learner
from torchrl_devdagger.config import RecipeConfig, UncertaintyGateConfig, gate_config
from torchrl_devdagger.dagger import UncertaintyGate, check_gate_inputs
from torchrl_devdagger.modules import ExactGPPredictor, GPPolicy, SparseGPPredictor

F64 = torch.float64


def _hyperparameters(m: int, d: int, generator: torch.Generator, mean: str) -> dict:
    def r(*shape, low=0.5):
        return torch.rand(*shape, generator=generator, dtype=F64) + low

    hp = dict(
        input_mean=torch.randn(d, generator=generator, dtype=F64), input_std=r(d),
        target_mean=torch.randn(m, generator=generator, dtype=F64), target_std=r(m),
        lengthscale=r(m, d), outputscale=r(m, low=0.3), noise=r(m, low=0.01) * 0.1,
    )
    if mean == "linear":
        hp.update(weights=torch.randn(m, d, generator=generator, dtype=F64),
                  bias=torch.randn(m, generator=generator, dtype=F64))
    else:
        hp.update(constant=torch.randn(m, generator=generator, dtype=F64))
    return hp


def _leave_one_out(X, Y, hp, **options):
    """Squared residuals and predictive / latent variances ``[n, m]`` of each point predicted by the others."""
    rows = []
    for i in range(X.shape[0]):
        keep = torch.arange(X.shape[0]) != i
        loc, scale, latent = ExactGPPredictor(X[keep], Y[keep], **hp, **options)(X[i : i + 1])
        rows.append(torch.stack(((Y[i] - loc[0]).square(), scale[0].square(), latent[0].square())))
    return torch.stack(rows).unbind(1)


def _reference(r2, v):
    return (r2.sum(0) / (r2 / v).sum(0)).sqrt()


@pytest.mark.parametrize(("mean", "options"), [("constant", {}), ("linear", {}),
                                               ("linear", {"weight_prior_std": 0.7, "basis_bias": True})],
                         ids=["constant", "linear", "linear-weight-variance"])
@pytest.mark.parametrize("m", [1, 2])
def test_heldout_reference_equals_the_leave_one_out_predictions(m, mean, options):
    g = torch.Generator().manual_seed(10 * m + len(mean))
    X, Y = torch.randn(11, 2, generator=g, dtype=F64) * 2, torch.randn(11, m, generator=g, dtype=F64)
    hp = _hyperparameters(m, 2, g, mean)
    reference = ExactGPPredictor(X, Y, **hp, **options).heldout_reference()
    r2, v, v_latent = _leave_one_out(X, Y, hp, **options)
    assert reference.shape == (2, m)
    torch.testing.assert_close(reference[0], _reference(r2, v))
    torch.testing.assert_close(reference[1], _reference(r2, v_latent))
    # error-weighted: between the smallest and the largest held-out std, never the prior's
    assert (reference[0] >= v.min(0).values.sqrt() - 1e-12).all() and (reference[0] <= v.max(0).values.sqrt() + 1e-12).all()


def test_heldout_reference_without_data_or_without_errors():
    g = torch.Generator().manual_seed(3)
    hp = _hyperparameters(1, 2, g, "constant")
    empty = ExactGPPredictor(torch.zeros(0, 2, dtype=F64), torch.zeros(0, 1, dtype=F64), **hp)
    torch.testing.assert_close(empty.heldout_reference(), torch.stack((empty.prior_std, empty.latent_prior_std)))
    # targets exactly on the constant mean: every held-out residual is 0, the reference is the rms held-out std
    X = torch.randn(7, 2, generator=g, dtype=F64)
    Y = (hp["target_mean"] + hp["target_std"] * hp["constant"]).expand(7, 1).clone()
    exact = ExactGPPredictor(X, Y, **hp)
    _, v, v_latent = _leave_one_out(X, Y, hp)
    torch.testing.assert_close(exact.heldout_reference(), torch.stack((v.mean(0).sqrt(), v_latent.mean(0).sqrt())))


def test_heldout_reference_is_kept_through_appends_and_recomputed_on_a_rebuild():
    g = torch.Generator().manual_seed(4)
    hp = _hyperparameters(1, 2, g, "linear")
    X, Y = torch.randn(12, 2, generator=g, dtype=F64), torch.randn(12, 1, generator=g, dtype=F64)
    predictor = ExactGPPredictor(X[:8], Y[:8], **hp)
    before = predictor.heldout_reference().clone()
    assert predictor.append(X[8:], Y[8:])
    torch.testing.assert_close(predictor.heldout_reference(), before)  # calibrated at the build
    rebuilt = ExactGPPredictor(X, Y, **hp).heldout_reference()
    assert not torch.allclose(rebuilt, before)


def _policy(**keys) -> GPPolicy:
    torch.manual_seed(0)
    policy = GPPolicy(2, 1, mean="linear", **keys)
    X = torch.randn(40, 2, dtype=F64)
    policy.set_data(X, torch.sin(2 * X[:, :1]) + 0.05 * torch.randn(40, 1, dtype=F64))
    policy.fit()
    return policy


def test_policy_writes_the_heldout_stds_only_when_asked(tmp_path):
    queries = TensorDict(observation=torch.randn(5, 2, dtype=F64), batch_size=[5])
    plain = _policy()
    assert "heldout_std" not in plain(queries.clone()).keys()
    policy = _policy(heldout_std_key="heldout_std", latent_heldout_std_key=("gate", "latent_heldout"))
    assert {"heldout_std", ("gate", "latent_heldout")} <= set(policy.out_keys)
    out = policy(queries.clone())
    reference = policy._cache.predictor.heldout_reference()
    assert out["heldout_std"].shape == out["loc"].shape == (5, 1)
    torch.testing.assert_close(out["heldout_std"], reference[0].expand(5, 1))
    torch.testing.assert_close(out["gate", "latent_heldout"], reference[1].expand(5, 1))
    # the same as the prior stds would be only by accident: here the held-out std is below the prior's
    assert (out["heldout_std"] < out["prior_std"]).all()
    policy.save(tmp_path / "novice.pt")
    loaded = GPPolicy.load(tmp_path / "novice.pt")
    assert loaded.heldout_std_key == "heldout_std" and loaded.latent_heldout_std_key == ("gate", "latent_heldout")
    torch.testing.assert_close(loaded(queries.clone())["heldout_std"], out["heldout_std"])


@pytest.mark.parametrize("std", ["predictive", "latent"])
def test_heldout_gate_compares_the_std_with_the_heldout_reference(std):
    gate = UncertaintyGate(alpha=1.5, std=std, prior="heldout")
    std_key = "scale" if std == "predictive" else "latent_scale"
    assert gate.prior_key == ("heldout_std" if std == "predictive" else "latent_heldout_std")
    td = TensorDict({std_key: torch.tensor([[1.0], [2.0], [1.6]]), gate.prior_key: torch.ones(3, 1),
                     "prior_std": torch.full((3, 1), 100.0), "latent_prior_std": torch.full((3, 1), 100.0)},
                    batch_size=[3])
    assert gate.decide(td).query.tolist() == [False, True, True]
    assert UncertaintyGate(alpha=1.5, std=std).decide(td).query.tolist() == [False, False, False]


def test_heldout_gate_asks_far_from_the_labels_where_the_prior_threshold_never_does():
    """A GP whose outputscale sits far above its local stds (a bump it fits on 12 labels): the paper's threshold
    0.7 * sqrt(outputscale + noise) is out of reach, the held-out one is crossed away from the labels only."""
    torch.manual_seed(0)
    policy = GPPolicy(1, 1, heldout_std_key="heldout_std", latent_heldout_std_key="latent_heldout_std")
    X = torch.linspace(-1, 1, 12, dtype=F64).unsqueeze(-1)
    policy.set_data(X, torch.sin(3 * X) + 0.01 * torch.randn(12, 1, dtype=F64))
    policy.fit()
    td = policy(TensorDict(observation=torch.tensor([[0.05], [1.6]], dtype=F64), batch_size=[2]))
    paper = UncertaintyGate(alpha=0.7, std="predictive", prior="total")
    heldout = UncertaintyGate(alpha=1.5, std="latent", prior="heldout")
    assert paper.decide(td).query.tolist() == [False, False]
    assert heldout.decide(td).query.tolist() == [False, True]


def test_make_learner_writes_what_a_heldout_gate_reads():
    gate = {"name": "uncertainty", "prior": "heldout", "std": "latent"}
    learner = make_learner({"kind": "gp"}, gate=gate)
    assert "latent_heldout_std" in learner.policy.out_keys and "heldout_std" in learner.policy.out_keys
    check_gate_inputs(UncertaintyGate(std="latent", prior="heldout"), learner.policy)
    assert "heldout_std" not in make_learner({"kind": "gp"}).policy.out_keys
    assert "heldout_std" not in make_learner({"kind": "gp"}, gate={"name": "uncertainty"}).policy.out_keys
    with pytest.raises(ValueError, match="latent_heldout_std"):  # a novice without it: refused, not a silent BC
        check_gate_inputs(UncertaintyGate(std="latent", prior="heldout"), make_learner({"kind": "gp"}).policy)
    with pytest.raises(ValueError, match="max_exact_points=500"):  # the run's config refuses it before anything runs
        RecipeConfig.from_dict({"novice": {"kind": "gp", "max_exact_points": 500, "inducing_points": 100}, "gate": gate})
    RecipeConfig.from_dict({"novice": {"kind": "gp", "max_exact_points": 500, "inducing_points": 100}})  # allowed with the prior's threshold


def test_heldout_prior_is_a_config_choice_and_the_sparse_gp_refuses_it():
    assert gate_config({"name": "uncertainty", "prior": "heldout"}).reads_heldout
    assert not UncertaintyGateConfig().reads_heldout
    assert gate_config({"name": "uncertainty", "prior": "heldout"}).novice_keys() == {
        "heldout_std_key": "heldout_std", "latent_heldout_std_key": "latent_heldout_std"}
    assert UncertaintyGateConfig().novice_keys() == {} and gate_config({"name": "quantile"}).novice_keys() == {}
    with pytest.raises(ValueError, match="heldout"):
        gate_config({"name": "uncertainty", "prior": "held_out"})
    g = torch.Generator().manual_seed(5)
    hp = _hyperparameters(1, 2, g, "constant")
    X, Y = torch.randn(10, 2, generator=g, dtype=F64), torch.randn(10, 1, generator=g, dtype=F64)
    sparse = SparseGPPredictor(X, Y, X[:4], **hp)
    with pytest.raises(ValueError, match="exact GP"):
        sparse.heldout_reference()


@pytest.mark.parametrize("std", ["predictive", "latent"])
def test_heldout_gate_does_not_ask_on_rounding_where_the_outputscale_collapsed(std):
    """Labels a linear mean explains exactly: the outputscale collapses and every latent std sits on its floor.
    The reference is never below that floor, so no query comes from a rounding error (it did before the clamp)."""
    torch.manual_seed(0)
    policy = GPPolicy(2, 1, mean="linear", heldout_std_key="heldout_std", latent_heldout_std_key="latent_heldout_std")
    X = torch.randn(30, 2, dtype=F64) * 0.3
    policy.set_data(X, X @ torch.tensor([[1.0], [0.5]], dtype=F64) + 1e-3 * torch.randn(30, 1, dtype=F64))
    policy.fit()
    assert policy.gp.hyperparameters()["outputscale"].item() < 1e-8  # collapsed
    td = policy(TensorDict(observation=torch.randn(200, 2, dtype=F64) * 0.3, batch_size=[200]))
    floor = policy._cache.predictor.min_var2.squeeze(-1).sqrt()[0 if std == "predictive" else 1]
    gate = UncertaintyGate(alpha=1.0, std=std, prior="heldout")
    assert (td[gate.prior_key] >= floor).all()
    if std == "latent":  # every latent std is the floor: nothing to rank, no query
        torch.testing.assert_close(td["latent_scale"], floor.expand(200, 1).to(td["latent_scale"]))
        assert not gate.decide(td).query.any()
