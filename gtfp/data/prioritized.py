"""Prioritized experience replay in plain torch: a TorchRL ``Sampler`` for where TorchRL's own cannot load.

TorchRL's ``PrioritizedSampler`` keeps its priorities in segment trees of its C++ extension, and that
extension does not load against the only CPU build of torch the registry has for gtfp's pin (torch
2.13.0+cpu with torchrl 0.14.1: ``import torchrl._torchrl`` fails on undefined symbols, and
``PrioritizedReplayBuffer`` raises ``SumSegmentTreeFp32 is not available``). :class:`TensorPrioritizedSampler`
is the same sampler on a priority tensor: the same probabilities ``P(i) ∝ (p_i + eps) ** alpha``, the
same importance weights ``(P(i) / min P) ** -beta`` under the same info key, ``"priority_weight"``, and
the same ``update_priority``, so a ``ReplayBuffer(sampler=TensorPrioritizedSampler(...))`` is a
drop-in for ``PrioritizedReplayBuffer``. Sampling is ``torch.multinomial``, O(N) a batch rather than
O(log N) a draw: fine for the window buffers of gtfp's size (tens of thousands).

Example: a loss with ``reduction="none"`` weighted by the buffer, its per-window losses as new priorities.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import LazyTensorStorage, ReplayBuffer
    >>> rb = ReplayBuffer(storage=LazyTensorStorage(100), batch_size=8,
    ...                   sampler=TensorPrioritizedSampler(100, alpha=0.7, beta=0.5))
    >>> _ = rb.extend(TensorDict({"x": torch.randn(100, 2)}, batch_size=[100]))
    >>> batch, info = rb.sample(return_info=True)
    >>> per_window = batch["x"].pow(2).sum(-1)  # e.g. loss(batch)["loss_forecaster"] with reduction="none"
    >>> loss = (info["priority_weight"] * per_window).mean()
    >>> rb.update_priority(info["index"], per_window.detach())
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage

from gtfp.atomic import load_torch, save_atomic

__all__ = ["TensorPrioritizedSampler"]


class TensorPrioritizedSampler(Sampler):
    """Prioritized replay (Schaul et al., 2015) with TorchRL's ``PrioritizedSampler`` rules, in torch.

    Args:
        max_capacity: the storage's capacity (indices ``[0, max_capacity)``).
        alpha: how much the priorities count (0: uniform).
        beta: how much the importance weights correct for it (1: fully).
        eps: added to every priority, so none is never drawn.
        generator: the ``torch.Generator`` draws come from (torch's global RNG when None).

    New entries get the largest priority seen so far (1 at first), as TorchRL's do.
    """

    def __init__(self, max_capacity: int, alpha: float, beta: float, eps: float = 1e-8,
                 generator: torch.Generator | None = None) -> None:
        if not isinstance(max_capacity, int) or max_capacity < 1:
            raise ValueError(f"TensorPrioritizedSampler: max_capacity must be an int >= 1, got {max_capacity!r}")
        if not alpha >= 0 or not beta >= 0 or not eps > 0:
            raise ValueError(f"TensorPrioritizedSampler: alpha and beta must be >= 0 and eps > 0, got alpha={alpha}, "
                             f"beta={beta}, eps={eps}")
        self.max_capacity, self.alpha, self.beta, self.eps, self.generator = max_capacity, alpha, beta, eps, generator
        self._empty()

    @property
    def default_priority(self) -> float:
        return self._max_priority

    def _empty(self) -> None:
        self._priority = torch.zeros(self.max_capacity, dtype=torch.float64)  # (p + eps) ** alpha; 0: never written
        self._max_priority = 1.0

    def _set(self, index: torch.Tensor, priority: torch.Tensor) -> None:
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        priority = torch.as_tensor(priority, dtype=torch.float64).reshape(-1).expand(index.shape)
        if not bool(torch.isfinite(priority).all()) or bool((priority < 0).any()):
            raise ValueError(f"TensorPrioritizedSampler: priorities must be finite and >= 0, got {priority.tolist()}")
        if index.numel() and not (0 <= int(index.min()) and int(index.max()) < self.max_capacity):
            raise IndexError(f"TensorPrioritizedSampler: index out of [0, {self.max_capacity}): {index.tolist()}")
        self._priority[index] = (priority + self.eps) ** self.alpha

    def add(self, index: int) -> None:
        self.extend(torch.as_tensor([index]))

    def extend(self, index: torch.Tensor) -> None:
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        self._set(index, torch.full(index.shape, self.default_priority, dtype=torch.float64))

    def update_priority(self, index: torch.Tensor, priority: torch.Tensor, *, storage: Storage | None = None) -> None:
        """Set the priorities of ``index`` (e.g. each window's loss); the largest ever becomes the default."""
        priority = torch.as_tensor(priority, dtype=torch.float64).detach().reshape(-1)
        self._set(index, priority)
        if priority.numel():
            self._max_priority = max(self._max_priority, float(priority.max()))

    def mark_update(self, index: torch.Tensor, *, storage: Storage | None = None) -> None:
        self.extend(index)

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """``batch_size`` indices drawn with replacement by priority, and their ``"priority_weight"``."""
        size = len(storage)
        if size == 0:
            raise RuntimeError("TensorPrioritizedSampler: the storage is empty; extend the buffer before sampling")
        priority = self._priority[:size]
        if not bool((priority > 0).all()):
            raise RuntimeError("TensorPrioritizedSampler: an entry of the storage has no priority; add data through "
                               "the buffer (extend / add), which gives each new entry the default priority")
        index = torch.multinomial(priority, batch_size, replacement=True, generator=self.generator)
        weight = (priority[index] / priority.min()) ** -self.beta
        return index, {"priority_weight": weight.to(torch.float32)}

    def state_dict(self) -> dict[str, Any]:
        return {"priority": self._priority.clone(), "max_priority": self._max_priority}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if tuple(state_dict["priority"].shape) != (self.max_capacity,):
            raise ValueError(f"TensorPrioritizedSampler: a state of capacity {state_dict['priority'].shape[0]} "
                             f"cannot load into one of {self.max_capacity}")
        self._priority = state_dict["priority"].to(torch.float64).clone()
        self._max_priority = float(state_dict["max_priority"])

    def dumps(self, path: str | Path) -> None:
        save_atomic(self.state_dict(), Path(path) / "sampler_priorities.pt")

    def loads(self, path: str | Path) -> None:
        self.load_state_dict(load_torch(Path(path) / "sampler_priorities.pt"))

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(max_capacity={self.max_capacity}, alpha={self.alpha}, beta={self.beta}, "
                f"eps={self.eps})")
