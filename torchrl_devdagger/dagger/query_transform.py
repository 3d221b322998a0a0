"""The expert-query transform: DAgger's decision rule inside the env, so inside TorchRL's collector."""
from __future__ import annotations

import io
import warnings
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs.transforms import Transform

from torchrl_devdagger._validation import check_choice
from torchrl_devdagger.dagger.gates import Gate
from torchrl_devdagger.dagger.oracle_gate import EXPERT_LABEL_KEY
from torchrl_devdagger.dagger.requirements import STEP_COUNT_KEY, has_step_count, missing_step_count_message
from torchrl_devdagger.experts.reliable import ExpertUnavailableError

__all__ = ["EXPERT_FAILURE_MODES", "ExpertQueryTransform", "decode_query_state", "encode_query_state"]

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

    A gate whose ``reads_expert_label`` is true (:class:`~torchrl_devdagger.dagger.OracleGate`, a bound for
    benchmarks) finds the expert's label of the step under ``EXPERT_LABEL_KEY`` while it decides; the entry
    is removed before the env steps, so it is never collected.

    The gate's and the expert's state (warm-up count, quantile history, random generator, the
    PID's integral) travel with the transform's ``state_dict()`` as its extra state, so that
    ``env.state_dict()`` and a TorchRL collector's ``state_dict()`` hold them, from collector
    workers too; ``load_state_dict`` gives them back.

    On a batched env (a :class:`~torchrl.envs.SerialEnv` of N envs, the transform appended once
    over it) the gate sees the N envs of a step together, so a budget can be shared among them;
    the expert runs on the whole batch (:class:`~torchrl_devdagger.experts.PIDExpert` keeps one
    controller per env).

    The label: the expert's ``expert_command_key`` entry if it writes one (the experts of this
    project write ``"expert_action"``, a continuous command), else its action (``action_key``, what
    any stock TorchRL actor writes). A float action is the label as it is; an integer
    (categorical) action becomes a float label: its one-hot vector where ``label_shape`` is
    ``(n,)`` with ``n > 1`` the number of actions, or the action index as a float ``[1]`` where
    ``label_shape`` is ``(1,)``; a one-hot action of ``label_shape`` is cast to float. The source is
    found from the expert's declared ``out_keys`` when the transform is built (an expert that
    declares neither key is refused there, listing the keys it writes), else at its first call; the
    action spec is checked against ``label_shape`` at the env's first reset; a label whose shape is not
    ``label_shape`` is refused, naming both shapes. All of these happen before the env steps.

    The expert reads its ``in_keys`` and, where the env writes them, ``"step_count"`` and
    ``"is_init"``; an episode-aware expert (the PID) needs one of them to find episode starts, and
    :class:`~torchrl_devdagger.dagger.DAggerTrainer` needs ``"step_count"``
    (:func:`~torchrl_devdagger.dagger.ensure_step_counter` adds it; :meth:`check` says if it is missing).

    Args:
        expert (TensorDictModuleBase): reads ``observation_key`` (and ``"step_count"``), writes
            ``expert_command_key`` (the label) and/or ``"action"``, e.g.
            :class:`~torchrl_devdagger.experts.PIDExpert`, or any TorchRL actor.
        gate (Gate): the decision rule.
        execute_expert (bool): where queried, execute the expert's action. With ``False`` the
            expert only labels. Gates that decide the takeover themselves (vanilla DAgger's beta
            mixture) are honoured either way.
        action_key (NestedKey): the policy's action. Defaults to ``"action"``.
        expert_command_key (NestedKey): the expert's command entry, the label where the expert writes
            it (else its action is). Defaults to ``"expert_action"``.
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
        >>> env = env.append_transform(ExpertQueryTransform(PIDExpert(), AlwaysQuery()))
        >>> data = env.rollout(100)  # the expert acts and labels every step: demonstrations
        >>> data["next", "expert_queried"].all()
        tensor(True)

        A remote expert that may give up: the run keeps what was labelled and stops querying.

        >>> from torchrl_devdagger.experts import RetryingExpert
        >>> query = ExpertQueryTransform(RetryingExpert(PIDExpert(), timeout_s=5.0, retries=2), AlwaysQuery())
        >>> env = make_cartpole_env(max_steps=100)
        >>> env = env.append_transform(query)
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
        self._expert_in_keys = list(dict.fromkeys([*expert.in_keys, STEP_COUNT_KEY, "is_init"]))
        self._num_actions: int | None = None  # of a categorical action spec, read at the first reset
        self._spec_checked = False
        #: where the label comes from: "command" (expert_command_key), "action" (action_key), or None
        #: until the expert's first call (an expert that declares no out_keys)
        self.label_source: str | None = self._declared_label_source()

    # ---------------------------------------------------------------- the label's source and shape
    def _declared_label_source(self) -> str | None:
        declared = getattr(self.expert, "out_keys", None)
        if not declared:
            return None
        declared = [unravel_key(k) for k in declared]
        if unravel_key(self.expert_command_key) in declared:
            source = "command"
        elif unravel_key(self.action_key) in declared:
            source = "action"
        else:
            raise ValueError(self._no_label_message(declared, "declares out_keys"))
        if unravel_key(self.action_key) not in declared and self._may_execute():
            raise ValueError(self._no_action_message(declared, "declares out_keys"))
        return source

    def _may_execute(self) -> bool:
        return self.execute_expert or self.gate.decides_takeover

    def _no_label_message(self, keys, verb: str) -> str:
        return (
            f"ExpertQueryTransform: the expert {type(self.expert).__name__} {verb} {list(keys)}, without its label: "
            f"neither expert_command_key={self.expert_command_key!r} nor the action {self.action_key!r}. Pass "
            "expert_command_key=<the entry holding the expert's label> to ExpertQueryTransform."
        )

    def _no_action_message(self, keys, verb: str) -> str:
        return (
            f"ExpertQueryTransform: the expert {type(self.expert).__name__} {verb} {list(keys)}, without the action "
            f"{self.action_key!r} that the env executes where the expert drives. Make it write the action, or pass "
            "execute_expert=False (the expert only labels; a gate that decides the takeover itself, "
            "BetaMixtureGate, still needs the action)."
        )

    def _check_action_spec(self) -> None:
        """At the first reset: the env's action spec against ``label_shape``, for labels taken from the action."""
        self._spec_checked = True
        try:
            spec = self.parent.full_action_spec[self.action_key]
        except (KeyError, AttributeError):
            return
        space_n = getattr(getattr(spec, "space", None), "n", None)
        if isinstance(spec, Categorical) and not isinstance(spec, OneHot) and space_n is not None:
            self._num_actions = int(space_n)
        if self.label_source != "action":
            return
        shape = tuple(self.label_shape)
        if self._num_actions is not None:
            if shape != (1,) and shape != (self._num_actions,):
                raise ValueError(
                    f"ExpertQueryTransform: the label is the expert's categorical action {self.action_key!r} over "
                    f"{self._num_actions} actions, which gives a label of shape ({self._num_actions},) (one-hot) or "
                    f"(1,) (the index), not label_shape={shape}: pass label_shape=({self._num_actions},) or (1,)."
                )
        elif spec.dtype is not None and spec.dtype.is_floating_point:
            batch = len(self.parent.batch_size)
            per_env = tuple(spec.shape[batch:])
            if per_env != shape:
                raise ValueError(
                    f"ExpertQueryTransform: the label is the expert's action {self.action_key!r}, of shape {per_env} "
                    f"per env in the env's action spec, but label_shape={shape}: pass label_shape={per_env}."
                )

    def _label(self, expert_td: TensorDictBase, batch: torch.Size) -> torch.Tensor:
        """The step's label ``[*batch, *label_shape]`` from the expert's output (see the class docstring)."""
        if self.label_source is None:
            written = [k for k in expert_td.keys(True, True) if k not in self._expert_in_keys]
            if expert_td.get(self.expert_command_key, None) is not None:
                self.label_source = "command"
            elif expert_td.get(self.action_key, None) is not None:
                self.label_source = "action"
            else:
                raise ValueError(self._no_label_message(written, "wrote"))
        key = self.expert_command_key if self.label_source == "command" else self.action_key
        value = expert_td.get(key, None)
        if value is None:
            written = [k for k in expert_td.keys(True, True) if k not in self._expert_in_keys]
            raise ValueError(self._no_label_message(written, "wrote"))
        if self.label_source == "action":
            value = self._label_from_action(value, batch)
        per_env = tuple(value.shape[len(batch):])
        if per_env != tuple(self.label_shape) or tuple(value.shape[: len(batch)]) != tuple(batch):
            raise ValueError(
                f"ExpertQueryTransform: the expert's label {key!r} has shape {per_env} per env (shape "
                f"{tuple(value.shape)} for a batch of {tuple(batch)}), but label_shape={tuple(self.label_shape)}: "
                f"pass label_shape={per_env}, or make the expert write labels of shape {tuple(self.label_shape)}."
            )
        return value

    def _label_from_action(self, action: torch.Tensor, batch: torch.Size) -> torch.Tensor:
        dtype = torch.get_default_dtype()
        if action.is_floating_point():
            return action
        per_env = tuple(action.shape[len(batch):])
        shape = tuple(self.label_shape)
        if per_env == shape:
            return action.to(dtype)  # a one-hot action of the label's shape, or an index of shape [1]
        if per_env in ((), (1,)):  # a categorical index
            index = action.reshape(batch).long()
            if shape == (1,):
                return index.unsqueeze(-1).to(dtype)
            n = self._num_actions if self._num_actions is not None else shape[-1]
            if len(shape) == 1 and shape[0] == n and n > 1:
                if bool(((index < 0) | (index >= n)).any()):
                    raise ValueError(
                        f"ExpertQueryTransform: the expert's categorical action {self.action_key!r} is out of "
                        f"[0, {n}) (label_shape={shape}): {index.flatten().tolist()[:8]}."
                    )
                return torch.nn.functional.one_hot(index, n).to(dtype)
        raise ValueError(
            f"ExpertQueryTransform: the expert's integer action {self.action_key!r} has shape {per_env} per env, which "
            f"gives no label of label_shape={shape}: a categorical index gives label_shape (1,) or (number of "
            f"actions,) (one-hot); a one-hot action gives its own shape."
        )

    def check(self, env=None) -> None:
        """Raises a ``ValueError`` for what this transform needs of ``env`` (default: its parent) and lacks.

        The trainer needs the env's ``"step_count"`` (add TorchRL's StepCounter with
        :func:`~torchrl_devdagger.dagger.ensure_step_counter`). The expert's label source was checked when
        the transform was built, and the action spec is at the env's first reset.
        """
        env = self.parent if env is None else env
        if env is not None and not has_step_count(env):
            raise ValueError(missing_step_count_message("ExpertQueryTransform"))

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
        batch_ndim = len(tensordict.batch_size)
        command = self._label(expert_td, tensordict.batch_size)
        expert_action = expert_td.get(self.action_key, None)

        if getattr(self.gate, "reads_expert_label", False):  # an oracle's ranking: the label for this decision only, never stored
            tensordict.set(EXPERT_LABEL_KEY, command)
            try:
                decision = self.gate.decide(tensordict)
            finally:
                del tensordict[EXPERT_LABEL_KEY]
        else:
            decision = self.gate.decide(tensordict)
        if self.execute_expert or self.gate.decides_takeover:
            execute = decision.execute_expert
        else:
            execute = torch.zeros_like(decision.execute_expert)
        if expert_action is None:
            if bool(execute.any()):
                written = [k for k in expert_td.keys(True, True) if k not in self._expert_in_keys]
                raise ValueError(self._no_action_message(written, "wrote"))
            executed_action = novice_action
        else:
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

    # ---------------------------------------------------------------- state: the gate and the expert, the nn.Module way
    def get_extra_state(self) -> torch.Tensor:
        """The gate's and the expert's state (:meth:`Gate.state_dict`, the expert's ``state_dict_controller``) as
        one uint8 tensor, so that ``env.state_dict()``, and a TorchRL collector's ``state_dict()`` from its
        workers, carry it (see :func:`~torchrl_devdagger.dagger.worker_query_states`)."""
        getter = getattr(self.expert, "state_dict_controller", None)
        return encode_query_state({"gate": self.gate.state_dict(), "expert": getter() if getter is not None else None})

    def set_extra_state(self, state) -> None:
        decoded = decode_query_state(state)
        if decoded is None:
            raise ValueError(
                "ExpertQueryTransform.load_state_dict: the extra state is not an ExpertQueryTransform state (the uint8 "
                f"tensor get_extra_state() returns), got {getattr(state, 'dtype', type(state).__name__)}."
            )
        self.gate.load_state_dict(decoded["gate"])
        if decoded["expert"] is not None and hasattr(self.expert, "load_controller_state"):
            self.expert.load_controller_state(decoded["expert"])

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
        key = prefix + "_extra_state"
        absent = key not in state_dict
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)
        if absent and key in missing_keys:  # a state dict from before the gate's state was in it: the gate keeps its own
            missing_keys.remove(key)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        record = tensordict.get(self._TEMP)
        next_tensordict.update(record)
        if "executed_action" not in next_tensordict.keys():
            next_tensordict.set("executed_action", tensordict.get(self.action_key))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if not self._spec_checked:
            self._check_action_spec()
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


_STATE_MAGIC = b"torchrl-devdagger-query-state/1\n"


def encode_query_state(state: dict) -> torch.Tensor:
    """``state`` (tensors, numbers, lists, dicts) as a uint8 tensor, tagged as an ExpertQueryTransform state."""
    buffer = io.BytesIO()
    buffer.write(_STATE_MAGIC)
    torch.save(state, buffer)
    return torch.frombuffer(bytearray(buffer.getvalue()), dtype=torch.uint8)


def decode_query_state(value) -> dict | None:
    """What :func:`encode_query_state` encoded (loaded with ``weights_only=True``: no code runs), or ``None`` for a
    value that is not such a state."""
    if not isinstance(value, torch.Tensor) or value.dtype != torch.uint8 or value.ndim != 1:
        return None
    raw = value.detach().cpu().numpy().tobytes()
    if not raw.startswith(_STATE_MAGIC):
        return None
    return torch.load(io.BytesIO(raw[len(_STATE_MAGIC):]), weights_only=True)


def _broadcastable(mask: torch.Tensor, ndim: int) -> torch.Tensor:
    """``mask`` of shape ``batch`` with trailing singleton dims up to ``ndim`` dims."""
    return mask.reshape(tuple(mask.shape) + (1,) * (ndim - mask.ndim))
