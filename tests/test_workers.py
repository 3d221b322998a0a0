"""Scale-out: the DAgger loop on TorchRL's multi-process and Ray collectors, the novice synced to every worker."""
from __future__ import annotations

import json
import pickle

import pytest
import torch

from builders import QUICK, make_trainer, recipe_cfg, run_recipe
from torchrl_devdagger.config import CollectorConfig, RecipeConfig, collection_batch
from torchrl_devdagger.dagger import DAggerTrainer, LabelledReplayBuffer, load_checkpoint, worker_query_states
from torchrl_devdagger.factories import make_learner, make_training_env_fns, training_env_seeds

PROTOCOL = {"name": "paper", "max_steps": 100, "eval_random_action_prob": 0.2, "eval_episodes": 2,
            "train_frames": 120, "bc_demo_steps": 30}
GATE = {"name": "uncertainty", "alpha": 0.7, "std": "predictive", "warmup_steps": 5}


class RecordingTrainer(DAggerTrainer):
    """Before storing each batch, predicts its states with the trainer's novice (as last synced).

    A worker that acted with that novice wrote the same ``loc`` and ``scale``; a worker with a
    stale copy (the prior, or an older fit) did not.
    """

    checks: list

    def store(self, data):
        workers = self.num_envs
        per_worker = data.reshape(workers, -1)
        with torch.no_grad():
            expected = self.learner.policy(per_worker.select("observation").clone())
        self.checks.append({
            "num_data": int(self.learner.module.num_data),
            "fits": int(self.learner.module.num_fits),
            "loc_error": (expected["loc"] - per_worker["loc"]).abs().reshape(workers, -1).amax(-1).tolist(),
            "scale_error": (expected["scale"] - per_worker["scale"]).abs().reshape(workers, -1).amax(-1).tolist(),
            "scale": per_worker["scale"].reshape(workers, -1).mean(-1).tolist(),
        })
        return super().store(data)


def _recording_run(backend: str, workers: int = 2, frames: int = 130) -> RecordingTrainer:
    """The recipe's worker fleet (one env per worker) and novice, under a RecordingTrainer."""
    # batches of 10 env steps (5 per worker), refits every 30: labels reach the workers by
    # conditioning at the end of a batch, and by refits
    torch.manual_seed(0)
    cfg = RecipeConfig.from_dict({"protocol": PROTOCOL, "gate": GATE, "novice": {"kind": "gp", "features": "paper", "mean": "constant", "mirror": False},
                                  "collector": {"num_workers": workers, "backend": backend, "total_frames": frames}})
    learner = make_learner(cfg.novice, env=cfg.env, device="cpu", seed=0)
    dataset = LabelledReplayBuffer(max_size=frames, input_keys=["observation"])
    trainer = make_trainer(make_training_env_fns(cfg), learner, dataset, total_frames=frames, refit_every=30,
                           trainer_class=RecordingTrainer, backend=backend,
                           ray_init_config={"num_cpus": workers, "include_dashboard": False})
    assert trainer.num_envs == workers
    trainer.checks = []
    return trainer


def _assert_every_worker_acts_with_the_synced_novice(trainer, result):
    checks = trainer.checks
    assert len(checks) == result.frames // collection_batch(result.frames, 30, trainer.num_envs)
    for check in checks:
        assert max(check["loc_error"]) < 1e-5 and max(check["scale_error"]) < 1e-5, check
    # the novice did change under the workers: conditioned before the first refit, then refitted,
    # and its std fell from the prior's
    assert any(c["fits"] == 0 and c["num_data"] > 0 for c in checks), checks
    assert result.refits >= 1 and checks[-1]["fits"] >= 1 and checks[-1]["num_data"] == result.expert_labels
    first, last = checks[0]["scale"], checks[-1]["scale"]
    assert all(b < 0.5 * a for a, b in zip(first, last)), (first, last)
    # every worker's envs queried (warm-up), and every label is stored once
    assert all(n >= GATE["warmup_steps"] for n in result.labels_per_env)
    steps = trainer.dataset[:]["collection_step"]
    assert len(trainer.dataset) == result.expert_labels == len(set(steps.tolist()))


@pytest.mark.slow
def test_every_worker_acts_with_the_refitted_novice_multiprocessing():
    trainer = _recording_run("multiprocessing")
    result = trainer.train()
    assert not trainer.in_process and result.num_envs == 2 and result.frames == 130
    _assert_every_worker_acts_with_the_synced_novice(trainer, result)


@pytest.mark.slow
def test_ray_collector_runs_the_loop_on_a_local_ray_instance():
    ray = pytest.importorskip("ray")
    trainer = _recording_run("ray")
    try:
        result = trainer.train()
    finally:
        if ray.is_initialized():
            ray.shutdown()
    _assert_every_worker_acts_with_the_synced_novice(trainer, result)


# The recipe runs here: builders.QUICK, 120 steps, no baselines' evaluation; the collector options as plain values.
WORKER_RUN = ("collector.total_frames=120", "evaluation.baselines=false")


@pytest.mark.slow
def test_recipe_runs_on_two_workers_and_on_ray(tmp_path):
    results = run_recipe(recipe_cfg(*WORKER_RUN, base=QUICK, collector=dict(num_workers=2)), tmp_path / "mp")
    train = results["train"]
    assert train["num_workers"] == 2 and train["backend"] == "multiprocessing" and train["num_envs"] == 2
    assert train["env_seeds"] == training_env_seeds(0, 2) and sum(train["labels_per_env"]) == results["expert_labels"]
    assert train["frames"] == 120 and results["novice"]["episode_lengths"]
    assert json.loads((tmp_path / "mp" / "results.json").read_text())["train"]["num_workers"] == 2

    ray = pytest.importorskip("ray")
    try:
        on_ray = run_recipe(recipe_cfg(*WORKER_RUN, base=QUICK, collector=dict(num_workers=2, backend="ray")), tmp_path / "ray")
    finally:
        if ray.is_initialized():
            ray.shutdown()
    assert on_ray["train"]["backend"] == "ray"
    # the same seeds, the same synced novice: Ray collects what the multi-process collector does
    assert on_ray["train"]["labels_per_batch"] == train["labels_per_batch"]
    assert on_ray["novice"]["episode_lengths"] == results["novice"]["episode_lengths"]


def test_worker_env_factories_pickle_and_seed_their_share_of_the_fleet():
    cfg = RecipeConfig.from_dict({"protocol": PROTOCOL, "gate": GATE, "seed": 3,
                                  "collector": {"num_workers": 3, "num_envs": 2, "total_frames": 120}})
    fns = make_training_env_fns(cfg)
    fns = pickle.loads(pickle.dumps(fns))  # spawn pickles them
    assert [fn.keywords["seeds"] for fn in fns] == [[3000, 3001], [3002, 3003], [3004, 3005]]
    assert len({fn.keywords["gate_seed"] for fn in fns}) == 3
    env = fns[1]()
    try:
        assert tuple(env.batch_size) == (2,)
        reset = env.reset()
        assert reset["observation"].shape == (2, 4)
    finally:
        env.close()


@pytest.mark.parametrize(
    "collector,field",
    [
        ({"num_workers": 0}, "collector.num_workers"),
        ({"num_workers": "two"}, "collector.num_workers"),
        ({"num_workers": 2, "backend": "mpi"}, "collector.backend"),
        ({"ray_address": "auto"}, "collector.ray_address"),
        ({"backend": "ray", "ray_address": 7}, "collector.ray_address"),
        ({"num_workers": 7}, "collector.num_workers=7"),  # 120 frames do not split over 7 envs
        ({"num_workers": 300}, "collector.num_workers"),
    ],
)
def test_bad_worker_options_fail_early_naming_the_field(collector, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        RecipeConfig.from_dict(recipe_cfg(*WORKER_RUN, base=QUICK, collector=collector))


def test_ray_address_reaches_ray_init():
    assert CollectorConfig(backend="ray", ray_address="auto", num_workers=4).ray_init_config == {"address": "auto"}
    local = CollectorConfig(backend="ray", num_workers=4).ray_init_config
    assert local["num_cpus"] == 4
    assert CollectorConfig(num_workers=4).ray_init_config is None


@pytest.mark.slow
def test_one_ray_worker_runs_checkpoints_and_resumes_with_its_gate(tmp_path):
    ray = pytest.importorskip("ray")
    cfg = RecipeConfig.from_dict({"protocol": PROTOCOL, "gate": GATE, "collector": {"num_workers": 1, "backend": "ray", "total_frames": 120},
                                  "novice": {"kind": "gp", "features": "paper", "mean": "constant", "mirror": False}})

    def build(resume: bool) -> DAggerTrainer:
        torch.manual_seed(0)
        learner = make_learner(cfg.novice, env=cfg.env, device="cpu", seed=0)
        return make_trainer(make_training_env_fns(cfg, resumes=int(resume)), learner, LabelledReplayBuffer(120), total_frames=120,
                            refit_every=30, run_dir=tmp_path, resume=resume, backend="ray",
                            ray_init_config={"num_cpus": 1, "include_dashboard": False})

    try:
        first = build(False)
        for data in first.collector:
            first.store(data)
            if first.refit_due():
                first.refit()
                first.sync()
                first.save()
            if first.frames >= 60:
                break
        first.collector.shutdown()
        saved = load_checkpoint(tmp_path)[0]
        with pytest.warns(UserWarning, match="from the next episode start, not bit-exactly"):
            second = build(True)
        assert [w["gate"]["step"] for w in worker_query_states(second.collector)] == [saved["result"]["frames"]]
        assert second.learner.module.n_data == first.learner.module.n_data > 0
        second.train()
    finally:
        if ray.is_initialized():
            ray.shutdown()
    state = load_checkpoint(tmp_path)[0]
    assert not state["in_process"] and state["num_workers"] == 1 and state["workers"][0]["gate"]["step"] == 120
    rows = second.dataset[:]
    assert rows["collection_step"].unique().numel() == len(rows) == second.result.expert_labels
    assert state["resume_exact"] is False and second.frames == 120