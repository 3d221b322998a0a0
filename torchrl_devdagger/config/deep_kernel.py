"""Options of a deep-kernel fit (a feature module trained jointly with the GP): one default and one check each."""
from __future__ import annotations

import dataclasses
from typing import ClassVar, Optional

from torchrl_devdagger._validation import check_int, check_positive
from torchrl_devdagger.config._base import ConfigBase, check_non_negative

__all__ = ["DeepKernelFit"]


@dataclasses.dataclass
class DeepKernelFit(ConfigBase):
    """Options of :func:`~torchrl_devdagger.modules.fit_deep_kernel` (every field is also a keyword of it).

    Attributes:
        max_iterations: most joint AdamW steps (a DAgger loop's refits warm-start, so training accumulates).
        batch_size: training observations encoded with graph per step (the MLL is over all latents, the
            others from the last epoch); ``null``: full batch.
        feature_lr: learning rate of the feature module.
        gp_lr: learning rate of the GP's raw hyperparameters.
        weight_decay: decoupled weight decay of the feature module.
        warmup_iterations: steps of linear learning-rate warm-up (the best iterate and patience count after it).
        patience: stop after this many steps without a loss decrease of more than ``min_delta``.
        min_delta: the decrease (loss per point) that counts as progress.
        gp_iterations: L-BFGS iterations of the GP pre-fit and of the final GP-only fit on the eval-mode latents.
        state_weight: weight of the state-regression loss (with ``aux_targets``).
        ssl_weight: weight of the temporal contrastive loss (with ``unlabelled_pairs``).
        ssl_batch_size: pairs per step of the contrastive loss.
        ssl_temperature: temperature of the contrastive loss.
        eval_batch_size: chunk size of the no-grad passes (latent table, batch-norm statistics).
        seed: seed of the mini-batch order and subset draws; ``null``: drawn from torch's global RNG.
        mll_subset: ``null`` (the policy's ``fit_subset``) or the latents per step whose exact MLL is the loss.

    Examples:
        >>> DeepKernelFit(max_iterations=50, feature_lr=3e-3).batch_size
        32
    """

    _group: ClassVar[str] = "DeepKernelFit"

    max_iterations: int = 100
    batch_size: Optional[int] = 32
    feature_lr: float = 3e-3
    gp_lr: float = 1e-2
    weight_decay: float = 0.0
    warmup_iterations: int = 10
    patience: int = 30
    min_delta: float = 1e-3
    gp_iterations: int = 30
    state_weight: float = 1.0
    ssl_weight: float = 1.0
    ssl_batch_size: int = 32
    ssl_temperature: float = 1.0
    eval_batch_size: int = 2048
    seed: Optional[int] = None
    mll_subset: Optional[int] = None

    @classmethod
    def label(cls, name: str) -> str:
        return f"{cls._group}({name})" if cls._group == "DeepKernelFit" else super().label(name)

    def validate(self) -> None:
        name = self.label
        self.max_iterations = check_int(name("max_iterations"), self.max_iterations, minimum=0)
        if self.batch_size is not None:
            self.batch_size = check_int(name("batch_size"), self.batch_size, minimum=2)
        self.feature_lr = check_positive(name("feature_lr"), self.feature_lr)
        self.gp_lr = check_positive(name("gp_lr"), self.gp_lr)
        for field in ("weight_decay", "state_weight", "ssl_weight", "min_delta"):
            setattr(self, field, check_non_negative(name(field), getattr(self, field)))
        self.patience = check_int(name("patience"), self.patience, minimum=1)
        self.warmup_iterations = check_int(name("warmup_iterations"), self.warmup_iterations, minimum=0)
        self.gp_iterations = check_int(name("gp_iterations"), self.gp_iterations, minimum=0)
        self.ssl_batch_size = check_int(name("ssl_batch_size"), self.ssl_batch_size, minimum=2)
        self.ssl_temperature = check_positive(name("ssl_temperature"), self.ssl_temperature)
        self.eval_batch_size = check_int(name("eval_batch_size"), self.eval_batch_size, minimum=1)
        if self.seed is not None:
            self.seed = check_int(name("seed"), self.seed)
        if self.mll_subset is not None:
            self.mll_subset = check_int(name("mll_subset"), self.mll_subset, minimum=2)

    @classmethod
    def fit_fields(cls) -> list[str]:
        """The fields of :class:`DeepKernelFit` itself (a subclass's extra fields excluded)."""
        return [f.name for f in dataclasses.fields(DeepKernelFit)]

    def fit_options(self) -> "DeepKernelFit":
        """These options as a plain :class:`DeepKernelFit` (a subclass's extra fields dropped)."""
        return DeepKernelFit(**{k: getattr(self, k) for k in self.fit_fields()})
