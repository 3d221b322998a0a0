"""Hostile and damaged files: resuming or loading a novice never runs code from a file.

A payload whose ``__reduce__`` creates a marker file is written where the library reads: as the
checkpoint (``checkpoint.pt``), into the dataset dump of a checkpoint (TorchRL's replay-buffer
files: ``prefetch.pkl``, which ``ReplayBuffer.loads`` reads with ``pickle.load``; an
``other.pickle`` of tensordict's memory-mapped format, which ``load_memmap`` reads with
``pickle.load``; ``transform.t``), as ``novice.pt``; each is then loaded through the library's
own paths (``load_checkpoint``, ``RunCheckpoint``, ``DAggerTrainer(..., checkpoint=...)``, ``GPPolicy.load``, the
recipe's ``resume=``). A control load of the same file with the unsafe loader shows each
payload is live. Also: truncated or half-written checkpoints fall back to the previous one.
"""
from __future__ import annotations

import json
import pickle
import re
import shutil
import warnings
from pathlib import Path

import pytest
import torch
from torchrl.data import TensorDictReplayBuffer

from builders import cartpole_gp, cartpole_mlp, cartpole_trainer, run_script
from torchrl_devdagger.dagger import AlwaysQuery, CheckpointError, LabelledReplayBuffer, load_checkpoint
from torchrl_devdagger.dagger.checkpoint import UnsafeCheckpointError
from torchrl_devdagger.modules import GPPolicy

FRAMES = 90  # checkpoints at 30, 60 and 90 frames: checkpoint/ and checkpoint.prev/ both exist
RUN = {"frames": FRAMES, "dataset_size": FRAMES}  # the runs spoiled here (a label each step: AlwaysQuery)


class Payload:
    """Unpickling this runs code: it creates ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"import pathlib; pathlib.Path({self.marker!r}).touch()",)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("hostile") / "run"
    cartpole_trainer(run_dir, gate=AlwaysQuery(), **RUN).train()
    assert (run_dir / "checkpoint" / "dataset" / "prefetch.pkl").exists()
    return run_dir


@pytest.fixture
def run(finished_run, tmp_path):
    """A fresh copy of the finished run, to spoil."""
    copy = tmp_path / "run"
    shutil.copytree(finished_run, copy)
    return copy


@pytest.fixture
def marker(tmp_path):
    path = tmp_path / "payload-ran"
    assert not path.exists()
    return path


def test_the_payload_runs_when_unpickled(marker):
    pickle.loads(pickle.dumps(Payload(marker)))
    assert marker.exists()


# ------------------------------------------------------------------ checkpoint.pt
def _hostile_checkpoint(file: Path, marker: Path, how: str) -> None:
    if how == "torch.save":  # a real checkpoint whose learner state carries the payload
        state = torch.load(file, weights_only=True)
        state["learner"] = {"novice": Payload(marker)}
        torch.save(state, file)
    else:  # a bare pickle (torch.load's legacy format)
        file.write_bytes(pickle.dumps({"format": "torchrl-devdagger-checkpoint", "result": Payload(marker)}))


@pytest.mark.parametrize("how", ["torch.save", "raw pickle"])
def test_a_checkpoint_with_pickled_code_is_not_run(run, marker, how):
    current, previous = run / "checkpoint" / "checkpoint.pt", run / "checkpoint.prev" / "checkpoint.pt"
    _hostile_checkpoint(current, marker, how)
    with pytest.warns(UserWarning, match="checkpoint/checkpoint.pt cannot be read safely"):
        _, path = load_checkpoint(run)
    assert path.name == "checkpoint.prev" and not marker.exists()

    _hostile_checkpoint(previous, marker, how)
    with pytest.raises(CheckpointError, match=r"checkpoint/checkpoint\.pt.*checkpoint\.prev/checkpoint\.pt"):
        load_checkpoint(run)
    with pytest.raises(CheckpointError, match="weights_only=True"):
        cartpole_trainer(run, gate=AlwaysQuery(), resume=True, **RUN)
    assert not marker.exists()


def test_the_control_load_of_a_hostile_checkpoint_runs_it(run, marker):
    """The payload written by _hostile_checkpoint is live: torch.load(weights_only=False) runs it."""
    _hostile_checkpoint(run / "checkpoint" / "checkpoint.pt", marker, "torch.save")
    torch.load(run / "checkpoint" / "checkpoint.pt", weights_only=False)
    assert marker.exists()


# ------------------------------------------------------------------ the dataset dump
_NON_TENSOR = {"_type": "<class 'tensordict.tensorclass.NonTensorData'>", "_metadata": None, "_is_non_tensor": True}


def _spoil_dump(dump: Path, marker: Path, vector: str) -> Path:
    """Writes the payload into a replay-buffer dump; returns the hostile file."""
    payload = pickle.dumps({"data": Payload(marker)})
    if vector == "prefetch.pkl":
        file = dump / "prefetch.pkl"
        file.write_bytes(pickle.dumps(Payload(marker)))
    elif vector == "storage other.pickle":  # a non-tensor entry of the stored rows
        meta = json.loads((dump / "storage" / "meta.json").read_text())
        meta["extra"] = {"type": "NonTensorData"}
        (dump / "storage" / "meta.json").write_text(json.dumps(meta))
        (dump / "storage" / "extra").mkdir()
        (dump / "storage" / "extra" / "meta.json").write_text(json.dumps(_NON_TENSOR))
        file = dump / "storage" / "extra" / "other.pickle"
        file.write_bytes(payload)
    elif vector == "rng_state other.pickle":  # the buffer's generator, read with load_memmap's default
        (dump / "rng_state" / "x").mkdir(parents=True)
        (dump / "rng_state" / "meta.json").write_text(json.dumps(
            {"x": {"type": "NonTensorData"}, "shape": [], "device": "cpu", "_type": "<class 'tensordict._td.TensorDict'>",
             "_format_version": 1, "_class": "tensordict:TensorDict"}))
        (dump / "rng_state" / "x" / "meta.json").write_text(json.dumps(_NON_TENSOR))
        file = dump / "rng_state" / "x" / "other.pickle"
        file.write_bytes(payload)
    elif vector == "transform.t":
        file = dump / "transform.t"
        torch.save({"0": Payload(marker)}, file)
    else:
        raise ValueError(vector)
    return file


def _control_load(dump: Path, vector: str) -> None:
    """How the file would be read without the checkpoint's guard."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if vector == "transform.t":
                torch.load(dump / "transform.t", weights_only=False)  # torch.load's default if forced off
            else:  # TorchRL's own loads, without LabelledReplayBuffer's guard
                TensorDictReplayBuffer.loads(LabelledReplayBuffer(FRAMES), dump)
        except Exception:
            pass  # the payload ran before the buffer found the file odd


VECTORS = ["prefetch.pkl", "storage other.pickle", "rng_state other.pickle", "transform.t"]


@pytest.mark.parametrize("vector", VECTORS)
def test_the_control_load_of_a_hostile_dump_runs_it(run, marker, vector):
    """The files _spoil_dump writes are live: the raw replay-buffer load (or torch.load) runs them."""
    dump = run / "checkpoint" / "dataset"
    _spoil_dump(dump, marker, vector)
    _control_load(dump, vector)
    assert marker.exists(), f"the {vector} payload did not run in the control load: is this vector still read?"


@pytest.mark.parametrize("folder", ["checkpoint", "checkpoint.prev"])
@pytest.mark.parametrize("vector", VECTORS)
def test_a_dataset_dump_with_pickled_code_is_refused(run, marker, vector, folder):
    file = _spoil_dump(run / folder / "dataset", marker, vector)
    name = re.escape(f"{folder}/dataset/") + ".*" + re.escape(file.name)
    with pytest.raises(UnsafeCheckpointError, match=name):
        load_checkpoint(run)
    with pytest.raises(UnsafeCheckpointError, match=name):
        cartpole_trainer(run, gate=AlwaysQuery(), resume=True, **RUN)
    assert not marker.exists()


@pytest.mark.parametrize("vector", [v for v in VECTORS if v != "transform.t"])
def test_loading_a_hostile_dump_straight_into_the_dataset_is_refused(run, marker, vector):
    file = _spoil_dump(run / "checkpoint" / "dataset", marker, vector)
    with pytest.raises(UnsafeCheckpointError, match=re.escape(file.name)):
        LabelledReplayBuffer(FRAMES).loads(run / "checkpoint" / "dataset")
    assert not marker.exists()


def test_a_hostile_half_written_checkpoint_is_refused(run, marker):
    """A COMPLETE checkpoint.tmp/ is put in place on load only if it is code-free."""
    (run / "checkpoint").rename(run / "checkpoint.tmp")
    (run / "checkpoint.tmp" / "COMPLETE").write_text("complete\n")
    _spoil_dump(run / "checkpoint.tmp" / "dataset", marker, "prefetch.pkl")
    with pytest.raises(UnsafeCheckpointError, match=r"checkpoint\.tmp/dataset/prefetch\.pkl"):
        load_checkpoint(run)
    assert not marker.exists() and not (run / "checkpoint").exists()


def test_the_genuine_dump_passes_the_guard(run):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        state, path = load_checkpoint(run)
    assert path.name == "checkpoint" and state["result"]["frames"] == FRAMES


# ------------------------------------------------------------------ novice.pt and the MLP novice
@pytest.mark.parametrize("how", ["torch.save", "raw pickle"])
def test_a_hostile_novice_file_is_not_run(tmp_path, marker, how):
    path = tmp_path / "novice.pt"
    cartpole_gp().save(path)
    if how == "torch.save":
        payload = torch.load(path, weights_only=True)
        payload["config"] = Payload(marker)
        torch.save(payload, path)
    else:
        path.write_bytes(pickle.dumps(Payload(marker)))
    with pytest.raises(ValueError, match=rf"GPPolicy\.load\('{path}'\): refusing to load"):
        GPPolicy.load(path)
    assert not marker.exists()


def test_the_mlp_novice_state_is_code_free(tmp_path, marker):
    learner = cartpole_mlp(epochs=5)
    cartpole_trainer(tmp_path, gate=AlwaysQuery(), learner=learner, **RUN).train()
    state, _ = load_checkpoint(tmp_path)  # the MLP's weights in checkpoint.pt, read with weights_only=True
    assert state["learner"]
    torch.save(learner.module.state_dict(), tmp_path / "novice.pt")  # as the recipe writes an MLP novice
    assert torch.load(tmp_path / "novice.pt", weights_only=True).keys() == learner.module.state_dict().keys()

    for folder in ("checkpoint", "checkpoint.prev"):
        _hostile_checkpoint(tmp_path / folder / "checkpoint.pt", marker, "torch.save")
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        cartpole_trainer(tmp_path, gate=AlwaysQuery(), learner=cartpole_mlp(epochs=5), resume=True, **RUN)
    assert not marker.exists()


# ------------------------------------------------------------------ damaged checkpoints
def _truncate(file: Path) -> None:
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])


DAMAGES = {
    "half-length checkpoint.pt": (lambda c: _truncate(c / "checkpoint.pt"), "checkpoint/checkpoint.pt"),
    "half-length dataset tensor": (lambda c: _truncate(c / "dataset" / "storage" / "label.memmap"), "label.memmap"),
    "missing dataset tensor": (lambda c: (c / "dataset" / "storage" / "observation.memmap").unlink(), "observation"),
    "half-length storage meta.json": (lambda c: _truncate(c / "dataset" / "storage" / "meta.json"), "meta.json"),
    "missing buffer metadata": (lambda c: (c / "dataset" / "buffer_metadata.json").unlink(), "buffer_metadata.json"),
    "empty dataset dump": (lambda c: [shutil.rmtree(c / "dataset"), (c / "dataset").mkdir()], "dataset"),
    "half-length prefetch.pkl": (lambda c: _truncate(c / "dataset" / "prefetch.pkl"), "prefetch.pkl"),
}


@pytest.mark.parametrize("damage", list(DAMAGES))
def test_a_damaged_checkpoint_falls_back_to_the_previous_one(run, damage):
    spoil, named = DAMAGES[damage]
    spoil(run / "checkpoint")
    with pytest.warns(UserWarning, match=rf"previous checkpoint.*{named.replace('.', '[.]')}"):
        state, path = load_checkpoint(run)
    assert path.name == "checkpoint.prev" and state["result"]["frames"] == FRAMES - 30


def test_a_resume_that_falls_back_uses_the_previous_checkpoint_whole(run, finished_run):
    _truncate(run / "checkpoint" / "checkpoint.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        resumed = cartpole_trainer(run, gate=AlwaysQuery(), resume=True, **RUN)
    assert resumed.checkpoint.frames == FRAMES - 30
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # "The resumed dataset has N rows for M expert labels"
        resumed.train()
    reference = LabelledReplayBuffer(FRAMES)
    reference.loads(finished_run / "checkpoint" / "dataset")
    assert torch.equal(resumed.dataset[:]["collection_step"], reference[:]["collection_step"])


# ------------------------------------------------------------------ the recipe's resume=
@pytest.mark.slow
def test_the_recipe_refuses_to_resume_a_hostile_run_folder(tmp_path, marker):
    overrides = ["collector.total_frames=60", "diagnostics.episodes=0", "evaluation.baselines=false"]
    run_dir = tmp_path / "run"
    first = run_script("devdagger", run_dir, *overrides)
    assert first.returncode == 0, first.stderr[-3000:]
    (run_dir / "results.json").unlink()

    _spoil_dump(run_dir / "checkpoint" / "dataset", marker, "prefetch.pkl")
    resumed = run_script("devdagger", tmp_path / "unused", *overrides, f"resume={run_dir}")
    assert resumed.returncode != 0 and not marker.exists()
    assert "UnsafeCheckpointError" in resumed.stderr and f"{run_dir}/checkpoint/dataset/prefetch.pkl" in resumed.stderr
    assert not (run_dir / "results.json").exists()

    shutil.copy(run_dir / "checkpoint.prev" / "dataset" / "prefetch.pkl", run_dir / "checkpoint" / "dataset" / "prefetch.pkl")
    for folder in ("checkpoint", "checkpoint.prev"):
        _hostile_checkpoint(run_dir / folder / "checkpoint.pt", marker, "torch.save")
    resumed = run_script("devdagger", tmp_path / "unused", *overrides, f"resume={run_dir}")
    assert resumed.returncode != 0 and not marker.exists()
    assert "CheckpointError" in resumed.stderr and f"{run_dir}/checkpoint/checkpoint.pt" in resumed.stderr
