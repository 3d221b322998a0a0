"""TensorDict modules of torchrl-devdagger: the Gaussian-process novice, its feature steps, pixel encoders and an MLP ensemble."""
from torchrl_devdagger.modules._exact_predictor import ExactGPPredictor
from torchrl_devdagger.modules.ensemble import MLPEnsemble
from torchrl_devdagger.modules.features import FeatureScaling
from torchrl_devdagger.modules.gp_model import (
    BatchIndependentExactGP,
    exact_marginal_log_likelihood,
    make_likelihood,
)
from torchrl_devdagger.modules.gp_policy import FitResult, GPFitWarning, GPPolicy
from torchrl_devdagger.modules.encoders import ENCODER_ARCHITECTURES, PixelEncoder, make_encoder
from torchrl_devdagger.modules.deep_kernel import (
    DeepKernelFit,
    DeepKernelFitResult,
    fit_deep_kernel,
    recompute_batchnorm_statistics,
)

__all__ = [
    "GPPolicy",
    "FeatureScaling",
    "MLPEnsemble",
    "FitResult",
    "GPFitWarning",
    "ExactGPPredictor",
    "BatchIndependentExactGP",
    "make_likelihood",
    "exact_marginal_log_likelihood",
    "PixelEncoder",
    "make_encoder",
    "ENCODER_ARCHITECTURES",
    "DeepKernelFit",
    "DeepKernelFitResult",
    "fit_deep_kernel",
    "recompute_batchnorm_statistics",
]
