"""A bounded dataset: what each ``dataset.when_full`` policy evicts, and a GP novice that stays within its buffers."""
from __future__ import annotations

import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data.replay_buffers.writers import TensorDictRoundRobinWriter

from builders import cartpole_gp, cartpole_trainer, compose, run_until
from torchrl_devdagger.dagger import AlwaysQuery, GPLearner, LabelledReplayBuffer, UncertaintyGate
from torchrl_devdagger.dagger.dataset import WHEN_FULL, LowestStdWriter
from torchrl_devdagger.factories import make_dataset


def _batch(steps, scales=None, queried=None):
    """A collector-like batch at ``collection_step`` ``steps``; ``scales``: the novice's std per step (None: no entry)."""
    steps = torch.as_tensor(steps)
    n = steps.numel()
    queried = torch.ones(n, dtype=torch.bool) if queried is None else torch.as_tensor(queried)
    generator = torch.Generator().manual_seed(int(steps[0]) if n else 0)
    data = {
        "observation": torch.randn(n, 4, generator=generator),
        "loc": torch.randn(n, 1, generator=generator),
        "collection_step": steps,
        "next": {
            "expert_queried": queried.unsqueeze(-1),
            "expert_action": torch.randn(n, 1, generator=generator),
            "expert_executed": queried.unsqueeze(-1),
        },
    }
    if scales is not None:
        data["scale"] = torch.as_tensor(scales, dtype=torch.float32).reshape(n, 1)
    return TensorDict(data, batch_size=[n])


# ------------------------------------------------------------------ policies
def test_error_is_the_default_and_names_the_way_out():
    buffer = LabelledReplayBuffer(3)
    assert buffer.when_full == "error"
    buffer.extend_labelled(_batch([0, 1, 2]))
    with pytest.raises(RuntimeError, match=r"dataset.max_size=3.*dataset.when_full"):
        buffer.extend_labelled(_batch([3]))
    assert len(buffer) == 3 and buffer.evicted == 0
    with pytest.raises(ValueError, match=r"dataset.when_full='newest'.*'drop_oldest'"):
        LabelledReplayBuffer(3, when_full="newest")
    assert WHEN_FULL == ("error", "drop_oldest", "drop_lowest_std")


def test_drop_oldest_is_a_ring_buffer_of_the_newest_rows():
    buffer = LabelledReplayBuffer(5, when_full="drop_oldest")
    assert isinstance(buffer._writer, TensorDictRoundRobinWriter)
    queried = torch.arange(12) % 3 != 1  # rows 0, 2, 3, 5, 6, 8, 9, 11 are labelled
    batches = [_batch(torch.arange(4 * i, 4 * i + 4), queried=queried[4 * i : 4 * i + 4]) for i in range(3)]
    for batch in batches:
        buffer.extend_labelled(batch)
    labelled = torch.arange(12)[queried]
    assert len(buffer) == 5 and buffer.evicted == len(labelled) - 5 and buffer.rows_received == len(labelled)
    rows = buffer.ordered_rows()
    assert rows["collection_step"].tolist() == labelled[-5:].tolist()
    assert not torch.equal(buffer[:]["collection_step"], rows["collection_step"]), "the ring wrapped: storage order differs"
    x, y = buffer.inputs_and_labels()
    all_x = torch.cat([b["observation"] for b in batches])
    all_y = torch.cat([b["next", "expert_action"] for b in batches])
    torch.testing.assert_close(x, all_x[labelled[-5:]])
    torch.testing.assert_close(y, all_y[labelled[-5:]])
    # one batch larger than the cap keeps its newest max_size rows
    buffer.extend_labelled(_batch(torch.arange(100, 108)))
    assert buffer.ordered_rows()["collection_step"].tolist() == list(range(103, 108))


def test_drop_lowest_std_evicts_the_least_informative_rows():
    buffer = LabelledReplayBuffer(4, when_full="drop_lowest_std")
    assert isinstance(buffer._writer, LowestStdWriter)
    buffer.extend_labelled(_batch([0, 1, 2, 3], scales=[0.5, 0.1, 0.9, 0.3]))
    torch.testing.assert_close(buffer.ordered_rows()["novice_std"], torch.tensor([0.5, 0.1, 0.9, 0.3]))
    buffer.extend_labelled(_batch([4, 5], scales=[0.7, 0.2]))  # 0.1 and then 0.2 (lowest of 0.5, 0.9, 0.3, 0.2) go
    rows = buffer.ordered_rows()
    assert rows["collection_step"].tolist() == [0, 2, 3, 4]
    assert buffer.evicted == 2 and buffer._writer.discarded == 1  # 0.2 arrived lowest of all: never stored
    buffer.extend_labelled(_batch([6], scales=[0.3]))  # ties the lowest stored (0.3 at step 3): the older one goes
    assert buffer.ordered_rows()["collection_step"].tolist() == [0, 2, 4, 6]
    buffer.extend_labelled(_batch([7], scales=[0.01]))  # below every stored std: not stored
    assert buffer.ordered_rows()["collection_step"].tolist() == [0, 2, 4, 6]
    assert buffer.evicted == 4 and buffer.rows_received == 8
    # stored labels are the batch's labels of the kept steps
    x, y = buffer.inputs_and_labels()
    assert x.shape == (4, 4) and torch.isfinite(y).all()


def test_drop_lowest_std_without_a_std_falls_back_to_oldest():
    buffer = LabelledReplayBuffer(3, when_full="drop_lowest_std")
    for start in range(0, 10, 2):
        buffer.extend_labelled(_batch([start, start + 1]))  # no "scale" entry (e.g. an MLP novice)
    rows = buffer.ordered_rows()
    assert rows["collection_step"].tolist() == [7, 8, 9]
    assert torch.isnan(rows["novice_std"]).all()
    buffer.extend_labelled(_batch([10], scales=[0.0]))  # any std ranks above no std: the oldest (7) goes
    assert buffer.ordered_rows()["collection_step"].tolist() == [8, 9, 10]


@pytest.mark.parametrize("when_full", ["drop_oldest", "drop_lowest_std"])
def test_dumps_and_loads_round_trip_after_eviction(tmp_path, when_full):
    torch.manual_seed(0)
    scales = torch.rand(40)
    original = LabelledReplayBuffer(7, when_full=when_full)
    for i in range(0, 24, 3):
        original.extend_labelled(_batch(torch.arange(i, i + 3), scales=scales[i : i + 3]))
    assert original.evicted == 24 - 7
    original.dumps(tmp_path / "ds")
    loaded = LabelledReplayBuffer(7, when_full=when_full)
    loaded.loads(tmp_path / "ds")
    assert loaded.evicted == original.evicted
    assert torch.equal(loaded.ordered_rows()["collection_step"], original.ordered_rows()["collection_step"])
    # both evict the same rows afterwards: the writer's state came back exactly
    for i in range(24, 40, 4):
        for buffer in (original, loaded):
            buffer.extend_labelled(_batch(torch.arange(i, i + 4), scales=scales[i : i + 4]))
    a, b = original.ordered_rows(), loaded.ordered_rows()
    assert torch.equal(a["collection_step"], b["collection_step"])
    assert torch.equal(a["label"], b["label"]) and torch.equal(a["observation"], b["observation"])
    # a dataset of the other writer, or another cap, is refused by name
    other = "drop_oldest" if when_full == "drop_lowest_std" else "drop_lowest_std"
    with pytest.raises(ValueError, match="dataset.when_full"):
        LabelledReplayBuffer(7, when_full=other).loads(tmp_path / "ds")
    with pytest.raises(ValueError, match="dataset.max_size=8"):
        LabelledReplayBuffer(8, when_full=when_full).loads(tmp_path / "ds")


# ------------------------------------------------------------------ config and capacity
def test_make_dataset_reads_when_full_and_the_recipes_keep_error():
    for recipe in ("devdagger", "dagger", "bc"):
        group = compose(recipe)["dataset"]
        assert group["when_full"] == "error", recipe
        assert make_dataset(group, total_frames=100).when_full == "error"
    dataset = make_dataset({"max_size": 20, "when_full": "drop_lowest_std"}, total_frames=1000)
    assert (dataset.max_size, dataset.when_full) == (20, "drop_lowest_std")
    with pytest.raises(ValueError, match=r"dataset.when_full='oldest'"):
        make_dataset({"when_full": "oldest"})
    with pytest.raises(ValueError, match=r"dataset: unknown field\(s\) \['cap'\]"):
        make_dataset({"cap": 3})


def test_gp_capacity_covers_the_cap_plus_one_refit_period():
    assert GPLearner(cartpole_gp()).required_capacity(50, 30) == 80
    assert GPLearner(cartpole_gp(), mirror=True).required_capacity(50, 30) == 160
    assert GPLearner(cartpole_gp(), condition_online=False, mirror=True).required_capacity(50, 30) == 100
    assert GPLearner(cartpole_gp(), mirror=True).required_capacity(1000, 30, total_labels=1000) == 2000  # uncapped runs
    with pytest.raises(ValueError, match=r"novice.capacity=100 is too small.*novice.capacity >= 160"):
        GPLearner(cartpole_gp(100), mirror=True).check_capacity(50, 30)
    with pytest.raises(ValueError, match=r"novice.capacity=100 is too small"):
        make_dataset({"max_size": 50, "when_full": "drop_oldest"}, total_frames=600,
                     learner=GPLearner(cartpole_gp(100), mirror=True), labels_between_refits=30)
    learner = GPLearner(cartpole_gp(6), mirror=True)
    learner.condition(torch.randn(3, 4) * 0.05, torch.randn(3, 1))
    with pytest.raises(ValueError, match=r"holds 6 of novice.capacity=6 points and 2 more.*dataset.max_size"):
        learner.condition(torch.randn(1, 4) * 0.05, torch.randn(1, 1))


# ------------------------------------------------------------------ long runs
def _capped_run(run_dir=None, *, when_full, frames=600, max_size=50, refit_every=30, gate=None, resume=False):
    """A mirrored GP novice sized for a ``max_size``-row dataset that evicts by ``when_full`` (AlwaysQuery by default)."""
    learner = GPLearner(cartpole_gp(capacity=GPLearner(cartpole_gp(1), mirror=True).required_capacity(max_size, refit_every)),
                        mirror=True)
    dataset = make_dataset({"max_size": max_size, "when_full": when_full}, total_frames=frames,
                           learner=learner, labels_between_refits=refit_every)
    return cartpole_trainer(run_dir, frames=frames, gate=AlwaysQuery() if gate is None else gate, learner=learner,
                            dataset=dataset, refit_every=refit_every, resume=resume)


@pytest.mark.parametrize("when_full", ["drop_oldest", "drop_lowest_std"])
def test_a_capped_run_keeps_the_dataset_and_the_gp_bounded(when_full):
    trainer = _capped_run(when_full=when_full)
    gp, dataset = trainer.learner.module, trainer.dataset
    assert gp.capacity == 160  # (50 rows + 30 labels between refits) x 2 (mirror)
    pointers = (gp.train_inputs.data_ptr(), gp.train_targets.data_ptr())
    offered, peak = [], [0]
    original_condition, original_extend = trainer.learner.condition, dataset.extend_labelled

    def condition(inputs, labels):
        original_condition(inputs, labels)
        peak[0] = max(peak[0], gp.n_data)

    def extend_labelled(data):
        rows = original_extend(data)
        offered.append(rows.select("collection_step", *(["novice_std"] if when_full == "drop_lowest_std" else [])))
        return rows

    trainer.learner.condition, dataset.extend_labelled = condition, extend_labelled
    result = trainer.train()
    assert result.expert_labels == 600 and result.refits == 20
    assert len(dataset) == 50 and dataset.evicted == 550 and dataset.rows_received == 600
    assert gp.n_data == 100, "after the last refit the GP holds the dataset and its mirror"
    assert 100 < peak[0] <= gp.capacity, "between refits the GP holds at most the dataset plus one period's labels"
    assert (gp.train_inputs.data_ptr(), gp.train_targets.data_ptr()) == pointers, "the GP's buffers were reallocated"
    kept = dataset.ordered_rows()["collection_step"]
    if when_full == "drop_oldest":
        assert kept.tolist() == list(range(550, 600))
    else:
        every = torch.cat(offered)
        stds = every["novice_std"]
        assert torch.isfinite(stds).all() and (stds > 0).all()
        # the 50 highest (std, arrival) of all 600 labels: ties go oldest first
        order = sorted(range(600), key=lambda i: (stds[i].item(), i), reverse=True)[:50]
        assert sorted(kept.tolist()) == sorted(every["collection_step"][order].tolist())
        assert kept.tolist() == sorted(kept.tolist()), "ordered_rows is oldest first"
    x, y = gp.get_data()
    rows = dataset[:]
    torch.testing.assert_close(x[:50], rows["observation"])
    torch.testing.assert_close(x[50:], -rows["observation"])
    torch.testing.assert_close(y[:50].float(), rows["label"])


@pytest.mark.slow
@pytest.mark.parametrize("when_full", ["drop_oldest", "drop_lowest_std"])
def test_resume_after_eviction_gives_the_same_dataset_and_novice(tmp_path, when_full):
    options = dict(when_full=when_full, frames=300, max_size=40, gate=UncertaintyGate(0.05))
    reference = _capped_run(tmp_path / "a", **options)
    reference.train()
    assert reference.dataset.evicted > 0, "the run must evict for this test to mean anything"

    partial = run_until(_capped_run(tmp_path / "b", **options), 180)  # an interrupted run: stops after 180 steps
    assert partial.dataset.evicted > 0

    resumed = _capped_run(tmp_path / "b", resume=True, **options)
    with warnings.catch_warnings():
        # the resumed dataset counts its evicted rows: no "The resumed dataset has received ..." warning
        warnings.filterwarnings("error", message="The resumed dataset has")
        resumed.train()
    assert resumed.result.frames == 300
    assert resumed.result.expert_labels == reference.result.expert_labels
    assert resumed.dataset.evicted == reference.dataset.evicted
    a, b = reference.dataset.ordered_rows(), resumed.dataset.ordered_rows()
    assert torch.equal(a["collection_step"], b["collection_step"])
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["label"], b["label"])
    probe = TensorDict(observation=torch.randn(16, 4) * 0.05, batch_size=[16])
    torch.testing.assert_close(reference.learner.policy(probe.clone())["loc"], resumed.learner.policy(probe.clone())["loc"])
