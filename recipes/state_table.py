"""The state-based comparison table: BC, vanilla DAgger, DevDAgger and controls over several seeds.

Each row is a recipe config (recipes/conf) run once per training seed; every run evaluates on its
own disjoint evaluation seeds. A row reports the mean balanced duration over all evaluation
episodes of all seeds with a 95% confidence interval, and the mean number of expert labels.
A run whose ``results.json`` exists under ``--runs`` is reused, not rerun.

Usage::

    python recipes/state_table.py                          # paper protocol, 5 seeds
    python recipes/state_table.py --protocol standard --seeds 5
    python recipes/state_table.py --rows devdagger,bc_gp --seeds 2 --out table.md

Rows: devdagger, devdagger_no_mirror, devdagger_no_warmup, devdagger_paper, random_gate (at DevDAgger's measured query
rate), dagger_0.995, dagger_0.999, dagger_mlp, bc_gp, bc_gp_paper, bc_mlp. Runs go under --runs
(default outputs/state_table/).
"""
from __future__ import annotations

from compose import CONF
from tables import Row, table_cli

ROWS = {
    "devdagger": Row("DevDAgger (this project's GP novice and gate)", "devdagger"),
    "devdagger_no_mirror": Row("DevDAgger without the mirror labels", "devdagger", ("novice.mirror=false",)),
    "devdagger_no_warmup": Row("DevDAgger without the 20-step warm-up", "devdagger", ("gate.warmup_steps=0",)),
    "devdagger_paper": Row("DevDAgger as in the paper (constant mean, predictive-std gate)", "devdagger",
                           ("novice=gp_paper", "gate=uncertainty_paper")),
    "random_gate": Row("Random gate at DevDAgger's query rate", "devdagger", ("gate=random",), copy_query_rate=True),
    "dagger_0.995": Row("Vanilla DAgger, gamma 0.995 (GP)", "dagger", ("gate.gamma=0.995",)),
    "dagger_0.999": Row("Vanilla DAgger, gamma 0.999 (GP)", "dagger", ("gate.gamma=0.999",)),
    "dagger_mlp": Row("Vanilla DAgger, gamma 0.995 (MLP, BCLoss)", "dagger", ("gate.gamma=0.995", "novice=mlp")),
    "bc_gp": Row("BC on expert demos (GP)", "bc"),
    "bc_gp_paper": Row("BC on expert demos (the paper's GP)", "bc", ("novice=gp_paper",)),
    "bc_mlp": Row("BC on expert demos (MLP, BCLoss)", "bc", ("novice=mlp",)),
}


def main() -> None:
    table_cli(ROWS, script="recipes/state_table.py", description=__doc__.splitlines()[0], default_runs="outputs/state_table", conf=CONF,
              label="")


if __name__ == "__main__":
    main()
