"""A flaky or slow expert: retries, a per-call timeout, and a clear error when it gives up."""
from __future__ import annotations

import queue
import threading
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeoutError
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from torchrl_devdagger._validation import check_int, check_positive

__all__ = ["ExpertUnavailableError", "RetryingExpert"]


class ExpertUnavailableError(RuntimeError):
    """The expert failed every attempt of one call (:class:`RetryingExpert`).

    :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` catches it (by default) to record the
    failure and stop querying, so that the labels collected so far can be kept.

    Attributes:
        attempts (int): calls of the wrapped expert made (``retries + 1``).
        timeout_s (float or None): the per-attempt timeout.
        last_error (BaseException): the error of the last attempt (a ``TimeoutError`` for a timeout).
    """

    def __init__(self, message: str, *, attempts: int, timeout_s: float | None, last_error: BaseException):
        super().__init__(message)
        self.attempts = attempts
        self.timeout_s = timeout_s
        self.last_error = last_error


class RetryingExpert(TensorDictModuleBase):
    """Wraps an expert: retries a call that raises or exceeds ``timeout_s``, then gives up clearly.

    Each call runs the wrapped expert; an attempt fails if it raises one of ``retry_on``
    (``Exception`` by default) or, with ``timeout_s``, if it has not returned after ``timeout_s``
    seconds. A failed attempt is retried up to ``retries`` times; when the last one fails, the
    call raises :class:`ExpertUnavailableError` (a ``RuntimeError``) naming the attempts, the
    timeout and the last error.

    A stateful expert (one with ``state_dict_controller`` / ``load_controller_state``, e.g.
    :class:`~torchrl_devdagger.experts.PIDExpert`) is not advanced twice by a retry: its
    controller state is saved before the first attempt and restored before each retry, and
    restored again when the call gives up. The labels of a call that succeeds after retries are
    those of a call that succeeded at once.

    With ``timeout_s=None`` the expert is called directly in the caller's thread (and with
    ``retries=0`` too, the wrapper costs nothing). With a timeout, the attempts run on one
    persistent daemon worker thread, started at the first call, each on a shallow copy of the
    input (the caller waits on a future). Python cannot stop a thread: an attempt that timed out
    keeps running to its end on the worker, the next attempt waits behind it (its ``timeout_s``
    counts that wait), and its writes are undone by the restore that the worker runs before the
    retry. An expert that never returns leaves the worker busy: :class:`ExpertUnavailableError`
    is raised after ``(retries + 1) * timeout_s`` seconds all the same.

    It has the wrapped expert's ``in_keys`` and ``out_keys``; other attributes it does not define
    (``state_dict_controller``, ``load_controller_state``, ``action_type``, ...) are the wrapped
    expert's, when it has them. :meth:`reset` resets the wrapped expert.

    Args:
        expert (TensorDictModuleBase): the expert, e.g. a remote one.
        timeout_s (float, optional): seconds an attempt may take, > 0. ``None`` (default): no limit.
        retries (int): attempts after the first failed one, >= 0. Defaults to 0.
        retry_on (tuple of exception types): the errors that count as a failed attempt (others
            propagate at once; a timeout always counts). Defaults to ``(Exception,)``.

    Attributes:
        calls (int): calls made of the wrapper.
        failed_attempts (int): attempts that failed (raised or timed out), over all calls.

    Examples:
        >>> from torchrl_devdagger.envs import make_cartpole_env
        >>> from torchrl_devdagger.experts import PIDExpert
        >>> expert = RetryingExpert(PIDExpert(), timeout_s=1.0, retries=2)
        >>> data = make_cartpole_env(max_steps=50).rollout(50, expert)
        >>> expert.failed_attempts
        0
    """

    def __init__(
        self,
        expert: TensorDictModuleBase,
        *,
        timeout_s: float | None = None,
        retries: int = 0,
        retry_on: tuple[type[BaseException], ...] = (Exception,),
    ):
        super().__init__()
        if not isinstance(expert, torch.nn.Module) or not hasattr(expert, "in_keys"):
            raise TypeError(f"expert must be a TensorDict module (in_keys, out_keys), got {type(expert).__name__}.")
        self.expert = expert
        self.timeout_s = None if timeout_s is None else check_positive("expert.timeout_s", timeout_s)
        self.retries = check_int("expert.retries", retries, minimum=0)
        self.retry_on = tuple(retry_on)
        self.in_keys = list(expert.in_keys)
        self.out_keys = list(expert.out_keys)
        self.calls = 0
        self.failed_attempts = 0
        self._queue: queue.SimpleQueue | None = None
        self._thread: threading.Thread | None = None

    # ---------------------------------------------------------------- calls
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.calls += 1
        if self.timeout_s is None and self.retries == 0:
            return self.expert(tensordict)
        snapshot = self._snapshot()
        last_error: BaseException | None = None
        for attempt in range(self.retries + 1):
            restore = snapshot if attempt > 0 else None
            try:
                if self.timeout_s is None:
                    if restore is not None:
                        self._restore(restore)
                    return self.expert(tensordict)
                return self._call_on_worker(tensordict, restore)
            except (TimeoutError, *self.retry_on) as error:
                self.failed_attempts += 1
                last_error = error
        self._give_up_state(snapshot)
        attempts = self.retries + 1
        timeout = "no timeout" if self.timeout_s is None else f"timeout_s={self.timeout_s:g} per attempt"
        raise ExpertUnavailableError(
            f"The expert {type(self.expert).__name__} failed {attempts} attempt(s) of one call "
            f"(retries={self.retries}, {timeout}); last error: {type(last_error).__name__}: {last_error}. "
            "If it is only slow or flaky, raise expert.retries or expert.timeout_s; otherwise check the expert.",
            attempts=attempts,
            timeout_s=self.timeout_s,
            last_error=last_error,
        ) from last_error

    def _call_on_worker(self, tensordict: TensorDictBase, restore: Any) -> TensorDictBase:
        inputs = tensordict.copy()  # a late attempt must not write into the caller's data
        grad = torch.is_grad_enabled()
        expert = self.expert

        def attempt() -> TensorDictBase:
            with torch.set_grad_enabled(grad):
                if restore is not None:
                    self._restore(restore)
                return expert(inputs)

        future = self._submit(attempt)
        try:
            result = future.result(timeout=self.timeout_s)
        except FutureTimeoutError:
            future.cancel()  # still queued behind a late attempt: never run it
            raise TimeoutError(f"the call took longer than timeout_s={self.timeout_s:g}") from None
        for key in self.out_keys:
            tensordict.set(key, result.get(key))
        return tensordict

    # ---------------------------------------------------------------- controller state
    def _snapshot(self) -> Any:
        getter = getattr(self.expert, "state_dict_controller", None)
        if getter is None or not hasattr(self.expert, "load_controller_state"):
            return None
        state = getter()
        if isinstance(state, dict):
            return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in state.items()}
        return state

    def _restore(self, snapshot: Any) -> None:
        if snapshot is None:
            return
        state = snapshot
        if isinstance(snapshot, dict):  # a copy: the expert must not alias the snapshot
            state = {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in snapshot.items()}
        self.expert.load_controller_state(state)

    def _give_up_state(self, snapshot: Any) -> None:
        """Leaves the controller as before the call; again after a late attempt, if one runs."""
        if snapshot is None:
            return
        self._restore(snapshot)
        if self._queue is not None:
            self._submit(lambda: self._restore(snapshot))

    def reset(self) -> None:
        """Resets the wrapped expert (if it has a ``reset``)."""
        reset = getattr(self.expert, "reset", None)
        if reset is not None:
            reset()

    # ---------------------------------------------------------------- the worker thread
    def _submit(self, fn: Callable[[], Any]) -> Future:
        if self._thread is None or not self._thread.is_alive():
            self._queue = queue.SimpleQueue()
            self._thread = threading.Thread(target=_work, args=(self._queue,), name="RetryingExpert", daemon=True)
            self._thread.start()
        future: Future = Future()
        self._queue.put((future, fn))
        return future

    def close(self) -> None:
        """Stops the worker thread (after the attempt it runs, if any); a later call starts a new one."""
        if self._queue is not None:
            self._queue.put(None)
        self._queue = None
        self._thread = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()  # the worker does not travel (pickle, deepcopy)
        state["_queue"] = None
        state["_thread"] = None
        return state

    def __getattr__(self, name: str) -> Any:
        try:
            return super().__getattr__(name)
        except AttributeError:
            if name.startswith("__") or name == "expert":
                raise
            modules = self.__dict__.get("_modules") or {}
            expert = modules.get("expert")
            if expert is None:
                raise
            return getattr(expert, name)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.expert!r}, timeout_s={self.timeout_s}, retries={self.retries})"


def _work(jobs: queue.SimpleQueue) -> None:
    """The worker loop: runs each ``(future, fn)`` in turn until it gets ``None``."""
    while True:
        job = jobs.get()
        if job is None:
            return
        future, fn = job
        if not future.set_running_or_notify_cancel():
            continue
        try:
            future.set_result(fn())
        except BaseException as error:  # noqa: BLE001 - handed to the caller
            future.set_exception(error)
