"""The offline, epoch-based training loop shared by :class:`SupervisedTrainer` and :class:`GameTrainer`.

Why not ``torchrl.trainers.Trainer``: it is built around a collector and counts progress in
frames. Driving it from a fixed dataset needs an adapter posing as a collector; its ``num_epochs``
means passes over one collected batch, not over a dataset; checkpoints and logs fire on frame
intervals; and it has no validation pass, no model selection and no divergence check, all of which
would have to be bolted on through hooks while its resume path (collector state, frame counters)
would still have to be matched bitwise. TorchRL's own offline scripts (``td3_bc``, ``iql_offline``)
use a plain loop for the same reason. So this is a thin loop of our own that keeps torchrl's
vocabulary: ``register_op(stage, fn)`` hooks (:mod:`gtfp.trainers.hooks`), any
``torchrl.record.loggers.Logger``, and losses that are ``LossModule``s returning ``loss_*`` entries.

One epoch: a generator-seeded permutation of the windows (data with more batch dims, e.g.
``[N, T]``, is flattened first) is cut into minibatches; on each, every *player* (one for
supervised training, planner then forecaster for the game) takes one step of its own optimizer on
its own loss, recomputed after the previous player's step. Then both losses are
evaluated on the validation set, schedulers step on the epoch's mean train (or val) loss, the
:class:`SelectionRule` picks the best epoch so far, and the full state (modules, optimizers,
schedulers, sampler generator, global RNG, history) is written atomically to ``run_dir/last.pt``,
the selected weights to ``run_dir/best.pt`` and the history to ``run_dir/history.json``. Epoch 0 is
the evaluation of the initial models, before any step. A resumed run restores every piece of that
state, so it ends with bitwise the same parameters as an uninterrupted one. Each of the three files
carries a checksum record (:mod:`gtfp.atomic`), and a resume verifies all three first: a truncated
or altered one stops with :class:`gtfp.atomic.DamagedArtifact` naming it, never trains on.

``last.pt`` and ``best.pt`` also carry the run's *record*, taken when the trainer is built, before
anything is loaded: the :data:`~gtfp.trainers.checkpoint.STAGE_SCHEMA`, the caller's ``settings``
(e.g. a pipeline stage's config section), the loop's own settings, per player its loss (type, plain
attributes such as ``objective``, scalar buffers such as ``cost_coeff``, and the digest of its whole
state: the starting weights, frozen upstream models included), optimizer and scheduler
hyperparameters, the digests of the train / val windows, and the caller's ``inputs`` digests. A
resume or reuse compares it field by field: a checkpoint trained under anything else (or written
by an older gtfp, without a record) is refused with :class:`CheckpointMismatch` naming each field,
saved and now, or, with ``retrain=True``, deleted and trained again from scratch. Loading would
otherwise bring back the old coefficients and learning rates unseen. Only :data:`MAY_CHANGE` may
differ freely; :data:`MAY_CHANGE_ON_REQUEST` when the caller names it in ``allow_changed``.

The training windows may instead come from a torchrl ``ReplayBuffer`` with a
``SamplerWithoutReplacement`` (e.g. one that DAgger-style rounds extend between calls to ``fit``):
an epoch is then one ``for batch in buffer`` pass over whatever it holds at that time, in the
sampler's order, drawn from the global torch RNG. The checkpoint stores the sampler's state and
the buffer's length, not the stored windows: those are the owner's (the same ``LazyMemmapStorage``
scratch dir, ``rb.dumps`` / ``rb.loads``, or re-extending the same windows) and must be back in
the buffer before resuming, which checks the length. With that, a resumed run is bitwise the
uninterrupted one, as long as the buffer draws from the global RNG; a buffer built with its own
``generator`` needs that generator's state restored by its owner too (``rb.loads`` does).
"""
from __future__ import annotations

import functools
import json
import math
import random
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Literal, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn
from torch.optim import Optimizer
from torch.optim.lr_scheduler import ReduceLROnPlateau
from torchrl.data import ReplayBuffer, SamplerWithoutReplacement
from tqdm.auto import tqdm

from gtfp.modules.network_spec import network_spec
from gtfp.atomic import DamagedArtifact, record_path, save_atomic, save_json_atomic, verify
from gtfp.config import changed_fields
from gtfp.trainers.checkpoint import STAGE_SCHEMA, capture_rng_state, load_checkpoint, restore_rng_state, tensor_digest
from gtfp.trainers.hooks import HookRegistry
from gtfp.trainers.selection import SelectionRule

__all__ = ["CheckpointMismatch", "EpochTrainer", "MAY_CHANGE", "MAY_CHANGE_ON_REQUEST", "Player", "RUN_FILES",
           "TrainingDiverged", "discard_run", "reduce_on_plateau", "param_list"]

CHECKPOINT_VERSION = 2
RUN_FILES = ("last.pt", "best.pt", "history.json")
"""What a trainer writes into its ``run_dir``, each with its checksum record."""
MAY_CHANGE = ("epochs", "divergence_threshold")
"""Recorded settings a resume may change: more epochs extend the run (it may not have trained more
than it is now asked to), and the divergence threshold only decides when a run stops."""
MAY_CHANGE_ON_REQUEST = ("lr", "max_grad_norm")
"""Recorded settings a resume may change when the caller names them in ``allow_changed``: a diverged
run continued from its last good epoch with a lower lr or a gradient clip. A new lr replaces the
saved one in proportion, keeping the decay its schedule has applied so far."""
_SCHEDULE_COUNTERS = ("last_epoch", "best", "num_bad_epochs", "cooldown_counter", "mode_worse", "base_lrs")
OptimizerFactory = Callable[[list[torch.Tensor]], Optimizer]
SchedulerFactory = Callable[[Optimizer], Any]


class TrainingDiverged(RuntimeError):
    """A loss became NaN/inf or exceeded the divergence threshold; the run stopped before saving it.

    The diverged step is never applied and never checkpointed: recover by building a new trainer
    with ``resume=True``, a lower ``lr`` or a ``max_grad_norm`` and ``allow_changed=("lr",)`` (or
    ``("max_grad_norm",)``), which continues from ``last.pt``; or train again from scratch with
    ``retrain=True``.
    """

    def __init__(self, *, loss_key: str, value: float, epoch: int, optim_step: int | None,
                 threshold: float | None, last_good: Path | None, last_epoch: int) -> None:
        self.loss_key, self.value, self.epoch, self.optim_step = loss_key, value, epoch, optim_step
        self._fields = dict(loss_key=loss_key, value=value, epoch=epoch, optim_step=optim_step, threshold=threshold,
                            last_good=last_good, last_epoch=last_epoch)
        where = f"optimizer step {optim_step}" if optim_step is not None else "validation"
        why = "is not finite" if not math.isfinite(value) else f"exceeds the divergence threshold {threshold:g}"
        kept = (f"the last good checkpoint (epoch {last_epoch}) is intact at {last_good}"
                if last_good is not None else "no checkpoint had been written yet")
        super().__init__(f"training diverged: {loss_key} = {value} {why} at epoch {epoch}, {where}; {kept}")

    def __reduce__(self):  # raised in a side process, it reaches this one whole (pickle)
        return functools.partial(type(self), **self._fields), ()


class CheckpointMismatch(ValueError):
    """A checkpoint was trained under other settings, data, starting models or code than the trainer has now.

    ``changed`` holds one entry per differing field, ``name (saved x, now y)``; ``remedy`` says what to do.
    """

    def __init__(self, path: Path, changed: Sequence[str],
                 remedy: str = "pass retrain=True to train it again from scratch, or use a new run_dir") -> None:
        self.path, self.changed, self.remedy = Path(path), list(changed), remedy
        super().__init__(f"cannot resume or reuse {path}: {'; '.join(self.changed)}; {remedy}")

    def __reduce__(self):  # raised in a side process, it reaches this one whole (pickle)
        return type(self), (self.path, self.changed, self.remedy)


def discard_run(run_dir: str | Path) -> None:
    """Delete a run's files and their checksum records, so a trainer on ``run_dir`` starts from scratch."""
    for name in RUN_FILES:
        for path in (Path(run_dir) / name, record_path(Path(run_dir) / name)):
            path.unlink(missing_ok=True)


def _plain(value: Any) -> Any:
    """``value`` as a checkpoint stores it and JSON reads it: dicts, lists and scalars only."""
    return json.loads(json.dumps(value, default=lambda v: v.tolist() if isinstance(v, torch.Tensor) else str(v)))


def _without(tree: dict, names: Iterable[str]) -> dict:
    """``tree`` without the leaves whose own name is in ``names``, at any depth."""
    names = set(names)
    return {k: _without(v, names) if isinstance(v, dict) else v for k, v in tree.items()
            if isinstance(v, dict) or k not in names}


def _scalars_of(values: dict, skip: Iterable[str] = ()) -> dict:
    """The public entries of ``values`` that are plain scalars or lists of them (hyperparameters, not state)."""
    simple = (bool, int, float, str, type(None))
    return {k: v for k, v in values.items() if not k.startswith("_") and k not in skip
            and (isinstance(v, simple) or isinstance(v, (list, tuple)) and all(isinstance(x, simple) for x in v))}


def _player_record(player: Player) -> dict:
    """What a player trains under: its loss's type, plain settings, coefficients and whole state, its
    optimizer's and its scheduler's hyperparameters."""
    loss = player.loss_module
    return {
        "loss": {"type": type(loss).__name__, "key": player.loss_key,
                 **_scalars_of(vars(loss), skip=("training",)),
                 **{name: buffer.item() for name, buffer in loss.named_buffers() if buffer.numel() == 1},
                 "state": tensor_digest(loss.state_dict())},
        "optimizer": {"type": type(player.optimizer).__name__, **player.optimizer.defaults},
        "scheduler": None if player.scheduler is None else {
            "type": type(player.scheduler).__name__,
            **_scalars_of(player.scheduler.state_dict(), skip=_SCHEDULE_COUNTERS)},
    }


@dataclass
class Player:
    """One optimised network: its loss, the parameters its optimizer owns, and its schedule.

    ``network`` is the module those parameters are (when they were given as one): the checkpoints keep its
    ``state_dict`` and its :func:`~gtfp.modules.network_spec.network_spec` on their own, so loading it needs no loss.
    """

    name: str
    loss_module: nn.Module
    loss_key: str
    params: list[torch.Tensor]
    optimizer: Optimizer
    scheduler: Any = None
    prefix: str = ""
    network: nn.Module | None = None


def reduce_on_plateau(optimizer: Optimizer) -> ReduceLROnPlateau:
    """The released code's schedule: halve the lr after 20 epochs without a 1 % improvement."""
    return ReduceLROnPlateau(optimizer, mode="min", factor=0.5, patience=20, threshold=0.01, cooldown=20, min_lr=1e-5)


def param_list(params: nn.Module | Iterable[torch.Tensor], what: str, loss_module: nn.Module) -> list[torch.Tensor]:
    """``params`` as a list, checked to be trainable parameters of ``loss_module``.

    A tensor the loss does not own would get no gradient from it and would not be restored by a
    checkpoint (which stores the loss module's state), so it is rejected here.
    """
    if isinstance(params, nn.Module):
        params = params.parameters()
    params = list(params)
    if not params:
        raise ValueError(f"{what} is empty: the optimizer would own nothing")
    for i, p in enumerate(params):
        if not isinstance(p, torch.Tensor) or not p.requires_grad:
            raise ValueError(f"{what}[{i}] is not a tensor with requires_grad=True")
    owned = {id(p) for p in loss_module.parameters()}
    foreign = sum(id(p) not in owned for p in params)
    if foreign:
        raise ValueError(
            f"{what}: {foreign} of {len(params)} tensors are not parameters of {type(loss_module).__name__}; "
            "the loss would not train them and its checkpoint would not restore them"
        )
    return params


def _check_dataset(data: Any, name: str) -> TensorDictBase:
    """``data`` as ``[num_windows]``: more batch dims (e.g. ``[N, T]``) are flattened."""
    if not isinstance(data, TensorDictBase):
        raise TypeError(f"{name} must be a TensorDict of windows, got {type(data).__name__}")
    if data.batch_dims == 0 or data.batch_size.numel() == 0:
        raise ValueError(f"{name} must have at least one batch dim and some windows, got batch_size {tuple(data.shape)}")
    return data if data.batch_dims == 1 else data.reshape(-1)


def _check_buffer(buffer: ReplayBuffer, batch_size: int, drop_last: bool) -> ReplayBuffer:
    """A replay buffer whose iteration is one pass over its windows, in minibatches of ``batch_size``."""
    sampler = buffer.sampler
    if not isinstance(sampler, SamplerWithoutReplacement):
        raise TypeError(f"a ReplayBuffer train_data needs a SamplerWithoutReplacement (one epoch = one pass over "
                        f"what it stores), got {type(sampler).__name__}")
    if buffer.batch_size != batch_size:
        raise ValueError(f"the ReplayBuffer train_data samples batch_size={buffer.batch_size} but the trainer has "
                         f"batch_size={batch_size}; pass the buffer's")
    if sampler.drop_last != drop_last:
        raise ValueError(f"the ReplayBuffer's sampler has drop_last={sampler.drop_last} but the trainer has "
                         f"drop_last={drop_last}; pass the sampler's")
    if len(buffer) == 0:
        raise ValueError("the ReplayBuffer train_data is empty")
    return buffer


class EpochTrainer:
    """Alternating per-minibatch optimisation of one or more players over a TensorDict dataset.

    Subclasses build the :class:`Player` list; see :class:`~gtfp.trainers.SupervisedTrainer` and
    :class:`~gtfp.trainers.GameTrainer` for the arguments; ``train_data`` is a TensorDict of windows
    or a ``ReplayBuffer`` (module docstring). ``fit()`` returns the history: one dict
    per epoch (0 = initial models) with ``train/<metric>``, ``val/<metric>``, ``lr/<player>``,
    ``best_epoch``, ``optim_steps`` (optimizer steps so far, as the checkpoints count them too) and
    ``time/epoch_s``; a logger gets each record at ``step=epoch`` (the one meaning of a logged step here:
    every logged curve is per epoch, and ``optim_steps`` is logged beside it). ``fit()`` seeds the global RNGs with ``seed`` on
    a fresh run (and restores them on a resumed one) so dropout or sampling inside the losses is
    reproducible too. ``trainer.record`` is what the checkpoints record (module docstring); ``settings``
    and ``inputs`` add the caller's fields to it, and ``allow_changed`` / ``retrain`` decide what a
    resume does with a checkpoint whose record differs.
    """

    def __init__(
        self,
        players: Sequence[Player],
        *,
        train_data: TensorDictBase | ReplayBuffer,
        val_data: TensorDictBase,
        run_dir: str | Path,
        epochs: int,
        batch_size: int,
        val_batch_size: int,
        drop_last: bool,
        scheduler_on: Literal["train", "val"],
        selection: SelectionRule,
        logger: Any,
        seed: int,
        progress_bar: bool,
        max_grad_norm: float | None,
        divergence_threshold: float | None,
        resume: bool,
        settings: Mapping[str, Any] | None = None,
        inputs: Mapping[str, str] | None = None,
        allow_changed: Iterable[str] = (),
        retrain: bool = False,
    ) -> None:
        for name, value in (("epochs", epochs), ("batch_size", batch_size), ("val_batch_size", val_batch_size)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        self.buffer = _check_buffer(train_data, batch_size, drop_last) if isinstance(train_data, ReplayBuffer) else None
        self.train_data = train_data if self.buffer is not None else _check_dataset(train_data, "train_data")
        self.val_data = _check_dataset(val_data, "val_data")
        num_train = len(self.buffer) if self.buffer is not None else self.train_data.shape[0]
        if drop_last and batch_size > num_train:
            raise ValueError(f"drop_last with batch_size {batch_size} > {num_train} windows leaves no minibatch")
        if scheduler_on not in ("train", "val"):
            raise ValueError(f"scheduler_on must be 'train' or 'val', got {scheduler_on!r}")
        for name, value in (("max_grad_norm", max_grad_norm), ("divergence_threshold", divergence_threshold)):
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be None or > 0, got {value!r}")
        allow_changed = tuple(allow_changed)
        unknown = [name for name in allow_changed if name not in MAY_CHANGE_ON_REQUEST]
        if unknown:
            raise ValueError(f"allow_changed may name {MAY_CHANGE_ON_REQUEST}, got {unknown}: any other change "
                             "needs retrain=True (loading would bring the saved value back)")
        clash = sorted(set(settings or {}) & {"schema", "trainer", "players", "data", "inputs"})
        if clash:
            raise ValueError(f"settings may not use the record's own keys {clash}")
        seen: dict[int, str] = {}
        for player in players:
            for p in player.params:
                if id(p) in seen:
                    raise ValueError(f"a parameter is owned by both the {seen[id(p)]} and the {player.name} optimizer")
                seen[id(p)] = player.name

        self.players = list(players)
        self.epochs, self.batch_size, self.val_batch_size, self.drop_last = epochs, batch_size, val_batch_size, drop_last
        self.scheduler_on, self.selection, self.logger, self.seed = scheduler_on, selection, logger, seed
        self.allow_changed = allow_changed
        self.progress_bar, self.max_grad_norm, self.divergence_threshold = progress_bar, max_grad_norm, divergence_threshold
        self.run_dir = Path(run_dir)
        self.last_path, self.best_path = self.run_dir / "last.pt", self.run_dir / "best.pt"
        self.history: list[dict[str, Any]] = []
        self.epoch = -1
        self.optim_steps = 0
        self._hooks = HookRegistry()
        self._generator = torch.Generator().manual_seed(seed)
        self._pending_rng: dict | None = None
        self._stop = False
        self.record = _plain({
            **(settings or {}),
            "schema": STAGE_SCHEMA,
            "trainer": {"epochs": epochs, "batch_size": batch_size, "val_batch_size": val_batch_size,
                        "drop_last": drop_last, "seed": seed, "scheduler_on": scheduler_on,
                        "selection": asdict(selection), "max_grad_norm": max_grad_norm,
                        "divergence_threshold": divergence_threshold},
            "players": {p.name: _player_record(p) for p in players},
            "data": {**({"train": "replay_buffer"} if self.buffer is not None else  # its owner keeps the contents
                        {"train": tensor_digest(self.train_data), "train_windows": int(num_train)}),
                     "val": tensor_digest(self.val_data), "val_windows": int(self.val_data.shape[0])},
            "inputs": dict(inputs or {}),
        })
        if self.last_path.exists():
            if not resume:
                raise FileExistsError(f"{self.last_path} exists; pass resume=True to continue that run or use a new run_dir")
            state = load_checkpoint(self.last_path)
            changed = self._changes(state)
            if changed and not retrain:
                raise CheckpointMismatch(self.last_path, changed)
            if changed:
                print(f"{self.last_path}: {'; '.join(changed)}; retraining from scratch (retrain=True)", flush=True)
                discard_run(self.run_dir)
            else:
                self._load(state)
                verify(self.best_path)
                verify(self.run_dir / "history.json")
        elif self.best_path.exists() or (self.run_dir / "history.json").exists():
            raise DamagedArtifact(self.last_path, "the file is missing but the run's best.pt or history.json is there")

    @property
    def logger(self) -> Any:
        """The torchrl ``Logger`` of every epoch's record (``None``: none); may be set before ``fit``."""
        return self._logger

    @logger.setter
    def logger(self, logger: Any) -> None:
        if logger is not None and not callable(getattr(logger, "log_metrics", None)):
            raise TypeError(f"logger must be a torchrl Logger (with log_metrics), got {type(logger).__name__}")
        self._logger = logger

    def register_op(self, stage: str, op: Callable, **kwargs: Any) -> None:
        """Register ``op`` at a named hook point (see :mod:`gtfp.trainers.hooks`)."""
        self._hooks.register_op(stage, op, **kwargs)

    def request_stop(self) -> None:
        """Stop after the current epoch's checkpoint (e.g. from a ``post_epoch`` hook)."""
        self._stop = True

    @property
    def best_epoch(self) -> int | None:
        """The epoch chosen by the selection rule so far (``None`` before ``fit``)."""
        return self.history[-1]["best_epoch"] if self.history else None

    def load_best(self) -> int:
        """Load the selected epoch's weights into the loss modules; returns that epoch.

        Refuses (:class:`CheckpointMismatch`) a ``best.pt`` recorded under anything else than this trainer.
        """
        state = load_checkpoint(self.best_path)
        changed = self._changes(state)
        if changed:
            raise CheckpointMismatch(self.best_path, changed)
        for player in self.players:
            player.loss_module.load_state_dict(state["modules"][player.name])
        return int(state["epoch"])

    def fit(self) -> list[dict[str, Any]]:
        """Train up to ``epochs`` (continuing a resumed run) and return the per-epoch history."""
        self._stop = False
        if self._pending_rng is not None:
            restore_rng_state(self._pending_rng)
            self._pending_rng = None
        elif self.epoch < 0:
            torch.manual_seed(self.seed)
            random.seed(self.seed)
            np.random.seed(self.seed)
        if self.epoch < 0:
            self._finish_epoch(0, {}, time.perf_counter())
        with tqdm(total=self.epochs, initial=self.epoch, disable=not self.progress_bar, unit="epoch",
                  desc=type(self).__name__, dynamic_ncols=True) as bar:
            while self.epoch < self.epochs and not self._stop:
                start = time.perf_counter()
                epoch = self.epoch + 1
                record = self._finish_epoch(epoch, self._train_epoch(epoch), start)
                bar.update()
                bar.set_postfix({k: f"{v:.4g}" for k, v in record.items()
                                 if k.endswith("/" + self.players[0].loss_key) or k == "val/" + self.selection.metric})
        return self.history

    # -- one epoch ---------------------------------------------------------------------------------

    def _minibatches(self) -> Iterator[TensorDictBase]:
        """One epoch of training minibatches ``[batch_size]`` (the last one may be smaller)."""
        if self.buffer is not None:
            if len(self.buffer) == 0:
                raise ValueError("the ReplayBuffer train_data is empty")
            for batch in self.buffer:
                yield batch if batch.batch_dims == 1 else batch.reshape(-1)
            return
        n = self.train_data.shape[0]
        perm = torch.randperm(n, generator=self._generator)
        if self.train_data.device is not None:
            perm = perm.to(self.train_data.device)
        end = n - n % self.batch_size if self.drop_last else n
        for start in range(0, end, self.batch_size):
            yield self.train_data[perm[start:start + self.batch_size]]

    def _train_epoch(self, epoch: int) -> dict[str, float]:
        for player in self.players:
            player.loss_module.train()
        sums: dict[str, torch.Tensor] = {}
        seen = 0
        for batch in self._minibatches():
            batch = self._hooks.process_batch(batch)
            size = batch.shape[0]
            self.optim_steps += 1
            for player in self.players:
                for name, value in self._scalars(self._optim_step(player, batch, epoch), player).items():
                    sums[name] = sums.get(name, 0.0) + value * size
            seen += size
        return {f"train/{k}": (v / seen).item() for k, v in sums.items()}

    def _optim_step(self, player: Player, batch: TensorDictBase, epoch: int) -> TensorDictBase:
        player.optimizer.zero_grad(set_to_none=True)
        out = player.loss_module(batch.copy())
        loss = self._loss(out, player)
        self._check(loss.detach(), player.loss_key, epoch, self.optim_steps, self.divergence_threshold)
        loss.backward()
        grad_norm = None
        if self.max_grad_norm is not None:
            grad_norm = torch.nn.utils.clip_grad_norm_(player.params, self.max_grad_norm)
        player.optimizer.step()
        out = out.detach()
        if grad_norm is not None:
            out.set("grad_norm", grad_norm)
        self._hooks.notify("post_optim", player.name, out)
        return out

    def _evaluate(self, epoch: int) -> dict[str, float]:
        modes = [p.loss_module.training for p in self.players]
        for player in self.players:
            player.loss_module.eval()
        try:
            sums: dict[str, torch.Tensor] = {}
            with torch.no_grad():
                for chunk in self.val_data.split(self.val_batch_size):
                    for player in self.players:
                        out = player.loss_module(chunk.copy())
                        self._loss(out, player)
                        for name, value in self._scalars(out, player).items():
                            sums[name] = sums.get(name, 0.0) + value * chunk.shape[0]
            val = {f"val/{k}": (v / self.val_data.shape[0]).item() for k, v in sums.items()}
            for player in self.players:
                key = player.prefix + player.loss_key
                self._check(torch.tensor(val["val/" + key]), key, epoch, None, None)
            val.update({f"val/{k}": v for k, v in self._hooks.collect("eval", epoch).items()})
        finally:
            for player, mode in zip(self.players, modes):
                player.loss_module.train(mode)
        return val

    def _finish_epoch(self, epoch: int, train: dict[str, float], start: float) -> dict[str, Any]:
        record: dict[str, Any] = {"epoch": epoch, "optim_steps": self.optim_steps, **train, **self._evaluate(epoch)}
        record.update({f"lr/{p.name}": p.optimizer.param_groups[0]["lr"] for p in self.players})
        if epoch == 0:
            self.selection.check(record)
        else:
            for player in self.players:
                if isinstance(player.scheduler, ReduceLROnPlateau):
                    player.scheduler.step(record[f"{self.scheduler_on}/{player.prefix}{player.loss_key}"])
                elif player.scheduler is not None:
                    player.scheduler.step()
        record["best_epoch"] = self.selection.best_epoch([*self.history, record])
        record["time/epoch_s"] = time.perf_counter() - start
        record.update(self._hooks.collect("log", epoch, record))
        if self.logger is not None:
            self.logger.log_metrics({name: float(value) for name, value in record.items()
                                     if name != "epoch" and value is not None}, step=epoch)
        self._hooks.notify("post_epoch", epoch, record)
        self.history.append(record)
        self.epoch = epoch
        if record["best_epoch"] == epoch:
            save_atomic({"version": CHECKPOINT_VERSION, "record": self.record, "epoch": epoch,
                         "metric": self.selection.metric, "value": record["val/" + self.selection.metric],
                         "modules": self._module_states(), "networks": self._networks()}, self.best_path)
        save_atomic(self._state_dict(), self.last_path)
        save_json_atomic(self.history, self.run_dir / "history.json")
        self._hooks.notify("checkpoint", self.last_path, epoch)
        return record

    # -- helpers -----------------------------------------------------------------------------------

    @staticmethod
    def _loss(out: Any, player: Player) -> torch.Tensor:
        name = type(player.loss_module).__name__
        if not isinstance(out, TensorDictBase):
            raise TypeError(f"{name} must return a TensorDict, got {type(out).__name__}")
        if player.loss_key not in out.keys():
            raise KeyError(f"{name} returned {sorted(map(str, out.keys()))} but no {player.loss_key!r}")
        loss = out.get(player.loss_key)
        if loss.numel() != 1:
            raise ValueError(f"{name}'s {player.loss_key!r} has shape {tuple(loss.shape)}; it must be a scalar")
        return loss.reshape(())

    @staticmethod
    def _scalars(out: TensorDictBase, player: Player) -> dict[str, torch.Tensor]:
        scalars = {}
        for key, value in out.items(include_nested=True, leaves_only=True):
            name = key if isinstance(key, str) else "/".join(key)
            if not isinstance(value, torch.Tensor) or value.numel() != 1:
                raise ValueError(f"{type(player.loss_module).__name__} returned {name!r} that is not a scalar tensor; "
                                 "losses must return scalar entries only")
            scalars[player.prefix + name] = value.detach().reshape(()).float()
        return scalars

    def _check(self, value: torch.Tensor, key: str, epoch: int, optim_step: int | None,
               threshold: float | None) -> None:
        ok = torch.isfinite(value) if threshold is None else value.abs() <= threshold
        if not bool(ok):
            last = self.last_path if self.last_path.exists() else None
            raise TrainingDiverged(loss_key=key, value=value.item(), epoch=epoch, optim_step=optim_step,
                                   threshold=threshold, last_good=last, last_epoch=self.epoch)

    def _module_states(self) -> dict[str, dict]:
        return {p.name: p.loss_module.state_dict() for p in self.players}

    def _networks(self) -> dict[str, dict]:
        """Per player with a network: its ``state_dict`` and its spec (None for a module gtfp cannot rebuild)."""
        return {p.name: {"spec": network_spec(p.network), "state_dict": p.network.state_dict()}
                for p in self.players if p.network is not None}

    def _state_dict(self) -> dict[str, Any]:
        buffer = {} if self.buffer is None else {
            "buffer": {"len": len(self.buffer), "sampler": self.buffer.sampler.state_dict()}}
        return {
            "version": CHECKPOINT_VERSION,
            "record": self.record,
            "epoch": self.epoch,
            "optim_steps": self.optim_steps,
            "history": self.history,
            "modules": self._module_states(),
            "networks": self._networks(),
            "optimizers": {p.name: p.optimizer.state_dict() for p in self.players},
            "schedulers": {p.name: p.scheduler.state_dict() for p in self.players if p.scheduler is not None},
            "generator": self._generator.get_state(),
            "rng": capture_rng_state(),
            **buffer,
        }

    def _changes(self, state: dict[str, Any]) -> list[str]:
        """Each way ``state``'s record differs from this trainer's, beyond what may change on resume."""
        if state.get("version") != CHECKPOINT_VERSION:
            return [f"checkpoint version {state.get('version')} (this gtfp reads {CHECKPOINT_VERSION})"]
        saved = state.get("record")
        if not isinstance(saved, dict):
            return ["it was written by an older gtfp and records nothing of what it was trained under"]
        if saved.get("schema") != STAGE_SCHEMA:
            return [f"schema (saved {saved.get('schema')!r}, now {STAGE_SCHEMA!r}): a gtfp whose runs train "
                    "something else wrote it"]
        free = (*MAY_CHANGE, *self.allow_changed)
        changed = changed_fields(_without(saved, free), _without(self.record, free))
        if int(state["epoch"]) > self.epochs:
            changed.append(f"trainer.epochs (it has trained {state['epoch']}, now {self.epochs}): its selection "
                           "saw epochs beyond the ones asked for")
        return changed

    def _load(self, state: dict[str, Any]) -> None:
        if self.buffer is not None and len(self.buffer) != state["buffer"]["len"]:
            raise ValueError(f"cannot resume {self.last_path}: the ReplayBuffer holds {len(self.buffer)} windows but "
                             f"held {state['buffer']['len']} at that checkpoint; restore its contents first")
        for player in self.players:
            player.loss_module.load_state_dict(state["modules"][player.name])
            player.optimizer.load_state_dict(state["optimizers"][player.name])
            saved_lr = state["record"]["players"][player.name]["optimizer"].get("lr")
            lr = self.record["players"][player.name]["optimizer"].get("lr")
            if saved_lr != lr:  # an allowed change: the new rate, scaled by the schedule's decay so far
                for group in player.optimizer.param_groups:
                    group["lr"] = group["lr"] * lr / saved_lr if saved_lr else lr
            if player.scheduler is not None:
                player.scheduler.load_state_dict(state["schedulers"][player.name])
        if self.buffer is not None:
            self.buffer.sampler.load_state_dict(state["buffer"]["sampler"])
        self._generator.set_state(state["generator"])
        self._pending_rng = state["rng"]
        self.epoch, self.optim_steps, self.history = state["epoch"], state["optim_steps"], state["history"]
