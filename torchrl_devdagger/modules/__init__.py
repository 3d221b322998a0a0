"""TensorDict modules of torchrl-devdagger: the Gaussian-process novice and its feature steps."""
from torchrl_devdagger.modules._exact_predictor import ExactGPPredictor
from torchrl_devdagger.modules.features import FeatureScaling
from torchrl_devdagger.modules.gp_model import (
    BatchIndependentExactGP,
    exact_marginal_log_likelihood,
    make_likelihood,
)
from torchrl_devdagger.modules.gp_policy import FitResult, GPFitWarning, GPPolicy

__all__ = [
    "GPPolicy",
    "FeatureScaling",
    "FitResult",
    "GPFitWarning",
    "ExactGPPredictor",
    "BatchIndependentExactGP",
    "make_likelihood",
    "exact_marginal_log_likelihood",
]
