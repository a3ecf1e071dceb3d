"""Named hook points of the epoch trainers, registered like torchrl's ``trainer.register_op(stage, fn)``.

Each op is called as ``op(*stage_args, **kwargs)`` with the ``kwargs`` given at registration, in
registration order. The stages and what they receive:

==============  ====================================  ==========================================
stage           called with                           return value
==============  ====================================  ==========================================
``batch``       ``(batch)`` train minibatch           a replacement TensorDict, or ``None``
``post_optim``  ``(player, losses)`` after each step  ignored (``losses`` is detached)
``eval``        ``(epoch)`` models in eval mode       extra val metrics ``{name: float}`` or None
``log``         ``(epoch, record)``                   extra scalars to log and record, or None
``post_epoch``  ``(epoch, record)``                   ignored; may call ``trainer.request_stop()``
``checkpoint``  ``(path, epoch)`` after a write       ignored
==============  ====================================  ==========================================

``eval`` metrics take part in model selection (e.g. a closed-loop success rate); ``post_epoch``
runs before the epoch's checkpoint so whatever it changes is saved with it.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping

from tensordict import TensorDictBase

__all__ = ["STAGES", "HookRegistry"]

STAGES = ("batch", "post_optim", "eval", "log", "post_epoch", "checkpoint")


class HookRegistry:
    """Ordered ops per stage.

    Examples:
        >>> hooks = HookRegistry()
        >>> hooks.register_op("log", lambda epoch, record, scale: {"x": scale * epoch}, scale=2.0)
        >>> hooks.collect("log", 3, {})
        {'x': 6.0}
    """

    def __init__(self) -> None:
        self._ops: dict[str, list[tuple[Callable, dict]]] = {stage: [] for stage in STAGES}

    def register_op(self, stage: str, op: Callable, **kwargs: Any) -> None:
        """Append ``op`` to ``stage``; it is called with the stage's arguments and ``**kwargs``."""
        if stage not in self._ops:
            raise ValueError(f"unknown hook stage {stage!r}; expected one of {STAGES}")
        if not callable(op):
            raise TypeError(f"hook for stage {stage!r} must be callable, got {type(op).__name__}")
        self._ops[stage].append((op, kwargs))

    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """Chain the ``batch`` ops; one returning ``None`` leaves the batch as it is."""
        for op, kwargs in self._ops["batch"]:
            out = op(batch, **kwargs)
            if out is not None:
                if not isinstance(out, TensorDictBase):
                    raise TypeError(f"batch hook {op!r} returned {type(out).__name__}, expected a TensorDict or None")
                batch = out
        return batch

    def collect(self, stage: str, *args: Any) -> dict[str, float]:
        """Run the ops of ``stage`` and merge the scalar dicts they return."""
        merged: dict[str, float] = {}
        for op, kwargs in self._ops[stage]:
            out = op(*args, **kwargs)
            if out is None:
                continue
            if not isinstance(out, Mapping):
                raise TypeError(f"{stage} hook {op!r} returned {type(out).__name__}, expected a mapping or None")
            merged.update({str(k): float(v) for k, v in out.items()})
        return merged

    def notify(self, stage: str, *args: Any) -> None:
        """Run the ops of ``stage`` for their side effects."""
        for op, kwargs in self._ops[stage]:
            op(*args, **kwargs)
