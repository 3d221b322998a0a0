"""The visual comparison table: visual IL, vanilla DAgger and DevDAgger from pixels, and the encoder ablation.

Every row runs a recipe with ``env.from_pixels=true``: the novice sees two stacked 64x64 frames
and nothing else; its GP lives on the latents of a CNN encoder trained with it (deep kernel
learning). Besides balanced duration and labels, each row reports how far its std can be
trusted on held-out states (Spearman of std against the novice's error, AUROC of std for far
against near states, 1- and 2-sigma coverage). A run whose ``results.json`` exists under
``--runs`` is reused, not rerun.

Usage::

    python recipes/visual_table.py                      # paper protocol, 5 seeds, every row
    python recipes/visual_table.py --rows devdagger,devdagger_paper_encoder --seeds 2

Rows: see ``ROWS`` below (``--rows`` takes their keys). Runs go under --runs (default outputs/visual_table/).
"""
from __future__ import annotations

from compose import CONF
from tables import Row, table_cli
PIX = ("env.from_pixels=true", "env.crop=null", "encoder=state_aux")  # the whole frame and the deep-kernel encoder these rows were measured with
# Visual DevDAgger's collection: the expert drives (and labels) the first episode, and a uniform
# random action replaces the executed one 20% of the time (DART-style), so the gate sees the
# perturbed states that the noisy evaluation reaches. Without these the visual gate asked for
# 3-5 labels beyond the warm-up and the novice balanced 36 steps (seed 0; docs/visual.md).
DEV = (*PIX, "gate.warmup_steps=100", "collector.random_action_prob=0.2")
DAGGER = (*PIX, "encoder.feature_growth=3", "+novice.pixels.warm_fit_iterations=10")

ROWS = {
    "devdagger": Row("Visual DevDAgger, (b) auxiliary state head (the default encoder)", "devdagger", DEV),
    "devdagger_no_noise": Row("Visual DevDAgger without the training noise and warm-up episode", "devdagger", PIX),
    "devdagger_paper_encoder": Row("Visual DevDAgger, the paper's encoder (no structure)", "devdagger", (*DEV, "encoder=paper")),
    "devdagger_spectral": Row("Visual DevDAgger, (a) spectral-normalized residual encoder", "devdagger", (*DEV, "encoder=spectral")),
    "devdagger_self_supervised": Row("Visual DevDAgger, (c) self-supervised latent loss", "devdagger", (*DEV, "encoder=self_supervised")),
    "devdagger_paper": Row("Visual DevDAgger as in the paper (paper encoder, GP and gate)", "devdagger",
                           (*PIX, "encoder=paper", "novice=gp_paper", "gate=uncertainty_paper")),
    "random_gate": Row("Visual, random gate at DevDAgger's query rate", "devdagger", (*DEV, "gate=random"), copy_query_rate=True),
    "bc": Row("Visual IL, 1000 expert frames (default encoder)", "bc", PIX),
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
