"""Evaluation: balanced duration under a protocol, and how informative a novice's uncertainty is."""
from torchrl_devdagger.evaluation.calibration import (
    auroc,
    calibration_report,
    coverage,
    format_calibration,
    nearest_neighbour_distance,
    rankdata,
    scaled_state_features,
    spearman,
)
from torchrl_devdagger.evaluation.heldout import collect_heldout_states
from torchrl_devdagger.evaluation.plots import (
    pd_reference_command,
    plot_calibration,
    plot_latent_space,
    plot_learning_curves,
    plot_query_rates,
    plot_uncertainty_map,
    project_2d,
)
from torchrl_devdagger.evaluation.protocols import PROTOCOLS, Protocol, get_protocol
from torchrl_devdagger.evaluation.rollouts import EvalStats, evaluate_policy, summarize

__all__ = [
    "EvalStats",
    "PROTOCOLS",
    "Protocol",
    "auroc",
    "calibration_report",
    "collect_heldout_states",
    "coverage",
    "evaluate_policy",
    "format_calibration",
    "get_protocol",
    "nearest_neighbour_distance",
    "pd_reference_command",
    "plot_calibration",
    "plot_latent_space",
    "plot_learning_curves",
    "plot_query_rates",
    "plot_uncertainty_map",
    "project_2d",
    "rankdata",
    "scaled_state_features",
    "spearman",
    "summarize",
]
