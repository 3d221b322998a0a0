"""Files written before the redesign (commit 3d9627a, ``tests/data/v1/``) load and resume with the current code."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from builders import cartpole_gp, make_trainer, query_env
from torchrl_devdagger.dagger import GPLearner, LabelledReplayBuffer
from torchrl_devdagger.modules import GPPolicy, PixelEncoder

V1 = Path(__file__).parent / "data" / "v1"


@pytest.mark.parametrize("name,probe", [("state", "probe_state"), ("pixels", "probe_pixels")])
def test_novices_saved_before_the_redesign_load_and_predict_as_they_did(name, probe):
    expected = torch.load(V1 / "predictions.pt", weights_only=True)
    novice = GPPolicy.load(V1 / f"novice_{name}.pt")
    if name == "pixels":  # the encoder is rebuilt from the file, through the feature registry
        assert isinstance(novice.feature, PixelEncoder) and novice.feature.state_head is not None
    for got, want in zip(novice.predict(expected[probe]), expected[name]):
        torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)


def test_a_file_of_a_newer_format_is_refused_naming_the_versions(tmp_path):
    payload = torch.load(V1 / "novice_state.pt", weights_only=True)
    payload["format_version"] = 99
    torch.save(payload, tmp_path / "future.pt")
    with pytest.raises(ValueError, match=r"format version 99, newer than this library's \(1\); upgrade"):
        GPPolicy.load(tmp_path / "future.pt")


def test_a_run_checkpointed_before_the_redesign_resumes_exactly(tmp_path):
    """The checkpoint of a run stopped after 120 of 240 steps by the old trainer (its collector's carrier saved
    under ``"carrier"``) resumes with the new one to the run an uninterrupted new trainer makes."""
    def trainer(run_dir, **kwargs):
        torch.manual_seed(0)
        return make_trainer(query_env(), GPLearner(cartpole_gp()), LabelledReplayBuffer(1000), total_frames=240,
                            refit_every=30, run_dir=run_dir, **kwargs)

    reference = trainer(tmp_path / "reference")
    reference.train()
    shutil.copytree(V1 / "run", tmp_path / "old")
    resumed = trainer(tmp_path / "old", resume=True)
    assert resumed.checkpoint.frames == 120 and "carrier" in resumed.checkpoint.state["env"]
    resumed.train()
    assert resumed.result.frames == 240
    assert resumed.result.labels_per_batch == reference.result.labels_per_batch
    assert resumed.result.episode_lengths == reference.result.episode_lengths
    a, b = reference.dataset[:], resumed.dataset[:]
    assert torch.equal(a["collection_step"], b["collection_step"]) and torch.equal(a["label"], b["label"])
    probe = TensorDict(observation=torch.randn(16, 4, generator=torch.Generator().manual_seed(1)) * 0.05, batch_size=[16])
    torch.testing.assert_close(reference.learner.policy(probe.clone())["loc"], resumed.learner.policy(probe.clone())["loc"])
