"""What a DAgger run needs of the user's env, expert and novice, checked before any env step.

- :func:`ensure_step_counter`: the trainer counts episodes and hand-overs (and the PID expert finds
  episode starts) with the env's ``"step_count"``; this adds TorchRL's
  :class:`~torchrl.envs.StepCounter` to an env that lacks one (:func:`make_collector` calls it).
- :func:`check_gate_inputs`: a gate that reads the novice's std (``gate.std_key``, ``gate.prior_key``:
  :class:`~torchrl_devdagger.dagger.UncertaintyGate`, :class:`~torchrl_devdagger.dagger.QuantileGate`,
  wrapped in a :class:`~torchrl_devdagger.dagger.WarmupGate` or a :class:`~torchrl_devdagger.dagger.FleetGate`)
  queries on every step when the novice writes no std: a silent behaviour cloning. This refuses it
  (:class:`~torchrl_devdagger.dagger.DAggerTrainer` calls it).

The expert's label (``expert_command_key``, else ``"action"``) is checked by
:class:`~torchrl_devdagger.dagger.ExpertQueryTransform` itself.
"""
from __future__ import annotations

from typing import Any

from tensordict.utils import NestedKey, unravel_key
from torchrl.envs import Compose, EnvBase, StepCounter, TransformedEnv
from torchrl.envs.transforms import Transform

from torchrl_devdagger.dagger.gates import Gate

__all__ = ["STEP_COUNT_KEY", "ensure_step_counter", "has_step_count", "gate_input_keys", "check_gate_inputs",
           "missing_step_count_message"]

#: The entry the trainer's episode and hand-over counts read (TorchRL's StepCounter writes it).
STEP_COUNT_KEY = "step_count"


def _transforms(env: Any):
    """Every transform of ``env``: outer TransformedEnv first, through nested Composes and base envs."""
    while isinstance(env, TransformedEnv):
        stack = [env.transform]
        while stack:
            transform = stack.pop(0)
            if isinstance(transform, Compose):
                stack[:0] = list(transform.transforms)
            elif isinstance(transform, Transform):
                yield transform
        env = env.base_env


def has_step_count(env: EnvBase, key: NestedKey = STEP_COUNT_KEY) -> bool:
    """Whether ``env`` writes ``key`` (``"step_count"``): a :class:`~torchrl.envs.StepCounter` anywhere in its
    transforms (nested :class:`~torchrl.envs.TransformedEnv` and :class:`~torchrl.envs.Compose` included),
    or an entry of its observation spec (a :class:`~torchrl.envs.SerialEnv` of envs that count their steps,
    a custom env that writes it)."""
    if any(isinstance(t, StepCounter) for t in _transforms(env)):
        return True
    try:
        keys = env.observation_spec.keys(True, True)
    except Exception:  # an env whose spec cannot be built yet: decided by the transforms only
        return False
    return unravel_key(key) in {unravel_key(k) for k in keys}


def ensure_step_counter(env: EnvBase, max_steps: int | None = None) -> EnvBase:
    """``env`` with TorchRL's :class:`~torchrl.envs.StepCounter` when it counts no steps; ``env`` unchanged otherwise.

    The step counter goes first, right after the base env (inserted in place into a
    :class:`~torchrl.envs.TransformedEnv`, whose transforms keep their identity; a bare env is wrapped
    in a new one), so that every transform after it sees ``"step_count"``: the expert-query transform
    (the PID expert finds episode starts with it) and :class:`~torchrl_devdagger.dagger.EnvSnapshot`,
    which must restore it on resume. ``max_steps`` caps the episodes (truncation), as
    ``StepCounter(max_steps)`` does; it is ignored for an env that already counts its steps.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = ensure_step_counter(GymEnv("CartPole-v1"), max_steps=100)
        >>> env.rollout(3)["step_count"].flatten().tolist()
        [0, 1, 2]
        >>> ensure_step_counter(env) is env
        True
    """
    if not isinstance(env, EnvBase):
        raise TypeError(f"ensure_step_counter takes a TorchRL env, got {type(env).__name__}.")
    if has_step_count(env):
        return env
    counter = StepCounter(max_steps)
    if not isinstance(env, TransformedEnv):
        return TransformedEnv(env, counter)
    if not isinstance(env.transform, Compose):
        # TransformedEnv.insert_transform would clone a lone transform (the caller's query transform):
        # put the same object in a Compose first.
        transform = env.transform
        transform.reset_parent()
        env.transform = Compose(transform)
        env.empty_cache()
    env.insert_transform(0, counter)
    return env


def missing_step_count_message(where: str) -> str:
    return (
        f"{where}: the env writes no {STEP_COUNT_KEY!r} entry. The trainer counts episodes and expert/novice "
        "hand-overs with it, and episode-aware experts (the PID) find episode starts with it. Add TorchRL's "
        "StepCounter: env = ensure_step_counter(env) (torchrl_devdagger.dagger), before the collector is built "
        "(make_collector does it for you)."
    )


def gate_input_keys(gate: Gate) -> list[tuple[Gate, str, NestedKey]]:
    """``(gate, attribute, key)`` for each novice entry the gate reads: ``std_key``, ``prior_key`` and ``loc_key`` of the gate
    and of the gates it wraps (``gate.gate``: :class:`WarmupGate`, :class:`FleetGate`), innermost reader kept."""
    chain, seen = [], set()
    current = gate
    while isinstance(current, Gate) and id(current) not in seen:
        seen.add(id(current))
        chain.append(current)
        current = getattr(current, "gate", None)
    found: dict[Any, tuple[Gate, str, NestedKey]] = {}
    for g in reversed(chain):  # innermost first: a FleetGate's std_key is its wrapped gate's
        for attribute in ("std_key", "prior_key", "loc_key"):
            key = getattr(g, attribute, None)
            if key is not None and unravel_key(key) not in found:
                found[unravel_key(key)] = (g, attribute, key)
    return list(found.values())


def _gate_name(gate: Gate) -> str:
    names, seen, current = [], set(), gate
    while isinstance(current, Gate) and id(current) not in seen:
        seen.add(id(current))
        names.append(type(current).__name__)
        current = getattr(current, "gate", None)
    return "(".join(names) + ")" * (len(names) - 1)


def check_gate_inputs(gate: Gate, policy: Any, env: EnvBase | None = None, *, novice: Any = None) -> None:
    """Refuses a gate that reads a std the novice does not write (it would query on every step).

    The novice's entries are ``policy.out_keys`` (its declared outputs), with the env's own observation
    entries (``env``, optional). Gates that read no std (:class:`AlwaysQuery`, :class:`NeverQuery`,
    :class:`RandomGate`, :class:`BetaMixtureGate`) pass with any novice; a policy that declares no
    ``out_keys`` is not checked.

    Args:
        gate (Gate): the run's gate.
        policy: the module the collector runs (``learner.policy``).
        env (EnvBase, optional): the collection env, whose observation entries also reach the gate.
        novice (optional): the learner, named in the message.

    Raises:
        ValueError: naming the gate (its class and the keys it reads) and the novice (its class and out_keys).
    """
    needed = gate_input_keys(gate)
    out_keys = getattr(policy, "out_keys", None)
    if not needed or out_keys is None:
        return
    available = {unravel_key(k) for k in out_keys}
    if env is not None:
        try:
            available |= {unravel_key(k) for k in env.observation_spec.keys(True, True)}
        except Exception:
            pass
    missing = [(g, attribute, key) for g, attribute, key in needed if unravel_key(key) not in available]
    if not missing:
        return
    reads = ", ".join(f"{key!r} ({type(g).__name__}.{attribute})" for g, attribute, key in needed)
    lacks = ", ".join(repr(key) for _, _, key in missing)
    who = f"{type(novice).__name__} (policy {type(policy).__name__})" if novice is not None else type(policy).__name__
    raise ValueError(
        f"The gate {_gate_name(gate)} reads {reads} from the novice's output, but the novice {who} writes "
        f"out_keys={[k for k in out_keys]}, without {lacks}: the gate would query the expert on every step "
        "(a silent behaviour cloning). Use a gate that reads no std (AlwaysQuery, NeverQuery, RandomGate, "
        "BetaMixtureGate), a std the novice writes (e.g. QuantileGate(std='predictive') for a novice that "
        "writes 'scale'), or a novice with uncertainty (GPPolicy writes 'scale', 'latent_scale' and the prior stds)."
    )
