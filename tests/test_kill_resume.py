"""Kill -9 and resume: a recipe killed at several points ends exactly as an uninterrupted run.

The recipe subprocesses die by a real ``SIGKILL`` at points chosen deterministically through a
launcher that wraps the trainer's ``save_checkpoint`` (right after a checkpoint, between the two
renames of a checkpoint's commit, in the middle of a dataset dump, after the last checkpoint):
timing-based kills on a busy machine would not hit them reliably (``bench/kill_resume_soak.py``
does random kills by the clock). One uninterrupted reference run serves all of them. Also here,
in process: the random-action noise (``collector.random_action_prob``) resumes exactly, and the
checkpoint's interrupted commit is finished on load.
"""
from __future__ import annotations

import io
import json
import os
import shutil
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from builders import REPO, SCRIPT_TINY, cartpole_trainer, run_script, run_until
from torchrl_devdagger.dagger import CheckpointError, DAggerTrainer, LabelledReplayBuffer, load_checkpoint
from torchrl_devdagger.dagger import checkpoint as checkpoint_module
from torchrl_devdagger.envs import RandomActionTransform, make_cartpole_env
from torchrl_devdagger.modules import GPPolicy

# A run that labels throughout (the quantile gate asks for the top 5 % of the stds) with
# random-action noise, so that every part of the state (novice, gate history, dataset, the env's
# and the noise's generators) matters after a resume; evaluation trimmed to the novice's.
OVERRIDES = [
    "collector.total_frames=600", "collector.refit_every=30", "gate=quantile", "gate.rate=0.05",
    "collector.random_action_prob=0.3", "diagnostics.episodes=0", "evaluation.baselines=false",
]

# Runs a recipe (argv[1], hydra overrides after it) that SIGKILLs itself at the first checkpoint
# of at least KILL_AT_FRAMES frames, at KILL_PHASE.
LAUNCHER = r"""
import os, runpy, signal, sys
from pathlib import Path

import torchrl_devdagger.dagger.checkpoint as checkpoint
import torchrl_devdagger.dagger.trainer as trainer

at, phase = int(os.environ["KILL_AT_FRAMES"]), os.environ["KILL_PHASE"]
save = trainer.save_checkpoint


def die():
    os.kill(os.getpid(), signal.SIGKILL)


class DyingOs:  # checkpoint.py's os: dies once checkpoint/ has become checkpoint.prev/
    def __getattr__(self, name):
        return getattr(os, name)

    @staticmethod
    def replace(src, dst):
        os.replace(src, dst)
        if Path(dst).name == "checkpoint.prev":
            die()


def killing_save(directory, state, *, extra_dirs=None):
    if state["result"]["frames"] < at:
        return save(directory, state, extra_dirs=extra_dirs)
    if phase == "between_renames":
        checkpoint.os = DyingOs()
    elif phase == "mid_dataset":
        def half_dump(path, dump=extra_dirs["dataset"]):
            dump(path)
            label = path / "storage" / "label.memmap"
            label.write_bytes(label.read_bytes()[: label.stat().st_size // 2])
            (path / "buffer_metadata.json").unlink()
            die()
        extra_dirs = {**extra_dirs, "dataset": half_dump}
    elif phase != "after_save":
        raise ValueError(phase)
    save(directory, state, extra_dirs=extra_dirs)
    die()


trainer.save_checkpoint = killing_save
recipe = sys.argv[1]
sys.argv = [recipe, *sys.argv[2:]]
runpy.run_path(recipe, run_name="__main__")
"""


def _killed_run(run_dir: Path, at_frames: int, phase: str, timeout: float = 300, overrides=OVERRIDES) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-c", LAUNCHER, str(REPO / "recipes/devdagger/devdagger.py"), *SCRIPT_TINY, *overrides,
           f"hydra.run.dir={run_dir}"]
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "KILL_AT_FRAMES": str(at_frames), "KILL_PHASE": phase}
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)


def _frames_in(folder: Path) -> int:
    return int(torch.load(folder / "checkpoint.pt", weights_only=True)["result"]["frames"])


def _dataset_rows(run_dir: Path) -> TensorDict:
    """The rows of the dataset in the run's last checkpoint (the recipe's dataset: collector.total_frames rows)."""
    dump = run_dir / "checkpoint" / "dataset"
    meta = dump / "labelled_buffer.json"  # the dataset's own metadata, where it has one
    max_size = json.loads(meta.read_text()).get("max_size") if meta.exists() else None
    buffer = LabelledReplayBuffer(int(max_size or 600))
    buffer.loads(dump)
    return buffer[:]


def _comparable(results: dict) -> dict:
    """results.json without what may differ between two runs of the same seed: timings, the config."""
    results = {k: v for k, v in results.items() if k not in ("config", "run_seconds")}
    results["train"] = {k: v for k, v in results["train"].items() if k not in ("wall_seconds", "refit_seconds")}
    results["train"]["refit_log"] = [{k: v for k, v in r.items() if k != "fit_seconds"} for r in results["train"]["refit_log"]]
    return results


def assert_same_run(reference: Path, run: Path) -> None:
    """``run`` finished as ``reference``: results, labels (none lost or duplicated), novice."""
    expected = json.loads((reference / "results.json").read_text())
    got = json.loads((run / "results.json").read_text())
    assert got["expert_labels"] == expected["expert_labels"]
    assert got["train"]["labels_per_batch"] == expected["train"]["labels_per_batch"]
    assert got["novice"] == expected["novice"], "the novice's evaluation differs"
    assert _comparable(got) == _comparable(expected)

    rows, expected_rows = _dataset_rows(run), _dataset_rows(reference)
    steps = rows["collection_step"]
    assert steps.unique().numel() == steps.numel(), "a label was stored twice"
    assert torch.equal(steps, expected_rows["collection_step"]), "labels lost, duplicated or reordered"
    assert len(rows) == got["expert_labels"] + got["self_labels"]
    assert set(rows.keys()) == set(expected_rows.keys())
    for key in expected_rows.keys():
        assert torch.equal(rows[key], expected_rows[key]), key

    novice, expected_novice = GPPolicy.load(run / "novice.pt"), GPPolicy.load(reference / "novice.pt")
    assert novice.n_data == expected_novice.n_data >= got["expert_labels"]  # mirrored labels count twice
    state, expected_state = novice.state_dict(), expected_novice.state_dict()
    assert state.keys() == expected_state.keys()
    for key, value in expected_state.items():
        assert torch.equal(state[key], value), key


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run and the frames of its checkpoints (after each batch with labels, and the last)."""
    run_dir = tmp_path_factory.mktemp("kill_resume") / "reference"
    proc = run_script("devdagger", run_dir, *OVERRIDES)
    assert proc.returncode == 0, proc.stderr[-3000:]
    train = json.loads((run_dir / "results.json").read_text())["train"]
    batch = train["frames"] // len(train["labels_per_batch"])
    saved = [batch * (i + 1) for i, n in enumerate(train["labels_per_batch"]) if n > 0]
    if saved[-1] != train["frames"]:
        saved.append(train["frames"])
    assert len(saved) >= 4, f"the reference should checkpoint at least 4 times, not at {saved} frames"
    assert train["labels_per_batch"][0] > 0 and sum(train["labels_per_batch"][1:]) > 0
    return run_dir, saved


# (which checkpoint, where the kill lands; what the run folder looks like after it)
KILLS = {
    "early: right after the first checkpoint": (0, "after_save"),
    "middle: between the renames of a checkpoint's commit": (1, "between_renames"),
    "middle: halfway through a checkpoint's dataset dump": (2, "mid_dataset"),
    "late: after the last checkpoint, during the evaluation": (-1, "after_save"),
}


@pytest.mark.slow
@pytest.mark.parametrize("kill", list(KILLS), ids=["early", "between_renames", "mid_dataset", "late"])
def test_killed_run_resumes_to_the_same_result(tmp_path, reference, kill):
    reference_dir, saved = reference
    index, phase = KILLS[kill]
    at = saved[index]
    run_dir = tmp_path / "killed"
    killed = _killed_run(run_dir, at, phase)
    assert killed.returncode == -signal.SIGKILL, f"the run was not killed ({killed.returncode}): {killed.stderr[-3000:]}"
    assert not (run_dir / "results.json").exists()
    if phase == "after_save":
        assert _frames_in(run_dir / "checkpoint") == at
    elif phase == "between_renames":
        assert not (run_dir / "checkpoint").exists(), "the kill should land between the two renames"
        assert (run_dir / "checkpoint.tmp" / "COMPLETE").exists() and _frames_in(run_dir / "checkpoint.tmp") == at
        assert _frames_in(run_dir / "checkpoint.prev") == saved[index - 1]
    else:  # mid_dataset: the new checkpoint is incomplete, checkpoint/ is the one before
        assert not (run_dir / "checkpoint.tmp" / "COMPLETE").exists()
        assert _frames_in(run_dir / "checkpoint") == saved[index - 1]

    resumed = run_script("devdagger", tmp_path / "unused", *OVERRIDES, f"resume={run_dir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(reference_dir, run_dir)


# on workers, labels reach the novice at the end of each batch: the top 20 % of the stds, so that a run labels throughout
WORKERS = [o for o in OVERRIDES if not o.startswith("gate.rate=")] + [
    "gate.rate=0.2", "collector.num_workers=2", "evaluation.curve_points=[]", "evaluation.figures=false"]


@pytest.mark.slow
def test_a_killed_run_on_two_workers_resumes_from_new_episodes_with_no_label_lost(tmp_path):
    run_dir = tmp_path / "killed"
    killed = _killed_run(run_dir, 300, "after_save", overrides=WORKERS)
    assert killed.returncode == -signal.SIGKILL, f"the run was not killed ({killed.returncode}): {killed.stderr[-3000:]}"
    at = _frames_in(run_dir / "checkpoint")
    saved = _dataset_rows(run_dir)
    state = torch.load(run_dir / "checkpoint" / "checkpoint.pt", weights_only=True)
    assert at >= 300 and len(state["workers"]) == 2 and len(saved) == state["result"]["expert_labels"] > 0

    resumed = run_script("devdagger", tmp_path / "unused", *WORKERS, f"resume={run_dir}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "from the next episode start, not bit-exactly" in resumed.stderr
    results = json.loads((run_dir / "results.json").read_text())
    assert results["resume_exact"] is False and results["train"]["frames"] == 600 and results["train"]["num_workers"] == 2
    rows = _dataset_rows(run_dir)
    steps = rows["collection_step"]
    assert steps.unique().numel() == len(rows) == results["expert_labels"], "a label stored twice, or lost"
    for key in ("collection_step", "observation", "label"):
        assert torch.equal(rows[key][: len(saved)], saved[key]), f"a label of the checkpoint changed: {key}"
    assert len(rows) > len(saved) and (steps[len(saved):] >= at).all(), "the resumed run labelled after the checkpoint"
    gates = torch.load(run_dir / "checkpoint" / "checkpoint.pt", weights_only=True)["workers"]
    assert [(w["gate"]["step"], w["gate"]["gate"]["count"]) for w in gates] == [(300, 300)] * 2, "each worker's quantile gate went on from the checkpoint"


# ------------------------------------------------------------------ in process
def _interrupted(run_dir, stop_at, **kwargs) -> DAggerTrainer:
    """A run that stops after ``stop_at`` frames, checkpointed as train() does."""
    partial = run_until(cartpole_trainer(run_dir, **kwargs), stop_at)
    assert 0 < partial.result.frames < partial.total_frames
    return partial


def _assert_same_training(reference: DAggerTrainer, resumed: DAggerTrainer) -> None:
    assert resumed.result.frames == reference.result.frames
    assert resumed.result.labels_per_batch == reference.result.labels_per_batch
    assert resumed.result.expert_labels == reference.result.expert_labels
    assert resumed.result.episode_lengths == reference.result.episode_lengths
    a, b = reference.dataset[:], resumed.dataset[:]
    assert torch.equal(a["collection_step"], b["collection_step"])
    assert b["collection_step"].unique().numel() == len(b)
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(a["label"], b["label"])
    probe = TensorDict(observation=torch.randn(16, 4, generator=torch.Generator().manual_seed(1)) * 0.05, batch_size=[16])
    torch.testing.assert_close(reference.learner.policy(probe.clone())["loc"], resumed.learner.policy(probe.clone())["loc"])


@pytest.mark.slow
def test_resume_with_random_actions_gives_the_same_run(tmp_path):
    reference = cartpole_trainer(tmp_path / "a", frames=420, random_action_prob=0.3)
    reference.train()
    labels_after_the_kill = sum(reference.result.labels_per_batch[240 // 30:])
    assert labels_after_the_kill > 0, "the test needs labels after the interruption"
    noise = [t for t in reference.env.transform.transforms if isinstance(t, RandomActionTransform)]
    assert len(noise) == 1

    _interrupted(tmp_path / "b", 240, frames=420, random_action_prob=0.3)
    resumed = cartpole_trainer(tmp_path / "b", frames=420, random_action_prob=0.3, resume=True)
    resumed.train()
    _assert_same_training(reference, resumed)


def test_random_action_generator_is_in_the_state_dict():
    env = make_cartpole_env(max_steps=100, seed=0, random_action_prob=0.5)
    noise = next(t for t in env.transform.transforms if isinstance(t, RandomActionTransform))
    env.rollout(7)
    state = env.transform.state_dict()
    extra = [k for k in state if k.endswith("_extra_state")]
    assert len(extra) == 1 and state[extra[0]].dtype == torch.uint8
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    draws = torch.rand(5, generator=noise._generator)

    fresh = make_cartpole_env(max_steps=100, seed=0, random_action_prob=0.5)
    fresh.transform.load_state_dict(state)
    fresh_noise = next(t for t in fresh.transform.transforms if isinstance(t, RandomActionTransform))
    assert torch.equal(torch.rand(5, generator=fresh_noise._generator), draws)

    # written and read as a checkpoint is: torch.save, torch.load(weights_only=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    assert torch.equal(torch.load(buffer, weights_only=True)[extra[0]], state[extra[0]])


def test_a_state_dict_without_the_generator_still_loads_with_a_warning():
    noise = RandomActionTransform(0.3, seed=1)
    before = noise._generator.get_state()
    with pytest.warns(UserWarning, match="no random-action generator state"):
        noise.load_state_dict({})
    assert torch.equal(noise._generator.get_state(), before)
    with pytest.raises(ValueError, match="extra state"):
        noise.load_state_dict({"_extra_state": 3})


def test_a_save_killed_between_its_renames_is_finished_on_resume(tmp_path, monkeypatch):
    reference = cartpole_trainer(tmp_path / "a", frames=300)
    reference.train()
    saved = [30 * (i + 1) for i, n in enumerate(reference.result.labels_per_batch) if n > 0]
    assert len(saved) >= 2

    killed = RuntimeError("killed between the renames")
    commit = checkpoint_module._commit

    def dying_commit(tmp, current):
        if torch.load(tmp / "checkpoint.pt", weights_only=True)["result"]["frames"] >= saved[1]:
            raise killed
        commit(tmp, current)

    monkeypatch.setattr(checkpoint_module, "_commit", dying_commit)
    with pytest.raises(RuntimeError, match="killed between the renames"):
        cartpole_trainer(tmp_path / "b", frames=300).train()
    monkeypatch.setattr(checkpoint_module, "_commit", commit)
    assert not (tmp_path / "b" / "checkpoint").exists() and (tmp_path / "b" / "checkpoint.prev").exists()

    with pytest.warns(UserWarning, match="interrupted the last checkpoint write"):
        resumed = cartpole_trainer(tmp_path / "b", frames=300, resume=True)
    assert resumed.checkpoint.frames == saved[1]
    resumed.train()
    _assert_same_training(reference, resumed)


def test_an_incomplete_first_save_is_no_checkpoint(tmp_path):
    cartpole_trainer(tmp_path, frames=60).train()
    (tmp_path / "checkpoint").rename(tmp_path / "checkpoint.tmp")
    (tmp_path / "checkpoint.tmp" / "COMPLETE").unlink()  # killed before the new checkpoint was whole
    shutil.rmtree(tmp_path / "checkpoint.prev", ignore_errors=True)
    with pytest.raises(CheckpointError, match="No usable checkpoint"):
        load_checkpoint(tmp_path)
    assert not (tmp_path / "checkpoint").exists(), "an incomplete write must not be put in place"


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names fsynced files through /proc")
def test_checkpoint_write_is_atomic_and_keeps_the_previous(tmp_path, monkeypatch):
    """The file is fsynced before the rename, the rename is os.replace, the previous one is kept."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(checkpoint_module.os, "fsync", lambda fd: (events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}"))), real_fsync(fd))[1])
    monkeypatch.setattr(checkpoint_module.os, "replace", lambda a, b: (events.append(("replace", Path(a).name, Path(b).name)), real_replace(a, b))[1])
    state = {"format": "torchrl-devdagger-checkpoint", "result": {"frames": 1}}
    checkpoint_module.save_checkpoint(tmp_path, state)
    checkpoint_module.save_checkpoint(tmp_path, {**state, "result": {"frames": 2}})
    monkeypatch.undo()
    replaces = [e[1:] for e in events if e[0] == "replace"]
    assert replaces == [("checkpoint.tmp", "checkpoint"), ("checkpoint", "checkpoint.prev"), ("checkpoint.tmp", "checkpoint")]
    synced = [e[1] for e in events if e[0] == "fsync"]
    assert any(p.endswith("checkpoint.tmp/checkpoint.pt") for p in synced)
    assert any(p.endswith("checkpoint.tmp/COMPLETE") for p in synced)
    first_replace = events.index(("replace", "checkpoint.tmp", "checkpoint"))
    assert any(e[0] == "fsync" and e[1].endswith("checkpoint.tmp/checkpoint.pt") for e in events[:first_replace])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_checkpoint(tmp_path)[0]["result"]["frames"] == 2
    assert _frames_in(tmp_path / "checkpoint.prev") == 1
    assert not (tmp_path / "checkpoint.tmp").exists()
