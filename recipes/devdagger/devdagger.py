"""State-based DevDAgger on cart-pole: the GP novice acts; the expert is queried only where the GP is uncertain.

Usage (from the repository root; any config field can be overridden, hydra style)::

    python recipes/devdagger/devdagger.py                                # standard protocol, seed 0
    python recipes/devdagger/devdagger.py protocol=paper seed=3
    python recipes/devdagger/devdagger.py -m seed=0,1,2,3,4 protocol=paper  # five seeds
    python recipes/devdagger/devdagger.py resume=outputs/devdagger/<run>          # continue a killed run

Writes to the run folder (hydra's run dir): logs/, checkpoint/, results.json and novice.pt.
The config is recipes/conf/devdagger.yaml; the run itself, top to bottom, is
torchrl_devdagger.recipe.run_recipe (make env, expert, gate, novice, collector; train; evaluate).
"""
from pathlib import Path

from torchrl_devdagger.recipe import hydra_entry_point

if __name__ == "__main__":
    hydra_entry_point("devdagger", Path(__file__).resolve().parents[1] / "conf")
