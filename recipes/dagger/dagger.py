"""Vanilla DAgger on cart-pole: the expert acts with probability gamma**i and labels every visited state.

Usage (from the repository root; any config field can be overridden, hydra style)::

    python recipes/dagger/dagger.py                                # standard protocol, seed 0
    python recipes/dagger/dagger.py protocol=paper seed=3
    python recipes/dagger/dagger.py -m seed=0,1,2,3,4 protocol=paper  # five seeds
    python recipes/dagger/dagger.py resume=outputs/dagger/<run>          # continue a killed run

Writes to the run folder (hydra's run dir): logs/, checkpoint/, results.json and novice.pt.
The config is recipes/conf/dagger.yaml; the run itself, top to bottom, is
torchrl_devdagger.recipe.run_recipe (make env, expert, gate, novice, collector; train; evaluate).
"""
from pathlib import Path

from torchrl_devdagger.recipe import hydra_entry_point

if __name__ == "__main__":
    hydra_entry_point("dagger", Path(__file__).resolve().parents[1] / "conf")
