"""The aggregated dataset of DAgger: a replay buffer that keeps only labelled rows."""
from __future__ import annotations

import heapq
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictMaxValueWriter, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler
from torchrl.data.replay_buffers.writers import TensorDictRoundRobinWriter

from torchrl_devdagger._validation import check_choice, check_int
from torchrl_devdagger.config.run import LABEL_MODES, WHEN_FULL

__all__ = ["LabelledReplayBuffer", "LowestStdWriter", "LABEL_MODES", "WHEN_FULL"]

_METADATA = "labelled_buffer.json"  # written by LabelledReplayBuffer.dumps beside TorchRL's own files


class LowestStdWriter(TensorDictMaxValueWriter):
    """A TorchRL writer that, once the storage is full, evicts the row of lowest novice std.

    It is TorchRL's :class:`~torchrl.data.TensorDictMaxValueWriter` (keep the top rows of a rank
    entry) with three changes for DAgger's dataset:

    * ties are broken by age: the rank of a row is ``(std, arrival)``, so among rows of equal
      std the oldest goes first, and rows without a std (``NaN``, e.g. an MLP novice writes none)
      rank below every row with one and go oldest first: a ring buffer;
    * a whole batch is ranked in one pass (no per-row tensordict indexing), and the storage slot
      of every row's arrival number is kept, so :meth:`arrival_order` gives the rows oldest first;
    * :meth:`dumps` / :meth:`loads` save the heap exactly (JSON, float64 ranks), so a resumed run
      evicts what the original would have.

    The arriving row competes too: a row whose std is lower than that of every stored row is not
    stored (it is the least informative of them all). ``discarded`` counts those.

    Args:
        rank_key (NestedKey): the row entry holding the std. Defaults to ``"novice_std"``.

    Examples:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(2), writer=LowestStdWriter())
        >>> _ = rb.extend(TensorDict(novice_std=torch.tensor([0.3, 0.1, 0.2]), batch_size=[3]))
        >>> sorted(rb[:]["novice_std"].tolist())  # 0.1 was evicted
        [0.20000000298023224, 0.30000001192092896]
    """

    def __init__(self, rank_key: NestedKey = "novice_std", **kwargs) -> None:
        super().__init__(rank_key=rank_key, **kwargs)
        self._arrivals = 0  # rows offered so far (stored or not): the age tie-breaker
        self.discarded = 0  # arriving rows that were not stored (lower std than every stored row)
        self._slot_arrival: torch.Tensor | None = None  # [max_size] arrival number of each slot's row
        self._last_slot = -1  # the slot written last (the storage's own record of it is not saved)

    def _slots(self) -> torch.Tensor:
        max_size = self._storage.max_size
        if self._slot_arrival is None or self._slot_arrival.numel() != max_size:
            self._slot_arrival = torch.full((max_size,), -1, dtype=torch.long)
        return self._slot_arrival

    def add(self, data: TensorDictBase) -> int | torch.Tensor:
        index = self.extend(data.unsqueeze(0))
        return index[0]

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        if data.batch_dims != 1:
            raise RuntimeError(f"LowestStdWriter takes a 1-D batch of rows, got batch size {tuple(data.batch_size)}.")
        n = data.shape[0]
        max_size = self._storage.max_size
        slots = self._slots()
        ranks = data.get(self._rank_key).reshape(n, -1).to(torch.float64).amax(-1)
        ranks = torch.where(torch.isnan(ranks), torch.full_like(ranks, -math.inf), ranks).tolist()
        heap = self._current_top_values
        placed: dict[int, tuple[int, int]] = {}  # storage slot -> (row of data, arrival)
        for row, rank in enumerate(ranks):
            arrival = self._arrivals
            self._arrivals += 1
            if len(heap) < max_size:
                slot = self._cursor
                self._cursor += 1
                heapq.heappush(heap, (rank, arrival, slot))
            elif (rank, arrival) > heap[0][:2]:
                slot = heap[0][2]
                heapq.heapreplace(heap, (rank, arrival, slot))
            else:
                self.discarded += 1
                continue
            placed[slot] = (row, arrival)
        out_index = torch.full((n,), -1, dtype=torch.long, device=data.device)
        if placed:
            storage_idx = torch.tensor(list(placed), dtype=torch.long)
            rows = torch.tensor([r for r, _ in placed.values()], dtype=torch.long)
            slots[storage_idx] = torch.tensor([a for _, a in placed.values()], dtype=torch.long)
            out_index[rows.to(out_index.device)] = storage_idx.to(out_index.device)
            self._storage.set(storage_idx, data[rows])
            self._write_count += len(placed)
            self._last_slot = int(storage_idx[-1])
        index = self._replicate_index(out_index)
        self._mark_update_entities(index)
        return index

    def arrival_order(self, n: int) -> torch.Tensor:
        """Storage slots of the first ``n`` rows, oldest arrival first."""
        return self._slots()[:n].argsort()

    def _empty(self, empty_write_count: bool = True) -> None:
        super()._empty(empty_write_count)
        self._arrivals = 0
        self.discarded = 0
        self._slot_arrival = None
        self._last_slot = -1

    def dumps(self, path) -> None:
        path = Path(path).absolute()
        path.mkdir(parents=True, exist_ok=True)
        state = {
            "cursor": self._cursor,
            "write_count": self._write_count,
            "rank_key": self._rank_key if isinstance(self._rank_key, str) else list(self._rank_key),
            "arrivals": self._arrivals,
            "discarded": self.discarded,
            "last_slot": self._last_slot,
            "heap": [list(entry) for entry in self._current_top_values],  # [rank, arrival, slot]
            "slot_arrival": self._slots().tolist(),
        }
        (path / "metadata.json").write_text(json.dumps(state))  # -inf ranks are written as -Infinity

    def loads(self, path) -> None:
        path = Path(path).absolute()
        try:
            state = json.loads((path / "metadata.json").read_text())
            heap = [(float(rank), int(arrival), int(slot)) for rank, arrival, slot in state["heap"]]
            slot_arrival = torch.tensor(state["slot_arrival"], dtype=torch.long)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(
                f"LowestStdWriter.loads({str(path)!r}): not the state of a dataset with dataset.when_full='drop_lowest_std' "
                f"({type(err).__name__}: {err}); load it into a dataset with the when_full it was written with."
            ) from err
        self._cursor = int(state["cursor"])
        self._write_count = int(state["write_count"])
        key = state["rank_key"]
        self._rank_key = key if isinstance(key, str) else tuple(key)
        self._arrivals = int(state["arrivals"])
        self.discarded = int(state["discarded"])
        heapq.heapify(heap)
        self._current_top_values = heap
        self._slot_arrival = slot_arrival
        self._last_slot = int(state.get("last_slot", -1))
        set_last_cursor = getattr(self._storage, "_set_last_cursor", None)
        if set_last_cursor is not None and self._last_slot >= 0:
            # TorchRL's storage checkpointer reads it at the next dumps (a resumed run may write nothing before)
            set_last_cursor(self._last_slot)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(rank_key={self._rank_key!r}, rows={len(self._current_top_values)}, discarded={self.discarded})"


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

    When the ``max_size`` rows are taken, ``when_full`` says what happens to new labels:

    * ``"error"`` (default): refuse them with a ``RuntimeError`` (DAgger must not drop labels
      silently; the recipes size the buffer to the run, so this never fires there);
    * ``"drop_oldest"``: a ring buffer (TorchRL's round-robin writer): the oldest rows go;
    * ``"drop_lowest_std"``: the rows of lowest novice std *when they were labelled* go, the least
      informative ones (:class:`LowestStdWriter`, ties and rows without a std oldest first). Each
      row then also stores ``"novice_std"``: the largest entry of the batch's ``std_key``
      (the novice's ``"scale"``) at that step, ``NaN`` where the batch has none.

    With eviction, a novice refitted on ``dataset[:]`` holds at most ``max_size`` rows, and a GP
    conditioned online between refits at most ``max_size`` plus the labels of one refit period
    (twice that with mirrored labels): see :meth:`GPLearner.check_capacity
    <torchrl_devdagger.dagger.GPLearner.check_capacity>`. ``evicted`` counts the rows that left
    (or, for ``drop_lowest_std``, never entered); the storage order is not the arrival order once
    rows were evicted, :meth:`ordered_rows` is.

    The buffer is a :class:`~torchrl.data.TensorDictReplayBuffer` on a
    :class:`~torchrl.data.LazyTensorStorage`, so ``dumps(path)`` / ``loads(path)`` save and
    restore it (memory-mapped tensors, JSON and TorchRL's small code-free pickles; ``loads``
    refuses a folder with a pickle that names a class or function; the writer's state is saved
    too, so a resumed run evicts what the original would have), and ``sample()`` works as usual.

    Args:
        max_size (int): capacity in rows; the storage is allocated on the first write.
        input_keys (sequence of NestedKey): entries the novice learns from. Defaults to
            ``["observation"]``.
        label_key (NestedKey): the label entry under ``"next"``. Defaults to ``"expert_action"``.
        label_mode (str): ``"expert"`` or ``"expert_and_novice"``.
        novice_label_key (NestedKey): the novice's prediction, for self-labelling. Defaults to ``"loc"``.
        when_full (str): ``"error"``, ``"drop_oldest"`` or ``"drop_lowest_std"``.
        std_key (NestedKey): the novice's std entry ranked by ``"drop_lowest_std"``. Defaults to ``"scale"``.
        batch_size (int, optional): the ``sample()`` batch size.

    Examples:
        >>> buffer = LabelledReplayBuffer(max_size=1000)
        >>> rows = buffer.extend_labelled(collector_batch)  # doctest: +SKIP
        >>> x, y = buffer.inputs_and_labels()  # doctest: +SKIP
        >>> ring = LabelledReplayBuffer(max_size=2000, when_full="drop_oldest")  # a long run's last 2000 labels
    """

    def __init__(
        self,
        max_size: int = 10_000,
        *,
        input_keys: Sequence[NestedKey] = ("observation",),
        label_key: NestedKey = "expert_action",
        label_mode: str = "expert",
        novice_label_key: NestedKey = "loc",
        when_full: str = "error",
        std_key: NestedKey = "scale",
        batch_size: int | None = None,
    ):
        self.max_size = check_int("dataset.max_size", max_size, minimum=1)
        self.input_keys = list(input_keys)
        self.label_key = label_key
        self.label_mode = check_choice("dataset.label_mode", label_mode, LABEL_MODES)
        self.novice_label_key = novice_label_key
        self.when_full = check_choice("dataset.when_full", when_full, WHEN_FULL)
        self.std_key = std_key
        self.evicted = 0
        writer = LowestStdWriter() if self.when_full == "drop_lowest_std" else TensorDictRoundRobinWriter()
        super().__init__(
            storage=LazyTensorStorage(self.max_size), sampler=RandomSampler(), writer=writer, batch_size=batch_size
        )

    def extend_labelled(self, data: TensorDictBase) -> TensorDictBase:
        """Stores the labelled rows of a collected batch and returns them (all of them, evicted or not).

        Raises:
            ValueError: if a stored input or label is not finite, naming the entry.
            RuntimeError: with ``when_full="error"``, when the buffer would overflow (DAgger must
                not drop labels silently).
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
        before = len(self)
        if before + len(rows) > self.max_size:
            if self.when_full == "error":
                raise RuntimeError(
                    f"The dataset is full ({before} of dataset.max_size={self.max_size} rows) and "
                    f"{len(rows)} new labels arrived: raise dataset.max_size, or set dataset.when_full to "
                    "'drop_oldest' or 'drop_lowest_std' to evict rows."
                )
        stored = rows
        if self.when_full == "drop_oldest" and len(rows) > self.max_size:
            stored = rows[len(rows) - self.max_size :]  # a ring buffer keeps the newest max_size of them
        self.extend(stored)
        self.evicted += before + len(rows) - len(self)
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
        if self.when_full == "drop_lowest_std":
            std = picked.get(self.std_key, None)
            if std is None:
                std = torch.full((index.numel(),), math.nan)
            else:
                std = std.reshape(index.numel(), -1).to(torch.float32).amax(-1)
            rows.set("novice_std", std)
        return rows

    def ordered_rows(self) -> TensorDictBase:
        """All stored rows, oldest first (the storage order once rows were evicted is not that)."""
        rows = self[:]
        n = len(rows)
        if n == 0:
            return rows
        writer = self._writer
        if isinstance(writer, LowestStdWriter):
            return rows[writer.arrival_order(n)]
        cursor = int(writer._cursor)
        if n == self.max_size and cursor != 0:  # the ring has wrapped: the oldest row is at the cursor
            return rows[(torch.arange(n) + cursor) % n]
        return rows

    def inputs_and_labels(self, input_key: NestedKey | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """All stored ``(inputs, labels)``, oldest first (``input_key`` defaults to the first input key)."""
        if len(self) == 0:
            raise RuntimeError("The dataset is empty: no labelled step has been stored yet.")
        rows = self.ordered_rows()
        return rows.get(input_key or self.input_keys[0]), rows.get("label")

    @property
    def num_expert_labels(self) -> int:
        """Stored rows labelled by the expert (self-labelled rows excluded)."""
        if len(self) == 0:
            return 0
        return int((~self[:]["self_labelled"]).sum())

    @property
    def rows_received(self) -> int:
        """Rows offered to the buffer so far: the stored ones plus the evicted ones."""
        return len(self) + self.evicted

    def _metadata(self) -> dict[str, Any]:
        return {"max_size": self.max_size, "when_full": self.when_full, "evicted": self.evicted}

    def dumps(self, path) -> None:
        """Saves the buffer to ``path`` (TorchRL's files, plus ``labelled_buffer.json``: the cap, the policy, ``evicted``)."""
        super().dumps(path)
        (Path(path) / _METADATA).write_text(json.dumps(self._metadata()))

    def loads(self, path) -> None:
        """Restores a buffer written by :meth:`dumps`.

        Nothing in the folder runs: a pickle in it that names a class or function (TorchRL's
        ``prefetch.pkl`` and tensordict's ``other.pickle`` are read with ``pickle.load``) is
        refused before anything is read.

        Raises:
            ValueError: when it was written with another ``max_size``, or a ``when_full`` whose
                writer differs (``"error"`` and ``"drop_oldest"`` share one), naming the field.
            UnsafeCheckpointError: for a pickle that could run code, naming the file.
        """
        from torchrl_devdagger.dagger.checkpoint import _refuse_code

        # TorchRL's ReplayBuffer.loads unpickles prefetch.pkl and tensordict's load_memmap any
        # other.pickle: refuse a folder whose pickles name a class or function (code could run)
        _refuse_code(Path(path))
        meta_path = Path(path) / _METADATA
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}  # older dumps: no metadata
        saved_when = meta.get("when_full")
        if saved_when is not None and (saved_when == "drop_lowest_std") != (self.when_full == "drop_lowest_std"):
            raise ValueError(
                f"dataset.when_full={self.when_full!r}, but the dataset at {str(path)!r} was written with "
                f"when_full={saved_when!r}: the eviction state differs; set dataset.when_full={saved_when!r} to load it."
            )
        if meta.get("max_size") is not None and int(meta["max_size"]) != self.max_size:
            raise ValueError(
                f"dataset.max_size={self.max_size}, but the dataset at {str(path)!r} was written with "
                f"max_size={meta['max_size']}: set dataset.max_size={meta['max_size']} to load it."
            )
        super().loads(path)
        self.evicted = int(meta.get("evicted", 0))
