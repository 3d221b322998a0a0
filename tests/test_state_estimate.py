"""The state-estimate novice: a CNN regressed onto the scaled state, the GP on its estimate, the frames it keeps."""
from __future__ import annotations

import os

import pytest
import torch
from tensordict import TensorDict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from builders import compose, paper_feature, run_recipe
from torchrl_devdagger.config import EncoderConfig
from torchrl_devdagger.dagger import FrameStore, GPLearner, StateEstimateLearner, flip_width
from torchrl_devdagger.modules import GPPolicy, PixelEncoder, fit_state_estimator, state_estimate_error


def _blob_frames(n: int, size: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames of a bright square whose column and row are the two targets (an odd map under a left-right flip)."""
    g = torch.Generator().manual_seed(seed)
    cols = torch.randint(2, size - 3, (n,), generator=g)
    rows = torch.randint(2, size - 3, (n,), generator=g)
    frames = torch.zeros(n, 6, size, size)
    for i in range(n):
        frames[i, :, rows[i] : rows[i] + 2, cols[i] : cols[i] + 2] = 1.0
    centre = (size - 2) / 2
    targets = torch.stack([(cols.float() - centre), (rows.float() - centre)], 1)
    return frames, targets


def _encoder(size: int = 16) -> PixelEncoder:
    torch.manual_seed(0)
    return PixelEncoder(2, image_size=size, blocks=2)


def test_fit_state_estimator_learns_the_map_and_fixes_the_input_statistics():
    frames, targets = _blob_frames(256)
    test_frames, test_targets = _blob_frames(128, seed=1)
    encoder = _encoder()
    before = state_estimate_error(encoder, test_frames, test_targets)
    result = fit_state_estimator(encoder, frames, targets, steps=300, batch_size=32, lr=3e-3,
                                 generator=torch.Generator().manual_seed(0))
    after = state_estimate_error(encoder, test_frames, test_targets)
    assert result.success and result.steps == 300 and result.frames == 256
    assert bool(encoder.input_statistics_set) and not encoder.training
    assert all(a < 0.5 * b for a, b in zip(after.tolist(), before.tolist()))  # held-out error at least halved
    assert result.rmse[0] < result.initial_rmse[0]
    # uint8 frames are read as /255: the same frames give the same estimate
    torch.testing.assert_close(encoder((frames[:4] * 255).to(torch.uint8).float() / 255), encoder(frames[:4]))


def test_fit_state_estimator_refuses_bad_data_and_restores_weights_on_a_non_finite_loss():
    frames, targets = _blob_frames(16)
    encoder = _encoder()
    with pytest.raises(ValueError, match="non-finite"):
        fit_state_estimator(encoder, frames, torch.full_like(targets, float("nan")))
    with pytest.raises(ValueError, match="same n"):
        fit_state_estimator(encoder, frames, targets[:3])
    with pytest.raises(ValueError, match="steps"):
        fit_state_estimator(encoder, frames, targets, steps=-1)
    with pytest.raises(ValueError, match="lr"):
        fit_state_estimator(encoder, frames, targets, lr=0.0)
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    result = fit_state_estimator(encoder, frames, targets * 1e30, steps=3, lr=1e3)  # the squared error overflows
    assert not result.success and "non-finite" in result.message
    for name, value in encoder.state_dict().items():
        torch.testing.assert_close(value, before[name])


def test_frame_store_keeps_the_newest_frames_as_uint8_and_round_trips():
    store = FrameStore(5)
    frames = torch.rand(3, 6, 4, 4)
    store.extend(frames, torch.arange(3.0).reshape(3, 1))
    stored, targets = store.data()
    assert stored.dtype == torch.uint8 and len(store) == 3
    assert (stored.float() / 255 - frames).abs().max() <= 0.5 / 255 + 1e-6
    store.extend(torch.rand(4, 6, 4, 4), torch.arange(3.0, 7.0).reshape(4, 1))
    assert len(store) == 5 and store.seen == 7
    assert sorted(store.data()[1].reshape(-1).tolist()) == [2.0, 3.0, 4.0, 5.0, 6.0]  # the two oldest dropped
    copy = FrameStore(5)
    copy.load_state_dict(store.state_dict())
    assert copy.seen == 7 and torch.equal(copy.data()[0], store.data()[0])
    with pytest.raises(ValueError, match="non-finite"):
        store.extend(torch.rand(1, 6, 4, 4), torch.tensor([[float("inf")]]))
    with pytest.raises(ValueError, match="max_frames"):
        FrameStore(0)


def _learner(**kwargs) -> StateEstimateLearner:
    gp = GPPolicy(2, 1, in_keys=["pixels"], feature=_encoder(), obs_shape=(6, 16, 16), capacity=400,
                  mean="linear", mean_bias=False, target_scale=0.004, action_mapping="discrete",
                  input_normalization="none")
    return StateEstimateLearner(gp, state_transform=paper_feature(), estimator_options={"steps": 20, "batch_size": 16},
                                **kwargs)


def _steps(n: int, seed: int = 0) -> TensorDict:
    frames, targets = _blob_frames(n, seed=seed)
    state = torch.zeros(n, 4)
    state[:, 2], state[:, 3] = targets[:, 0] / 100, targets[:, 1] / 10  # scaled by the paper feature: the targets
    return TensorDict(pixels=frames, observation=state, batch_size=[n])


def test_state_estimate_learner_trains_its_encoder_on_every_frame_seen_on_a_growth_schedule():
    learner = _learner(mirror=True, feature_growth=2.0)
    assert learner.refit_wanted() is False  # nothing seen yet
    steps = _steps(40)
    learner.observe(steps)
    assert learner.refit_wanted() is True
    labels = torch.randn(10, 1) * 0.004
    info = learner.refit(steps["pixels"][:10], labels)
    assert info["estimator_fit"] == 1.0 and info["estimator_ok"] == 1.0 and "estimator_rmse_1" in info
    assert learner.last_estimator_fit.frames == 80  # 40 frames seen, with their mirror images
    assert learner.module.n_data == 20  # the labels and their mirrors, not the unlabelled frames
    assert learner.refit_wanted() is False
    learner.observe(_steps(30, seed=1))  # 70 frames seen: below twice the 40 of the last fit
    assert learner.refit_wanted() is False and "estimator_fit" not in learner.refit(steps["pixels"][:10], labels)
    learner.observe(_steps(10, seed=2))
    assert learner.refit_wanted() is True
    # the GP reads the encoder's estimate: its inputs are the feature of the frames
    x = steps["pixels"][:4]
    torch.testing.assert_close(learner.module.transform_inputs(x), learner.module.feature(x).double())
    # a checkpoint round trip keeps the frames and the schedule
    fresh = _learner(mirror=True, feature_growth=2.0)
    fresh.load_state_dict(learner.state_dict())
    assert fresh.store.seen == 80 and fresh.refit_wanted() is True and fresh._estimator_fits == 1
    with pytest.raises(ValueError, match="train_feature"):
        _learner(train_feature="sometimes")


def test_a_late_first_fit_catches_up_to_the_steps_per_frame():
    learner = _learner(steps_per_frame=2.0)  # at least 20 steps a fit (the options), 2 per frame seen over the run
    learner.observe(_steps(40))
    learner.refit(_steps(40)["pixels"][:5], torch.zeros(5, 1))
    assert learner.last_estimator_fit.steps == 80
    learner.observe(_steps(25, seed=1))  # 65 frames: owed 130 - 80 = 50 steps
    learner.refit(_steps(40)["pixels"][:5], torch.zeros(5, 1))
    assert learner.last_estimator_fit.steps == 50 and learner.state_dict()["estimator_steps"] == 130
    fresh = _learner()
    fresh.observe(_steps(40))
    fresh.refit(_steps(40)["pixels"][:5], torch.zeros(5, 1))
    assert fresh.last_estimator_fit.steps == 20  # steps_per_frame=0: the options' steps


def test_estimator_draws_are_seeded_per_fit():
    def fit_once(seed):
        learner = _learner(seed=seed)
        learner.observe(_steps(40))
        learner.refit(_steps(40)["pixels"][:5], torch.zeros(5, 1))
        return learner.module.feature(_steps(4, seed=3)["pixels"])

    torch.manual_seed(1)
    a = fit_once(0)
    torch.manual_seed(2)  # the global RNG does not enter
    torch.testing.assert_close(fit_once(0), a)
    assert not torch.allclose(fit_once(1), a)


def test_encoder_objective_is_checked_and_selects_the_state_estimate_novice():
    from torchrl_devdagger.factories import make_learner

    with pytest.raises(ValueError, match="encoder.objective.*'supervised'"):
        EncoderConfig.from_dict({"objective": "supervised"})
    with pytest.raises(ValueError, match="encoder.state_weight=1.0 with encoder.objective=state_estimate"):
        EncoderConfig.from_dict({"objective": "state_estimate", "state_weight": 1.0})
    with pytest.raises(ValueError, match="encoder.estimator_steps"):
        EncoderConfig.from_dict({"estimator_steps": -3})
    cfg = compose("devdagger", ["env.from_pixels=true"])  # the default encoder of a visual run
    learner = make_learner(cfg["novice"], env=cfg["env"], encoder=cfg["encoder"], task=cfg["task"])
    assert isinstance(learner, StateEstimateLearner) and learner.mirror and learner.mirror_inputs is flip_width
    gp = learner.module
    # the state novice's GP (linear mean through the origin, fixed units) on the 2-d estimate; novice.pixels' capacity
    assert gp.input_dim == 2 and gp.feature.latent_dim == 2 and gp.mean == "linear" and gp.capacity == 2000
    torch.testing.assert_close(gp.lengthscale[0], torch.tensor([2.0, 4.0], dtype=torch.float64))
    assert gp.config()["outputscale_lower_bound"] is None and gp.config()["lengthscale_upper_bound"] == 100.0
    # novice.estimate overrides the state novice's options for this GP only
    tuned = compose("devdagger", ["env.from_pixels=true", "+novice.estimate.outputscale_lower_bound=0.25",
                                  "+novice.estimate.capacity=300"])
    gp = make_learner(tuned["novice"], env=tuned["env"], encoder=tuned["encoder"], task=tuned["task"]).module
    assert gp.config()["outputscale_lower_bound"] == 0.25 and gp.capacity == 300 and gp.mean == "linear"
    state = compose("devdagger", ["+novice.estimate.outputscale_lower_bound=0.25"])  # the state novice: not applied
    options = make_learner(state["novice"], env=state["env"], encoder=state["encoder"], task=state["task"]).module.config()
    assert options["outputscale_lower_bound"] is None and options["lengthscale_upper_bound"] == 100.0
    for override, message in (("outputscale_lower_bound=3.0", "novice.estimate.outputscale_lower_bound=3.0"),
                              ("+novice.estimate.ls=3.0", r"novice.estimate: unknown field\(s\) \['ls'\]")):
        bad = compose("devdagger", ["env.from_pixels=true", override if override[0] == "+" else f"+novice.estimate.{override}"])
        with pytest.raises(ValueError, match=message):
            make_learner(bad["novice"], env=bad["env"], encoder=bad["encoder"], task=bad["task"])
    plain = compose("devdagger", ["env.from_pixels=true", "encoder=state_aux"])
    assert type(make_learner(plain["novice"], env=plain["env"], encoder=plain["encoder"], task=plain["task"])) is GPLearner
    mlp = compose("devdagger", ["env.from_pixels=true", "encoder=state_estimate", "novice=mlp"])
    with pytest.raises(ValueError, match="needs a GP novice"):
        make_learner(mlp["novice"], env=mlp["env"], encoder=mlp["encoder"], task=mlp["task"])


@pytest.mark.slow
def test_state_estimate_recipe_refits_on_unlabelled_frames_and_saves_a_loadable_novice(tmp_path):
    overrides = [
        "protocol=paper", "env.from_pixels=true", "encoder=state_estimate", "encoder.estimator_steps=10",
        "collector.total_frames=60", "collector.refit_every=20", "gate=never", "gate.warmup_steps=10",
        "protocol.eval_episodes=1", "diagnostics.episodes=1", "progress=false", "logger=none",
        "evaluation.curve_points=[]",
    ]
    torch.manual_seed(0)
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    log = results["train"]["refit_log"]
    assert results["expert_labels"] == 10
    # the warm-up's labels refit at 20; then no label comes, yet the frames seen grew 1.5x by 40 and by 60: refits
    assert [e["frames"] for e in log] == [20, 40, 60] and all(e["dataset_size"] == 10 for e in log)
    assert results["calibration"]["n"] > 0
    rmse = results["calibration"]["state_estimate_rmse"]  # the estimate's error on the held-out frames, per feature
    assert len(rmse) == 2 and all(0 < v < 100 for v in rmse)
    novice = GPPolicy.load(tmp_path / "novice.pt")
    assert novice.feature.latent_dim == 2 and novice.n_data == 20
    frames = novice.get_data()[0][:3]
    loc, scale, _ = novice.predict(frames)
    assert loc.shape == (3, 1) and torch.isfinite(scale).all()


@pytest.mark.slow
def test_a_killed_state_estimate_run_resumes_to_the_same_result(tmp_path):
    """The kept frames and the estimator's schedule are in the checkpoint: a run killed after its checkpoint at
    60 frames and resumed ends as the uninterrupted run (results, dataset, novice weights)."""
    from builders import run_script
    from test_kill_resume import _killed_run, assert_same_run

    overrides = [
        "env.from_pixels=true", "env.frame_size=16", "encoder=state_estimate", "encoder.blocks=2",
        "encoder.estimator_steps=5", "novice.pixels.capacity=200", "collector.total_frames=90",
        "collector.refit_every=30", "gate=quantile", "gate.rate=0.2", "gate.warmup_steps=5",
        "diagnostics.episodes=0", "evaluation.baselines=false", "evaluation.curve_points=[]",
    ]
    reference = tmp_path / "reference"
    proc = run_script("devdagger", reference, *overrides)
    assert proc.returncode == 0, proc.stderr[-3000:]
    killed = _killed_run(tmp_path / "killed", 60, "after_save", overrides=overrides)
    assert killed.returncode != 0 and not (tmp_path / "killed" / "results.json").exists()
    resumed = run_script("devdagger", tmp_path / "unused", *overrides, f"resume={tmp_path / 'killed'}")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert_same_run(reference, tmp_path / "killed")


@pytest.mark.slow
def test_no_refit_before_the_first_label_even_when_the_encoder_wants_one(tmp_path):
    """A gate that has not asked yet (no warm-up) leaves the dataset empty at the first refit point: the encoder
    waits for a label instead of the run failing on an empty dataset."""
    overrides = [
        "protocol=paper", "env.from_pixels=true", "env.frame_size=16", "encoder.blocks=2", "encoder.estimator_steps=5",
        "novice.pixels.capacity=200", "collector.total_frames=60", "collector.refit_every=20", "gate=never",
        "gate.warmup_steps=0", "protocol.eval_episodes=1", "diagnostics.episodes=1", "progress=false", "logger=none",
        "evaluation.curve_points=[]", "evaluation.baselines=false",
    ]
    results = run_recipe(compose("devdagger", overrides), tmp_path)
    assert results["expert_labels"] == 0 and results["train"]["refits"] == 0 and results["train"]["frames"] == 60
    # the diagnostics measure the label-free novice too (they took the frames for training states once)
    assert results["calibration"]["n"] > 0 and len(results["calibration"]["state_estimate_rmse"]) == 2


def _row_frames(n: int, columns: tuple[int, int], size: int = 16, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames of a bright square whose row is the target, at a column drawn from ``columns`` (which it ignores)."""
    g = torch.Generator().manual_seed(seed)
    cols = torch.randint(columns[0], columns[1], (n,), generator=g)
    rows = torch.randint(2, size - 3, (n,), generator=g)
    frames = torch.zeros(n, 6, size, size)
    for i in range(n):
        frames[i, :, rows[i] : rows[i] + 2, cols[i] : cols[i] + 2] = 1.0
    return frames, (rows.float() - (size - 2) / 2).unsqueeze(-1)


def test_shift_sideways_moves_each_frame_and_repeats_its_edge():
    from torchrl_devdagger.modules.state_estimator import shift_sideways

    frames = torch.arange(2 * 6 * 4 * 5, dtype=torch.float32).view(2, 6, 4, 5)
    out = shift_sideways(frames, torch.tensor([2, -1]))
    torch.testing.assert_close(out[0, ..., 2:], frames[0, ..., :3])
    torch.testing.assert_close(out[0, ..., :2], frames[0, ..., :1].expand(6, 4, 2))
    torch.testing.assert_close(out[1, ..., :4], frames[1, ..., 1:])
    torch.testing.assert_close(out[1, ..., 4], frames[1, ..., 4])
    torch.testing.assert_close(shift_sideways(frames, torch.zeros(2, dtype=torch.long)), frames)


def test_estimator_shift_carries_a_position_free_target_to_columns_it_never_saw():
    """Trained on squares in columns 2-5 only, tested in columns 9-12: the sideways shift carries the row
    estimate over; without it the error there is larger."""
    frames, targets = _row_frames(256, (2, 6))
    far_frames, far_targets = _row_frames(128, (9, 13), seed=1)
    errors = {}
    for shift in (0, 6):
        torch.manual_seed(0)
        encoder = PixelEncoder(1, image_size=16, blocks=2)
        result = fit_state_estimator(encoder, frames, targets, steps=300, batch_size=32, lr=3e-3, shift=shift,
                                     generator=torch.Generator().manual_seed(0))
        assert result.success
        errors[shift] = state_estimate_error(encoder, far_frames, far_targets).item()
    assert errors[6] < 0.7 * errors[0], errors
    with pytest.raises(ValueError, match="shift"):
        fit_state_estimator(PixelEncoder(1, image_size=16, blocks=2), frames, targets, shift=-1)
    with pytest.raises(ValueError, match="encoder.estimator_shift"):
        EncoderConfig.from_dict({"objective": "state_estimate", "estimator_shift": -2})
    assert EncoderConfig.from_dict({"estimator_shift": 3}).estimator_options()["shift"] == 3


def _moving_patch_frames(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Two frames of a random static scene (a new one each sample) with a faint patch whose brightness
    changes between them; the target is that change: motion, a few percent of the scene's intensity."""
    g = torch.Generator().manual_seed(seed)
    scene = torch.rand(n, 3, 16, 16, generator=g)
    before, after = torch.rand(n, generator=g), torch.rand(n, generator=g)
    patch = torch.zeros(3, 16, 16)
    patch[:, 6:10, 6:10] = 0.1
    frames = torch.cat([scene + before[:, None, None, None] * patch, scene + after[:, None, None, None] * patch], 1)
    return frames, 10 * (after - before)[:, None]


def test_frame_differences_let_the_estimator_read_a_faint_motion():
    """The same fit with and without ``frame_differences``: the differences cancel the scene, so the held-out
    error of the motion falls well below the error of the plain CNN (2.8 -> 0.24 with these seeds)."""
    frames, targets = _moving_patch_frames(256)
    test_frames, test_targets = _moving_patch_frames(256, seed=1)
    errors = {}
    for differences in (False, True):
        torch.manual_seed(0)
        encoder = PixelEncoder(1, image_size=16, blocks=2, frame_differences=differences)
        result = fit_state_estimator(encoder, frames, targets, steps=300, batch_size=32, lr=3e-3,
                                     generator=torch.Generator().manual_seed(0))
        assert result.success
        errors[differences] = state_estimate_error(encoder, test_frames, test_targets).item()
    assert errors[True] < 0.3 * errors[False], errors
    assert errors[True] < 0.25 * float(test_targets.std())  # and it reads the motion, not only less badly


def test_encoder_frame_differences_is_checked_and_reaches_the_encoder():
    from torchrl_devdagger.config import EnvConfig
    from torchrl_devdagger.config.recipe import check_encoder_frames
    from torchrl_devdagger.factories import make_pixel_encoder

    with pytest.raises(ValueError, match="encoder.frame_differences"):
        EncoderConfig.from_dict({"frame_differences": "sometimes"})
    cfg = EncoderConfig.from_dict({"frame_differences": True})
    with pytest.raises(ValueError, match=r"encoder.frame_differences=true with env.frames=1"):
        check_encoder_frames(cfg, EnvConfig.from_dict({"from_pixels": True, "frames": 1}))
    env = EnvConfig.from_dict({"from_pixels": True, "frames": 3, "previous_action": True})
    encoder = make_pixel_encoder(cfg, env, action_planes=1)
    assert (encoder.frames, encoder.in_channels, encoder.conv_in_channels) == (3, 10, 16)
    assert make_pixel_encoder(EncoderConfig(), env, action_planes=1).conv_in_channels == 10
