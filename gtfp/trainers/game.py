"""Algorithm 1: joint Adv-Forecaster / Safe-Planner training as an alternating two-player game.

In every minibatch the planner takes one step on the Safe-Planner loss against the current
forecasts, then the forecaster takes one step on the Adv-Forecaster loss recomputed with the
*updated* planner (its gradient flows through the planner's response). Each player has its own
Adam optimizer over the parameters passed in, and its own plateau scheduler stepped per epoch on
that player's mean loss, as in the released code.

Model selection replaces the released code's hand-picked game epoch 10: by default the chosen epoch
is the one with the lowest Safe-Planner val loss against the co-trained adversarial forecasts
(``planner/loss_planner``), among the game's epochs (1 on) whose Adv-Forecaster val ADE stays
within 10 % of the initial (MLE) forecaster's, so the adversary remains a plausible forecaster.
Epoch 0, the initialisation, is that constraint's reference and the fallback when no game epoch
keeps it: a game trades some imitation error for a lower cost, so a loss dominated by the
imitation term would otherwise often hand back the untouched Nom-Planner.
"""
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

__all__ = ["GameTrainer"]


class GameTrainer(EpochTrainer):
    """Alternate a planner step (``safe_loss``) and a forecaster step (``adv_loss``) on every minibatch.

    Args:
        adv_loss: Adv-Forecaster ``LossModule`` returning ``forecaster_loss_key`` and scalar metrics.
        safe_loss: Safe-Planner ``LossModule`` returning ``planner_loss_key`` and scalar metrics.

    Keyword Args:
        forecaster_params: what the forecaster optimizer owns (module or iterable of parameters of
            ``adv_loss``), typically ``forecaster.parameters()``.
        planner_params: what the planner optimizer owns (parameters of ``safe_loss``); must be
            disjoint from ``forecaster_params``.
        selection_metric, selection_mode: val metric (``"planner/<name>"`` or ``"forecaster/<name>"``)
            picking ``best.pt``.
        constraint_metric, constraint_tolerance: only epochs whose val ``constraint_metric`` is at
            most ``(1 + tolerance)`` times its epoch-0 value are eligible; ``None`` disables.
        selection_min_epoch: the first eligible epoch (earlier ones only as a fallback); 0 lets
            the initialisation compete.
        planner_lr: the planner's Adam learning rate, when it differs from ``lr`` (0 freezes the
            planner: the forecaster then plays a best response to a fixed planner).
        lr, optimizer, scheduler, scheduler_on, train_data, val_data, run_dir, epochs, batch_size,
        logger, seed, progress_bar, max_grad_norm, divergence_threshold, resume, val_batch_size,
        drop_last, settings, inputs, allow_changed, retrain: as for :class:`~gtfp.trainers.SupervisedTrainer`,
        applied to each player.

    History keys are namespaced per player: ``train/planner/loss_planner``,
    ``val/forecaster/ade``, ``lr/planner``, ...

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> from torchrl.objectives import LossModule
        >>> class Fit(LossModule):  # each player regresses its own target; the planner sees the forecast
        ...     def __init__(self, forecaster, planner, key):
        ...         super().__init__()
        ...         self.forecaster, self.planner, self.which = forecaster, planner, key
        ...     def forward(self, td):
        ...         forecast = self.forecaster(td["x"])
        ...         plan = self.planner(torch.cat([td["x"], forecast], -1))
        ...         out = forecast if self.which == "loss_forecaster" else plan
        ...         target = td["y"] if self.which == "loss_forecaster" else td["z"]
        ...         return TensorDict({self.which: (out - target).pow(2).mean(), "ade": (forecast - td["y"]).abs().mean()})
        >>> _ = torch.manual_seed(0)
        >>> x = torch.randn(200, 2)
        >>> data = TensorDict(x=x, y=2 * x, z=-x, batch_size=[200])
        >>> f, p = torch.nn.Linear(2, 2), torch.nn.Linear(4, 2)
        >>> trainer = GameTrainer(Fit(f, p, "loss_forecaster"), Fit(f, p, "loss_planner"),
        ...                       forecaster_params=f, planner_params=p, train_data=data[:160],
        ...                       val_data=data[160:], run_dir=tempfile.mkdtemp(), epochs=5, batch_size=32,
        ...                       lr=0.02, progress_bar=False)
        >>> history = trainer.fit()
        >>> history[-1]["val/planner/loss_planner"] < history[0]["val/planner/loss_planner"]
        True
    """

    def __init__(
        self,
        adv_loss: nn.Module,
        safe_loss: nn.Module,
        *,
        forecaster_params: nn.Module | Iterable[torch.Tensor],
        planner_params: nn.Module | Iterable[torch.Tensor],
        train_data: TensorDictBase | ReplayBuffer,
        val_data: TensorDictBase,
        run_dir: str | Path,
        epochs: int = 200,
        batch_size: int = 128,
        lr: float = 1e-3,
        planner_lr: float | None = None,
        optimizer: OptimizerFactory | None = None,
        scheduler: SchedulerFactory | None = reduce_on_plateau,
        scheduler_on: Literal["train", "val"] = "train",
        forecaster_loss_key: str = "loss_forecaster",
        planner_loss_key: str = "loss_planner",
        selection_metric: str = "planner/loss_planner",
        selection_mode: Literal["min", "max"] = "min",
        constraint_metric: str | None = "forecaster/ade",
        constraint_tolerance: float = 0.1,
        selection_min_epoch: int = 1,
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
        if planner_lr is not None and (optimizer is not None or not planner_lr >= 0):
            raise ValueError(f"planner_lr must be >= 0 and sets the default Adam's rate (no optimizer=), got {planner_lr!r}")
        players = []
        for name, loss, params, key, rate in (
                ("planner", safe_loss, planner_params, planner_loss_key, lr if planner_lr is None else planner_lr),
                ("forecaster", adv_loss, forecaster_params, forecaster_loss_key, lr)):
            if not key.startswith("loss_"):
                raise ValueError(f"{name}_loss_key must name a 'loss_*' entry, got {key!r}")
            owned = param_list(params, f"{name}_params", loss)
            opt = optimizer(owned) if optimizer is not None else torch.optim.Adam(owned, lr=rate)
            players.append(Player(name=name, loss_module=loss, loss_key=key, params=owned, optimizer=opt,
                                  scheduler=scheduler(opt) if scheduler is not None else None, prefix=f"{name}/",
                                  network=params if isinstance(params, nn.Module) else None))
        super().__init__(
            players, train_data=train_data, val_data=val_data, run_dir=run_dir, epochs=epochs,
            batch_size=batch_size, val_batch_size=val_batch_size, drop_last=drop_last, scheduler_on=scheduler_on,
            selection=SelectionRule(selection_metric, mode=selection_mode, constraint=constraint_metric,
                                    tolerance=constraint_tolerance, min_epoch=selection_min_epoch),
            logger=logger, seed=seed, progress_bar=progress_bar, max_grad_norm=max_grad_norm,
            divergence_threshold=divergence_threshold, resume=resume, settings=settings, inputs=inputs,
            allow_changed=allow_changed, retrain=retrain,
        )
