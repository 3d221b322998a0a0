"""Fault tolerance: non-finite observations (NonFiniteGuard) and a flaky or slow expert (RetryingExpert)."""
from __future__ import annotations

import time

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import check_env_specs

from torchrl_devdagger.dagger import AlwaysQuery, ExpertQueryTransform, find_transform
from torchrl_devdagger.envs import (
    NonFiniteGuard,
    NonFiniteObservationError,
    make_cartpole_env,
    make_env,
)
from torchrl_devdagger.experts import ExpertUnavailableError, PIDExpert, RetryingExpert
from builders import cartpole_trainer, compose, make_trainer, query_env
from torchrl_devdagger.config import EnvConfig
from torchrl_devdagger.factories import make_expert


# ------------------------------------------------------------------ non-finite observations
class InjectNonFinite(Transform):
    """Writes ``value`` into ``observation[index]`` on the steps that reach ``at_step`` (``step_count``).

    Inserted between the step counter and the guard, as a simulator that blew up would be.
    ``once``: only the first time.
    """

    def __init__(self, at_step: int, value: float = float("nan"), index: int = 2, once: bool = False):
        super().__init__(in_keys=[], out_keys=[])
        self.at_step, self.value, self.index, self.once = at_step, value, index, once
        self.fired = 0

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.once and self.fired:
            return next_tensordict
        if bool((next_tensordict.get("step_count") == self.at_step).any()):
            observation = next_tensordict.get("observation").clone()
            observation[..., self.index] = self.value
            next_tensordict.set("observation", observation)
            self.fired += 1
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def _guard(env) -> tuple[int, NonFiniteGuard]:
    for i, transform in enumerate(env.transform):
        if isinstance(transform, NonFiniteGuard):
            return i, transform
    raise AssertionError("make_cartpole_env should always carry a NonFiniteGuard")


def _with_fault(env, at_step: int, value: float = float("nan"), once: bool = False):
    """``env`` with an :class:`InjectNonFinite` just before its guard; returns it and the guard."""
    index, guard = _guard(env)
    env.insert_transform(index, InjectNonFinite(at_step, value, once=once))
    return env, guard


def test_the_guard_is_on_by_default_and_before_whatever_reads_the_state():
    for options in ({}, {"from_pixels": True, "frames": 1, "frame_size": 16}, {"random_action_prob": 0.2}):
        env = make_cartpole_env(**options)
        _, guard = _guard(env)
        assert guard.on_nonfinite == "raise" and guard.in_keys == ["observation"]
    fast = make_cartpole_env(from_pixels=True, renderer="fast", frame_size=16)
    names = [type(t).__name__ for t in fast.transform]
    assert names.index("NonFiniteGuard") < names.index("RenderFrames")
    with pytest.raises(ValueError, match="on_nonfinite='skip'.*'raise', 'skip_episode'"):
        make_env("CartPole-v1", on_nonfinite="skip")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_state_stops_the_rollout_naming_the_key_and_the_step(value):
    env, _ = _with_fault(make_cartpole_env(max_steps=100, seed=0), at_step=7, value=value)
    with pytest.raises(NonFiniteObservationError, match=r"'observation' at step_count=\[7\].*env.on_nonfinite=skip_episode") as info:
        env.rollout(50, PIDExpert())
    assert isinstance(info.value, ValueError)
    assert info.value.key == "observation" and info.value.step_count == [7]


def test_a_clean_rollout_is_unchanged_by_the_guard():
    torch.manual_seed(0)
    plain = make_cartpole_env(max_steps=100, seed=0).rollout(60, PIDExpert())
    torch.manual_seed(0)
    skipping = make_cartpole_env(max_steps=100, seed=0, on_nonfinite="skip_episode").rollout(60, PIDExpert())
    assert torch.equal(plain["observation"], skipping["observation"])
    assert not skipping["next", "nonfinite"].any()
    assert "nonfinite" not in plain["next"].keys()  # the default mode adds no entry


def test_skip_episode_ends_the_episode_with_finite_values_and_flags_it():
    env, guard = _with_fault(make_cartpole_env(max_steps=100, seed=0, on_nonfinite="skip_episode"), at_step=7, once=True)
    check_env_specs(make_cartpole_env(on_nonfinite="skip_episode"), seed=0)
    with pytest.warns(RuntimeWarning, match=r"step_count=\[7\]"):
        data = env.rollout(30, PIDExpert(), break_when_any_done=False)
    flags = data["next", "nonfinite"].reshape(-1)
    assert flags.tolist() == [t == 6 for t in range(30)]  # the 7th step
    assert data["next", "truncated"][6].item() and data["next", "done"][6].item()
    assert not data["next", "terminated"][6].item()
    # the state is the last finite one; nothing non-finite left the env
    assert torch.equal(data["next", "observation"][6], data["observation"][6])
    assert torch.isfinite(data["observation"]).all() and torch.isfinite(data["next", "observation"]).all()
    assert data["step_count"][7].item() == 0  # the next episode started
    assert guard.skipped_episodes == 1


def test_skip_episode_on_pixels_renders_the_last_finite_state():
    # RenderFrames refuses nan states: the guard must clean the state before it draws the frame.
    env, _ = _with_fault(make_cartpole_env(max_steps=100, seed=0, on_nonfinite="skip_episode", from_pixels=True,
                                           renderer="fast", frame_size=16, frames=2), at_step=5, once=True)
    with pytest.warns(RuntimeWarning):
        data = env.rollout(12, PIDExpert(), break_when_any_done=False)
    assert data["next", "nonfinite"][4].item()
    assert torch.isfinite(data["next", "pixels"]).all()
    newest = slice(3, 6)  # CatFrames stacks oldest first: the last 3 channels are the new frame
    assert torch.equal(data["next", "pixels"][4, newest], data["pixels"][4, newest])


@pytest.mark.parametrize("mode", ["raise", "skip_episode"])
def test_a_huge_but_finite_state_passes_the_guard(mode):
    # Its sum overflows to inf: the cheap check must not be the last word.
    guard = NonFiniteGuard(on_nonfinite=mode)
    huge = TensorDict(observation=torch.full((4,), 3e38), done=torch.zeros(1, dtype=torch.bool),
                      truncated=torch.zeros(1, dtype=torch.bool), batch_size=[])
    out = guard._step(huge.clone(), huge.clone())
    assert torch.equal(out["observation"], huge["observation"]) and not out["done"].any()
    assert guard.skipped_episodes == 0


def test_the_guard_refuses_a_non_finite_reset_in_both_modes():
    class NanReset(Transform):
        def _reset(self, tensordict, tensordict_reset):
            return tensordict_reset.set("observation", torch.full_like(tensordict_reset["observation"], float("nan")))

    for mode in ("raise", "skip_episode"):
        env = make_cartpole_env(seed=0, on_nonfinite=mode)
        index, _ = _guard(env)
        env.insert_transform(index, NanReset(in_keys=[], out_keys=[]))
        with pytest.raises(NonFiniteObservationError, match="reset.*cannot be skipped"):
            env.reset()


def test_env_on_nonfinite_is_a_checked_config_field():
    assert EnvConfig.from_dict({"on_nonfinite": "raise"}).env_kwargs()["on_nonfinite"] == "raise"  # the default
    assert EnvConfig.from_dict({"on_nonfinite": "skip_episode"}).env_kwargs()["on_nonfinite"] == "skip_episode"
    with pytest.raises(ValueError, match="env.on_nonfinite='skip'.*'raise', 'skip_episode'"):
        EnvConfig.from_dict({"on_nonfinite": "skip"})


def _faulty_trainer(on_nonfinite: str, frames: int = 120):
    torch.manual_seed(0)
    env, guard = _with_fault(query_env(on_nonfinite=on_nonfinite), at_step=20, value=float("inf"))  # every episode
    return make_trainer(env, total_frames=frames, refit_every=30), guard  # the cart-pole GP, a 1000-row dataset


def test_a_trainer_run_stops_at_a_non_finite_state_by_default():
    trainer, _ = _faulty_trainer("raise")
    with pytest.raises(NonFiniteObservationError, match=r"step_count=\[20\]"):
        trainer.train()


def test_a_trainer_run_with_skip_episode_finishes_with_a_finite_dataset():
    trainer, guard = _faulty_trainer("skip_episode")
    with pytest.warns(RuntimeWarning, match="skip_episode"):
        result = trainer.train()
    assert result.frames == 120
    assert result.episode_lengths and all(length <= 20 for length in result.episode_lengths)
    assert guard.skipped_episodes == result.episode_lengths.count(20) >= 5  # every episode cut at 20
    x, y = trainer.dataset.inputs_and_labels()
    assert len(trainer.dataset) == result.expert_labels > 0
    assert torch.isfinite(x).all() and torch.isfinite(y).all()


# ------------------------------------------------------------------ a flaky or slow expert
class FlakyPID(PIDExpert):
    """A PID whose attempts fail (after advancing the controller) the first ``k`` times per state."""

    def __init__(self, k: int, error=ConnectionError):
        super().__init__()
        self.k, self.error = k, error
        self.attempts = 0
        self._last, self._tries = None, 0

    def forward(self, td):
        self.attempts += 1
        observation = td["observation"]
        if self._last is None or not torch.equal(observation, self._last):
            self._last, self._tries = observation.clone(), 0
        self._tries += 1
        td = super().forward(td)  # the worst case: the controller moved, then the call failed
        if self._tries <= self.k:
            raise self.error(f"flaky attempt {self._tries}")
        return td


class SlowPID(PIDExpert):
    """A PID whose first attempt at the calls ``slow_calls`` (0-based) sleeps ``delay`` s, then advances."""

    def __init__(self, slow_calls, delay: float):
        super().__init__()
        self.slow_calls, self.delay = set(slow_calls), delay
        self._last, self._call = None, -1
        self._slowed = set()

    def forward(self, td):
        observation = td["observation"]
        if self._last is None or not torch.equal(observation, self._last):
            self._last, self._call = observation.clone(), self._call + 1
        if self._call in self.slow_calls and self._call not in self._slowed:
            self._slowed.add(self._call)
            time.sleep(self.delay)
        return super().forward(td)


def _states(n=25, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, 4, generator=gen) * 0.05


def _commands(expert, states):
    # No step_count: every call advances a PID, so a second advance on a retry would show.
    return torch.stack([expert(TensorDict(observation=s, batch_size=[]))["expert_action"] for s in states])


def test_retried_calls_give_the_labels_of_an_expert_that_never_failed():
    states = _states()
    reference = _commands(PIDExpert(), states)
    flaky = FlakyPID(k=2)
    expert = RetryingExpert(flaky, retries=2)
    assert torch.equal(_commands(expert, states), reference)
    assert flaky.attempts == 3 * len(states) and expert.failed_attempts == 2 * len(states)
    assert expert._thread is None  # no timeout: called directly, no worker


def test_without_the_controller_snapshot_a_retry_would_advance_the_pid_twice(monkeypatch):
    # The sensitivity check of the test above: the restore is what makes the labels right.
    expert = RetryingExpert(FlakyPID(k=1), retries=1)
    monkeypatch.setattr(expert, "_snapshot", lambda: None)
    assert not torch.equal(_commands(expert, _states()), _commands(PIDExpert(), _states()))


def test_retries_after_a_timeout_give_the_same_labels_and_undo_the_late_attempt():
    states = _states(12)
    reference = _commands(PIDExpert(), states)
    expert = RetryingExpert(SlowPID(slow_calls=[3, 8], delay=0.3), timeout_s=0.2, retries=2)
    start = time.perf_counter()
    assert torch.equal(_commands(expert, states), reference)
    assert expert.failed_attempts == 2
    assert time.perf_counter() - start < 3.0
    expert.close()


def test_in_an_env_retried_labels_equal_those_of_a_reliable_expert():
    def labels(expert):
        torch.manual_seed(0)
        return query_env(AlwaysQuery(), expert).rollout(40)

    reference = labels(PIDExpert())
    retried = labels(RetryingExpert(FlakyPID(k=1), retries=1))
    assert torch.equal(retried["next", "expert_action"], reference["next", "expert_action"])
    assert torch.equal(retried["observation"], reference["observation"])


def test_exhausted_retries_raise_expert_unavailable_naming_attempts_and_last_error():
    inner = FlakyPID(k=10)
    expert = RetryingExpert(inner, retries=2)
    first = TensorDict(observation=torch.full((4,), 0.02), batch_size=[])
    inner.k = 0
    expert(first.clone())  # one good call: the controller has state
    before = {k: v.clone() for k, v in inner.state_dict_controller().items()}
    inner.k = 10
    with pytest.raises(ExpertUnavailableError, match=r"3 attempt\(s\).*retries=2, no timeout.*ConnectionError: flaky attempt 3") as info:
        expert(TensorDict(observation=torch.full((4,), 0.03), batch_size=[]))
    error = info.value
    assert isinstance(error, RuntimeError) and error.attempts == 3 and error.timeout_s is None
    assert isinstance(error.last_error, ConnectionError) and error.__cause__ is error.last_error
    after = inner.state_dict_controller()
    assert all(torch.equal(before[k], after[k]) for k in before)  # as before the failed call


def test_an_expert_that_always_times_out_gives_up_in_bounded_time():
    class Hung(PIDExpert):
        def forward(self, td):
            time.sleep(1.0)
            return super().forward(td)

    expert = RetryingExpert(Hung(), timeout_s=0.05, retries=1)
    start = time.perf_counter()
    with pytest.raises(ExpertUnavailableError, match=r"2 attempt\(s\).*timeout_s=0.05.*TimeoutError"):
        expert(TensorDict(observation=torch.zeros(4), batch_size=[]))
    assert time.perf_counter() - start < 0.6  # two timeouts, not the hung call's second
    expert.close()


def test_the_wrapper_has_the_experts_keys_and_controller_methods():
    pid = PIDExpert()
    expert = RetryingExpert(pid, retries=1)
    assert expert.in_keys == pid.in_keys and expert.out_keys == pid.out_keys
    assert expert.state_dict_controller.__self__ is pid and expert.load_controller_state.__self__ is pid
    expert(TensorDict(observation=torch.full((4,), 0.1), batch_size=[]))
    assert pid.state_dict_controller()["integral"] is not None
    expert.reset()
    assert pid.state_dict_controller()["integral"] is None

    class Stateless(TensorDictModuleBase):
        in_keys, out_keys = ["observation"], ["expert_action", "action"]

        def forward(self, td):
            return td

    assert getattr(RetryingExpert(Stateless(), retries=1), "state_dict_controller", None) is None
    with pytest.raises(ValueError, match="expert.timeout_s=0 "):
        RetryingExpert(pid, timeout_s=0)
    with pytest.raises(ValueError, match="expert.retries=-1 "):
        RetryingExpert(pid, retries=-1)


def test_expert_timeout_and_retries_are_checked_config_fields():
    assert type(make_expert({"name": "pid"})) is PIDExpert  # defaults: the bare expert
    wrapped = make_expert({"name": "pd", "timeout_s": 2.5, "retries": 3})
    assert isinstance(wrapped, RetryingExpert) and (wrapped.timeout_s, wrapped.retries) == (2.5, 3)
    with pytest.raises(ValueError, match="expert.timeout_s=-1 .*null for no timeout"):
        make_expert({"timeout_s": -1})
    with pytest.raises(ValueError, match="expert.retries=0.5 .*integer >= 0"):
        make_expert({"retries": 0.5})


@pytest.mark.parametrize("recipe", ["devdagger", "dagger", "bc"])
def test_the_recipe_configs_carry_the_new_fields_at_their_defaults(recipe):
    cfg = compose(recipe)
    assert cfg["env"]["on_nonfinite"] == "raise"
    assert cfg["expert"]["timeout_s"] is None and cfg["expert"]["retries"] == 0
    assert EnvConfig.from_dict(cfg["env"]).env_kwargs()["from_pixels"] is False
    assert type(make_expert(cfg["expert"])) is PIDExpert


# ------------------------------------------------------------------ the query transform when the expert gives up
class DiesAt(PIDExpert):
    """A PID that raises from the episode step ``at`` on; counts its attempts."""

    def __init__(self, at: int):
        super().__init__()
        self.at, self.attempts = at, 0

    def forward(self, td):
        self.attempts += 1
        if int(td["step_count"]) >= self.at:
            raise ConnectionError("expert host down")
        return super().forward(td)


def _failing_env(on_expert_failure="stop", at=10):
    torch.manual_seed(0)
    inner = DiesAt(at)
    env = query_env(AlwaysQuery(), RetryingExpert(inner, retries=1), query_options={"on_expert_failure": on_expert_failure})
    return env, find_transform(env, ExpertQueryTransform), inner


def test_when_the_expert_gives_up_the_step_is_flagged_and_querying_stops():
    env, query, inner = _failing_env()
    check_env_specs(env, seed=0)
    env, query, inner = _failing_env()
    torch.manual_seed(0)
    reference = query_env(AlwaysQuery()).rollout(10)
    with pytest.warns(RuntimeWarning, match="expert is unavailable"):
        data = env.rollout(30, break_when_any_done=False)  # a new episode too: still no query
    assert data.shape[0] == 30 and (data["step_count"][1:] < data["step_count"][:-1]).any()
    failed = data["next", "expert_failed"].reshape(-1)
    assert failed.tolist() == [t == 10 for t in range(30)]
    queried = data["next", "expert_queried"].reshape(-1)
    assert queried[:10].all() and not queried[10:].any()
    assert not data["next", "expert_executed"][10:].any()
    assert torch.equal(data["next", "expert_action"][:10], reference["next", "expert_action"])
    assert (data["next", "expert_action"][10:] == 0).all()
    assert torch.isnan(data["next", "query_threshold"][10]).all()
    assert isinstance(query.failed_error, ExpertUnavailableError)
    assert inner.attempts == 10 + 2  # 10 labels, 2 attempts at step 10, no call after


def test_on_expert_failure_raise_propagates_and_other_errors_always_do():
    env, query, _ = _failing_env("raise")
    with pytest.raises(ExpertUnavailableError, match="expert host down"):
        env.rollout(30)
    torch.manual_seed(0)
    env = query_env(AlwaysQuery(), DiesAt(5))  # unwrapped: a plain error
    with pytest.raises(ConnectionError):
        env.rollout(30)
    with pytest.raises(ValueError, match="on_expert_failure='ignore'.*'stop', 'raise'"):
        ExpertQueryTransform(PIDExpert(), AlwaysQuery(), on_expert_failure="ignore")


# ------------------------------------------------------------------ the trainer when the expert gives up
def test_a_trainer_run_whose_expert_gives_up_stops_with_a_checkpoint_of_every_label(tmp_path):
    from torchrl_devdagger.dagger import load_checkpoint

    inner = DiesAt(45)  # the first episode lasts 100 steps under AlwaysQuery: the expert dies at step 45
    trainer = cartpole_trainer(tmp_path, frames=300, gate=AlwaysQuery(), expert=RetryingExpert(inner, retries=2))
    with pytest.warns(RuntimeWarning, match="expert is unavailable"), \
            pytest.raises(ExpertUnavailableError, match="expert host down") as caught:
        trainer.train()
    assert any("45 expert labels" in note and "resume" in note for note in caught.value.__notes__)
    # the 45 labels before the failure, 15 of them from the batch in flight (steps 30-59), are all kept
    assert trainer.result.expert_labels == len(trainer.dataset) == 45
    state, _ = load_checkpoint(tmp_path)
    assert state["result"]["expert_labels"] == 45 and state["result"]["frames"] == trainer.result.frames == 60
    resumed = make_trainer(query_env(AlwaysQuery()), total_frames=300, refit_every=30, run_dir=tmp_path, resume=True)
    result = resumed.train()
    assert result.frames == 300 and result.expert_labels == 45 + 240
    steps = resumed.dataset[:]["collection_step"].tolist()
    assert steps[:45] == list(range(45)) and len(set(steps)) == len(steps)
