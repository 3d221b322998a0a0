"""K-way discrete (``action_mapping="argmax"``) and multi-dimensional continuous actions of the novices,
and the gates on several outputs."""
from __future__ import annotations


import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv

from torchrl_devdagger.config import GPConfig
from torchrl_devdagger.config.gp import ACTION_MAPPINGS, check_action_mapping
from torchrl_devdagger.dagger import (
    ActionFromLoc,
    EnsembleLearner,
    ExpertQueryTransform,
    FleetGate,
    GPLearner,
    MLPLearner,
    QuantileGate,
    RandomGate,
    UncertaintyGate,
)
from torchrl_devdagger.evaluation.heldout import collect_heldout_states
from torchrl_devdagger.modules import GPPolicy

F64 = torch.float64
CENTERS = torch.tensor([[-0.6, -0.4], [0.6, -0.4], [0.0, 0.6]])


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield


def region(x: torch.Tensor) -> torch.Tensor:
    """The 3-class label of 2-d points: the index of the nearest of three centres (int64 ``[*batch]``)."""
    return torch.cdist(x.reshape(-1, 2).float(), CENTERS).argmin(-1).reshape(x.shape[:-1])


def one_hot(x: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.one_hot(region(x), 3).to(torch.float32)


def points(n: int, seed: int) -> torch.Tensor:
    return torch.rand(n, 2, generator=torch.Generator().manual_seed(seed)) * 2 - 1


def target_2d(x: torch.Tensor) -> torch.Tensor:
    """A smooth 2-d continuous command of 2-d inputs."""
    return torch.stack([torch.sin(2 * x[:, 0]) + 0.5 * x[:, 1], x[:, 0] * x[:, 1] - 0.3 * x[:, 1]], -1)


def assert_picks_every_class(action: torch.Tensor, truth: torch.Tensor, accuracy: float, recall: float) -> None:
    assert action.dtype == torch.int64 and action.shape == truth.shape
    assert float((action == truth).float().mean()) > accuracy
    for k in range(3):  # each action picked where it should be
        assert float((action[truth == k] == k).float().mean()) > recall, k


# ====================================================================== validation
def test_mappings_listed_and_argmax_needs_two_outputs():
    assert ACTION_MAPPINGS == ("identity", "discrete", "argmax")
    assert "argmax" in GPConfig.__doc__ and GPConfig(action_mapping="argmax").action_mapping == "argmax"
    for build in (
        lambda: GPPolicy(2, 1, action_mapping="argmax"),
        lambda: MLPLearner(2, 1, action_mapping="argmax"),
        lambda: EnsembleLearner(2, 1, action_mapping="argmax"),
        lambda: ActionFromLoc("argmax", action_dim=1),
    ):
        with pytest.raises(ValueError, match=r"\(action_mapping\)='argmax' with action_dim=1 is not allowed.*Set action_dim=K"):
            build()
    for build in (
        lambda: GPPolicy(2, 3, action_mapping="discrete"),
        lambda: MLPLearner(2, 3, action_mapping="discrete"),
        lambda: EnsembleLearner(2, 3, action_mapping="discrete"),
        lambda: ActionFromLoc("discrete", action_dim=3),
    ):
        with pytest.raises(ValueError, match=r"\(action_mapping\)='discrete' with action_dim=3 is not allowed.*'argmax'"):
            build()
    with pytest.raises(ValueError, match=r"GPPolicy\(action_mapping\)='softmax'"):
        GPPolicy(3, 3, action_mapping="softmax")
    assert check_action_mapping("X", "identity", 4) == "identity"
    # the mirror image of a one-hot label is no label
    with pytest.raises(ValueError, match="mirror=True.*argmax"):
        GPLearner(GPPolicy(2, 3, action_mapping="argmax"), mirror=True)
    with pytest.raises(ValueError, match="mirror=True.*argmax"):
        EnsembleLearner(2, 3, action_mapping="argmax", mirror=True)
    with pytest.raises(ValueError, match=r"labels of shape \(10, 1\).*\[10, 3\]"):
        MLPLearner(2, 3, action_mapping="argmax", epochs=1).refit(torch.zeros(10, 2), torch.zeros(10, 1))


def test_action_from_loc_shapes():
    loc = torch.tensor([[0.1, 0.7, -0.2], [0.9, 0.0, 0.3]])
    out = ActionFromLoc("argmax")(TensorDict(loc=loc, batch_size=[2]))
    assert out["action"].dtype == torch.int64 and out["action"].tolist() == [1, 0]
    single = ActionFromLoc("argmax", action_dim=3)(TensorDict(loc=loc[0], batch_size=[]))
    assert single["action"].shape == () and int(single["action"]) == 1
    disc = ActionFromLoc("discrete")(TensorDict(loc=torch.tensor([[0.2], [-0.1]]), batch_size=[2]))
    assert disc["action"].tolist() == [1, 0]
    ident = ActionFromLoc("identity", action_dim=2)(TensorDict(loc=loc[:, :2], batch_size=[2]))
    assert torch.equal(ident["action"], loc[:, :2])


# ====================================================================== K-way discrete
def _argmax_gp(n: int = 150, **options) -> GPPolicy:
    X = points(n, seed=1)
    gp = GPPolicy(2, 3, action_mapping="argmax", **options)
    gp.set_data(X, one_hot(X))
    assert gp.fit().success
    return gp


def test_gp_argmax_picks_every_action():
    gp = _argmax_gp()
    X = points(400, seed=2)
    td = gp(TensorDict(observation=X, batch_size=[400]))
    for key in ("loc", "scale", "latent_scale", "prior_std", "latent_prior_std"):
        assert td[key].shape == (400, 3), key
    assert torch.equal(td["action"], td["loc"].argmax(-1))
    assert_picks_every_class(td["action"], region(X), accuracy=0.9, recall=0.8)
    # batch dims [2, 5] and one unbatched observation
    td2 = gp(TensorDict(observation=X[:10].reshape(2, 5, 2), batch_size=[2, 5]))
    assert td2["action"].shape == (2, 5) and torch.equal(td2["action"].reshape(10), td["action"][:10])
    td1 = gp(TensorDict(observation=X[0], batch_size=[]))
    assert td1["action"].shape == () and td1["action"].dtype == torch.int64 and td1["loc"].shape == (3,)


def test_gp_argmax_save_load_round_trip(tmp_path):
    gp = _argmax_gp(n=60)
    gp.save(tmp_path / "gp.pt")
    loaded = GPPolicy.load(tmp_path / "gp.pt")
    assert loaded.action_mapping == "argmax" and loaded.action_dim == 3 and loaded.config() == gp.config()
    X = points(50, seed=3)
    a, b = gp(TensorDict(observation=X, batch_size=[50])), loaded(TensorDict(observation=X, batch_size=[50]))
    assert torch.equal(a["action"], b["action"])
    torch.testing.assert_close(a["loc"], b["loc"])
    torch.testing.assert_close(a["scale"], b["scale"])


def test_mlp_argmax_picks_every_action():
    X = points(300, seed=1)
    learner = MLPLearner(2, 3, action_mapping="argmax", epochs=300, lr=1e-2)
    info = learner.refit(X, one_hot(X))
    assert info["fit_ok"] == 1.0
    Xt = points(400, seed=2)
    td = learner.policy(TensorDict(observation=Xt, batch_size=[400]))
    assert td["loc"].shape == (400, 3)
    assert_picks_every_class(td["action"], region(Xt), accuracy=0.85, recall=0.75)


def test_ensemble_argmax_picks_every_action_and_spreads_over_outputs():
    X = points(300, seed=1)
    learner = EnsembleLearner(2, 3, action_mapping="argmax", members=4, epochs=250, lr=1e-2, seed=1)
    learner.refit(X, one_hot(X))
    Xt = points(400, seed=2)
    td = learner.policy(TensorDict(observation=Xt, batch_size=[400]))
    assert td["loc"].shape == td["scale"].shape == td["latent_scale"].shape == (400, 3)
    assert_picks_every_class(td["action"], region(Xt), accuracy=0.85, recall=0.75)
    # the spread is per output: far from the data (the inputs live in [-1, 1]^2) it is larger
    far = learner.policy(TensorDict(observation=torch.full((20, 2), 6.0), batch_size=[20]))
    assert float(far["scale"].amax(-1).median()) > 2 * float(td["scale"].amax(-1).median())


# ====================================================================== continuous m > 1
def test_gp_identity_fits_a_2d_target():
    X = points(120, seed=1)
    gp = GPPolicy(2, 2)  # identity
    gp.set_data(X, target_2d(X))
    assert gp.fit().success
    Xt = points(200, seed=2)
    td = gp(TensorDict(observation=Xt, batch_size=[200]))
    assert td["action"].shape == (200, 2) and td["action"].is_floating_point()
    assert torch.equal(td["action"], td["loc"])
    assert float((td["loc"] - target_2d(Xt)).abs().max()) < 0.05
    assert td["scale"].shape == td["prior_std"].shape == (200, 2)


@pytest.mark.parametrize("kind", ["mlp", "ensemble"])
def test_nn_identity_fits_a_2d_target(kind):
    X = points(300, seed=1)
    if kind == "mlp":
        learner = MLPLearner(2, 2, action_mapping="identity", epochs=400, lr=1e-2)
    else:
        learner = EnsembleLearner(2, 2, action_mapping="identity", members=3, epochs=400, lr=1e-2, seed=2)
    learner.refit(X, target_2d(X))
    Xt = points(200, seed=2)
    td = learner.policy(TensorDict(observation=Xt, batch_size=[200]))
    assert td["action"].shape == (200, 2) and td["action"].is_floating_point()
    rmse = float((td["action"] - target_2d(Xt)).pow(2).mean().sqrt())
    baseline = float((target_2d(Xt) - target_2d(X).mean(0)).pow(2).mean().sqrt())
    assert rmse < 0.1 * baseline, (rmse, baseline)
    one = learner.policy(TensorDict(observation=Xt[0], batch_size=[]))
    assert one["action"].shape == (2,)  # the env's action shape, [m]


# ====================================================================== gates on several outputs
def test_uncertainty_gate_queries_when_one_output_is_uncertain():
    gate = UncertaintyGate(alpha=0.7)
    prior = torch.tensor([1.0, 0.2, 1.0]).expand(4, 3)  # thresholds 0.7, 0.14, 0.7
    scale = torch.tensor([
        [0.1, 0.1, 0.1],   # all certain
        [0.1, 0.15, 0.1],  # only output 1, over ITS threshold (0.15 > 0.14), though below the others'
        [0.1, 0.1, 0.8],   # only output 2
        [0.6, 0.13, 0.6],  # each below its own threshold (0.6 would be over output 1's)
    ])
    decision = gate.decide(TensorDict(scale=scale, prior_std=prior, batch_size=[4]))
    assert decision.query.tolist() == [False, True, True, False]
    assert torch.equal(decision.execute_expert, decision.query)
    # reported per env: the largest of the outputs' thresholds
    torch.testing.assert_close(decision.threshold, torch.full((4,), 0.7))
    torch.testing.assert_close(gate.ratio(TensorDict(scale=scale, prior_std=prior, batch_size=[4])).float(),
                               torch.tensor([0.1 / 0.14, 0.15 / 0.14, 0.8 / 0.7, 0.13 / 0.14]))
    # batch dims [2, 2] and an unbatched step
    batched = gate.decide(TensorDict(scale=scale.reshape(2, 2, 3), prior_std=prior.reshape(2, 2, 3), batch_size=[2, 2]))
    assert batched.query.tolist() == [[False, True], [True, False]] and batched.threshold.shape == (2, 2)
    single = gate.decide(TensorDict(scale=scale[1], prior_std=prior[1], batch_size=[]))
    assert single.query.shape == () and bool(single.query)
    # the latent std against the latent prior, per output too
    latent = UncertaintyGate(alpha=0.5, std="latent")
    td = TensorDict(latent_scale=torch.tensor([[0.05, 0.3, 0.05]]), latent_prior_std=torch.tensor([[0.2, 0.5, 1.0]]), batch_size=[1])
    assert latent.decide(td).query.tolist() == [True]  # 0.3 > 0.25
    # a std without its output dim is refused (its any(-1) would reduce over the envs)
    with pytest.raises(ValueError, match=r"\[\*batch, m\]"):
        gate.decide(TensorDict(scale=torch.ones(4), prior_std=torch.ones(4), batch_size=[4]))


def test_uncertainty_gate_on_a_three_output_gp():
    gp = _argmax_gp(n=80)
    gate = UncertaintyGate(alpha=0.7)
    near = gp(TensorDict(observation=points(30, seed=5) * 0.8, batch_size=[30]))
    far = gp(TensorDict(observation=torch.full((5, 2), 8.0), batch_size=[5]))
    assert float(gate.decide(near).query.float().mean()) < 0.2
    assert gate.decide(far).query.all()
    decision = gate.decide(far)
    torch.testing.assert_close(decision.threshold, (0.7 * gp.prior_std.float().max()).expand(5))
    # only one output made uncertain: still queries
    td = near[:1].clone()
    td["scale"][0, 2] = td["prior_std"][0, 2]
    assert bool(gate.decide(td).query[0])


def test_fleet_gate_ranks_by_the_per_output_ratio():
    gate = FleetGate(UncertaintyGate(alpha=0.7), budget=1)
    prior = torch.tensor([[1.0, 0.2, 1.0], [1.0, 0.2, 1.0]])
    # env 0: output 1 at 3.6x its threshold; env 1: output 0 at 1.14x (the larger std, 0.8)
    td = TensorDict(scale=torch.tensor([[0.1, 0.5, 0.1], [0.8, 0.1, 0.1]]), prior_std=prior, batch_size=[2])
    decision = gate.decide(td)
    assert decision.query.tolist() == [True, False] and decision.denied.tolist() == [False, True]
    # one output: the ranking of before (std / threshold)
    td1 = TensorDict(scale=torch.tensor([[0.6], [0.9], [0.8], [0.2]]), prior_std=torch.tensor([[1.0], [1.0], [0.5], [1.0]]), batch_size=[4])
    assert FleetGate(UncertaintyGate(alpha=0.5), budget=1).decide(td1).query.tolist() == [False, False, True, False]


def test_quantile_random_and_ensemble_spread_gates_with_three_outputs():
    X = points(200, seed=1)
    learner = EnsembleLearner(2, 3, action_mapping="argmax", members=4, epochs=150, lr=1e-2, seed=3)
    learner.refit(X, one_hot(X))
    gate = QuantileGate(rate=0.25, window=50, min_history=10)
    rates = []
    for step in range(30):
        obs = points(8, seed=100 + step) * 1.5
        td = learner.policy(TensorDict(observation=obs, batch_size=[8]))
        decision = gate.decide(td)
        assert decision.query.shape == (8,) and decision.threshold.shape == (8,)
        if step >= 10:
            rates.append(float(decision.query.float().mean()))
            # an env's value is its largest std over the outputs
            torch.testing.assert_close(decision.query, td["scale"].amax(-1).double() >= decision.threshold.double())
    assert 0.1 < sum(rates) / len(rates) < 0.45
    # one output far over the others' quantile queries
    td = learner.policy(TensorDict(observation=points(8, seed=999), batch_size=[8]))
    td["scale"][3, 1] = 100.0
    assert bool(gate.decide(td).query[3])
    random = RandomGate(rate=0.5, seed=0).decide(td)
    assert random.query.shape == (8,) and torch.equal(random.query, random.execute_expert)


# ====================================================================== through the query transform
class ThreeWayEnv(EnvBase):
    """A tiny env with 3 actions: i.i.d. 2-d states in [-1, 1]^2, reward 1 for the state's region's action."""

    def __init__(self, seed: int = 0, max_steps: int = 40):
        super().__init__(batch_size=[])
        self.max_steps = max_steps
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)),
                                          step_count=Unbounded(shape=(1,), dtype=torch.int64))
        self.action_spec = Categorical(3)
        self.reward_spec = Unbounded(shape=(1,))
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _draw(self) -> torch.Tensor:
        return torch.rand(2, generator=self.rng) * 2 - 1

    def _reset(self, tensordict):
        return TensorDict(observation=self._draw(), step_count=torch.zeros(1, dtype=torch.int64),
                          done=torch.zeros(1, dtype=torch.bool), terminated=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        action = tensordict["action"]
        reward = (action == region(tensordict["observation"])).float().reshape(1)
        count = tensordict["step_count"] + 1
        done = count >= self.max_steps
        return TensorDict(observation=self._draw(), step_count=count, reward=reward, done=done,
                          terminated=torch.zeros(1, dtype=torch.bool), truncated=done)


def three_way_expert() -> TensorDictModule:
    """Writes the one-hot label ``"expert_action"`` (float ``[3]``) and the categorical ``"action"``."""
    return TensorDictModule(lambda obs: (one_hot(obs), region(obs)), in_keys=["observation"],
                            out_keys=["expert_action", "action"])


def test_gp_learner_through_the_query_transform_on_a_three_action_env():
    # a short initial lengthscale: before its first fit a few labels do not make the GP sure of the whole square
    gp = GPPolicy(2, 3, action_mapping="argmax", capacity=200, initial_lengthscale=0.3)
    learner = GPLearner(gp)  # conditioned online on each label, refitted between rollouts
    env = TransformedEnv(ThreeWayEnv(seed=0, max_steps=40), ExpertQueryTransform(
        three_way_expert(), UncertaintyGate(alpha=0.7), label_shape=(3,),
        on_label=lambda states, labels: learner.condition(states["observation"], labels),
    ))
    rates, rewards, inputs, labels = [], [], [], []
    for _ in range(3):
        data = env.rollout(40, learner.policy)
        queried = data["next", "expert_queried"].squeeze(-1)
        assert data["next", "expert_action"].shape == (40, 3)
        assert data["next", "novice_action"].dtype == torch.int64 and data["next", "novice_action"].shape == (40,)
        assert set(data["next", "executed_action"].unique().tolist()) <= {0, 1, 2}
        assert torch.equal(data["next", "expert_action"][queried].argmax(-1), region(data["observation"][queried]))
        inputs.append(data["observation"][queried])
        labels.append(data["next", "expert_action"][queried])
        rates.append(float(queried.float().mean()))
        rewards.append(float(data["next", "reward"].mean()))
        learner.refit(torch.cat(inputs), torch.cat(labels))
    assert rates[0] > 0.2 and rates[-1] < rates[0] and sum(rates) / 3 < 0.4, rates  # fewer queries as it learns
    assert sum(rewards) / 3 > 0.8, rewards  # the right action, the expert's where the novice is unsure
    assert gp.n_data == sum(x.shape[0] for x in inputs)
    Xt = points(300, seed=7)
    action = gp(TensorDict(observation=Xt, batch_size=[300]))["action"]
    assert_picks_every_class(action, region(Xt), accuracy=0.8, recall=0.6)
    # held-out states with the novice acting: the K-way action goes to the env as it is
    heldout = collect_heldout_states(lambda seed: ThreeWayEnv(seed, max_steps=10), [11, 12], 10,
                                     expert=three_way_expert(), behaviour=learner.policy, behaviour_random_prob=0.0)
    assert heldout["expert_action"].shape == (20, 3) and heldout["action"].dtype == torch.int64
    torch.testing.assert_close(heldout["action"], gp(heldout.select("observation"))["action"])
