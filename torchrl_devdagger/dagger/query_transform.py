"""The expert-query transform: DAgger's decision rule inside the env, so inside TorchRL's collector."""
from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.dagger.gates import Gate
from torchrl_devdagger.experts.reliable import ExpertUnavailableError

__all__ = ["EXPERT_FAILURE_MODES", "ExpertQueryTransform"]

# What ExpertQueryTransform does when the expert raises ExpertUnavailableError.
EXPERT_FAILURE_MODES = ("stop", "raise")


class ExpertQueryTransform(Transform):
    """Asks a gate, every step, whether to query the expert, and records what happened.

    Before each env step it runs the expert on the state (every step, so a stateful expert such
    as the PID sees every state, queried or not), asks the gate for a decision from the policy's
    outputs (``"scale"``, ``"latent_scale"``, ``"prior_std"``, ...), and where the gate says so
    replaces the novice's action by the expert's (``execute_expert=True``, as in the paper).

    The step records under ``"next"`` (the convention of TorchRL env outputs; the entries
    describe the transition from the state at ``t``):

    - ``"expert_queried"`` (bool ``[1]``): the expert labelled the state at ``t``;
    - ``"expert_action"`` (``label_shape``): the expert's label, valid where queried (0 elsewhere);
    - ``"expert_executed"`` (bool ``[1]``): the env executed the expert's action;
    - ``"novice_action"``: the policy's action; ``"executed_action"``: the action taken;
    - ``"query_threshold"`` (float ``[1]``): the threshold in force (``nan`` if the gate has none);
    - ``"expert_forced"`` (bool ``[1]``): a query the gate's rule would not have made (a warm-up);
    - ``"expert_denied"`` (bool ``[1]``): a query the gate's rule asked for that a budget refused
      (:class:`~torchrl_devdagger.dagger.FleetGate`; the env acted as the novice);
    - ``"expert_failed"`` (bool ``[1]``): the expert gave up on this step (see below).

    An expert that gives up: when the expert raises
    :class:`~torchrl_devdagger.experts.ExpertUnavailableError` (what
    :class:`~torchrl_devdagger.experts.RetryingExpert` raises once its retries are spent),
    ``on_expert_failure="stop"`` (default) does not propagate it: the step is recorded with
    ``"expert_failed"`` set (on every env of a batched step), no label, the novice's action
    executed and no gate decision (``"query_threshold"`` is ``nan``); the error is kept in
    :attr:`failed_error`, a ``RuntimeWarning`` is issued, and from then on the transform neither
    calls the expert nor the gate: every later step acts as the novice, unlabelled (with
    ``"expert_failed"`` ``False``). The rows labelled before the failure, the batch in flight
    included, are intact, so a trainer can store them, checkpoint and then raise
    :attr:`failed_error`. Set :attr:`failed_error` to ``None`` to query again.
    ``on_expert_failure="raise"`` propagates the error at once. Any other error of the expert
    always propagates.

    On a batched env (a :class:`~torchrl.envs.SerialEnv` of N envs, the transform appended once
    over it) the gate sees the N envs of a step together, so a budget can be shared among them;
    the expert runs on the whole batch (:class:`~torchrl_devdagger.experts.PIDExpert` keeps one
    controller per env).

    Args:
        expert (TensorDictModuleBase): reads ``observation_key`` (and ``"step_count"``), writes
            ``expert_command_key`` and ``"action"``, e.g. :class:`~torchrl_devdagger.experts.PIDExpert`.
        gate (Gate): the decision rule.
        execute_expert (bool): where queried, execute the expert's action. With ``False`` the
            expert only labels. Gates that decide the takeover themselves (vanilla DAgger's beta
            mixture) are honoured either way.
        action_key (NestedKey): the policy's action. Defaults to ``"action"``.
        expert_command_key (NestedKey): the expert's command entry. Defaults to ``"expert_action"``.
        label_shape (sequence of int): shape of a label. Defaults to ``(1,)``.
        on_label (callable, optional): called as ``on_label(states, labels)`` the moment the
            expert labels states (``states``: the step's data of the queried envs), e.g. to
            condition a GP novice at once. Defaults to ``None``.
        on_expert_failure (str): ``"stop"`` (default) or ``"raise"``, what an
            :class:`~torchrl_devdagger.experts.ExpertUnavailableError` of the expert does (above).

    Attributes:
        failed_error (ExpertUnavailableError or None): the error the expert gave up with, under
            ``on_expert_failure="stop"``; ``None`` while it has not.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> from torchrl_devdagger.experts import PIDExpert
        >>> from torchrl_devdagger.dagger import AlwaysQuery
        >>> env = make_cartpole_env(max_steps=100)
        >>> env.append_transform(ExpertQueryTransform(PIDExpert(), AlwaysQuery()))
        >>> data = env.rollout(100)  # the expert acts and labels every step: demonstrations
        >>> data["next", "expert_queried"].all()
        tensor(True)

        A remote expert that may give up: the run keeps what was labelled and stops querying.

        >>> from torchrl_devdagger.experts import RetryingExpert
        >>> query = ExpertQueryTransform(RetryingExpert(PIDExpert(), timeout_s=5.0, retries=2), AlwaysQuery())
        >>> env = make_cartpole_env(max_steps=100)
        >>> env.append_transform(query)
        >>> data = env.rollout(100)
        >>> query.failed_error is None, data["next", "expert_failed"].any()
        (True, tensor(False))
    """

    _TEMP = "_expert_query"

    def __init__(
        self,
        expert: TensorDictModuleBase,
        gate: Gate,
        *,
        execute_expert: bool = True,
        action_key: NestedKey = "action",
        expert_command_key: NestedKey = "expert_action",
        label_shape: Sequence[int] = (1,),
        on_label: Callable[[TensorDictBase, torch.Tensor], None] | None = None,
        on_expert_failure: str = "stop",
    ):
        if not isinstance(gate, Gate):
            raise TypeError(f"gate must be a torchrl_devdagger.dagger.Gate, got {type(gate).__name__}.")
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.expert = expert
        self.gate = gate
        self.execute_expert = bool(execute_expert)
        self.action_key = action_key
        self.expert_command_key = expert_command_key
        self.label_shape = torch.Size(label_shape)
        self.on_label = on_label
        self.on_expert_failure = check_choice("on_expert_failure", on_expert_failure, EXPERT_FAILURE_MODES)
        self.failed_error: ExpertUnavailableError | None = None
        self._expert_in_keys = list(dict.fromkeys([*expert.in_keys, "step_count", "is_init"]))

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        novice_action = tensordict.get(self.action_key)
        if self.failed_error is not None:
            return self._act_as_novice(tensordict, novice_action, failed_now=False)
        expert_td = tensordict.select(*self._expert_in_keys, strict=False)
        try:
            expert_td = self.expert(expert_td)
        except ExpertUnavailableError as error:
            if self.on_expert_failure == "raise":
                raise
            self.failed_error = error
            warnings.warn(
                f"ExpertQueryTransform: the expert is unavailable ({error}); this step and every later "
                "one act as the novice, unlabelled (on_expert_failure='stop'); the step is flagged "
                "('next', 'expert_failed').",
                RuntimeWarning,
                stacklevel=2,
            )
            return self._act_as_novice(tensordict, novice_action, failed_now=True)
        command = expert_td.get(self.expert_command_key)
        expert_action = expert_td.get(self.action_key)

        decision = self.gate.decide(tensordict)
        if self.execute_expert or self.gate.decides_takeover:
            execute = decision.execute_expert
        else:
            execute = torch.zeros_like(decision.execute_expert)
        batch_ndim = len(tensordict.batch_size)
        executed_action = torch.where(
            _broadcastable(execute, novice_action.ndim), expert_action.to(novice_action.dtype), novice_action
        )
        tensordict.set(self.action_key, executed_action)

        query = decision.query
        label = torch.where(_broadcastable(query, command.ndim), command, 0.0)
        if self.on_label is not None and query.any():
            if batch_ndim == 0:
                self.on_label(tensordict.unsqueeze(0), command.unsqueeze(0))
            else:
                self.on_label(tensordict[query], command[query])
        tensordict.set(
            self._TEMP,
            {
                "expert_queried": query.unsqueeze(-1),
                "expert_action": label,
                "expert_executed": execute.unsqueeze(-1),
                "novice_action": novice_action,
                "query_threshold": decision.threshold.unsqueeze(-1).to(torch.float32),
                "expert_forced": (
                    torch.zeros_like(query) if decision.forced is None else decision.forced & query
                ).unsqueeze(-1),
                "expert_denied": (
                    torch.zeros_like(query) if decision.denied is None else decision.denied & ~query
                ).unsqueeze(-1),
                "expert_failed": torch.zeros_like(query).unsqueeze(-1),
            },
        )
        return tensordict

    def _act_as_novice(self, tensordict: TensorDictBase, novice_action: torch.Tensor, *, failed_now: bool) -> TensorDictBase:
        """The record of a step without the expert: no label, no gate decision, the novice acts."""
        batch = tensordict.batch_size
        device = novice_action.device
        no = torch.zeros((*batch, 1), dtype=torch.bool, device=device)
        tensordict.set(
            self._TEMP,
            {
                "expert_queried": no,
                "expert_action": torch.zeros((*batch, *self.label_shape), device=device),
                "expert_executed": no.clone(),
                "novice_action": novice_action,
                "query_threshold": torch.full((*batch, 1), float("nan"), device=device),
                "expert_forced": no.clone(),
                "expert_denied": no.clone(),
                "expert_failed": torch.full((*batch, 1), failed_now, dtype=torch.bool, device=device),
            },
        )
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        record = tensordict.get(self._TEMP)
        next_tensordict.update(record)
        if "executed_action" not in next_tensordict.keys():
            next_tensordict.set("executed_action", tensordict.get(self.action_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        spec = self._record_specs(tensordict_reset.batch_size, tensordict_reset.device)
        for key, leaf in spec.items():
            if key not in tensordict_reset.keys():
                tensordict_reset.set(key, leaf.zero())
        return tensordict_reset

    def _record_specs(self, batch: torch.Size, device) -> Composite:
        action_spec = self.parent.full_action_spec[self.action_key]
        return Composite(
            expert_queried=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            expert_action=Unbounded(shape=(*batch, *self.label_shape), device=device),
            expert_executed=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            novice_action=action_spec.clone(),
            executed_action=action_spec.clone(),
            query_threshold=Unbounded(shape=(*batch, 1), device=device),
            expert_forced=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            expert_denied=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            expert_failed=Categorical(2, shape=(*batch, 1), dtype=torch.bool, device=device),
            shape=batch,
        )

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, leaf in self._record_specs(observation_spec.shape, observation_spec.device).items():
            if key not in observation_spec.keys():
                observation_spec[key] = leaf
        return observation_spec


def _broadcastable(mask: torch.Tensor, ndim: int) -> torch.Tensor:
    """``mask`` of shape ``batch`` with trailing singleton dims up to ``ndim`` dims."""
    return mask.reshape(tuple(mask.shape) + (1,) * (ndim - mask.ndim))
