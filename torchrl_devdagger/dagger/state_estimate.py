"""The state-estimate novice: a GP on the state that a CNN estimates from the frames.

:class:`StateEstimateLearner` is a :class:`~torchrl_devdagger.dagger.GPLearner` whose GP's
``feature`` is a pixel encoder trained by regression onto the simulator's scaled state
(:func:`~torchrl_devdagger.modules.fit_state_estimator`) on every frame the run has seen, labelled
or not. The GP then regresses the expert's labels on the estimated state with the state novice's
kernel, mean and units, so its std is in the units where the state novice's gate works. The state
is privileged (free in simulation, not an expert label); the expert labels count as for any novice.
With an :class:`~torchrl_devdagger.modules.EncoderEnsemble` as the feature every member is fitted
on its own bootstrap resample, and the GP's prediction spreads with the members' disagreement.
"""
from __future__ import annotations

import math
import time
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_devdagger._validation import check_bool, check_choice, check_int
from torchrl_devdagger.dagger.learners import TRAIN_FEATURE_SCHEDULES, GPLearner, flip_width
from torchrl_devdagger.modules.encoder_ensemble import EncoderEnsemble
from torchrl_devdagger.modules.state_estimator import (
    StateEstimatorFitResult,
    ensemble_fit_figures,
    fit_state_estimator,
    state_estimate_error,
)

__all__ = ["FrameStore", "StateEstimateLearner"]


class FrameStore:
    """The last ``capacity`` frames a run has seen (``uint8``) with their state targets: a ring buffer.

    Frames in ``[0, 1]`` are stored as ``round(255 * frame)`` (a quarter of the memory of floats);
    the estimator trains on them divided by 255.
    """

    def __init__(self, capacity: int):
        self.capacity = check_int("encoder.max_frames", capacity, minimum=1)
        self.frames: torch.Tensor | None = None
        self.targets: torch.Tensor | None = None
        self.seen = 0  # frames received, dropped ones included

    def __len__(self) -> int:
        return min(self.seen, self.capacity)

    def extend(self, frames: torch.Tensor, targets: torch.Tensor) -> None:
        """Appends ``frames`` ``[k, C, H, W]`` (floats in [0, 1]) and ``targets`` ``[k, d]``; the oldest go when full."""
        if frames.shape[0] != targets.shape[0]:
            raise ValueError(f"FrameStore.extend: {frames.shape[0]} frames but {targets.shape[0]} targets.")
        if not torch.isfinite(targets).all() or not torch.isfinite(frames).all():
            raise ValueError("FrameStore.extend: non-finite frames or state targets; refusing to store them.")
        if self.frames is None:
            self.frames = torch.zeros((self.capacity, *frames.shape[1:]), dtype=torch.uint8)
            self.targets = torch.zeros((self.capacity, targets.shape[-1]), dtype=torch.float32)
        frames = frames[-self.capacity :]
        targets = targets[-self.capacity :]
        k = frames.shape[0]
        rows = (self.seen + torch.arange(k)) % self.capacity
        self.frames[rows] = (frames.detach().to(torch.float32).clamp(0, 1) * 255).round().to(torch.uint8).cpu()
        self.targets[rows] = targets.detach().to(torch.float32).cpu()
        self.seen += k

    def data(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(frames, targets)`` of the stored rows (storage order)."""
        n = len(self)
        if self.frames is None or n == 0:
            raise ValueError("FrameStore.data: no frames stored yet.")
        return self.frames[:n], self.targets[:n]

    def state_dict(self) -> dict[str, Any]:
        n = len(self)
        return {"seen": self.seen, "frames": None if self.frames is None else self.frames[:n].clone(),
                "targets": None if self.targets is None else self.targets[:n].clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.seen = int(state["seen"])
        if state["frames"] is None:
            self.frames = self.targets = None
            return
        n = state["frames"].shape[0]
        self.frames = torch.zeros((self.capacity, *state["frames"].shape[1:]), dtype=torch.uint8)
        self.targets = torch.zeros((self.capacity, state["targets"].shape[-1]), dtype=torch.float32)
        self.frames[:n] = state["frames"]
        self.targets[:n] = state["targets"]


class StateEstimateLearner(GPLearner):
    """A GP novice on the state a CNN estimates from the frames (``encoder.objective=state_estimate``).

    The GP's ``feature`` is a :class:`~torchrl_devdagger.modules.PixelEncoder` with ``latent_dim``
    the size of the state feature. :meth:`observe` keeps every frame stack the run visits with its
    scaled state (``state_transform(step[state_key])``, e.g. ``(theta * 100, theta_dot * 10)``);
    at a refit the encoder is first trained on all of them by regression (when due: at the first
    refit and whenever the frames seen grew by ``feature_growth``), with the frames' mirror images
    and negated targets when ``mirror``; then the GP is refitted on the labels as a
    :class:`~torchrl_devdagger.dagger.GPLearner` with a fixed feature does. Between encoder fits
    the refits fit only the GP.

    Args:
        gp (GPPolicy): the novice, its ``feature`` the encoder and its options the state novice's.
        state_transform (callable): maps ``[n, state_dim]`` states to the ``[n, d]`` targets.
        state_key (NestedKey): the state in each collected step. Defaults to ``"observation"``.
        frames_key (NestedKey): the frames in each collected step. Defaults to ``"pixels"``.
        max_frames (int): frames kept (the oldest are dropped). Defaults to 5000.
        estimator_options (dict, optional): keywords of
            :func:`~torchrl_devdagger.modules.fit_state_estimator` (``steps``, ``batch_size``, ``lr``,
            ``weight_decay``); ``steps`` is the fewest steps of a fit.
        steps_per_frame (float): a fit takes more than ``steps`` when needed to bring the estimator's
            steps over the run to ``steps_per_frame`` times the frames seen. Defaults to 0 (never).
        seed (int): seed of the estimator's mini-batch order (one stream per encoder fit, so a
            resumed run draws what the uninterrupted one did).
        bootstrap (bool): with an :class:`~torchrl_devdagger.modules.EncoderEnsemble` as the feature, each
            member is fitted on its own resample (with replacement) of the frames; False: every member on
            all of them (the members then differ by their initial weights and mini-batch order). Each fit
            logs ``estimator_spread_<j>``, the members' mean std of the estimate on the frames. Defaults to True.
        **kwargs: :class:`~torchrl_devdagger.dagger.GPLearner`'s (``condition_online``, ``mirror``,
            ``train_feature``, ``feature_growth``); ``mirror_inputs`` (the frames' mirror, for the GP's labels and
            the estimator's frames) defaults to :func:`flip_width`
            (:func:`~torchrl_devdagger.envs.mirror_action_planes` for frames with action planes).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_devdagger.dagger import StateEstimateLearner
        >>> from torchrl_devdagger.modules import FeatureScaling, GPPolicy, PixelEncoder
        >>> encoder = PixelEncoder(2, image_size=16, blocks=2)
        >>> gp = GPPolicy(2, 1, in_keys=["pixels"], feature=encoder, obs_shape=(6, 16, 16), capacity=64)
        >>> learner = StateEstimateLearner(gp, state_transform=FeatureScaling([2, 3], [100.0, 10.0]),
        ...                                estimator_options={"steps": 5, "batch_size": 8})
        >>> steps = TensorDict(pixels=torch.rand(20, 6, 16, 16), observation=torch.randn(20, 4) * 0.05, batch_size=[20])
        >>> learner.observe(steps)
        >>> info = learner.refit(steps["pixels"][:10], torch.randn(10, 1) * 0.004)
        >>> info["estimator_fit"], len(learner.last_estimator_fit.rmse)
        (1.0, 2)
    """

    def __init__(
        self,
        gp: nn.Module,
        *,
        state_transform: Callable[[torch.Tensor], torch.Tensor],
        state_key: NestedKey = "observation",
        frames_key: NestedKey = "pixels",
        max_frames: int = 5000,
        estimator_options: dict[str, Any] | None = None,
        seed: int = 0,
        steps_per_frame: float = 0.0,
        train_feature: str = "growth",
        bootstrap: bool = True,
        **kwargs: Any,
    ):
        kwargs.setdefault("mirror_inputs", flip_width)
        super().__init__(gp, train_feature="never", **kwargs)  # the GP never trains its feature on the MLL
        if getattr(gp, "feature", None) is None:
            raise ValueError("StateEstimateLearner: the GP needs a feature module (the pixel encoder) to train.")
        self.estimator_schedule = check_choice("StateEstimateLearner(train_feature)", train_feature, TRAIN_FEATURE_SCHEDULES)
        self.state_transform = state_transform
        self.state_key, self.frames_key = state_key, frames_key
        self.store = FrameStore(max_frames)
        self.estimator_options = dict(estimator_options or {})
        self.seed = int(seed)
        self.steps_per_frame = float(steps_per_frame)
        self.bootstrap = check_bool("StateEstimateLearner(bootstrap)", bootstrap)
        self._estimator_steps = 0  # Adam steps of every encoder fit so far
        self._estimator_fits = 0
        self._estimator_fit_seen = 0  # frames seen at the last encoder fit
        self.last_estimator_fit: StateEstimatorFitResult | None = None

    def observe(self, data: TensorDictBase) -> None:
        """Keeps the frames and scaled states of every step of a collected batch ``data``."""
        data = data.reshape(-1)
        states = self.state_transform(data.get(self.state_key).to(torch.float64))
        self.store.extend(data.get(self.frames_key), states)

    def _estimator_due(self) -> bool:
        if self.estimator_schedule == "never" and self._estimator_fits > 0:
            return False
        if self.estimator_schedule == "always" or self._estimator_fits == 0:
            return True
        return self.store.seen >= self.feature_growth * self._estimator_fit_seen

    def refit_wanted(self) -> bool:
        """Whether an encoder fit is due (the frames seen grew by ``feature_growth``): a refit then runs even without new labels."""
        return len(self.store) > 0 and self._estimator_due()

    def refit(self, inputs: torch.Tensor, labels: torch.Tensor, rows=None) -> dict[str, Any]:
        start = time.perf_counter()
        info: dict[str, Any] = {}
        if len(self.store) > 0 and self._estimator_due():
            frames, targets = self.store.data()
            if self.mirror:
                frames, targets = torch.cat([frames, self.mirror_inputs(frames)]), torch.cat([targets, -targets])
            generator = torch.Generator().manual_seed(self.seed * 100_003 + self._estimator_fits)
            options = dict(self.estimator_options)
            owed = math.ceil(self.steps_per_frame * self.store.seen) - self._estimator_steps
            options["steps"] = max(int(options.get("steps", 200)), owed)
            feature = self.module.feature
            if isinstance(feature, EncoderEnsemble):
                result = self._fit_members(feature, frames, targets, generator, options)
                info.update({f"estimator_spread_{j}": value for j, value in enumerate(result.spread)})
            else:
                result = fit_state_estimator(feature, frames, targets, generator=generator, **options)
            self._estimator_steps += result.steps
            self._estimator_fits += 1
            self._estimator_fit_seen = self.store.seen
            self.module.invalidate_cache()  # the features of the GP's data changed with the weights
            info.update(estimator_fit=1.0, estimator_ok=float(result.success), estimator_seconds=result.seconds)
            info.update({f"estimator_rmse_{j}": value for j, value in enumerate(result.rmse)})
            self.last_estimator_fit = result
        info.update(super().refit(inputs, labels, rows))
        info["fit_seconds"] = time.perf_counter() - start
        return info

    def _fit_members(self, ensemble: EncoderEnsemble, frames: torch.Tensor, targets: torch.Tensor,
                     generator: torch.Generator, options: dict[str, Any]) -> StateEstimatorFitResult:
        """Fits each member of ``ensemble`` on its own resample of the frames (with replacement when
        ``bootstrap``; its own mini-batch order either way); returns the fit of the members' mean."""
        start = time.perf_counter()
        n = frames.shape[0]
        ok, messages, steps = True, [], 0
        initial = state_estimate_error(ensemble, frames, targets).tolist()
        for i, member in enumerate(ensemble.members):
            rows = torch.randint(n, (n,), generator=generator) if self.bootstrap else None
            member_frames = frames if rows is None else frames[rows]
            member_targets = targets if rows is None else targets[rows]
            result = fit_state_estimator(member, member_frames, member_targets, generator=generator, **options)
            ok, steps = ok and result.success, result.steps  # every member takes the same steps
            if not result.success:
                messages.append(f"member {i}: {result.message}")
        rmse, spread = ensemble_fit_figures(ensemble, frames, targets)
        return StateEstimatorFitResult(success=ok, steps=steps, frames=n, initial_rmse=initial, rmse=rmse, spread=spread,
                                       message="; ".join(messages), seconds=time.perf_counter() - start)

    def estimate_error(self, frames: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        """RMSE ``[d]`` of the encoder's state estimate on ``frames`` against the scaled ``states``."""
        return state_estimate_error(self.module.feature, frames, self.state_transform(states.to(torch.float64)))

    def state_dict(self) -> dict[str, Any]:
        state = super().state_dict()
        state.update(frames=self.store.state_dict(), estimator_fits=self._estimator_fits,
                     estimator_fit_seen=self._estimator_fit_seen, estimator_steps=self._estimator_steps)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.store.load_state_dict(state["frames"])
        self._estimator_fits = int(state["estimator_fits"])
        self._estimator_fit_seen = int(state["estimator_fit_seen"])
        self._estimator_steps = int(state.get("estimator_steps", 0))
