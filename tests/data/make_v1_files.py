"""Writes the files of ``tests/data/v1/`` with the code of commit 3d9627a (before the redesign).

Run at that commit (``git worktree add /tmp/v1 3d9627a && PYTHONPATH=/tmp/v1 python tests/data/make_v1_files.py``):
a state novice (``novice_state.pt``), a small visual novice (``novice_pixels.pt``), the predictions
of both at fixed probe inputs (``predictions.pt``) and the checkpoint of a DAgger run interrupted
after 120 of 240 steps (``run/checkpoint``, ``run/checkpoint.prev``). ``tests/test_compat.py``
loads them with the current code.
"""
import shutil
import sys
from pathlib import Path

import torch

from torchrl_devdagger.dagger import DAggerTrainer, ExpertQueryTransform, GPLearner, LabelledReplayBuffer, UncertaintyGate
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.experts import PIDExpert
from torchrl_devdagger.modules import FeatureScaling, GPPolicy, PixelEncoder

out = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent / "v1")
shutil.rmtree(out, ignore_errors=True)
out.mkdir(parents=True)
gen = torch.Generator().manual_seed(0)

# a state novice, as the recipe's: GP on (theta*100, theta_dot*10), linear mean through the origin
state = GPPolicy(2, 1, feature=FeatureScaling([2, 3], [100.0, 10.0]), obs_shape=(4,), action_mapping="discrete",
                 mean="linear", mean_bias=False, input_normalization="none", target_scale=0.004, capacity=200)
X = torch.randn(40, 4, generator=gen) * 0.05
state.set_data(X, (0.1 * X[:, 2:3] + 0.5 * X[:, 3:4]).double())
state.fit()
state.save(out / "novice_state.pt")

# a small visual novice: 16x16 stacks, the paper's encoder with a state head, trained with the GP
torch.manual_seed(0)
encoder = PixelEncoder(2, image_size=16, blocks=2, state_head_dim=2)
pixels = GPPolicy(2, 1, in_keys=["pixels"], feature=encoder, obs_shape=(6, 16, 16), action_mapping="discrete", capacity=64)
P = torch.rand(30, 6, 16, 16, generator=gen)
pixels.set_data(P, P.mean((1, 2, 3)).unsqueeze(-1))
pixels.fit(train_feature=True, max_iterations=5, batch_size=16, seed=0)
pixels.save(out / "novice_pixels.pt")

probe_state = torch.randn(8, 4, generator=gen) * 0.05
probe_pixels = torch.rand(4, 6, 16, 16, generator=gen)
torch.save({"probe_state": probe_state, "state": state.predict(probe_state),
            "probe_pixels": probe_pixels, "pixels": pixels.predict(probe_pixels)}, out / "predictions.pt")

# a run's checkpoints, interrupted after 120 of 240 steps (refits every 30)
torch.manual_seed(0)
env = make_cartpole_env(max_steps=100, seed=0)
env.append_transform(ExpertQueryTransform(PIDExpert(), UncertaintyGate(0.7)))
learner = GPLearner(GPPolicy(2, 1, feature=FeatureScaling([2, 3], [100.0, 10.0]), obs_shape=(4,), action_mapping="discrete"))
trainer = DAggerTrainer(env, learner, LabelledReplayBuffer(1000), total_frames=240, refit_every=30, progress=False,
                        run_dir=out / "run")
collector = trainer._make_collector(240)
for data in collector:
    if trainer._process_batch(data):
        trainer.save(collector)
    if trainer.result.frames >= 120:
        break
collector.shutdown()
print("wrote", sorted(p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()))
