"""Evaluation: balanced duration, return and success under a protocol, and how informative a novice's uncertainty is."""
from torchrl_devdagger.evaluation.baseline_cache import BaselineCache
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
from torchrl_devdagger.evaluation.metrics import (
    SUCCESS_CRITERIA,
    ReturnAtLeast,
    episode_return,
    get_success,
    normalized_score,
    success_reached_goal,
    success_return_at_least,
    success_survived,
)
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
from torchrl_devdagger.evaluation.rollouts import EvalStats, evaluate_policy, mean_ci95, summarize
from torchrl_devdagger.evaluation.run_figures import plot_learning_curve, plot_query_timeline
from torchrl_devdagger.evaluation.learned_ceiling import plot_score_ceiling, previous_rows, score_ceiling

__all__ = [
    "BaselineCache",
    "EvalStats",
    "PROTOCOLS",
    "Protocol",
    "ReturnAtLeast",
    "SUCCESS_CRITERIA",
    "auroc",
    "calibration_report",
    "collect_heldout_states",
    "coverage",
    "episode_return",
    "evaluate_policy",
    "format_calibration",
    "get_protocol",
    "get_success",
    "mean_ci95",
    "nearest_neighbour_distance",
    "normalized_score",
    "pd_reference_command",
    "plot_calibration",
    "plot_latent_space",
    "plot_learning_curve",
    "plot_learning_curves",
    "plot_query_rates",
    "plot_query_timeline",
    "plot_score_ceiling",
    "plot_uncertainty_map",
    "previous_rows",
    "project_2d",
    "rankdata",
    "scaled_state_features",
    "score_ceiling",
    "spearman",
    "success_reached_goal",
    "success_return_at_least",
    "success_survived",
    "summarize",
]
