"""TorchRL's collectors for a DAgger run: in-process, multi-process or Ray, one factory for all three."""
from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import EnvBase

from torchrl_devdagger._validation import check_choice, check_int
from torchrl_devdagger.config.run import BACKENDS
from torchrl_devdagger.dagger.query_transform import decode_query_state, encode_query_state
from torchrl_devdagger.dagger.requirements import ensure_step_counter

__all__ = ["BACKENDS", "ensure_step_counter", "load_worker_query_states", "make_collector", "sync_policy", "worker_query_states"]


def _with_step_counter(factory: Callable[[], EnvBase]) -> EnvBase:
    """``factory()`` with a step counter (:func:`ensure_step_counter`): a worker's env (picklable as a partial)."""
    return ensure_step_counter(factory())


def make_collector(
    env: EnvBase | Sequence[Callable[[], EnvBase]],
    policy: TensorDictModuleBase,
    *,
    frames_per_batch: int,
    total_frames: int,
    backend: str = "multiprocessing",
    policy_device: torch.device | str | None = None,
    ray_init_config: Mapping[str, Any] | None = None,
    remote_config: Mapping[str, Any] | None = None,
) -> BaseCollector:
    """The collector of a DAgger run: a single :class:`~torchrl.collectors.Collector`, or one per worker.

    ``env`` an env: TorchRL's :class:`~torchrl.collectors.Collector`, in this process.

    ``env`` a sequence of ``W`` env factories (picklable zero-argument callables, each building its
    worker's env with its :class:`~torchrl_devdagger.dagger.ExpertQueryTransform`): ``W`` workers,
    each stepping its env with its own copy of ``policy``, gathered synchronously into batches of
    ``frames_per_batch`` env steps over all workers (``frames_per_batch / W`` each, stacked along a
    leading worker dim). ``backend="multiprocessing"`` uses TorchRL's
    :class:`~torchrl.collectors.MultiSyncCollector` (spawned processes on this machine; the
    policy's weights and buffers go through shared memory, with the atomic
    :class:`~torchrl.weight_update.SharedMemWeightSyncScheme`: a worker sees new weights only
    after :func:`sync_policy`, never a mix of two versions); ``backend="ray"`` uses TorchRL's
    :class:`~torchrl.collectors.distributed.RayCollector` (one Ray actor per worker, on a local
    Ray instance or the cluster ``ray_init_config`` points at, e.g. ``{"address": "auto"}``).

    Workers read the policy's weights only at a :func:`sync_policy`; the trainer calls it after
    each batch that changed the novice. Each multiprocessing worker runs one torch thread
    (TorchRL's ``num_sub_threads``).

    Every env gets TorchRL's :class:`~torchrl.envs.StepCounter` if it counts no steps
    (:func:`~torchrl_devdagger.dagger.ensure_step_counter`, in place for a
    :class:`~torchrl.envs.TransformedEnv`; in each worker for env factories): the trainer reads
    ``"step_count"``. The collector's env is ``collector.env``.

    Args:
        env: the env, or the workers' env factories.
        policy (TensorDictModuleBase): the novice; its parameters and buffers are the weights synced.
        frames_per_batch (int): env steps per batch, over all workers (a multiple of ``W``).
        total_frames (int): env steps in all.
        backend (str): ``"multiprocessing"`` or ``"ray"`` (only with env factories).
        policy_device: where the policy runs (each worker's copy too).
        ray_init_config (mapping, optional): ``ray.init`` keyword arguments (``backend="ray"``);
            default: a local instance with one CPU per worker.
        remote_config (mapping, optional): the Ray actors' resources; default ``{"num_cpus": 1}``.

    Raises:
        ValueError: for an unknown backend, or a batch that does not split evenly over the workers.
        ImportError: for ``backend="ray"`` without ray installed (``pip install "torchrl-devdagger[ray]"``).

    Examples:
        >>> import functools
        >>> from torchrl_devdagger.dagger import AlwaysQuery, ExpertQueryTransform
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> from torchrl_devdagger.experts import PIDExpert
        >>> def make_env(seed):
        ...     env = make_cartpole_env(max_steps=100, seed=seed)
        ...     return env.append_transform(ExpertQueryTransform(PIDExpert(), AlwaysQuery()))
        >>> collector = make_collector(  # doctest: +SKIP
        ...     [functools.partial(make_env, s) for s in (0, 1)], PIDExpert(),
        ...     frames_per_batch=20, total_frames=100)
    """
    common = dict(trust_policy=True, auto_register_policy_transforms=False)
    if policy_device is not None:
        common["policy_device"] = policy_device
    frames_per_batch = check_int("frames_per_batch", frames_per_batch, minimum=1)
    if isinstance(env, EnvBase):
        env = ensure_step_counter(env)
        return Collector(env, policy, frames_per_batch=frames_per_batch, total_frames=total_frames, **common)
    factories = list(env)
    if not factories or not all(callable(f) for f in factories):
        raise TypeError("make_collector takes an env or a non-empty sequence of env factories (zero-argument callables).")
    factories = [functools.partial(_with_step_counter, f) for f in factories]
    workers = len(factories)
    backend = check_choice("collector.backend", backend, BACKENDS)
    if frames_per_batch % workers:
        raise ValueError(
            f"frames_per_batch={frames_per_batch} does not split over {workers} workers: it must be a multiple "
            f"of collector.num_workers={workers}."
        )
    if backend == "multiprocessing":
        from torchrl.collectors import MultiSyncCollector
        from torchrl.weight_update import SharedMemWeightSyncScheme

        return MultiSyncCollector(
            factories,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
    try:
        import ray  # noqa: F401
    except ImportError as err:
        raise ImportError(
            'collector.backend=ray needs ray: pip install "torchrl-devdagger[ray]" (or pip install "ray[default]").'
        ) from err
    from torchrl.collectors.distributed import RayCollector

    init = dict(ray_init_config) if ray_init_config is not None else {"num_cpus": workers, "include_dashboard": False}
    remote = dict(remote_config) if remote_config is not None else {"num_cpus": 1}
    collector = RayCollector(
        factories,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=total_frames,
        collector_class=Collector,
        collector_kwargs=common,
        num_collectors=workers,
        sync=True,
        ray_init_config=init,
        remote_configs=remote,
    )
    collector.update_policy_weights_(policy)  # the remote copies start from the novice as it is now
    return collector


def sync_policy(collector: BaseCollector, policy: TensorDictModuleBase) -> None:
    """Sends ``policy``'s weights and buffers to the collector's workers (nothing to do in-process).

    The GP novice's training set lives in fixed-capacity buffers of
    :class:`~torchrl_devdagger.modules.GPPolicy` (inputs, targets, ``num_data``, statistics), so a
    refit or a conditioning reaches the workers as a weight update of unchanged shapes; each
    worker's prediction cache sees the new tensor versions and rebuilds on its next call.
    """
    if isinstance(collector, Collector):
        return
    collector.update_policy_weights_(policy)


# ---------------------------------------------------------------- the gates and experts of the workers
def _per_worker(state_dict) -> list[dict]:
    """A collector's ``state_dict()`` as one collector state per worker (MultiSyncCollector: ``workerN`` entries;
    RayCollector: a list)."""
    if isinstance(state_dict, Mapping):
        workers = sorted((k for k in state_dict if str(k).startswith("worker")), key=lambda k: int(str(k)[6:]))
        return [state_dict[k] for k in workers]
    return list(state_dict)


def _query_keys(worker_state: Mapping) -> list[str]:
    env_state = worker_state.get("env_state_dict", {})
    return [k for k, v in env_state.items() if str(k).endswith("_extra_state") and decode_query_state(v) is not None]


def worker_query_states(collector: BaseCollector) -> list[dict[str, Any]]:
    """The state of each worker's :class:`~torchrl_devdagger.dagger.ExpertQueryTransform`: ``{"gate": ...,
    "expert": ...}`` per worker, read through TorchRL's ``collector.state_dict()`` between two batches.

    Raises:
        ValueError: for an in-process collector (read ``query.gate.state_dict()`` there), or a worker whose env
            has no ExpertQueryTransform (or more than one).
    """
    if isinstance(collector, Collector):
        raise ValueError("worker_query_states: an in-process collector has no workers; read the transform's gate directly.")
    states = []
    for w, worker in enumerate(_per_worker(collector.state_dict())):
        keys = _query_keys(worker)
        if len(keys) != 1:
            raise ValueError(
                f"worker_query_states: worker {w}'s env state holds {len(keys)} ExpertQueryTransform states; each worker's "
                "env must carry exactly one ExpertQueryTransform (append it in the env factory)."
            )
        states.append(decode_query_state(worker["env_state_dict"][keys[0]]))
    return states


def load_worker_query_states(collector: BaseCollector, states: Sequence[Mapping[str, Any]]) -> None:
    """Gives each worker's :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` the gate and expert state of
    :func:`worker_query_states` (worker ``w`` gets ``states[w]``), through TorchRL's ``collector.load_state_dict``;
    the rest of each worker's state (its env, policy and counters) is left as it is.

    Raises:
        ValueError: for another number of workers than of states.
    """
    current = collector.state_dict()
    workers = _per_worker(current)
    if len(workers) != len(states):
        raise ValueError(
            f"load_worker_query_states: the collector has {len(workers)} worker(s) but {len(states)} states were given "
            "(a checkpoint resumes with as many workers as the run that wrote it: collector.num_workers)."
        )
    for worker, state in zip(workers, states):
        keys = _query_keys(worker)
        if len(keys) != 1:
            raise ValueError("load_worker_query_states: each worker's env must carry exactly one ExpertQueryTransform.")
        worker["env_state_dict"][keys[0]] = encode_query_state(dict(state))
    collector.load_state_dict(current)
