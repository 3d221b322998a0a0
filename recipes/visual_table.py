"""The visual comparison table: visual IL, vanilla DAgger and DevDAgger from pixels, each switch of the visual novice
ablated, and every gate beside a random gate at its label count.

Every row runs a recipe with ``env.from_pixels=true``: the novice sees two stacked 64x64 frames
and nothing else when it acts. The first rows are the default visual novice (the state estimate on
the window that follows the cart; the simulator's state trains its CNN, which is privileged
information, not an expert label) and its switches, one at a time; the last rows are deep kernel
learning on the whole frame, the paper's design. A row ending in ``_random`` is the paired control
of the row before it: per seed, a paced random gate (``gate=random gate.pace=true``) with that
run's warm-up, query rate and label count (``collector.label_budget``), on the same novice; it
reports the gate row's balanced duration minus its own, paired by seed, with a 95% t interval.
Besides balanced duration and labels, each row reports how far its std can be trusted on held-out
states (Spearman of std against the novice's error, AUROC of std for far against near states,
1- and 2-sigma coverage, and the share of the mistakes' cost in the top 20% of the std and of
P(wrong action)). A run whose ``results.json`` exists under ``--runs`` is reused, not rerun.

Usage::

    python recipes/visual_table.py --workers 2          # paper protocol, 5 seeds, every row (a day on 2 cores)
    python recipes/visual_table.py --rows estimate,estimate_random --seeds 5 --workers 2   # ~10 minutes
    python recipes/visual_table.py --rows ensemble_decision,ensemble_decision_random --first-seed 5 --workers 2

Rows: see ``ROWS`` below (``--rows`` takes their keys). Runs go under --runs (default outputs/visual_table/).
"""
from __future__ import annotations

from compose import CONF
from tables import Row, table_cli

# The default visual novice: the CNN regresses the simulator's scaled state, the GP lives on that estimate
# with the state novice's options, the window follows the cart, a 20-step warm-up (docs/visual.md).
EST = ("env.from_pixels=true",)
RANDOM = ("gate=random", "gate.pace=true")  # a paired control: its count, warm-up and rate come from the gate's run
# Deep kernel learning on the window: the CNN is trained with the GP on its labels, the decision gate, a 50-step
# warm-up and 20% random actions in the collection (DART-style).
DKL = (*EST, "encoder=state_aux", "gate.warmup_steps=50", "collector.random_action_prob=0.2")
PIX = ("env.from_pixels=true", "env.crop=null", "encoder=state_aux")  # the whole frame and the deep-kernel encoder these rows were measured with
# Visual DevDAgger's collection: the expert drives (and labels) the first episode, and a uniform
# random action replaces the executed one 20% of the time (DART-style), so the gate sees the
# perturbed states that the noisy evaluation reaches. Without these the visual gate asked for
# 3-5 labels beyond the warm-up and the novice balanced 36 steps (seed 0; docs/visual.md).
DEV = (*PIX, "gate.warmup_steps=100", "collector.random_action_prob=0.2")
DAGGER = (*PIX, "encoder.feature_growth=3", "+novice.pixels.warm_fit_iterations=10")


def _gated(key: str, title: str, overrides: tuple[str, ...], control: tuple[str, ...]) -> dict[str, Row]:
    """A gate row and its paired random control (``control``: the same novice's overrides without the gate)."""
    return {key: Row(title, "devdagger", overrides),
            f"{key}_random": Row(f"... its random gate at the same count, warm-up and novice", "devdagger", (*control, *RANDOM),
                                 control_of=key)}


ROWS = {
    **_gated("estimate", "Visual DevDAgger, the default (state estimate, the window that follows the cart)", EST, EST),
    **_gated("estimate_decision", "... with gate=decision", (*EST, "gate=decision"), EST),
    # the decision gate asks the 10 steps before the first refit (the GP's hyperparameters not yet fitted): a longer warm-up
    "estimate_warmup30": Row("... with a 30-step warm-up (and no gated label after it)", "devdagger", (*EST, "gate.warmup_steps=30")),
    **_gated("estimate_heldout", "... with a threshold calibrated on held-out errors", (*EST, "gate.prior=heldout", "gate.alpha=1.0"), EST),
    **_gated("estimate_weight_variance", "... with the linear mean's weight variance",
             (*EST, "+novice.estimate.mean_weight_prior_std=1.0"), (*EST, "+novice.estimate.mean_weight_prior_std=1.0")),
    **_gated("ensemble", "... with three state estimators (encoder.members=3)", (*EST, "encoder.members=3"), (*EST, "encoder.members=3")),
    **_gated("ensemble_decision", "... with three state estimators and gate=decision", (*EST, "encoder.members=3", "gate=decision"),
             (*EST, "encoder.members=3")),
    "estimate_restart": Row("... restarting collapsed outputs", "devdagger", (*EST, "novice.restart_collapsed=true")),
    "estimate_frame_differences": Row("... with frame differences as input channels", "devdagger", (*EST, "encoder.frame_differences=true")),
    "estimate_previous_action": Row("... with the last action as image planes", "devdagger", (*EST, "env.previous_action=true")),
    "estimate_whole_frame": Row("... on the whole frame", "devdagger", (*EST, "env.crop=null")),
    **_gated("dkl_decision", "Visual DevDAgger, deep kernel learning on the window, gate=decision", (*DKL, "gate=decision"), DKL),
    "bc_estimate": Row("Visual IL, 1000 expert frames (state estimate, the window)", "bc", EST),
    "devdagger": Row("Visual DevDAgger, deep kernel learning on the whole frame, (b) auxiliary state head", "devdagger", DEV),
    "devdagger_random": Row("... its random gate at the same count, warm-up and novice", "devdagger", (*DEV, *RANDOM), control_of="devdagger"),
    "devdagger_no_noise": Row("Visual DevDAgger without the training noise and warm-up episode", "devdagger", PIX),
    "devdagger_paper_encoder": Row("Visual DevDAgger, the paper's encoder (no structure)", "devdagger", (*DEV, "encoder=paper")),
    "devdagger_spectral": Row("Visual DevDAgger, (a) spectral-normalized residual encoder", "devdagger", (*DEV, "encoder=spectral")),
    "devdagger_self_supervised": Row("Visual DevDAgger, (c) self-supervised latent loss", "devdagger", (*DEV, "encoder=self_supervised")),
    "devdagger_paper": Row("Visual DevDAgger as in the paper (paper encoder, GP and gate)", "devdagger",
                           (*PIX, "encoder=paper", "novice=gp_paper", "gate=uncertainty_paper")),
    "bc": Row("Visual IL, 1000 expert frames (deep kernel learning, the whole frame)", "bc", PIX),
    "bc_paper_encoder": Row("Visual IL, 1000 expert frames, the paper's encoder", "bc", (*PIX, "encoder=paper")),
    # 1000 labels: the encoder is retrained at 30, 90, 270 and 810 labels and the GP-only refits
    # between take 10 L-BFGS iterations, to keep a run near 10 minutes on 2 cores.
    "dagger_0.995": Row("Visual vanilla DAgger, gamma 0.995", "dagger", (*DAGGER, "gate.gamma=0.995")),
    "dagger_0.999": Row("Visual vanilla DAgger, gamma 0.999", "dagger", (*DAGGER, "gate.gamma=0.999")),
}


def main() -> None:
    table_cli(ROWS, script="recipes/visual_table.py", description=__doc__.splitlines()[0], default_runs="outputs/visual_table", conf=CONF,
              label=", visual")


if __name__ == "__main__":
    main()
