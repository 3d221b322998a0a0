"""The DAgger loop: gates, the expert-query transform, the dataset, the trainer and its checkpoints."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs

from torchrl_devdagger.dagger import (
    AlwaysQuery,
    BetaMixtureGate,
    CheckpointError,
    GPLearner,
    LabelledReplayBuffer,
    NeverQuery,
    RandomGate,
    TrainResult,
    UncertaintyGate,
    WarmupGate,
    load_checkpoint,
    make_gate,
)
from torchrl_devdagger.experts import PIDExpert

from builders import cartpole_gp, cartpole_mlp, cartpole_trainer, query_env, reference_pid_labels, run_until


# ------------------------------------------------------------------ stubs
class StubExpert(TensorDictModuleBase):
    """Command = 10 * theta; counts its calls."""

    def __init__(self):
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["expert_action", "action"]
        self.calls = 0

    def forward(self, td):
        self.calls += 1
        command = 10 * td["observation"][..., 2:3]
        td.set("expert_action", command)
        td.set("action", (command.squeeze(-1) > 0).long())
        return td


class StubPolicy(TensorDictModuleBase):
    """Always pushes left (action 0); its std follows a fixed schedule, prior std 1."""

    def __init__(self, scales):
        super().__init__()
        self.in_keys, self.out_keys = ["observation"], ["loc", "scale", "latent_scale", "prior_std", "latent_prior_std", "action"]
        self.scales = list(scales)
        self.t = 0

    def forward(self, td):
        scale = self.scales[self.t % len(self.scales)]
        self.t += 1
        td.set("loc", torch.full((1,), -1.0))
        td.set("scale", torch.full((1,), scale))
        td.set("latent_scale", torch.full((1,), scale / 2))
        td.set("prior_std", torch.ones(1))
        td.set("latent_prior_std", torch.ones(1))
        td.set("action", torch.zeros((), dtype=torch.long))
        return td


# ------------------------------------------------------------------ gates
def test_uncertainty_gate_predictive_and_latent():
    td = TensorDict(
        scale=torch.tensor([[0.5], [0.8]]), latent_scale=torch.tensor([[0.5], [0.2]]),
        prior_std=torch.full((2, 1), 1.0), latent_prior_std=torch.full((2, 1), 0.5), batch_size=[2],
    )
    predictive = UncertaintyGate(0.7).decide(td)
    assert predictive.query.tolist() == [False, True]
    assert predictive.execute_expert.tolist() == [False, True]
    torch.testing.assert_close(predictive.threshold, torch.full((2,), 0.7))
    latent = UncertaintyGate(0.7, std="latent").decide(td)
    assert latent.query.tolist() == [True, False]  # 0.5 > 0.35, 0.2 < 0.35
    torch.testing.assert_close(latent.threshold, torch.full((2,), 0.35))
    latent_total = UncertaintyGate(0.7, std="latent", prior="total").decide(td)
    assert latent_total.query.tolist() == [False, False]  # 0.5, 0.2 < 0.7
    torch.testing.assert_close(latent_total.threshold, torch.full((2,), 0.7))


def test_uncertainty_gate_queries_without_a_novice_output():
    decision = UncertaintyGate().decide(TensorDict(batch_size=[3]))
    assert decision.query.all() and torch.isnan(decision.threshold).all()


def test_always_never_beta_random():
    td = TensorDict(batch_size=[4000])
    assert AlwaysQuery().decide(td).query.all() and AlwaysQuery().decide(td).execute_expert.all()
    assert not NeverQuery().decide(td).query.any()
    beta = BetaMixtureGate(gamma=0.99, seed=0)
    first = beta.decide(td)
    assert first.query.all() and first.execute_expert.all()  # beta_0 = 1
    for _ in range(199):
        later = beta.decide(td)
    assert later.query.all()
    assert abs(later.execute_expert.float().mean().item() - 0.99**199) < 0.03
    rate = RandomGate(0.25, seed=1).decide(td)
    assert abs(rate.query.float().mean().item() - 0.25) < 0.03
    assert torch.equal(rate.query, rate.execute_expert)


def test_gate_state_round_trip_reproduces_draws():
    td = TensorDict(batch_size=[50])
    gate = BetaMixtureGate(0.995, seed=3)
    gate.decide(td)
    state = {k: (v.clone() if torch.is_tensor(v) else v) for k, v in gate.state_dict().items()}
    expected = gate.decide(td).execute_expert
    other = BetaMixtureGate(0.995, seed=99)
    other.load_state_dict(state)
    assert torch.equal(other.decide(td).execute_expert, expected)


@pytest.mark.parametrize("name,options,field", [
    ("uncertainty", {"alpha": 0.0}, "gate.alpha"),
    ("uncertainty", {"alpha": -1}, "gate.alpha"),
    ("uncertainty", {"std": "epistemic"}, "gate.std"),
    ("uncertainty", {"prior": "posterior"}, "gate.prior"),
    ("random", {"rate": 1.5}, "gate.rate"),
    ("beta_mixture", {"gamma": 0.0}, "gate.gamma"),
    ("ensemble", {}, "gate.name"),
])
def test_gate_options_are_checked(name, options, field):
    with pytest.raises(ValueError, match=field):
        make_gate(name, **options)


# ------------------------------------------------------------------ transform
# The transform's envs: seed 1, the StubExpert unless a test needs another.
def test_transform_passes_check_env_specs():
    check_env_specs(query_env(UncertaintyGate(0.7), StubExpert(), seed=1), seed=0)


def test_transform_queries_where_std_exceeds_threshold_and_executes_the_expert():
    scales = [0.9, 0.1, 0.1, 0.9, 0.1]  # prior std 1, alpha 0.7: query on steps 0 and 3 of 5
    env = query_env(UncertaintyGate(0.7), StubExpert(), seed=1)
    data = env.rollout(40, StubPolicy(scales), break_when_any_done=False)
    queried = data["next", "expert_queried"].squeeze(-1)
    expected = torch.tensor([scales[t % 5] > 0.7 for t in range(data.shape[0])])
    assert torch.equal(queried, expected)
    expert_action = (data["observation"][:, 2] > 0).long()
    executed = data["next", "executed_action"]
    assert torch.equal(executed[queried], expert_action[queried])
    assert (executed[~queried] == 0).all(), "where not queried the novice (always 0) acts"
    assert (data["next", "novice_action"] == 0).all()
    labels = data["next", "expert_action"].squeeze(-1)
    torch.testing.assert_close(labels[queried], 10 * data["observation"][queried, 2])
    assert (labels[~queried] == 0).all()
    torch.testing.assert_close(data["next", "query_threshold"], torch.full((data.shape[0], 1), 0.7))


def test_execute_expert_false_labels_without_taking_over():
    env = query_env(AlwaysQuery(), StubExpert(), seed=1, query_options={"execute_expert": False})
    data = env.rollout(30, StubPolicy([0.9]), break_when_any_done=False)
    assert data["next", "expert_queried"].all()
    assert not data["next", "expert_executed"].any()
    assert (data["next", "executed_action"] == 0).all()


def test_beta_mixture_takeover_is_honoured_without_execute_expert():
    env = query_env(BetaMixtureGate(1.0), StubExpert(), seed=1, query_options={"execute_expert": False})  # beta = 1 forever
    data = env.rollout(20, StubPolicy([0.1]), break_when_any_done=False)
    assert data["next", "expert_executed"].all()


def test_on_label_sees_each_label_once_and_expert_runs_every_step():
    seen = []
    expert = StubExpert()
    env = query_env(UncertaintyGate(0.7), expert, seed=1, query_options={"on_label": lambda states, labels: seen.append(labels)})
    data = env.rollout(50, StubPolicy([0.9, 0.1, 0.1]), break_when_any_done=False)
    assert sum(len(x) for x in seen) == int(data["next", "expert_queried"].sum())
    assert expert.calls == data.shape[0], "the expert must run on every step, queried or not"


def test_pid_labels_are_right_under_sparse_gating():
    env = query_env(RandomGate(0.1, seed=4), PIDExpert(), seed=1)
    data = env.rollout(300, StubPolicy([0.1]), break_when_any_done=False)
    thetas = data["observation"][:, 2].numpy()
    starts = (data["step_count"].squeeze(-1) == 0).numpy()
    reference = reference_pid_labels(thetas, starts)
    queried = data["next", "expert_queried"].squeeze(-1).numpy()
    assert 10 <= queried.sum() <= 60 and starts.sum() >= 2
    np.testing.assert_allclose(
        data["next", "expert_action"].squeeze(-1).numpy()[queried], reference[queried], rtol=1e-5, atol=1e-7
    )


# ------------------------------------------------------------------ dataset
def _batch(n=12, queried_every=3):
    queried = torch.arange(n) % queried_every == 0
    return TensorDict(
        {
            "observation": torch.randn(n, 4),
            "loc": torch.randn(n, 1),
            "collection_step": torch.arange(n),
            "next": {
                "expert_queried": queried.unsqueeze(-1),
                "expert_action": torch.where(queried.unsqueeze(-1), torch.randn(n, 1), 0.0),
                "expert_executed": queried.unsqueeze(-1),
            },
        },
        batch_size=[n],
    )


def test_dataset_keeps_only_labelled_rows(tmp_path):
    data = _batch()
    buffer = LabelledReplayBuffer(100)
    rows = buffer.extend_labelled(data)
    queried = data["next", "expert_queried"].squeeze(-1)
    assert len(buffer) == len(rows) == int(queried.sum())
    x, y = buffer.inputs_and_labels()
    torch.testing.assert_close(x, data["observation"][queried])
    torch.testing.assert_close(y, data["next", "expert_action"][queried])
    assert buffer.num_expert_labels == len(buffer)
    buffer.dumps(tmp_path / "ds")
    loaded = LabelledReplayBuffer(100)
    loaded.loads(tmp_path / "ds")
    assert len(loaded) == len(buffer)
    torch.testing.assert_close(loaded.inputs_and_labels()[1], y)


def test_dataset_self_labelling_is_an_option_and_flagged():
    data = _batch()
    buffer = LabelledReplayBuffer(100, label_mode="expert_and_novice")
    buffer.extend_labelled(data)
    assert len(buffer) == 12
    assert buffer.num_expert_labels == 4
    rows = buffer[:]
    torch.testing.assert_close(rows["label"][rows["self_labelled"]], data["loc"][~data["next", "expert_queried"].squeeze(-1)])
    assert torch.equal(rows["collection_step"], torch.arange(12))


def test_dataset_refuses_non_finite_and_overflow():
    data = _batch()
    data["observation"][0, 1] = float("nan")
    with pytest.raises(ValueError, match="observation"):
        LabelledReplayBuffer(100).extend_labelled(data)
    with pytest.raises(RuntimeError, match="max_size"):
        LabelledReplayBuffer(3).extend_labelled(_batch())


# ------------------------------------------------------------------ trainer
def test_trainer_devdagger_asks_less_than_it_collects(tmp_path):
    trainer = cartpole_trainer(tmp_path, frames=300)
    result = trainer.train()
    assert result.frames == 300
    # Seed 0 labels 18 of 300 steps (8, 1, 6, 3, then none in the last 6 batches of 30): the gate asks while the
    # novice is unsure, on a few % of the steps in all, and stops once the refitted novice knows the states it visits.
    batches = result.labels_per_batch
    assert batches[0] > 0, "the prior novice is unsure of everything: the first batch must ask"
    assert sum(batches) == result.expert_labels <= 0.1 * result.frames, batches
    assert sum(batches[len(batches) // 2:]) <= 3, f"the last 150 steps should ask on under 2 % of them: {batches}"
    assert len(trainer.dataset) == result.expert_labels
    assert trainer.learner.module.n_data == result.expert_labels
    assert result.refits >= 1 and len(result.thresholds) == 10  # batches of gcd(30, 300) = 30 steps
    state, path = load_checkpoint(tmp_path)
    assert path.name == "checkpoint" and state["result"]["frames"] == 300


def test_threshold_follows_each_refit():
    trainer = cartpole_trainer(frames=240, gate=UncertaintyGate(0.7))
    seen = []
    original = trainer.store

    def spy(data):
        # The threshold of a batch is that of the novice collecting it.
        seen.append((data["next", "query_threshold"][-1].item(), 0.7 * trainer.learner.module.prior_std.item()))
        return original(data)

    trainer.store = spy
    trainer.train()
    for in_force, expected in seen[1:]:
        assert in_force == pytest.approx(expected, rel=1e-5)
    assert len({round(x, 6) for x, _ in seen[1:]}) > 1, "refits should move the threshold"


def test_refit_log_records_each_refit_and_the_threshold_it_set():
    trainer = cartpole_trainer(frames=240, gate=UncertaintyGate(0.7))
    fits = []
    original = trainer.refit

    def spy():
        info = original()
        fits.append((trainer.result.frames, trainer.learner.module.prior_std.item(), trainer.learner.module.noise.item()))
        return info

    trainer.refit = spy
    trainer.train()
    log = trainer.result.refit_log
    assert len(log) == trainer.result.refits == len(fits) >= 2
    assert [entry["frames"] for entry in log] == [frames for frames, _, _ in fits]
    for entry, (_, prior_std, noise) in zip(log, fits):
        assert entry["prior_std"] == [pytest.approx(prior_std)] and entry["noise"] == [pytest.approx(noise)]
        assert entry["outputscale"][0] > 0 and len(entry["lengthscale"]) == trainer.learner.module.lengthscale.numel() >= 1 and entry["fit_ok"] == 1.0
    # the threshold the next batch met is the gate's alpha * prior std of that refit (none after the run's end)
    for entry in log:
        if entry["frames"] == trainer.result.frames:
            assert entry["threshold"] is None
        else:
            assert entry["threshold"] == pytest.approx(0.7 * entry["prior_std"][0], rel=1e-5)
    assert len({round(entry["prior_std"][0], 6) for entry in log}) > 1, "refits should move the prior std"
    assert TrainResult.from_dict(trainer.result.to_dict()).refit_log == log  # checkpointed with the rest


def test_logger_gets_the_hyperparameters_at_each_refit_only():
    class Scalars:
        def __init__(self):
            self.logged = []

        def log_scalar(self, name, value, step=None):
            self.logged.append((name, value, step))

    trainer = cartpole_trainer(frames=240, gate=UncertaintyGate(0.7))
    trainer.logger = Scalars()
    trainer.train()
    outputscales = [(step, value) for name, value, step in trainer.logger.logged if name == "novice/outputscale"]
    expected = [(entry["frames"], entry["outputscale"][0]) for entry in trainer.result.refit_log]
    assert outputscales == [(frames, pytest.approx(value)) for frames, value in expected] and len(expected) >= 2
    batches = [step for name, _, step in trainer.logger.logged if name == "collection/expert_labels"]
    assert len(batches) > len(expected), "every batch is logged, the hyperparameters only after a refit"


def test_mlp_learner_learns_the_expert():
    learner = cartpole_mlp(epochs=200)
    trainer = cartpole_trainer(frames=200, gate=AlwaysQuery(), learner=learner, refit_every=200)
    trainer.train()
    x, y = trainer.dataset.inputs_and_labels()
    prediction = learner.policy(TensorDict(observation=x, batch_size=[len(x)]))["loc"]
    agreement = ((prediction > 0) == (y > 0)).float().mean()
    assert agreement > 0.8


def test_resume_gives_the_same_dataset_and_novice(tmp_path):
    reference = cartpole_trainer(tmp_path / "a", frames=420)
    reference.train()

    partial = run_until(cartpole_trainer(tmp_path / "b", frames=420), 240)  # an interrupted run: stops after 240 steps
    assert 0 < partial.result.frames < 420

    resumed = cartpole_trainer(tmp_path / "b", frames=420, resume=True)
    resumed.train()
    assert resumed.result.frames == 420
    assert resumed.result.expert_labels == reference.result.expert_labels
    xa, ya = reference.dataset.inputs_and_labels()
    xb, yb = resumed.dataset.inputs_and_labels()
    assert torch.equal(xa, xb) and torch.equal(ya, yb)
    probe = TensorDict(observation=torch.randn(16, 4) * 0.05, batch_size=[16])
    torch.testing.assert_close(reference.learner.policy(probe.clone())["loc"], resumed.learner.policy(probe.clone())["loc"])
    assert resumed.result.episode_lengths == reference.result.episode_lengths


class FailingExpert(PIDExpert):
    def __init__(self, fail_at_call):
        super().__init__()
        self.fail_at_call, self.calls = fail_at_call, 0

    def forward(self, td):
        self.calls += 1
        if self.calls >= self.fail_at_call:
            raise RuntimeError("expert unavailable")
        return super().forward(td)


def test_an_expert_that_raises_stops_the_run_keeping_the_checkpoint(tmp_path):
    trainer = cartpole_trainer(tmp_path, frames=300, expert=FailingExpert(fail_at_call=200))
    with pytest.raises(RuntimeError, match="expert unavailable"):
        trainer.train()
    state, _ = load_checkpoint(tmp_path)
    assert 0 < state["result"]["frames"] < 200
    assert state["result"]["expert_labels"] > 0


def test_corrupted_checkpoint_falls_back_to_the_previous_one(tmp_path):
    cartpole_trainer(tmp_path, frames=300).train()
    (tmp_path / "checkpoint" / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.warns(UserWarning, match="previous checkpoint"):
        state, path = load_checkpoint(tmp_path)
    assert path.name == "checkpoint.prev"
    (tmp_path / "checkpoint.prev" / "checkpoint.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        load_checkpoint(tmp_path)


def test_mirror_labels_double_the_gp_data_not_the_dataset():
    learner = GPLearner(cartpole_gp(), mirror=True)
    trainer = cartpole_trainer(frames=120, gate=AlwaysQuery(), learner=learner, refit_every=60)
    result = trainer.train()
    assert len(trainer.dataset) == result.expert_labels == 120
    assert learner.module.n_data == 240
    x, y = learner.module.get_data()
    torch.testing.assert_close(x[120:], -x[:120])
    torch.testing.assert_close(y[120:], -y[:120])


def test_warmup_gate_forces_the_first_steps_and_counts_them_apart():
    inner = UncertaintyGate(0.7)
    env = query_env(WarmupGate(inner, steps=5), StubExpert(), seed=1)
    data = env.rollout(20, StubPolicy([0.1, 0.9]), break_when_any_done=False)  # inner queries every other step
    queried = data["next", "expert_queried"].squeeze(-1)
    forced = data["next", "expert_forced"].squeeze(-1)
    assert queried[:5].all() and data["next", "expert_executed"][:5].all()
    assert forced[:5].tolist() == [True, False, True, False, True]  # forced only where the rule would not ask
    assert not forced[5:].any()
    assert queried[5:].tolist() == [t % 2 == 1 for t in range(5, 20)]
    trainer = cartpole_trainer(frames=120, gate=WarmupGate(UncertaintyGate(0.7), steps=20))
    result = trainer.train()
    assert 0 < result.forced_labels <= 20 <= result.expert_labels
