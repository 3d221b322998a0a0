"""The calibration diagnostics of a recipe run: how well the GP novice's std tracks its errors on held-out states."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.envs import make_cartpole_env
from torchrl_devdagger.evaluation.calibration import calibration_report, format_calibration
from torchrl_devdagger.evaluation.heldout import collect_heldout_states
from torchrl_devdagger.evaluation.plots import plot_calibration, plot_latent_space, plot_uncertainty_map
from torchrl_devdagger.factories import CALIBRATION_SEED_OFFSET, eval_seeds, make_expert

__all__ = ["run_diagnostics"]


def run_diagnostics(cfg: RecipeConfig, learner, dataset, run_dir: str | Path) -> dict[str, Any]:
    """Calibration of the novice's std on held-out states (printed, and returned for ``results.json``).

    The held-out states are ``diagnostics.episodes`` expert episodes in which a uniformly random action
    replaces the expert's with probability ``diagnostics.random_action_prob`` (seeds disjoint from
    training and evaluation), labelled by a PID that sees every step. Rank figures (Spearman, AUROC)
    are for the std the gate reads, coverage for the predictive std. With ``diagnostics.figures`` the
    run folder also gets ``calibration.png`` and ``latent_space.png`` (visual) or ``uncertainty_map.png`` (state).
    """
    diag = cfg.diagnostics
    if diag.episodes <= 0:
        return {}
    run_dir = Path(run_dir)
    options = cfg.env.env_kwargs()
    input_key = cfg.env.input_key
    heldout = collect_heldout_states(
        lambda s: make_cartpole_env(max_steps=cfg.protocol.max_steps, seed=s, **options),
        eval_seeds(cfg.seed, diag.episodes, offset=CALIBRATION_SEED_OFFSET),
        cfg.protocol.max_steps,
        expert=make_expert(cfg.expert, continuous=cfg.env.continuous),
        behaviour_random_prob=diag.random_action_prob,
    )
    gp = learner.module
    train_states = dataset[:].get("observation") if len(dataset) else None
    train_labels = dataset[:].get("label") if len(dataset) else None
    if train_states is not None and getattr(learner, "mirror", False):  # the GP holds the mirrored states too
        train_states, train_labels = torch.cat([train_states, -train_states]), torch.cat([train_labels, -train_labels])
    gate_std = "latent_scale" if getattr(cfg.gate, "std", None) == "latent" else "scale"
    report = calibration_report(gp, heldout, train_states=train_states, input_key=input_key, std=gate_std)
    if gate_std != "scale":  # the latent std leaves the noise out: it cannot cover the labels
        predictive = calibration_report(gp, heldout, train_states=train_states, input_key=input_key, std="scale")
        report.update({k: predictive[k] for k in ("coverage_1sigma", "coverage_2sigma", "mean_std")})
        report["coverage_std"] = "scale"
    print("calibration:", format_calibration(report))
    if diag.figures:
        with torch.no_grad():
            loc, scale, _ = gp.predict(heldout.get(input_key))
        error = (loc - heldout.get("expert_action")).abs()
        plot_calibration(scale.reshape(-1), error.reshape(-1), run_dir / "calibration.png")
        if input_key == "pixels":
            plot_latent_space(gp.transform_inputs(heldout.get("pixels")), heldout.get("observation"), run_dir / "latent_space.png")
        elif train_states is not None:
            held = heldout.get("observation").to(torch.float64)
            both = torch.cat([held, train_states.double()])  # the grid spans the held-out states too
            plot_uncertainty_map(
                gp, run_dir / "uncertainty_map.png", train_states=train_states, train_labels=train_labels, std=gate_std,
                theta_range=(float(both[:, 2].min()), float(both[:, 2].max())),
                theta_dot_range=(float(both[:, 3].min()), float(both[:, 3].max())),
            )
    return report
