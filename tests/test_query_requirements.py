"""No hidden requirements on the user's env, expert and novice: a missing step counter is added, an expert's
label is found where any TorchRL actor writes it, and what cannot work is refused before any env step, naming
what is missing."""
from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, GymEnv, InitTracker, SerialEnv, StepCounter, TransformedEnv

from builders import cartpole_gp, cartpole_mlp, make_trainer, paper_feature, query_env
from torchrl_devdagger.dagger import (
    AlwaysQuery,
    BetaMixtureGate,
    DAggerTrainer,
    EnsembleLearner,
    ExpertQueryTransform,
    FleetGate,
    GPLearner,
    LabelledReplayBuffer,
    MLPLearner,
    NeverQuery,
    NoviceLearner,
    QuantileGate,
    RandomGate,
    UncertaintyGate,
    WarmupGate,
    check_gate_inputs,
    ensure_step_counter,
    gate_input_keys,
    has_step_count,
)
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import PIDExpert


# ------------------------------------------------------------------ small envs, experts and novices
class LineEnv(EnvBase):
    """A tiny hand-written env: a 2-d state whose first entry action ``a`` of ``n_actions`` pushes by
    ``0.1 * ((n_actions - 1) / 2 - a)``, the second a random walk; episodes end where ``|x| > 1``; counts its steps."""

    def __init__(self, n_actions: int = 3, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.n_actions = n_actions
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Categorical(n_actions, shape=())
        self.reward_spec = Unbounded(shape=(1,))
        self.steps = 0  # base-env steps taken
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _reset(self, tensordict):
        self.x = torch.rand(2, generator=self.rng) - 0.5
        return TensorDict(observation=self.x.clone(), done=torch.zeros(1, dtype=torch.bool),
                          terminated=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        self.steps += 1
        action = tensordict["action"]
        push = (self.n_actions - 1) / 2 - action.float().reshape(())
        self.x = self.x + 0.1 * torch.stack([push, torch.rand((), generator=self.rng) - 0.5])
        done = (self.x.abs().max() > 1).reshape(1)
        return TensorDict(observation=self.x.clone(), reward=torch.ones(1), done=done, terminated=done)


def three_way(obs: torch.Tensor) -> torch.Tensor:
    """A 3-action stock-actor policy: int64 ``[*batch]`` in {0, 1, 2} from the sign of the state's first entry."""
    return (obs[..., 0] > -0.05).long() + (obs[..., 0] > 0.05).long()


def three_way_actor() -> TensorDictModule:
    """A stock TorchRL actor: writes only ``"action"`` (int64 categorical, 3 actions)."""
    return TensorDictModule(three_way, in_keys=["observation"], out_keys=["action"])


def push(obs: torch.Tensor) -> torch.Tensor:
    """A continuous cart-pole controller: a float action ``[*batch, 1]`` in [-1, 1]."""
    return (10.0 * obs[..., 2:3] + 2.0 * obs[..., 3:4]).clamp(-1.0, 1.0)


class CountingExpert(TensorDictModuleBase):
    """Writes ``writes`` (a mapping key -> function of the observation); counts its calls; declares ``declared``."""

    def __init__(self, writes, declared=None):
        super().__init__()
        self.in_keys = ["observation"]
        self.out_keys = list(writes) if declared is None else list(declared)
        self.writes, self.calls = writes, 0

    def forward(self, td):
        self.calls += 1
        for key, fn in self.writes.items():
            td.set(key, fn(td["observation"]))
        return td


class RecordingLearner(NoviceLearner):
    """A novice that acts at random (seeded) and refits nothing: the dataset holds what the transform labelled."""

    def __init__(self, n_actions: int):
        self.module = torch.nn.Linear(1, 1)
        generator = torch.Generator().manual_seed(0)

        def act(obs):
            return torch.randint(n_actions, obs.shape[:-1], generator=generator)

        self.policy = TensorDictModule(act, in_keys=["observation"], out_keys=["action"])

    def refit(self, inputs, labels, rows=None):
        return {"fit_seconds": 0.0, "fit_ok": 1.0}


def _line_trainer(expert, label_shape, *, frames=60, gate=None, n_actions=3, **options):
    torch.manual_seed(0)
    env = TransformedEnv(LineEnv(n_actions), ExpertQueryTransform(expert, gate or AlwaysQuery(), label_shape=label_shape, **options))
    return make_trainer(env, RecordingLearner(n_actions), LabelledReplayBuffer(200), total_frames=frames, refit_every=30)


# ------------------------------------------------------------------ the step counter
def test_ensure_step_counter_adds_one_first_and_only_where_none_is():
    bare = GymEnv("CartPole-v1", categorical_action_encoding=True)
    assert not has_step_count(bare)
    counted = ensure_step_counter(bare, max_steps=5)
    assert isinstance(counted, TransformedEnv) and has_step_count(counted)
    counted.set_seed(0)
    data = counted.rollout(12, break_when_any_done=False)
    assert data["step_count"].flatten().tolist() == [0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 0, 1]  # max_steps truncates
    assert ensure_step_counter(counted) is counted and isinstance(counted.transform, StepCounter)

    # a lone query transform: inserted in place, the transform object kept, the counter before it
    query = ExpertQueryTransform(PIDExpert(), AlwaysQuery())
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), query)
    assert ensure_step_counter(env) is env
    assert isinstance(env.transform, Compose) and isinstance(env.transform[0], StepCounter) and env.transform[1] is query
    assert "step_count" in env.reset().keys()

    # found through nested TransformedEnvs and Composes, or in the spec of a batched env: unchanged
    nested = TransformedEnv(TransformedEnv(GymEnv("CartPole-v1"), Compose(InitTracker(), Compose(StepCounter()))), InitTracker())
    assert ensure_step_counter(nested) is nested and repr(nested).count("StepCounter") == 1
    fleet = TransformedEnv(SerialEnv(2, [functools.partial(make_cartpole_env, max_steps=10, seed=s) for s in (0, 1)]))
    assert has_step_count(fleet) and ensure_step_counter(fleet) is fleet
    fleet.close(raise_if_closed=False)


def test_an_env_without_a_step_counter_trains():
    torch.manual_seed(0)
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True, max_episode_steps=40))
    env.set_seed(0)
    env.append_transform(ExpertQueryTransform(PIDExpert(), UncertaintyGate(0.7)))
    trainer = make_trainer(env, GPLearner(cartpole_gp(capacity=500)), LabelledReplayBuffer(200), total_frames=120, refit_every=30)
    assert isinstance(trainer.env.transform[0], StepCounter)  # make_collector added it
    result = trainer.train()
    assert result.frames == 120 and 0 < result.expert_labels < 120
    assert result.episode_lengths and all(0 < n <= 40 for n in result.episode_lengths)
    assert sum(result.episode_lengths) <= 120


def test_a_collector_built_without_a_step_counter_is_refused_by_the_trainer():
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True), ExpertQueryTransform(PIDExpert(), AlwaysQuery()))
    learner = GPLearner(cartpole_gp(capacity=200))
    collector = Collector(env, learner.policy, frames_per_batch=10, total_frames=20, trust_policy=True,
                          auto_register_policy_transforms=False)
    with pytest.raises(ValueError, match=r"DAggerTrainer: the env writes no 'step_count'.*ensure_step_counter"):
        DAggerTrainer(collector, learner, LabelledReplayBuffer(20), total_frames=20)
    with pytest.raises(ValueError, match="ensure_step_counter"):
        env.transform.check(env)
    collector.shutdown()


# ------------------------------------------------------------------ where the label comes from
def test_a_float_action_of_a_stock_actor_is_the_label():
    actor = TensorDictModule(push, in_keys=["observation"], out_keys=["action"])
    query = ExpertQueryTransform(actor, AlwaysQuery())
    assert query.label_source == "action"
    env = make_cartpole_env(max_steps=50, seed=0, continuous=True).append_transform(query)
    data = env.rollout(40, break_when_any_done=False)
    expected = push(data["observation"])
    assert data["next", "expert_queried"].all()
    torch.testing.assert_close(data["next", "expert_action"], expected)
    torch.testing.assert_close(data["next", "executed_action"], expected)  # and it drove
    assert expected.abs().max() > 0.05 and expected.std() > 0


@pytest.mark.parametrize("label_shape", [(3,), (1,)], ids=["one_hot", "index"])
def test_an_int64_categorical_action_gives_one_hot_or_index_labels(label_shape):
    trainer = _line_trainer(three_way_actor(), label_shape, frames=90, gate=RandomGate(0.5, seed=0))
    assert trainer.query.label_source == "action"
    trainer.train()
    rows = trainer.dataset[:]
    assert 20 < len(rows) < 70 and rows["collection_step"].unique().numel() == len(rows)
    index = three_way(rows["observation"])
    assert set(index.tolist()) == {0, 1, 2}, "the run should see all three actions"
    if label_shape == (3,):
        assert torch.equal(rows["label"], torch.nn.functional.one_hot(index, 3).float())
    else:
        assert rows["label"].shape == (len(rows), 1) and torch.equal(rows["label"], index.float().unsqueeze(-1))


def test_the_command_key_wins_over_the_action():
    expert = CountingExpert({"expert_action": lambda obs: obs[..., :1] * 3.0, "action": three_way})
    trainer = _line_trainer(expert, (1,), frames=30)
    assert trainer.query.label_source == "command"
    trainer.train()
    rows = trainer.dataset[:]
    assert len(rows) == 30 and torch.equal(rows["label"], rows["observation"][:, :1] * 3.0)


def test_an_expert_declaring_neither_key_is_refused_when_the_transform_is_built():
    expert = TensorDictModule(lambda obs: obs[..., :1], in_keys=["observation"], out_keys=["logits"])
    with pytest.raises(ValueError, match=r"declares out_keys \['logits'\].*neither expert_command_key='expert_action' "
                                         r"nor the action 'action'.*Pass expert_command_key="):
        ExpertQueryTransform(expert, AlwaysQuery())
    # with its key named, it labels (and, writing no action, it may only label)
    with pytest.raises(ValueError, match="without the action 'action'.*execute_expert=False"):
        ExpertQueryTransform(expert, AlwaysQuery(), expert_command_key="logits")
    assert ExpertQueryTransform(expert, AlwaysQuery(), expert_command_key="logits", execute_expert=False).label_source == "command"


def test_an_expert_writing_neither_key_fails_before_any_env_step():
    expert = CountingExpert({"logits": lambda obs: obs[..., :1], "value": lambda obs: obs[..., 1:]}, declared=[])
    trainer = _line_trainer(expert, (1,))
    base = trainer.env.base_env
    with pytest.raises(ValueError, match=r"wrote \['logits', 'value'\].*Pass expert_command_key="):
        trainer.train()
    assert base.steps == 0 and expert.calls == 1


def test_a_label_of_the_wrong_shape_is_refused_naming_both_shapes():
    expert = CountingExpert({"expert_action": lambda obs: obs * 2.0, "action": three_way})  # [2] labels
    trainer = _line_trainer(expert, (1,))
    with pytest.raises(ValueError, match=r"label 'expert_action' has shape \(2,\) per env.*label_shape=\(1,\)"):
        trainer.train()
    assert trainer.env.base_env.steps == 0

    # a categorical action over 3 actions cannot give a label of 4: refused at the env's first reset
    with pytest.raises(ValueError, match=r"over 3 actions.*not label_shape=\(4,\)"):
        _line_trainer(three_way_actor(), (4,))
    # a float action [1] and label_shape (2,)
    actor = TensorDictModule(push, in_keys=["observation"], out_keys=["action"])
    env = make_cartpole_env(max_steps=50, seed=0, continuous=True).append_transform(
        ExpertQueryTransform(actor, AlwaysQuery(), label_shape=(2,)))
    with pytest.raises(ValueError, match=r"of shape \(1,\) per env in the env's action spec, but label_shape=\(2,\)"):
        env.reset()


# ------------------------------------------------------------------ std-reading gates need a novice with a std
@pytest.mark.parametrize("gate, reads", [
    (UncertaintyGate(0.7), r"'scale' \(UncertaintyGate.std_key\), 'prior_std' \(UncertaintyGate.prior_key\)"),
    (WarmupGate(QuantileGate(0.1, std="latent"), 5), r"WarmupGate\(QuantileGate\) reads 'latent_scale' \(QuantileGate.std_key\)"),
    (FleetGate(UncertaintyGate(0.7, std="latent"), 1), r"FleetGate\(UncertaintyGate\) reads 'latent_scale'"),
], ids=["uncertainty", "warmup_quantile", "fleet"])
def test_a_std_reading_gate_with_a_novice_without_a_std_is_refused_before_any_step(gate, reads):
    expert = PIDExpert()
    calls = []
    expert.register_forward_hook(lambda *args: calls.append(1))
    env = query_env(gate, expert, max_steps=50)
    with pytest.raises(ValueError, match=reads + r".*MLPLearner \(policy TensorDictSequential\) writes out_keys=\['loc', "
                                                 r"'action'\].*query the expert on every step"):
        make_trainer(env, cartpole_mlp(epochs=5), total_frames=60)
    assert not calls, "refused before any env step"


def test_an_ensemble_without_a_prior_std_is_refused_under_the_uncertainty_gate_and_runs_under_the_quantile_gate():
    learner = EnsembleLearner(2, 1, feature=paper_feature(), epochs=5, seed=0)
    with pytest.raises(ValueError, match=r"without 'prior_std'"):
        check_gate_inputs(UncertaintyGate(0.7, std="latent", prior="total"), learner.policy, novice=learner)
    check_gate_inputs(QuantileGate(0.1, std="predictive"), learner.policy)  # 'scale' is there


@pytest.mark.parametrize("gate", [RandomGate(0.3, seed=0), AlwaysQuery(), NeverQuery(), BetaMixtureGate(0.9, seed=0)],
                         ids=["random", "always", "never", "beta_mixture"])
def test_gates_without_a_std_run_with_any_novice(gate):
    assert gate_input_keys(gate) == []
    torch.manual_seed(0)
    trainer = make_trainer(query_env(gate, max_steps=50), cartpole_mlp(epochs=5), total_frames=60)
    result = trainer.train()
    assert result.frames == 60
    if isinstance(gate, RandomGate):
        assert 5 < result.expert_labels < 35


def test_gate_input_keys_reads_the_wrapped_gates():
    assert [(type(g).__name__, a, k) for g, a, k in gate_input_keys(WarmupGate(FleetGate(UncertaintyGate(0.7, std="latent", prior="total"), 2), 3))] == [
        ("UncertaintyGate", "std_key", "latent_scale"), ("UncertaintyGate", "prior_key", "prior_std")]
    assert [k for _, _, k in gate_input_keys(QuantileGate(0.1))] == ["scale"]
    check_gate_inputs(UncertaintyGate(0.7), cartpole_gp(capacity=10))  # the GP writes every std
    check_gate_inputs(UncertaintyGate(0.7), object())  # a policy that declares no out_keys: not checked
    with pytest.raises(ValueError, match="without 'scale', 'prior_std'"):
        check_gate_inputs(UncertaintyGate(0.7), MLPLearner(2, 1).policy)
