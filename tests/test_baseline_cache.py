"""evaluation.BaselineCache and `evaluation.baseline_cache`: the baselines evaluated once, read back unchanged."""
from __future__ import annotations

import json
import math

import pytest

from builders import recipe_cfg, run_recipe

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.evaluation import BaselineCache, summarize

FIELDS = {"task": {"name": "cartpole"}, "seeds": (10, 11), "commit": "abc123"}


def _counting(lengths):
    calls = []

    def evaluate():
        calls.append(1)
        return summarize(lengths, returns=[float(x) for x in lengths])

    return evaluate, calls


def test_a_stored_evaluation_is_read_back_instead_of_evaluated_again(tmp_path):
    evaluate, calls = _counting([200, 150])
    first = BaselineCache(tmp_path, FIELDS).get("expert", evaluate)
    cache = BaselineCache(tmp_path, FIELDS)  # a later run: a new object, the same folder and fields
    again = cache.get("expert", evaluate)
    assert len(calls) == 1 and cache.hits == ["expert"]
    assert again.episode_lengths == first.episode_lengths == [200, 150] and again.returns == [200.0, 150.0]
    # another baseline, other seeds or another commit is another evaluation
    for name, fields in (("random", FIELDS), ("expert", {**FIELDS, "seeds": (12, 13)}), ("expert", {**FIELDS, "commit": "def456"})):
        other, other_calls = _counting([7])
        assert BaselineCache(tmp_path, fields).get(name, other).episode_lengths == [7] and other_calls == [1]
    assert len(list(tmp_path.glob("*.json"))) == 4 and not list(tmp_path.glob("*.tmp"))


def test_without_a_folder_every_call_evaluates(tmp_path):
    evaluate, calls = _counting([5])
    cache = BaselineCache(None, FIELDS)
    cache.get("expert", evaluate), cache.get("expert", evaluate)
    assert len(calls) == 2 and cache.hits == [] and cache.path("expert") is None
    with pytest.raises(ValueError, match="directory"):
        BaselineCache("", FIELDS)


@pytest.mark.parametrize("damage", ["not json", "nan", "other fields", "no stats"])
def test_a_damaged_or_foreign_entry_is_evaluated_again_and_rewritten(tmp_path, damage):
    evaluate, calls = _counting([100, 90])
    cache = BaselineCache(tmp_path, FIELDS)
    cache.get("expert", evaluate)
    path = cache.path("expert")
    entry = json.loads(path.read_text())
    if damage == "not json":
        path.write_text("{truncated")
    elif damage == "nan":
        entry["stats"]["returns"] = [math.nan, 90.0]
        path.write_text(json.dumps(entry))
    elif damage == "other fields":
        entry["fields"]["commit"] = "somewhere else"
        path.write_text(json.dumps(entry))
    else:
        del entry["stats"]
        path.write_text(json.dumps(entry))
    again = BaselineCache(tmp_path, FIELDS)
    if damage == "other fields":
        stats = again.get("expert", evaluate)
    else:
        with pytest.warns(UserWarning, match="computing 'expert' again"):
            stats = again.get("expert", evaluate)
    assert len(calls) == 2 and again.hits == [] and stats.returns == [100.0, 90.0]
    assert json.loads(path.read_text())["stats"]["returns"] == [100.0, 90.0]  # rewritten, readable again


def test_the_config_field_takes_a_folder_or_null():
    assert RecipeConfig.from_dict(recipe_cfg()).evaluation.baseline_cache is None
    for bad in ("", 3):
        with pytest.raises(ValueError, match="evaluation.baseline_cache"):
            RecipeConfig.from_dict(recipe_cfg(evaluation={"baseline_cache": bad}))


def test_a_run_reading_the_cached_baselines_gives_the_same_results(tmp_path):
    cfg = recipe_cfg(f"evaluation.baseline_cache={tmp_path / 'baselines'}", "diagnostics.episodes=2")
    first = run_recipe(cfg, tmp_path / "first")
    second = run_recipe(cfg, tmp_path / "second")
    plain = run_recipe(recipe_cfg("diagnostics.episodes=2"), tmp_path / "plain")
    assert first["baselines_cached"] == [] and second["baselines_cached"] == ["expert", "random", "heldout"]
    assert plain["baselines_cached"] == []
    for key in ("expert", "random", "novice", "normalized_score", "expert_labels", "calibration"):
        assert second[key] == first[key] == plain[key], key
    # a different evaluation protocol is another entry, not the stored one
    other = run_recipe(recipe_cfg(f"evaluation.baseline_cache={tmp_path / 'baselines'}", "protocol.eval_episodes=3"),
                       tmp_path / "other")
    assert other["baselines_cached"] == [] and len(other["expert"]["episode_lengths"]) == 3
    assert len(list((tmp_path / "baselines").glob("*.json"))) == 4 and len(list((tmp_path / "baselines").glob("*.pt"))) == 1


def test_states_are_stored_as_tensors_and_read_back_equal(tmp_path):
    import torch
    from tensordict import TensorDict

    calls = []

    def collect():
        calls.append(1)
        return TensorDict({"observation": torch.arange(6.0).reshape(3, 2), ("next", "pixels"): torch.ones(3, 2, 4, 4, dtype=torch.uint8),
                           "episode": torch.tensor([0, 0, 1])}, batch_size=[3])

    first = BaselineCache(tmp_path, FIELDS).get_states("heldout", collect, extra={"seeds": [1, 2]})
    cache = BaselineCache(tmp_path, FIELDS)
    again = cache.get_states("heldout", collect, extra={"seeds": [1, 2]})
    assert calls == [1] and cache.hits == ["heldout"] and again.batch_size == torch.Size([3])
    assert (again == first).all() and again["next", "pixels"].dtype == torch.uint8
    cache.get_states("heldout", collect, extra={"seeds": [3, 4]})  # other seeds: collected
    assert calls == [1, 1]
    # a file that is not the cache's (or holds a non-finite state) is collected again, with a warning
    path = cache.path("heldout", {"seeds": [1, 2]}, suffix=".pt")
    entry = torch.load(path, weights_only=True)
    entry["values"][0] = torch.full((3, 2), math.nan)
    torch.save(entry, path)
    with pytest.warns(UserWarning, match="computing 'heldout' again"):
        states = BaselineCache(tmp_path, FIELDS).get_states("heldout", collect, extra={"seeds": [1, 2]})
    assert calls == [1, 1, 1] and bool(torch.isfinite(states["observation"]).all())
    path.write_bytes(b"not a torch file")
    with pytest.warns(UserWarning, match="not a readable entry"):
        BaselineCache(tmp_path, FIELDS).get_states("heldout", collect, extra={"seeds": [1, 2]})
    assert len(calls) == 4
