"""Resume on any env: a custom EnvBase and a SerialEnv fleet are checkpointed and resumed from the next episode
start, with every label of the checkpoint kept and none collected twice, the run flagged as not bit-exact; a
single GymEnv keeps its exact resume (``test_kill_resume.py``, ``test_dagger.py``), and says so."""
from __future__ import annotations

import functools
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, GymEnv, SerialEnv, TransformedEnv

from builders import cartpole_gp, cartpole_trainer, make_trainer, query_env
from torchrl_devdagger.config import collection_batch
from torchrl_devdagger.dagger import (
    DAggerTrainer,
    EnvSnapshot,
    ExpertQueryTransform,
    GPLearner,
    LabelledReplayBuffer,
    QuantileGate,
    RunCheckpoint,
    WarmupGate,
    can_snapshot,
    find_transform,
    load_checkpoint,
    make_collector,
    save_checkpoint,
    worker_query_states,
)
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import PIDExpert

WARMUP = 6


class PoleEnv(EnvBase):
    """A tiny hand-written cart-pole: the linearized dynamics in torch, 2 actions (push left, right), a
    4-d state ``[x, x_dot, theta, theta_dot]``; an episode ends when the pole falls or after 60 steps. It writes
    no step count (the collector factory adds TorchRL's StepCounter)."""

    def __init__(self, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(observation=Unbounded(shape=(4,)))
        self.action_spec = Categorical(2, shape=())
        self.reward_spec = Unbounded(shape=(1,))
        self._set_seed(seed)

    def _set_seed(self, seed):
        self.rng = torch.Generator().manual_seed(int(seed or 0))

    def _reset(self, tensordict):
        self.s, self.t = (torch.rand(4, generator=self.rng) - 0.5) * 0.1, 0
        return TensorDict(observation=self.s.clone(), done=torch.zeros(1, dtype=torch.bool),
                          terminated=torch.zeros(1, dtype=torch.bool))

    def _step(self, tensordict):
        force = tensordict["action"].float().reshape(()) * 2 - 1
        x, v, th, om = self.s
        om = om + 0.02 * (15.8 * th - 14.6 * force)
        v = v + 0.02 * 9.8 * force
        self.s, self.t = torch.stack([x + 0.02 * v, v, th + 0.02 * om, om]), self.t + 1
        done = torch.tensor([bool(self.s[2].abs() > 0.21) or self.t >= 60])
        return TensorDict(observation=self.s.clone(), reward=torch.ones(1), done=done, terminated=done)


def _gate():
    """A warm-up, then the top 20 % of the novice's stds: labels throughout, a gate with state (its history)."""
    return WarmupGate(QuantileGate(0.2, std="predictive", window=50), WARMUP)


def _pole_trainer(run_dir, total, *, resume=False):
    torch.manual_seed(0)
    env = TransformedEnv(PoleEnv(seed=0), ExpertQueryTransform(PIDExpert(), _gate()))
    return make_trainer(env, GPLearner(cartpole_gp(capacity=600)), LabelledReplayBuffer(total), total_frames=total,
                        refit_every=30, run_dir=run_dir, resume=resume)


def _fleet_trainer(run_dir, total, *, resume=False):
    torch.manual_seed(0)
    env = TransformedEnv(SerialEnv(2, [functools.partial(make_cartpole_env, max_steps=40, seed=s) for s in (10, 11)]))
    env.append_transform(ExpertQueryTransform(PIDExpert(), _gate()))
    env.append_transform(EnvSnapshot())  # as the recipe does for any in-process env: it snapshots nothing here
    return make_trainer(env, GPLearner(cartpole_gp(capacity=600)), LabelledReplayBuffer(total), total_frames=total,
                        refit_every=30, run_dir=run_dir, resume=resume)


def _pole_worker_env(seed: int):
    """A worker's env (picklable: a module-level function under functools.partial)."""
    return TransformedEnv(PoleEnv(seed=seed), ExpertQueryTransform(PIDExpert(), _gate()))


def _worker_trainer(run_dir, total, *, resume=False, backend="multiprocessing"):
    """Two collector workers (spawned processes), each with its own PoleEnv, gate and expert."""
    torch.manual_seed(0)
    resumes = int(load_checkpoint(run_dir)[0]["resumes"]) + 1 if resume else 0  # new env seeds, as the recipe gives
    factories = [functools.partial(_pole_worker_env, seed=20 + w + 7919 * resumes) for w in range(2)]
    return make_trainer(factories, GPLearner(cartpole_gp(capacity=600)), LabelledReplayBuffer(total), total_frames=total,
                        refit_every=30, run_dir=run_dir, resume=resume, backend=backend)


def _gate_steps(trainer) -> list[int]:
    """The gate's step count on each worker (in-process: the transform's gate)."""
    if trainer.in_process:
        return [trainer.query.gate.step]
    return [state["gate"]["step"] for state in worker_query_states(trainer.collector)]


def _collect(trainer, stop_at=None, *, lose_last=False):
    """``train()``'s loop, stopped after ``stop_at`` env steps; ``lose_last``: the batch that reaches them is stored
    but never checkpointed (a kill just before its save). Returns the first batch."""
    first = None
    for data in trainer.collector:
        first = data.clone() if first is None else first
        trainer.store(data)
        fit = trainer.refit() if trainer.refit_due() else {}
        trainer.sync()
        stopping = stop_at is not None and trainer.frames >= stop_at
        if (fit or trainer.finished) and not (stopping and lose_last):
            trainer.save()
        if stopping:
            break
    trainer.collector.shutdown()
    return first


def _checkpoint_rows(checkpoint: RunCheckpoint, max_size: int) -> TensorDict:
    buffer = LabelledReplayBuffer(max_size)
    buffer.loads(checkpoint.path / "dataset")
    return buffer[:]


def _assert_rows_equal(a: TensorDict, b: TensorDict) -> None:
    assert len(a) == len(b)
    for key in ("collection_step", "observation", "label", "expert_executed"):
        assert torch.equal(a[key], b[key]), key


def _kill_and_resume(build, run_dir, total, kills, *, num_envs):
    """Runs ``build``'s trainer, killed after each of ``kills`` env steps (losing the batch in flight) and resumed
    from its checkpoint, to the end. Checks what every resume must keep; returns the last trainer."""
    trainer, checkpoint, saved, lost = build(run_dir, total), None, None, 0
    for n in range(len(kills) + 1):
        killed = n < len(kills)
        first = _collect(trainer, kills[n] if killed else None, lose_last=killed)
        if checkpoint is not None:  # a resumed trainer: it went on from the checkpoint, at new episodes
            first_step = first["step_count"].reshape(first.batch_size)[..., 0]  # time is the batch's last dim
            assert first_step.numel() == num_envs and (first_step == 0).all(), "the resumed run starts new episodes"
            rows = trainer.dataset[:]
            _assert_rows_equal(rows[: len(saved)], saved)  # every label of the checkpoint, in place
            new = rows["collection_step"][len(saved):]
            assert len(new) > 0 and (new >= checkpoint.frames).all()
        if not killed:
            assert lost > 0, "the kills should lose labels taken after their checkpoint"
            return trainer
        killed_rows = trainer.dataset[:]
        checkpoint = RunCheckpoint(run_dir)
        assert not checkpoint.exact and checkpoint.state.get("env") is None
        assert checkpoint.frames < trainer.frames, "the kill should lose the batch after the checkpoint"
        saved = _checkpoint_rows(checkpoint, total)
        _assert_rows_equal(saved, killed_rows[killed_rows["collection_step"] < checkpoint.frames])
        lost += len(killed_rows) - len(saved)  # labels taken after the checkpoint: lost with the kill

        with pytest.warns(UserWarning, match="from the next episode start, not bit-exactly"):
            trainer = build(run_dir, total, resume=True)
        assert trainer.resume_exact is False and trainer.resumes == n + 1
        assert trainer.frames == checkpoint.frames
        steps = _gate_steps(trainer)
        assert steps == [checkpoint.frames // num_envs] * len(steps), "every gate goes on where it was"
    raise AssertionError("unreachable")


def _assert_finished(trainer, total, num_envs):
    result = trainer.result
    assert result.frames == total and len(result.labels_per_batch) == total // collection_batch(total, 30, num_envs)
    rows = trainer.dataset[:]
    steps = rows["collection_step"]
    assert steps.unique().numel() == len(rows) and torch.equal(steps, steps.sort().values), "a label stored twice"
    assert int(steps.max()) < total and len(rows) == result.expert_labels == sum(result.labels_per_batch)
    assert result.forced_labels <= WARMUP * num_envs, "a resume warmed up again"
    state, _ = load_checkpoint(trainer.run_dir)
    assert state["result"]["frames"] == total
    assert state["resume_exact"] is False and state["exact"] is False and state["resumes"] == trainer.resumes


def test_a_custom_env_is_checkpointed_and_resumed_twice_from_new_episodes(tmp_path):
    trainer = _kill_and_resume(_pole_trainer, tmp_path, 300, [120, 180], num_envs=1)
    assert trainer.resumes == 2 and trainer.resume_exact is False
    assert isinstance(find_transform(trainer.env, EnvSnapshot), EnvSnapshot) and not can_snapshot(trainer.env)
    _assert_finished(trainer, 300, 1)
    assert len(trainer.result.episode_lengths) >= 2


def test_a_serial_env_of_two_cartpoles_is_checkpointed_and_resumed(tmp_path):
    trainer = _kill_and_resume(_fleet_trainer, tmp_path, 240, [120], num_envs=2)
    assert trainer.num_envs == 2 and trainer.resumes == 1
    _assert_finished(trainer, 240, 2)
    assert len(trainer.result.labels_per_env) == 2 and sum(trainer.result.labels_per_env) == trainer.result.expert_labels


def test_a_single_gym_env_resumes_exactly_and_says_so(tmp_path):
    partial = cartpole_trainer(tmp_path, frames=180)
    _collect(partial, 90)
    checkpoint = RunCheckpoint(tmp_path)
    assert checkpoint.exact and checkpoint.resume_exact and checkpoint.state["exact"] is True
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*not bit-exactly")
        resumed = cartpole_trainer(tmp_path, frames=180, resume=True)
    assert resumed.resume_exact is True and resumed.resumes == 1
    first = _collect(resumed)
    assert int(first["step_count"][0]) == 90, "an exact resume continues the episode"
    state, _ = load_checkpoint(tmp_path)
    assert state["resume_exact"] is True and state["resumes"] == 1


def _bare_gym_trainer(run_dir, total, *, resume=False):
    """A plain TorchRL GymEnv, without a step counter (the collector factory adds one before the query transform)."""
    torch.manual_seed(0)
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=True, max_episode_steps=50))
    env.set_seed(3)
    env.append_transform(ExpertQueryTransform(PIDExpert(), _gate()))
    return make_trainer(env, GPLearner(cartpole_gp(capacity=600)), LabelledReplayBuffer(total), total_frames=total,
                        refit_every=30, run_dir=run_dir, resume=resume)


def test_a_gym_env_given_its_step_counter_by_the_collector_still_resumes_exactly(tmp_path):
    reference = _bare_gym_trainer(tmp_path / "a", 150)
    reference.train()
    _collect(_bare_gym_trainer(tmp_path / "b", 150), 90, lose_last=True)
    assert RunCheckpoint(tmp_path / "b").exact
    resumed = _bare_gym_trainer(tmp_path / "b", 150, resume=True)
    assert resumed.resume_exact is True
    resumed.train()
    assert resumed.result.episode_lengths == reference.result.episode_lengths and len(reference.result.episode_lengths) >= 2
    assert resumed.result.labels_per_batch == reference.result.labels_per_batch
    _assert_rows_equal(resumed.dataset[:], reference.dataset[:])


@pytest.mark.parametrize("when", ["never", "after_the_collector"])
def test_a_gym_env_not_restored_before_its_collector_resumes_from_a_new_episode(tmp_path, when):
    _collect(cartpole_trainer(tmp_path, frames=120), 60)
    checkpoint = RunCheckpoint(tmp_path)
    assert checkpoint.exact
    torch.manual_seed(0)
    env = query_env().append_transform(EnvSnapshot())
    learner = GPLearner(cartpole_gp())
    collector = make_collector(env, learner.policy, frames_per_batch=30, total_frames=120 - checkpoint.frames)
    if when == "after_the_collector":
        assert checkpoint.restore_env(env) is True  # too late: the collector has reset the env
    with pytest.warns(UserWarning, match="restore_env.*(not called|after the collector was built)"):
        trainer = DAggerTrainer(collector, learner, LabelledReplayBuffer(1000), total_frames=120, run_dir=tmp_path,
                                checkpoint=checkpoint)
    assert trainer.resume_exact is False and not find_transform(env, EnvSnapshot).armed
    first = _collect(trainer)
    assert int(first["step_count"][0]) == 0
    assert trainer.frames == 120 and trainer.dataset[:]["collection_step"].unique().numel() == len(trainer.dataset)


@pytest.mark.slow
def test_a_run_on_two_workers_is_checkpointed_and_resumed_with_every_gate_where_it_was(tmp_path):
    trainer = _kill_and_resume(_worker_trainer, tmp_path, 300, [150], num_envs=2)
    assert not trainer.in_process and trainer.resumes == 1
    _assert_finished(trainer, 300, 2)
    state, _ = load_checkpoint(tmp_path)
    assert state["num_workers"] == 2 and [w["gate"]["step"] for w in state["workers"]] == [150, 150]
    assert [w["gate"]["gate"]["count"] for w in state["workers"]] == [150, 150], "the quantile histories went on"
    assert all(w["expert"]["last_step"] >= 0 for w in state["workers"])  # the PID's state came back from each worker


def test_a_worker_checkpoint_resumes_only_on_workers(tmp_path):
    _collect(_pole_trainer(tmp_path, 120), 60)
    state, _ = load_checkpoint(tmp_path)
    save_checkpoint(tmp_path, {**state, "in_process": False, "num_workers": 2, "workers": [{"gate": {}, "expert": None}] * 2})
    with pytest.raises(ValueError, match=r"written by a run on collector workers; this trainer's collector runs in-process"):
        _pole_trainer(tmp_path, 120, resume=True)


def test_a_checkpoint_of_a_run_on_workers_without_their_states_is_refused_naming_why(tmp_path):
    save_checkpoint(tmp_path, {"format": "torchrl-devdagger-checkpoint", "result": {"frames": 30, "expert_labels": 0},
                               "in_process": False, "num_workers": 2, "num_envs": 1})
    with pytest.raises(ValueError, match=r"collector.num_workers > 1.*holds no state of the workers' gates.*warming up again"):
        RunCheckpoint(tmp_path)


def test_the_query_transform_state_travels_with_the_env_state_dict():
    env = _pole_worker_env(0)
    env.rollout(10, cartpole_gp(), break_when_any_done=False)  # the novice's stds fill the quantile gate's history
    gate = env.transform.gate
    state = env.transform.state_dict()
    other = _pole_worker_env(1)
    assert other.transform.gate.step == 0
    other.transform.load_state_dict(state)
    assert other.transform.gate.step == gate.step == 10
    history = gate.gate.history
    assert torch.isfinite(history).sum() == 10 and torch.equal(other.transform.gate.gate.history.nan_to_num(-1), history.nan_to_num(-1))
    other.transform.load_state_dict({})  # a state dict from before: the gate keeps its own state
    assert other.transform.gate.step == 10
    with pytest.raises(ValueError, match="not an ExpertQueryTransform state"):
        other.transform.load_state_dict({"_extra_state": torch.zeros(3, dtype=torch.uint8)})


def test_a_checkpoint_of_another_number_of_envs_is_refused(tmp_path):
    _collect(_fleet_trainer(tmp_path, 120), 60)
    with pytest.raises(ValueError, match=r"run over 2 env\(s\); this trainer collects from 1"):
        _pole_trainer(tmp_path, 120, resume=True)
