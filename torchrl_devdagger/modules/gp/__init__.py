"""The Gaussian-process novice: :class:`GPPolicy` and its parts, one concern per module.

- :mod:`~torchrl_devdagger.modules.gp.model`: the GPyTorch model, likelihood and marginal likelihoods;
- :mod:`~torchrl_devdagger.modules.gp.training_set`: the fixed-capacity training set and its checks;
- :mod:`~torchrl_devdagger.modules.gp.standardization`: input and target standardization;
- :mod:`~torchrl_devdagger.modules.gp.fitting`: hyperparameter fits (:func:`fit_hyperparameters`);
- :mod:`~torchrl_devdagger.modules.gp.exact_predictor`, :mod:`~torchrl_devdagger.modules.gp.sparse_predictor`
  and :mod:`~torchrl_devdagger.modules.gp.cache`: the cached posterior predictions come from;
- :mod:`~torchrl_devdagger.modules.gp.prediction`: the per-step prediction;
- :mod:`~torchrl_devdagger.modules.gp.serialization`: save and load;
- :mod:`~torchrl_devdagger.modules.gp.deep_kernel`: a feature module trained with the GP (:func:`fit_deep_kernel`).
"""
from torchrl_devdagger.config.deep_kernel import DeepKernelFit
from torchrl_devdagger.config.gp import GPConfig
from torchrl_devdagger.modules.gp.exact_predictor import ExactGPPredictor
from torchrl_devdagger.modules.gp.deep_kernel import DeepKernelFitResult, fit_deep_kernel
from torchrl_devdagger.modules.gp.fitting import FitResult, GPFitWarning, fit_hyperparameters
from torchrl_devdagger.modules.gp.model import BatchIndependentExactGP, exact_marginal_log_likelihood, make_likelihood
from torchrl_devdagger.modules.gp.policy import GPPolicy
from torchrl_devdagger.modules.gp.sparse_predictor import SparseGPPredictor

__all__ = [
    "BatchIndependentExactGP",
    "DeepKernelFit",
    "DeepKernelFitResult",
    "ExactGPPredictor",
    "FitResult",
    "GPConfig",
    "GPFitWarning",
    "GPPolicy",
    "SparseGPPredictor",
    "exact_marginal_log_likelihood",
    "fit_deep_kernel",
    "fit_hyperparameters",
    "make_likelihood",
]
