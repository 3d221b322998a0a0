"""Behaviour cloning on cart-pole: the expert drives and labels protocol.bc_demo_steps steps; the novice fits once.

Usage (from the repository root; any config field can be overridden, hydra style)::

    python recipes/bc/bc.py                                # standard protocol, seed 0
    python recipes/bc/bc.py protocol=paper seed=3
    python recipes/bc/bc.py -m seed=0,1,2,3,4 protocol=paper  # five seeds
    python recipes/bc/bc.py resume=outputs/bc/<run>          # continue a killed run

Writes to the run folder (hydra's run dir): logs/, checkpoint/, results.json and novice.pt.
The config is recipes/conf/bc.yaml; the run itself, top to bottom, is
torchrl_devdagger.recipe.run_recipe (make env, expert, gate, novice, collector; train; evaluate).
"""
from pathlib import Path

from torchrl_devdagger.recipe import hydra_entry_point

if __name__ == "__main__":
    hydra_entry_point("bc", Path(__file__).resolve().parents[1] / "conf")
