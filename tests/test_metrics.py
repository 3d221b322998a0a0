"""Task metrics: returns, success criteria, the normalized score, training returns and the query timeline, the run figures."""
from __future__ import annotations

import math
import pickle
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_devdagger.dagger.stats import TrainResult, empty_timeline, time_ordered
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.evaluation import (
    EvalStats,
    ReturnAtLeast,
    evaluate_policy,
    get_success,
    normalized_score,
    plot_learning_curve,
    plot_query_timeline,
    success_reached_goal,
    success_return_at_least,
    success_survived,
    summarize,
)
from torchrl_devdagger.evaluation.curve import LearningCurve

REPO_DATA = __import__("pathlib").Path(__file__).parent / "data"


# ---------------------------------------------------------------- a hand-built env with known rewards
class GoalEnv(EnvBase):
    """Reaches its goal (terminated) after ``3 + seed`` steps; step ``t`` (1-based) pays ``reward(t)``."""

    def __init__(self, seed: int, reward=lambda t: -1.0):
        super().__init__(batch_size=torch.Size([]))
        self.goal_at = 3 + int(seed)
        self.reward_fn = reward
        self.observation_spec = Composite(observation=Unbounded(shape=(1,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _reset(self, tensordict=None):
        self.t = 0
        return TensorDict({"observation": torch.zeros(1), "done": torch.zeros(1, dtype=torch.bool),
                           "terminated": torch.zeros(1, dtype=torch.bool)}, [])

    def _step(self, tensordict):
        self.t += 1
        terminated = torch.tensor([self.t >= self.goal_at])
        return TensorDict({"observation": torch.full((1,), float(self.t)), "reward": torch.tensor([self.reward_fn(self.t)]),
                           "done": terminated.clone(), "terminated": terminated}, [])

    def _set_seed(self, seed):
        return seed


def constant_policy(td):
    td.set("action", torch.zeros(1))
    return td


def test_returns_of_an_env_with_known_rewards():
    # MountainCar-like: -1 a step until the goal; seed 0..3 reach it after 3..6 steps, the cap (5) cuts seeds 3
    stats = evaluate_policy(constant_policy, lambda seed: GoalEnv(seed), seeds=[0, 1, 2, 3], max_steps=5, success=success_reached_goal)
    assert stats.episode_lengths == [3, 4, 5, 5]
    assert stats.returns == [-3.0, -4.0, -5.0, -5.0]
    assert stats.mean_return == pytest.approx(-4.25) and stats.mean_return < 0
    sd = math.sqrt(sum((x + 4.25) ** 2 for x in stats.returns) / 3)
    assert stats.return_ci95 == pytest.approx(1.96 * sd / 2)
    assert stats.successes == [True, True, True, False]  # seed 3 ran into the cap, not the goal
    assert stats.success_rate == pytest.approx(0.75)
    # rewards that vary with the step: t pays t, so an episode of n steps returns n (n + 1) / 2
    stats = evaluate_policy(None, lambda seed: GoalEnv(seed, reward=float), seeds=[0, 2], max_steps=50)
    assert stats.returns == [6.0, 15.0] and stats.successes is None and stats.success_rate is None
    d = stats.to_dict()
    assert "success_rate" not in d and d["returns"] == [6.0, 15.0] and d["mean_return"] == 10.5


def test_cartpole_return_is_the_balanced_duration():
    make = lambda seed: make_cartpole_env(max_steps=40, seed=seed)  # noqa: E731
    stats = evaluate_policy(None, make, seeds=[0, 1, 2, 3], max_steps=40, success=success_survived)
    assert stats.returns == [float(n) for n in stats.episode_lengths]
    assert stats.mean_return == stats.mean_balanced_duration and stats.return_ci95 == pytest.approx(stats.ci95)
    assert stats.successes == [n == 40 for n in stats.episode_lengths]
    assert min(stats.episode_lengths) < 40  # a random policy drops the pole: the check above has both cases


def test_eval_stats_dict_round_trip_and_old_dicts():
    stats = summarize([3, 5], returns=[-3.0, -5.0], successes=[True, False])
    d = stats.to_dict()
    assert {"mean_balanced_duration", "ci95", "episode_lengths", "returns", "mean_return", "return_ci95", "successes",
            "success_rate"} == set(d)
    assert EvalStats.from_dict(d) == stats
    old = EvalStats.from_dict({"mean_balanced_duration": 4.0, "ci95": 1.96, "episode_lengths": [3, 5]})
    assert old.mean_balanced_duration == 4.0 and math.isnan(old.mean_return) and old.success_rate is None
    assert summarize([7]).ci95 == 0.0
    with pytest.raises(ValueError, match="returns"):
        summarize([1, 2], returns=[1.0])


# ---------------------------------------------------------------- success criteria on hand-made episodes
def episode(rewards, terminated=None, truncated=None, done=None):
    n = len(rewards)
    nxt = {"reward": torch.tensor(rewards, dtype=torch.float32).reshape(n, 1)}
    for key, last in (("terminated", terminated), ("truncated", truncated), ("done", done)):
        if last is not None:
            flags = torch.zeros(n, 1, dtype=torch.bool)
            flags[-1] = last
            nxt[key] = flags
    return TensorDict({"next": TensorDict(nxt, [n])}, [n])


def test_success_criteria_on_hand_made_episodes():
    goal = episode([-1.0] * 4, terminated=True, truncated=False, done=True)
    timeout = episode([-1.0] * 4, terminated=False, truncated=True, done=True)
    capped = episode([-1.0] * 4, terminated=False, truncated=False, done=False)
    assert [success_reached_goal(e) for e in (goal, timeout, capped)] == [True, False, False]
    assert [success_survived(e) for e in (goal, timeout, capped)] == [False, True, True]
    assert success_reached_goal(episode([0.0, 1.0], done=True))  # no terminated entry: done without truncation
    assert not success_reached_goal(episode([0.0, 1.0], done=True, truncated=True))
    # a flag earlier in the episode is not its end
    early = episode([0.0, 0.0, 0.0], terminated=False)
    early["next", "terminated"][0] = True
    assert not success_reached_goal(early)

    landed, crashed = episode([100.0, 150.0], terminated=True), episode([100.0, -150.0], terminated=True)
    criterion = success_return_at_least(200.0)
    assert criterion(landed) and not criterion(crashed)
    assert criterion(episode([200.0], terminated=True))  # at least: the threshold itself counts
    clone = pickle.loads(pickle.dumps(criterion))
    assert clone == criterion and clone(landed) and not clone(crashed)
    assert get_success("return_at_least", threshold=200) == ReturnAtLeast(200.0)
    assert get_success("reached_goal") is success_reached_goal and get_success(None) is None
    with pytest.raises(ValueError, match="not a criterion"):
        get_success("landed")
    with pytest.raises(ValueError, match="takes no options"):
        get_success("survived", threshold=1.0)
    with pytest.raises(ValueError):
        ReturnAtLeast(math.nan)


def test_normalized_score():
    expert, random = summarize([100, 100], returns=[100.0, 100.0]), summarize([20, 22], returns=[20.0, 22.0])
    assert normalized_score(expert, expert, random) == 1.0
    assert normalized_score(random, expert, random) == 0.0
    assert normalized_score(60.5, expert.to_dict(), random.to_dict()) == pytest.approx(0.5)
    assert normalized_score(-128.0, -110.0, -200.0) == pytest.approx(0.8)  # negative returns (MountainCar-like)
    assert normalized_score(-250.0, -110.0, -200.0) < 0  # worse than random
    assert math.isnan(normalized_score(5.0, 3.0, 3.0))  # expert == random: no scale
    assert math.isnan(normalized_score(math.nan, 3.0, 1.0))
    assert math.isnan(normalized_score(summarize([3]), 3.0, 1.0))  # stats without returns
    with pytest.raises(TypeError):
        normalized_score("a lot", 1.0, 0.0)


# ---------------------------------------------------------------- training returns and the query timeline
def make_batch(rewards, done, step_count, *, queried=None, threshold=None, scale=None):
    """A time-ordered batch ``[T * N]`` as ``time_ordered`` gives it, from ``[T, N]`` tensors (``scale``: ``[T, N, m]``)."""
    T, N = rewards.shape
    q = torch.zeros(T, N, dtype=torch.bool) if queried is None else queried
    th = torch.full((T, N), math.nan) if threshold is None else threshold
    flat = lambda x: x.reshape(T * N, *x.shape[2:])  # noqa: E731
    col = lambda x: flat(x).reshape(T * N, 1)  # noqa: E731
    data = TensorDict({
        "step_count": col(step_count),
        "next": TensorDict({
            "reward": col(rewards.float()), "done": col(done), "step_count": col(step_count + 1),
            "expert_queried": col(q), "expert_executed": col(q), "expert_forced": col(torch.zeros_like(q)),
            "query_threshold": col(th.float()),
        }, [T * N]),
    }, [T * N])
    if scale is not None:
        data.set("scale", flat(scale))
    return data


def episodes_of(T, N, generator, running_at=()):
    """Random rewards and episode ends over ``T`` steps of ``N`` envs, with their step counts (no end at ``running_at``)."""
    rewards = torch.randint(-8, 9, (T, N), generator=generator).double() / 4  # exact in float32
    done = torch.rand(T, N, generator=generator) < 0.15
    done[list(running_at)] = False
    step_count = torch.zeros(T, N, dtype=torch.long)
    for t in range(1, T):
        step_count[t] = torch.where(done[t - 1], 0, step_count[t - 1] + 1)
    return rewards, done, step_count


def reference_returns(rewards, done):
    """Walks the whole run step by step, env by env within a step: the returns in the order the episodes ended."""
    T, N = rewards.shape
    running, out = [0.0] * N, []
    for t in range(T):
        for i in range(N):
            running[i] += float(rewards[t, i])
            if done[t, i]:
                out.append(running[i])
                running[i] = 0.0
    return out, running


def record_all(result, batches):
    previous = None
    for data in batches:
        previous, _, _ = result.record(data, TensorDict({}, [0]), previous)
    return result


@pytest.mark.parametrize("num_envs", [1, 3])
def test_train_result_episode_returns_across_batches_and_a_checkpoint(num_envs):
    g = torch.Generator().manual_seed(0)
    T = 60
    rewards, done, step_count = episodes_of(T, num_envs, g, running_at=[19, 20])
    cuts = [0, 7, 20, 21, 45, 60]  # batches of 7, 13, 1, 24 and 15 steps: episodes run across them
    batches = [make_batch(rewards[a:b], done[a:b], step_count[a:b]) for a, b in zip(cuts, cuts[1:])]
    expected, running = reference_returns(rewards, done)
    assert len(expected) >= 5 * num_envs

    whole = record_all(TrainResult(num_envs=num_envs), batches)
    assert whole.episode_returns == pytest.approx(expected, abs=1e-9)
    assert len(whole.episode_returns) == len(whole.episode_lengths)
    assert whole.partial_returns == pytest.approx(running, abs=1e-9)

    # killed after the third batch, mid-episode: the checkpoint's dict (through torch's weights-only loader) resumes
    first = record_all(TrainResult(num_envs=num_envs), batches[:3])
    assert bool((step_count[21] >= 2).all()) and first.partial_returns == pytest.approx(
        [float(rewards[21 - int(step_count[21, i]):21, i].sum()) for i in range(num_envs)])  # mid-episode in every env
    buffer = __import__("io").BytesIO()
    torch.save(first.to_dict(), buffer)
    buffer.seek(0)
    resumed = TrainResult.from_dict(torch.load(buffer, weights_only=True))
    record_all(first, batches[3:])  # the original goes on: the checkpoint's dict is its own copy
    record_all(resumed, batches[3:])
    assert resumed.episode_returns == pytest.approx(expected, abs=1e-9)
    assert first.episode_returns == pytest.approx(expected, abs=1e-9)
    assert resumed.query_timeline["frames"] == whole.query_timeline["frames"]


def test_train_result_through_time_ordered_fleet_layout():
    # a fleet batch [N, T] as the collector gives it: time_ordered interleaves the envs, returns follow
    rewards = torch.tensor([[1.0, 2.0, 3.0], [10.0, 20.0, 30.0]])  # [N=2, T=3]
    done = torch.tensor([[False, True, False], [True, False, True]])
    step_count = torch.tensor([[4, 5, 0], [0, 0, 1]])
    fleet = make_batch(rewards.T.contiguous(), done.T.contiguous(), step_count.T.contiguous())  # [T * N], time-ordered
    by_env = fleet.reshape(3, 2).permute(1, 0)  # back to [N, T]
    data = time_ordered(by_env.exclude("collection_step"), 2, start=0)
    result = TrainResult(num_envs=2, partial_returns=[100.0, 7.0])
    result.record(data, TensorDict({}, [0]), None)
    # env 1 starts fresh (step 0), so its 7 is dropped; env 0 carries 100 into its episode ending at t=1
    assert result.episode_returns == [10.0, 103.0, 20.0 + 30.0]
    assert result.partial_returns == [3.0, 0.0]


def test_old_train_result_dicts_load():
    state = torch.load(REPO_DATA / "v1" / "run" / "checkpoint" / "checkpoint.pt", weights_only=True)["result"]
    assert "episode_returns" not in state
    result = TrainResult.from_dict(state)
    assert result.episode_returns == [] and result.frames == 120
    assert len(result.partial_returns) == 1 and math.isnan(result.partial_returns[0])  # the episode in progress: unknown
    assert result.query_timeline["frames"] == [] and result.query_timeline["batches_per_point"] == 1
    # the episode in progress ends with a nan return; the next one, begun after the checkpoint, is exact
    rewards = torch.ones(6, 1)
    done = torch.tensor([[False], [True], [False], [False], [False], [True]])
    step_count = torch.tensor([[50], [51], [0], [1], [2], [3]])
    result.record(make_batch(rewards, done, step_count), TensorDict({}, [0]), None)
    assert math.isnan(result.episode_returns[0]) and result.episode_returns[1:] == [4.0]
    # a fresh old dict (no frames yet) starts at zero
    fresh = TrainResult.from_dict({k: v for k, v in TrainResult().to_dict().items() if k not in ("episode_returns", "partial_returns", "query_timeline")})
    assert fresh.partial_returns == []


def test_query_timeline_summaries_and_bounded_memory():
    g = torch.Generator().manual_seed(1)
    result = TrainResult(num_envs=2, query_timeline=empty_timeline(max_points=8))
    total = 0
    for b in range(100):
        T = 5
        rewards, done, step_count = episodes_of(T, 2, g)
        queried = torch.rand(T, 2, generator=g) < 0.3
        total += int(queried.sum())
        threshold = torch.full((T, 2), 0.1 * (b + 1)) if b < 90 else None  # the last batches: a gate without one
        scale = torch.rand(T, 2, 3, generator=g) + 0.5 if b % 10 else None  # every tenth batch: no score
        result.record(make_batch(rewards, done, step_count, queried=queried, threshold=threshold, scale=scale),
                      TensorDict({}, [0]), None)
        if b == 0:
            first = dict(result.query_timeline)
            assert first["score_rows"] == [0] and math.isnan(first["score_mean"][0])
            assert first["threshold"] == [pytest.approx(0.1)] and first["start_frames"] == 0
    timeline = result.query_timeline
    n = len(timeline["frames"])
    assert 4 <= n <= 8 and timeline["batches_per_point"] == 16
    assert all(len(timeline[k]) == n for k in ("batches", "labels", "expert_labels", "score_rows", "score_mean", "threshold"))
    assert sum(timeline["batches"]) == 100 and sum(timeline["labels"]) == total == result.expert_labels
    assert timeline["expert_labels"][-1] == total and timeline["frames"][-1] == result.frames == 1000
    assert sum(timeline["score_rows"]) == 90 * 10  # 90 batches with a score, 10 rows each
    assert all(0.5 <= lo <= m <= hi <= 1.5 for lo, m, hi in zip(timeline["score_min"], timeline["score_mean"], timeline["score_max"]))
    # the point of batches 80-95 ends with the last threshold (batch 89's), the last one (96-99) had none
    assert math.isnan(timeline["threshold"][-1]) and timeline["threshold"][-2] == pytest.approx(9.0)
    assert timeline["frames"] == sorted(timeline["frames"])


def test_scale_score_is_the_max_over_action_dims():
    scale = torch.tensor([[[0.1, 0.4]], [[0.3, 0.2]]])  # [T=2, N=1, m=2]
    result = TrainResult()
    result.record(make_batch(torch.zeros(2, 1), torch.zeros(2, 1, dtype=torch.bool), torch.arange(2).reshape(2, 1),
                             scale=scale), TensorDict({}, [0]), None)
    t = result.query_timeline
    assert t["score_max"] == [pytest.approx(0.4)] and t["score_min"] == [pytest.approx(0.3)]
    assert t["score_mean"] == [pytest.approx(0.35)] and math.isnan(t["threshold"][0])


# ---------------------------------------------------------------- the learning curve's points
def test_learning_curve_records_return_and_success():
    make = lambda seed: make_cartpole_env(max_steps=30, seed=seed)  # noqa: E731
    trainer = SimpleNamespace(result=TrainResult(frames=60, expert_labels=7), learner=SimpleNamespace(policy=None))
    LearningCurve(make, seeds=[0, 1, 2], max_steps=30, at_frames=[30, 60], success=success_survived)(trainer)
    points = trainer.result.curve
    assert [p["frames_due"] for p in points] == [30, 60] and points[0]["expert_labels"] == 7
    for p in points:
        assert p["mean_return"] == p["mean_balanced_duration"] and p["return_ci95"] == pytest.approx(p["ci95"])
        assert 0.0 <= p["success_rate"] <= 1.0
    plain = SimpleNamespace(result=TrainResult(frames=30), learner=SimpleNamespace(policy=None))
    LearningCurve(make, seeds=[0], max_steps=30, at_frames=[30])(plain)
    assert "success_rate" not in plain.result.curve[0] and "mean_return" in plain.result.curve[0]


# ---------------------------------------------------------------- the run figures
def is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_learning_curve(tmp_path):
    pytest.importorskip("matplotlib")
    results = {
        "protocol": "paper", "seed": 0,
        "curve": [{"frames": 30 * i, "expert_labels": 5 * i, "mean_return": 10.0 * i, "return_ci95": 2.0,
                   "mean_balanced_duration": 10.0 * i, "ci95": 2.0} for i in range(1, 6)]
                 + [{"frames": 300, "expert_labels": 40, "mean_balanced_duration": 60.0, "ci95": 1.0}],  # a final point without returns
        "expert": {"mean_return": 100.0, "mean_balanced_duration": 100.0},
        "random": {"mean_return": 20.0},
    }
    assert is_png(plot_learning_curve(results, tmp_path / "curves.png"))
    assert is_png(plot_learning_curve(results, tmp_path / "duration.png", metric="mean_balanced_duration"))
    assert is_png(plot_learning_curve({"curve": [{"expert_labels": 3, "success_rate": 0.5}]}, tmp_path / "s.png", metric="success_rate"))
    # missing pieces: no curve, nan values, references without the metric
    assert is_png(plot_learning_curve({}, tmp_path / "empty.png"))
    nan = {"curve": [{"expert_labels": 1, "mean_return": math.nan}], "expert": {"mean_return": math.nan}, "random": None}
    assert is_png(plot_learning_curve(nan, tmp_path / "sub" / "nan.png"))


def test_plot_query_timeline(tmp_path):
    pytest.importorskip("matplotlib")
    g = torch.Generator().manual_seed(2)
    result = TrainResult()
    for b in range(34):  # a 1000-step run in batches of 30
        rewards, done, step_count = episodes_of(30, 1, g)
        result.record(make_batch(rewards, done, step_count, queried=torch.rand(30, 1, generator=g) < 0.2,
                                 threshold=torch.full((30, 1), 0.05), scale=torch.rand(30, 1, 1, generator=g) * 0.1),
                      TensorDict({}, [0]), None)
    assert is_png(plot_query_timeline(result.query_timeline, tmp_path / "queries.png", title="a run"))
    # missing pieces: no timeline, no points, nan thresholds and no score, zero scores (no log axis)
    assert is_png(plot_query_timeline(None, tmp_path / "none.png"))
    assert is_png(plot_query_timeline(empty_timeline(), tmp_path / "empty.png"))
    bare = TrainResult()
    bare.record(make_batch(torch.zeros(4, 1), torch.zeros(4, 1, dtype=torch.bool), torch.arange(4).reshape(4, 1)),
                TensorDict({}, [0]), None)
    assert is_png(plot_query_timeline(bare.query_timeline, tmp_path / "bare.png"))
    zero = {**empty_timeline(), "frames": [10, 20], "labels": [1, 0], "score_mean": [0.0, 0.1], "score_min": [0.0, 0.0],
            "score_max": [0.1, 0.2], "threshold": [math.nan, 0.1]}  # no expert_labels: the running sum of labels
    assert is_png(plot_query_timeline(zero, tmp_path / "zero.png"))
