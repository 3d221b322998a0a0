"""The calibration diagnostics of a recipe run: how well the GP novice's std tracks its errors on held-out states."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from torchrl_devdagger.config import RecipeConfig
from torchrl_devdagger.config.novice import FEATURES
from torchrl_devdagger.evaluation.baseline_cache import BaselineCache
from torchrl_devdagger.evaluation.calibration import calibration_report, format_calibration
from torchrl_devdagger.evaluation.heldout import collect_heldout_states
from torchrl_devdagger.evaluation.plots import plot_calibration, plot_latent_space, plot_uncertainty_map
from torchrl_devdagger.factories import CALIBRATION_SEED_OFFSET, eval_seeds, make_expert, make_task_env, probe

__all__ = ["labelling_expert", "run_diagnostics"]


def run_diagnostics(cfg: RecipeConfig, learner, dataset, run_dir: str | Path, interface=None,
                    cache: BaselineCache | None = None) -> dict[str, Any]:
    """Calibration of the novice's std on held-out states (printed, and returned for ``results.json``).

    The held-out states are ``diagnostics.episodes`` expert episodes in which a uniformly random action
    replaces the expert's with probability ``diagnostics.random_action_prob`` (seeds disjoint from
    training and evaluation), labelled by the task's expert, which sees every step. Rank figures
    (Spearman, AUROC) are for the std the gate reads, coverage for the predictive std. With
    ``diagnostics.figures`` the run folder also gets ``calibration.png`` and, on cart-pole,
    ``latent_space.png`` (visual) or ``uncertainty_map.png`` (state: theta against theta_dot).
    ``interface`` (default :func:`~torchrl_devdagger.factories.probe`) says where the expert writes its label;
    an expert that writes only a discrete ``"action"`` has no label to compare with, and is skipped.
    ``cache`` (a :class:`~torchrl_devdagger.evaluation.BaselineCache`) keeps the held-out states, which do not
    depend on the novice, for the next run of the same task, env, protocol and seed.
    """
    diag = cfg.diagnostics
    if diag.episodes <= 0:
        return {}
    interface = probe(cfg.task, cfg.env) if interface is None else interface
    if interface.expert_key != "expert_action" and interface.num_actions is not None:
        print("calibration: skipped (the expert writes a discrete 'action' only, no label to measure errors against)")
        return {}
    run_dir = Path(run_dir)
    input_key = cfg.input_key
    state_key = "observation" if input_key == "pixels" else input_key
    seeds = eval_seeds(cfg.seed, diag.episodes, offset=CALIBRATION_SEED_OFFSET)

    def collect():
        return collect_heldout_states(
            lambda s: make_task_env(cfg.task, cfg.env, max_steps=cfg.protocol.max_steps, seed=s), seeds,
            cfg.protocol.max_steps, expert=labelling_expert(make_expert(cfg.expert, cfg.task), interface.expert_key),
            behaviour_random_prob=diag.random_action_prob, observation_key=state_key,
        )

    cache = BaselineCache(None, {}) if cache is None else cache
    heldout = cache.get_states("heldout", collect, extra={"seeds": seeds, "random_action_prob": diag.random_action_prob,
                                                          "state_key": state_key, "expert_key": interface.expert_key})
    gp = learner.module
    # a run that took no label: no training states (not the policy's inputs, which are frames from pixels)
    train_states = dataset[:].get(state_key) if len(dataset) else heldout.get(state_key)[:0]
    train_labels = dataset[:].get("label") if len(dataset) else None
    if train_labels is not None and getattr(learner, "mirror", False):  # the GP holds the mirrored states too
        train_states, train_labels = torch.cat([train_states, -train_states]), torch.cat([train_labels, -train_labels])
    gate_std = "latent_scale" if getattr(cfg.gate, "std", None) == "latent" else "scale"
    # "far" and "near" by the distance in the task's feature units (cart-pole: theta*100, theta_dot*10)
    features = cfg.features
    if features is None:
        dims = heldout.get(state_key).shape[-1]
        distance_in = {"state_features": list(range(dims)), "state_scales": [1.0] * dims}
    else:
        indices, scales = FEATURES[features] if isinstance(features, str) else (features["indices"], features["scales"])
        distance_in = {"state_features": list(indices), "state_scales": list(scales)}
    options = dict(train_states=train_states, input_key=input_key, state_key=state_key, action_mapping=interface.action_mapping,
                   **distance_in)
    report = calibration_report(gp, heldout, std=gate_std, **options)
    if gate_std != "scale":  # the latent std leaves the noise out: it cannot cover the labels
        predictive = calibration_report(gp, heldout, std="scale", **options)
        report.update({k: predictive[k] for k in ("coverage_1sigma", "coverage_2sigma", "mean_std")})
        report["coverage_std"] = "scale"
    if hasattr(learner, "estimate_error") and input_key == "pixels":  # a state-estimate novice: how good its estimate is
        rmse = learner.estimate_error(heldout.get("pixels"), heldout.get("observation"))
        report["state_estimate_rmse"] = [float(v) for v in rmse]
    print("calibration:", format_calibration(report))
    if "state_estimate_rmse" in report:
        print("state estimate: held-out RMSE per feature", [round(v, 3) for v in report["state_estimate_rmse"]])
    if diag.figures:
        with torch.no_grad():
            loc, scale, _ = gp.predict(heldout.get(input_key))
        error = (loc - heldout.get("expert_action")).abs()
        plot_calibration(scale.reshape(-1), error.reshape(-1), run_dir / "calibration.png")
        if not cfg.task.is_cartpole:
            pass  # the other figures read cart-pole's theta and theta_dot
        elif input_key == "pixels":
            plot_latent_space(gp.transform_inputs(heldout.get("pixels")), heldout.get("observation"), run_dir / "latent_space.png")
        elif train_labels is not None:
            held = heldout.get("observation").to(torch.float64)
            both = torch.cat([held, train_states.double()])  # the grid spans the held-out states too
            plot_uncertainty_map(
                gp, run_dir / "uncertainty_map.png", train_states=train_states, train_labels=train_labels, std=gate_std,
                theta_range=(float(both[:, 2].min()), float(both[:, 2].max())),
                theta_dot_range=(float(both[:, 3].min()), float(both[:, 3].max())),
            )
    return report


def labelling_expert(expert, key: str):
    """``expert``, writing its label under ``"expert_action"`` (a continuous ``"action"`` of an actor-style expert)."""
    if key == "expert_action":
        return expert

    def label(td):
        td = expert(td)
        return td.set("expert_action", td.get(key).to(torch.float32))

    return label
