"""The aggregated dataset of DAgger: a replay buffer that keeps only labelled rows."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from torchrl_devdagger._validation import check_choice, check_int

__all__ = ["LabelledReplayBuffer", "LABEL_MODES"]

LABEL_MODES = ("expert", "expert_and_novice")


class LabelledReplayBuffer(TensorDictReplayBuffer):
    """DAgger's aggregated dataset: the labelled steps of the collected data, nothing else.

    :meth:`extend_labelled` takes a batch from a collector whose env carries
    :class:`~torchrl_devdagger.dagger.ExpertQueryTransform` and stores, for each step whose
    state the expert labelled, the novice's inputs at that step (``input_keys``), the label
    (``"label"``), and where it came from (``"collection_step"``, ``"expert_executed"``).

    ``label_mode="expert"`` (default) stores expert labels only. ``"expert_and_novice"`` also
    stores the novice's own prediction (``novice_label_key``, e.g. ``"loc"``) as the label of the
    steps it acted on, as the DevDAgger authors' code did (flagged ``"self_labelled"``): a
    faithfulness option, not a recommendation, since the novice then learns from itself.

    The buffer is a :class:`~torchrl.data.TensorDictReplayBuffer` on a
    :class:`~torchrl.data.LazyTensorStorage`, so ``dumps(path)`` / ``loads(path)`` save and
    restore it (memory-mapped tensors and JSON, no pickled code), and ``sample()`` works as usual.

    Args:
        max_size (int): capacity in rows; the storage is allocated on the first write.
        input_keys (sequence of NestedKey): entries the novice learns from. Defaults to
            ``["observation"]``.
        label_key (NestedKey): the label entry under ``"next"``. Defaults to ``"expert_action"``.
        label_mode (str): ``"expert"`` or ``"expert_and_novice"``.
        novice_label_key (NestedKey): the novice's prediction, for self-labelling. Defaults to ``"loc"``.
        batch_size (int, optional): the ``sample()`` batch size.

    Examples:
        >>> buffer = LabelledReplayBuffer(max_size=1000)
        >>> rows = buffer.extend_labelled(collector_batch)
        >>> x, y = buffer.inputs_and_labels()
    """

    def __init__(
        self,
        max_size: int = 10_000,
        *,
        input_keys: Sequence[NestedKey] = ("observation",),
        label_key: NestedKey = "expert_action",
        label_mode: str = "expert",
        novice_label_key: NestedKey = "loc",
        batch_size: int | None = None,
    ):
        self.max_size = check_int("dataset.max_size", max_size, minimum=1)
        self.input_keys = list(input_keys)
        self.label_key = label_key
        self.label_mode = check_choice("label_mode", label_mode, LABEL_MODES)
        self.novice_label_key = novice_label_key
        super().__init__(
            storage=LazyTensorStorage(self.max_size), sampler=RandomSampler(), batch_size=batch_size
        )

    def extend_labelled(self, data: TensorDictBase) -> TensorDictBase:
        """Stores the labelled rows of a collected batch and returns them.

        Raises:
            ValueError: if a stored input or label is not finite, naming the entry.
            RuntimeError: when the buffer would overflow (DAgger must not drop labels silently).
        """
        data = data.reshape(-1)
        queried = data.get(("next", "expert_queried")).reshape(-1)
        rows = self._rows(data, queried, data.get(("next", self.label_key)), self_labelled=False)
        if self.label_mode == "expert_and_novice":
            novice = ~queried
            rows = torch.cat([rows, self._rows(data, novice, data.get(self.novice_label_key), self_labelled=True)])
            rows = rows[rows["collection_step"].argsort()]
        if len(rows) == 0:
            return rows
        for key in (*self.input_keys, "label"):
            value = rows.get(key)
            if value.is_floating_point() and not torch.isfinite(value).all():
                raise ValueError(
                    f"Refusing to store non-finite values in the dataset entry {key!r} (collection steps "
                    f"{rows['collection_step'][~torch.isfinite(value).reshape(len(rows), -1).all(-1)].tolist()}): "
                    "check the env and the expert."
                )
        if len(self) + len(rows) > self.max_size:
            raise RuntimeError(
                f"The dataset is full ({len(self)} of dataset.max_size={self.max_size} rows) and "
                f"{len(rows)} new labels arrived: raise dataset.max_size."
            )
        self.extend(rows)
        return rows

    def _rows(self, data: TensorDictBase, mask: torch.Tensor, labels: torch.Tensor, self_labelled: bool):
        steps = data.get("collection_step", None)
        if steps is None:
            steps = torch.arange(data.shape[0])
        index = mask.nonzero().squeeze(-1)
        picked = data[index]
        rows = TensorDict(
            {key: picked.get(key) for key in self.input_keys},
            batch_size=[index.numel()],
        )
        rows.set("label", labels[index].to(torch.float32))
        rows.set("collection_step", steps.reshape(-1)[index])
        rows.set("expert_executed", picked.get(("next", "expert_executed")).reshape(-1))
        rows.set("self_labelled", torch.full((index.numel(),), self_labelled))
        return rows

    def inputs_and_labels(self, input_key: NestedKey | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """All stored ``(inputs, labels)`` in insertion order (``input_key`` defaults to the first input key)."""
        if len(self) == 0:
            raise RuntimeError("The dataset is empty: no labelled step has been stored yet.")
        rows = self[:]
        return rows.get(input_key or self.input_keys[0]), rows.get("label")

    @property
    def num_expert_labels(self) -> int:
        """Rows labelled by the expert (self-labelled rows excluded)."""
        if len(self) == 0:
            return 0
        return int((~self[:]["self_labelled"]).sum())
