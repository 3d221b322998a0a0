"""TensorDict modules of torchrl-devdagger: the Gaussian-process novice, its feature steps, pixel encoders (alone or as an ensemble) and an MLP ensemble."""
from torchrl_devdagger.modules.batchnorm import recompute_batchnorm_statistics
from torchrl_devdagger.modules.encoders import ENCODER_ARCHITECTURES, PixelEncoder, make_encoder
from torchrl_devdagger.modules.encoder_ensemble import EncoderEnsemble
from torchrl_devdagger.modules.ensemble import MLPEnsemble
from torchrl_devdagger.modules.features import FeatureScaling
from torchrl_devdagger.modules.gp import (
    BatchIndependentExactGP,
    DeepKernelFit,
    DeepKernelFitResult,
    ExactGPPredictor,
    FitResult,
    GPConfig,
    GPFitWarning,
    GPPolicy,
    SparseGPPredictor,
    exact_marginal_log_likelihood,
    fit_deep_kernel,
    fit_hyperparameters,
    make_likelihood,
)
from torchrl_devdagger.modules.state_estimator import StateEstimatorFitResult, fit_state_estimator, state_estimate_error
from torchrl_devdagger.modules.registry import build_feature, feature_config, register_feature

__all__ = [
    "GPPolicy",
    "GPConfig",
    "FeatureScaling",
    "MLPEnsemble",
    "FitResult",
    "GPFitWarning",
    "fit_hyperparameters",
    "ExactGPPredictor",
    "SparseGPPredictor",
    "BatchIndependentExactGP",
    "make_likelihood",
    "exact_marginal_log_likelihood",
    "PixelEncoder",
    "EncoderEnsemble",
    "make_encoder",
    "ENCODER_ARCHITECTURES",
    "DeepKernelFit",
    "DeepKernelFitResult",
    "fit_deep_kernel",
    "recompute_batchnorm_statistics",
    "fit_state_estimator",
    "state_estimate_error",
    "StateEstimatorFitResult",
    "register_feature",
    "feature_config",
    "build_feature",
]
