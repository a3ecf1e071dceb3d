"""Single-network training of the MLE-Forecaster and the Nom-Planner on a window dataset."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Literal, Mapping

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import ReplayBuffer

from gtfp.trainers.base import (
    EpochTrainer,
    OptimizerFactory,
    Player,
    SchedulerFactory,
    param_list,
    reduce_on_plateau,
)
from gtfp.trainers.selection import SelectionRule

__all__ = ["SupervisedTrainer"]


def _infer_loss_key(loss_module: nn.Module) -> str:
    keys = [k for k in getattr(loss_module, "out_keys", ()) if isinstance(k, str) and k.startswith("loss_")]
    if len(keys) != 1:
        raise ValueError(f"cannot infer loss_key from {type(loss_module).__name__}.out_keys={keys}; pass loss_key=")
    return keys[0]


class SupervisedTrainer(EpochTrainer):
    """Minimise one ``LossModule``'s ``loss_key`` with one optimizer (the paper's Adam + plateau schedule).

    Args:
        loss_module: returns a TensorDict with ``loss_key`` and scalar metrics (e.g. ``ade``).
        params: the parameters the optimizer owns (a module or an iterable); they must belong to
            ``loss_module``, e.g. only the planner's in the Nom-Planner loss, whose forecaster is frozen.

    Keyword Args:
        train_data, val_data: TensorDicts ``[num_windows]`` with the keys of :mod:`gtfp.keys` (more
            batch dims, e.g. ``[N, T]``, are flattened). ``train_data`` may also be a torchrl
            ``ReplayBuffer`` with a ``SamplerWithoutReplacement``, its ``batch_size`` and
            ``drop_last`` equal to the trainer's: an epoch is one pass over what it stores (resume:
            :mod:`gtfp.trainers.base`).
        run_dir: where ``last.pt``, ``best.pt`` and ``history.json`` go.
        epochs: number of passes over ``train_data`` (the released code: 200).
        batch_size: minibatch size (128); the last, smaller minibatch is kept unless ``drop_last``.
        lr: learning rate of the default Adam; ignored when ``optimizer`` is given.
        optimizer: ``params -> Optimizer`` factory; ``None`` means ``Adam(params, lr)``.
        scheduler: ``Optimizer -> scheduler`` factory stepped once per epoch, ``None`` for none.
            A ``ReduceLROnPlateau`` is stepped on the mean ``scheduler_on`` loss.
        scheduler_on: ``"train"`` (as the released code) or ``"val"``.
        loss_key: the entry to minimise; inferred from ``loss_module.out_keys`` when unique.
        selection_metric, selection_mode: val metric picking ``best.pt`` (default: the val loss, min).
        selection_min_epoch: the first eligible epoch (earlier ones only as a fallback): 1 keeps a fine-tuned
            network's starting point (epoch 0) out of the choice, as :class:`~gtfp.trainers.GameTrainer` does.
        logger: any ``torchrl.record.loggers.Logger``; every history entry is logged at step = epoch.
        seed: seeds the minibatch order and the global RNGs of a fresh run.
        max_grad_norm: clip the owned parameters' gradient norm (logged as ``grad_norm``).
        divergence_threshold: stop with :class:`TrainingDiverged` when ``|loss|`` exceeds it (NaN/inf
            always stop); ``None`` checks finiteness only.
        resume: continue from ``run_dir/last.pt`` if it exists (otherwise start fresh); without
            it an existing checkpoint is an error rather than silently overwritten. A checkpoint
            whose record differs from this trainer's (:mod:`gtfp.trainers.base`) is refused with
            :class:`~gtfp.trainers.base.CheckpointMismatch` naming each field.
        settings: what else the run is trained under, as plain data recorded in its checkpoints and
            compared on resume (e.g. a pipeline stage's config section, ``{"mle": {...}}``).
        inputs: digests of what the run depends on beyond its data and losses (e.g. upstream models,
            :func:`~gtfp.trainers.checkpoint.tensor_digest`), recorded and compared the same way.
        allow_changed: names from :data:`~gtfp.trainers.base.MAY_CHANGE_ON_REQUEST` that this resume
            may change (e.g. ``("lr",)`` to continue a diverged run with a lower lr).
        retrain: with ``resume``, delete a checkpoint whose record differs and train from scratch
            instead of refusing it.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import LossModule
        >>> class Regression(LossModule):
        ...     out_keys = ["loss_model", "mae"]
        ...     def __init__(self, net):
        ...         super().__init__()
        ...         self.net = net
        ...     def forward(self, td):
        ...         err = self.net(td["x"]) - td["y"]
        ...         return TensorDict(loss_model=err.pow(2).mean(), mae=err.abs().mean())
        >>> _ = torch.manual_seed(0)
        >>> x = torch.randn(256, 3)
        >>> data = TensorDict(x=x, y=x @ torch.tensor([[1.0], [-2.0], [0.5]]), batch_size=[256])
        >>> net = torch.nn.Linear(3, 1)
        >>> trainer = SupervisedTrainer(Regression(net), net, train_data=data[:200], val_data=data[200:],
        ...                             run_dir=tempfile.mkdtemp(), epochs=20, batch_size=32, lr=0.05,
        ...                             progress_bar=False)
        >>> history = trainer.fit()
        >>> history[-1]["val/mae"] < 0.1 * history[0]["val/mae"]
        True
    """

    def __init__(
        self,
        loss_module: nn.Module,
        params: nn.Module | Iterable[torch.Tensor],
        *,
        train_data: TensorDictBase | ReplayBuffer,
        val_data: TensorDictBase,
        run_dir: str | Path,
        epochs: int = 200,
        batch_size: int = 128,
        lr: float = 1e-3,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = reduce_on_plateau,
        scheduler_on: Literal["train", "val"] = "train",
        loss_key: str | None = None,
        selection_metric: str | None = None,
        selection_mode: Literal["min", "max"] = "min",
        selection_min_epoch: int = 0,
        logger: Any = None,
        seed: int = 0,
        progress_bar: bool = True,
        max_grad_norm: float | None = None,
        divergence_threshold: float | None = 1e6,
        resume: bool = False,
        val_batch_size: int = 1024,
        drop_last: bool = False,
        settings: Mapping[str, Any] | None = None,
        inputs: Mapping[str, str] | None = None,
        allow_changed: Iterable[str] = (),
        retrain: bool = False,
    ) -> None:
        loss_key = _infer_loss_key(loss_module) if loss_key is None else loss_key
        if not loss_key.startswith("loss_"):
            raise ValueError(f"loss_key must name a 'loss_*' entry, got {loss_key!r}")
        owned = param_list(params, "params", loss_module)
        opt = optimizer(owned) if optimizer is not None else torch.optim.Adam(owned, lr=lr)
        player = Player(name=loss_key[len("loss_"):], loss_module=loss_module, loss_key=loss_key, params=owned,
                        optimizer=opt, scheduler=scheduler(opt) if scheduler is not None else None,
                        network=params if isinstance(params, nn.Module) else None)
        super().__init__(
            [player], train_data=train_data, val_data=val_data, run_dir=run_dir, epochs=epochs,
            batch_size=batch_size, val_batch_size=val_batch_size, drop_last=drop_last, scheduler_on=scheduler_on,
            selection=SelectionRule(selection_metric or loss_key, mode=selection_mode, min_epoch=selection_min_epoch),
            logger=logger, seed=seed,
            progress_bar=progress_bar, max_grad_norm=max_grad_norm, divergence_threshold=divergence_threshold,
            resume=resume, settings=settings, inputs=inputs, allow_changed=allow_changed, retrain=retrain,
        )
