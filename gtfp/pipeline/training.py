"""The training stages both game pipelines run: MLE-Forecaster, Nom-Planner, Cost-Planner, the game, and with
K-mode forecasts the risk-aware planners.

Each stage takes a factory of its network, its typed config section and the train / val windows,
trains (or resumes, or reuses) in its own folder and returns the val-selected module with the
selected epoch. Five rules hold for every stage of every pipeline:

* **seeding**: the network is built right after ``torch.manual_seed(seed)`` and its trainer runs
  with ``seed`` (minibatch order and the global RNGs of a fresh run), so a stage's result depends
  on the seed and its inputs only, never on what ran before it in the process;
* **timing**: a stage's time is the seconds its trainer spent, summed over every run that resumed
  it (:func:`train_time`), so it is the same whether the stage ran at once or across restarts;
* **logging**: a stage that still has epochs to train gets its own logger run from ``logger``
  (``job_type`` = the stage); a finished stage is only loaded;
* **damage**: a stage whose checkpoint or history fails its checksum is retrained from scratch
  (by the seeding rule, into the very model it held), never trained on;
* **selection**: every planner's epoch is picked by the one val rule of the ``selection`` section
  (:class:`~gtfp.pipeline.config.SelectionSection`), computed by
  :func:`~gtfp.eval.open_loop.performance_gap` with the game's lambda (the Nom-Planner by its own val
  loss only under ``selection.nom: imitation``, the ablation);
* **provenance**: a stage's checkpoints record its config section, its batch hook, the digests of its
  windows and of the upstream models it starts from (the Nom-Planner: the MLE-Forecaster; the
  Cost-Planner and the game: both) and the code's :data:`~gtfp.trainers.checkpoint.STAGE_SCHEMA` (:mod:`gtfp.trainers.base`).
  A stage trained under anything else is refused, naming each field saved and now, before anything
  is loaded, whether it would be resumed or reused; with ``retrain`` it is trained again from scratch.
  More ``epochs`` than a stage has trained extend it.
"""
from __future__ import annotations

import copy
import dataclasses
import functools
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from gtfp.atomic import DamagedArtifact, load_json
from gtfp.eval.open_loop import game_validation, mle_side, performance_gap, with_forecasts
from gtfp.loggers import LoggerSection, close_logger, make_logger
from gtfp.model_ids import MODELS, PLANNERS, RISK_PLANNERS, ModelId
from gtfp.modules.network_spec import network_spec
from gtfp.objectives import AdvForecasterLoss, MLEForecasterLoss, NominalPlannerLoss, SafePlannerLoss
from gtfp.pipeline.factories import make_scheduler
from gtfp.pipeline.stage_pool import Deferred, StagePool
from gtfp.pipeline.config import (CostSection, GameSection, MLESection, RiskBaselinesSection, SelectionSection,
                                  TrainSection)
from gtfp.trainers import GameTrainer, SupervisedTrainer
from gtfp.trainers.base import CheckpointMismatch, discard_run
from gtfp.trainers.checkpoint import load_checkpoint, network_from, tensor_digest

T = TypeVar("T")

__all__ = ["StageContext", "TrainedGame", "cost_planner_trainer", "game_trainer", "load_trained_game",
           "nom_planner_trainer", "risk_planners", "stage_loggers", "train_cost_planner", "train_game",
           "train_mle_forecaster", "train_nom_planner", "train_risk_planner", "train_time", "trained_games"]

RETRAIN = ("re-run with retrain=true to train each stage that changed again from scratch (those that did not "
           "are reused), or use a new --out")
"""The remedy a refused stage names: the pipelines' opt-in (their config's ``retrain``)."""


@dataclasses.dataclass
class StageContext:
    """What every training stage of one seed shares.

    Attributes:
        seed: the seed of the pipeline run (see the module's seeding rule).
        logger: ``(stage, run_dir) -> Logger | None``, called once per stage that trains.
        eval_batch_size: windows per forward pass of the game's validation hook.
        progress_bar: tqdm bars for the epochs.
        batch_hook: a trainer ``batch`` hook (e.g. ETH-UCY's augmentation), or None.
    """

    seed: int
    logger: Callable[[str, Path], Any]
    eval_batch_size: int
    progress_bar: bool = True
    batch_hook: Callable[[TensorDictBase], TensorDictBase] | None = None


def _stage_logger(section: LoggerSection, group: str, run_name: str, config: dict | None, stage: str, run_dir: Path):
    return make_logger(section, run_dir, exp_name=f"{stage}-{run_name}", group=group, job_type=stage, config=config)


def stage_loggers(section: LoggerSection, group: str, run_name: str,
                  config: dict | None = None) -> Callable[[str, Path], Any]:
    """The ``logger`` of a :class:`StageContext`: stage ``s`` of run ``run_name`` (e.g. ``seed0``) logs to its
    own run ``<s>-<run_name>`` in its folder, grouped under ``group`` (the run folder's name), ``job_type`` ``s``.
    A partial, so that a side stage (:mod:`gtfp.pipeline.stage_pool`) makes its logger in its own process."""
    return functools.partial(_stage_logger, section, group, run_name, config)


def _history(run_dir: Path) -> list[dict]:
    return load_json(run_dir / "history.json")


def _rebuilt(run_dir: Path, stage: str, train: Callable[[], T]) -> T:
    """``train()``, or, when a stage file is damaged, the stage retrained from scratch: a stage is a
    function of its seed and inputs, so the rebuilt one is the one the damaged files held."""
    try:
        return train()
    except DamagedArtifact as err:
        print(f"{stage}: {err.path} is damaged ({err.why}); retraining the stage from scratch", flush=True)
        discard_run(run_dir)
        return train()


def train_time(run_dir: str | Path) -> float:
    """Seconds the stage's trainer spent in ``run_dir``, over all the runs that resumed it."""
    return sum(record["time/epoch_s"] for record in _history(Path(run_dir)))


def _fit(make_trainer: Callable[[], Any], stage: str, ctx: StageContext) -> int:
    """Build the trainer (which checks the stage's checkpoint against its record first), give it a
    logger when it has epochs left to train, fit, load the selected epoch."""
    try:
        trainer = make_trainer()
        if ctx.batch_hook is not None:
            trainer.register_op("batch", ctx.batch_hook)
        if trainer.epoch < trainer.epochs:
            trainer.logger = ctx.logger(stage, trainer.run_dir)
        try:
            trainer.fit()
        finally:
            close_logger(trainer.logger)
        return trainer.load_best()
    except CheckpointMismatch as err:
        raise CheckpointMismatch(err.path, err.changed, remedy=RETRAIN) from None


def _described(hook: Callable | None) -> Any:
    """A batch hook as plain data: a ``functools.partial``'s function and arguments, else its name."""
    if hook is None:
        return None
    if isinstance(hook, functools.partial):
        return {"function": f"{hook.func.__module__}.{hook.func.__qualname__}", "args": list(hook.args),
                **hook.keywords}
    return f"{getattr(hook, '__module__', '')}.{getattr(hook, '__qualname__', type(hook).__qualname__)}"


def _trainer_kwargs(section: TrainSection, data: dict[str, TensorDictBase], run_dir: Path, ctx: StageContext,
                    settings: dict, retrain: bool) -> dict:
    """The stage's trainer arguments; ``settings`` (its config sections) go into its checkpoints' record."""
    return dict(train_data=data["train"], val_data=data["val"], run_dir=run_dir, epochs=section.epochs,
                batch_size=section.batch_size, lr=section.lr, scheduler=make_scheduler(section), seed=ctx.seed,
                progress_bar=ctx.progress_bar, resume=True, retrain=retrain,
                settings={**settings, "batch_hook": _described(ctx.batch_hook)})


def nom_planner_trainer(forecaster: TensorDictModuleBase | None, planner: TensorDictModuleBase,
                        **kwargs: Any) -> SupervisedTrainer:
    """The Nom-Planner's trainer (Eq. 3 as the released code trains it: MSE to the demonstrations on the frozen
    ``forecaster``'s forecasts, or with None those the windows hold), the one both the offline stage and the
    on-policy rounds build; ``kwargs`` go to :class:`~gtfp.trainers.SupervisedTrainer`."""
    return SupervisedTrainer(NominalPlannerLoss(planner, forecaster), planner, **kwargs)


def cost_planner_trainer(forecaster: TensorDictModuleBase | None, planner: TensorDictModuleBase, section: GameSection,
                         cost: CostSection, **kwargs: Any) -> SupervisedTrainer:
    """The Cost-Planner's trainer (the paper's Eq. 3 with its cost term, no adversary): the Safe-Planner's loss and
    rate (lambda, likelihood weight and ``planner_lr`` of ``section``) against the frozen ``forecaster``'s (the
    MLE-Forecaster's) forecasts, which get no gradient (None: those the windows hold); the one both the offline
    stage and the on-policy rounds build. ``kwargs`` go to :class:`~gtfp.trainers.SupervisedTrainer`; its rate is always ``planner_lr``, as the
    Safe-Planner's is."""
    weights, _ = section.weights(cost)
    return SupervisedTrainer(SafePlannerLoss(planner, forecaster, **weights, **cost.risk_weights()), planner,
                             **{**kwargs, "lr": section.planner_lr})


def game_trainer(forecaster: TensorDictModuleBase, planner: TensorDictModuleBase, section: GameSection,
                 cost: CostSection, objective: str, **kwargs: Any) -> GameTrainer:
    """Algorithm 1's trainer: the Adv-Forecaster's loss (``objective``, lambda and the likelihood weight of
    ``section``) and the Safe-Planner's, alternating, the one both the offline game and the on-policy rounds
    build; ``kwargs`` (the selection rule, data, run folder, ...) go to :class:`~gtfp.trainers.GameTrainer`."""
    weights, adv_weights = section.weights(cost)
    return GameTrainer(AdvForecasterLoss(forecaster, planner, objective=objective, **adv_weights,
                                         **cost.risk_weights()),
                       SafePlannerLoss(planner, forecaster, **weights, **cost.risk_weights()), forecaster_params=forecaster,
                       planner_params=planner, planner_lr=section.planner_lr, **kwargs)


def train_mle_forecaster(make_forecaster: Callable[[], TensorDictModuleBase], section: MLESection,
                         data: dict[str, TensorDictBase], run_dir: str | Path,
                         ctx: StageContext, *, retrain: bool = False) -> tuple[TensorDictModuleBase, int]:
    """Eq. 2: the forecaster's likelihood (``section.loss``) of the observed human futures; best val loss.

    ``section.min_steps`` stretches the epochs on a small training set (:meth:`MLESection.for_windows`).
    ``retrain``: train a stage recorded under other settings, data or code again instead of refusing it.
    """
    section, run_dir = section.for_windows(data["train"].shape[0]), Path(run_dir)
    settings = {"mle": dataclasses.asdict(section)}

    def train():
        torch.manual_seed(ctx.seed)
        forecaster = make_forecaster()
        return forecaster, _fit(lambda: SupervisedTrainer(
            MLEForecasterLoss(forecaster, loss=section.loss), forecaster,
            **_trainer_kwargs(section, data, run_dir, ctx, settings, retrain)), "mle_forecaster", ctx)

    return _rebuilt(run_dir, "mle_forecaster", train)


def _fed(forecaster: TensorDictModuleBase, data: dict[str, TensorDictBase],
         ctx: StageContext) -> tuple[TensorDictModuleBase | None, dict[str, TensorDictBase]]:
    """``(forecaster, data)`` of a planner's stage on the frozen ``forecaster``: with no batch hook, ``(None, the
    train and val windows with its forecasts)`` (:func:`~gtfp.eval.open_loop.with_forecasts`, once per stage,
    where its loss would run it on every minibatch and val pass: a sixth of a Nom-Planner step; the same values);
    a batch hook
    (ETH-UCY's augmentation) changes each minibatch before it is forecast, so the forecaster stays in the loss."""
    if ctx.batch_hook is not None:
        return forecaster, data
    return None, {split: with_forecasts(data[split], forecaster, ctx.eval_batch_size) for split in ("train", "val")}


def _gap_hook(forecaster: TensorDictModuleBase | None, planner: TensorDictModuleBase, val: TensorDictBase,
              weights: dict, ctx: StageContext) -> Callable[[int], dict[str, float]]:
    """The ``eval`` hook of a planner's stage: its :func:`~gtfp.eval.open_loop.performance_gap` on the val
    windows as ``planner/<metric>``, what the shared selection rule reads (``forecaster=None``: ``val`` holds the
    forecasts, :func:`_fed`)."""
    def gap(epoch: int) -> dict[str, float]:
        return {f"planner/{k}": v for k, v in performance_gap(val, forecaster, planner, batch_size=ctx.eval_batch_size,
                                                               **weights).items()}
    return gap


def train_nom_planner(make_planner: Callable[[], TensorDictModuleBase], forecaster: TensorDictModuleBase,
                      section: TrainSection, data: dict[str, TensorDictBase], run_dir: str | Path,
                      ctx: StageContext, *, selection: SelectionSection, game: GameSection, cost: CostSection,
                      retrain: bool = False) -> tuple[TensorDictModuleBase, int]:
    """Eq. 3 as trained in the released code: MSE to the demonstrated future, on frozen MLE forecasts.

    The epoch is the one ``selection`` picks (with ``selection.nom: shared``, scored with ``game``'s lambda
    and ``cost``, recorded with them), or its lowest val imitation loss (``imitation``). Its checkpoints
    record the MLE-Forecaster's digest; ``retrain`` as for :func:`train_mle_forecaster`.
    """
    run_dir = Path(run_dir)
    shared = selection.nom == "shared"
    settings = {"nom": dataclasses.asdict(section), "selection": dataclasses.asdict(selection)}
    if shared:
        settings["selection_weights"] = game.weights(cost)[0]
    inputs = {"mle_forecaster": tensor_digest(forecaster.state_dict())}

    def train():
        torch.manual_seed(ctx.seed)
        planner = make_planner()
        frozen, fed = _fed(forecaster, data, ctx)

        def make_trainer():
            trainer = nom_planner_trainer(
                frozen, planner, inputs=inputs, selection_metric=selection.planner_metric if shared else None,
                **_trainer_kwargs(section, fed, run_dir, ctx, settings, retrain))
            if shared:
                trainer.register_op("eval", _gap_hook(frozen, planner, fed["val"], game.weights(cost)[0], ctx))
            return trainer

        return planner, _fit(make_trainer, "nom_planner", ctx)

    return _rebuilt(run_dir, "nom_planner", train)


def train_cost_planner(forecaster: TensorDictModuleBase, planner: TensorDictModuleBase, section: GameSection,
                       cost: CostSection, selection: SelectionSection, data: dict[str, TensorDictBase],
                       run_dir: str | Path, ctx: StageContext, *, retrain: bool = False,
                       stage: str = "cost_planner") -> tuple[TensorDictModuleBase, int]:
    """The Cost-Planner from a copy of the Nom-Planner ``planner`` on the frozen MLE-Forecaster ``forecaster``:
    the game's planner side with no adversary (:func:`cost_planner_trainer`), under everything the Safe-Planner
    gets (``section``'s epochs, batch, rate and schedule; ``selection``'s rule from game epoch 1 on), so that
    the two differ only in the forecasts they plan against. Its checkpoints record both upstream models'
    digests; ``retrain`` as for :func:`train_mle_forecaster`. ``stage`` names it in messages and logs (a
    risk-aware planner is this stage under its own ``cost.risk``, :func:`train_risk_planner`).
    """
    run_dir = Path(run_dir)
    settings = {"game": dataclasses.asdict(section), "cost": dataclasses.asdict(cost),
                "selection": dataclasses.asdict(selection)}
    inputs = {"mle_forecaster": tensor_digest(forecaster.state_dict()), "nom_planner": tensor_digest(planner.state_dict())}

    def train():
        trained = copy.deepcopy(planner)
        frozen, fed = _fed(forecaster, data, ctx)

        def make_trainer():
            trainer = cost_planner_trainer(
                frozen, trained, section, cost, selection_metric=selection.planner_metric, selection_min_epoch=1,
                inputs=inputs, **_trainer_kwargs(section, fed, run_dir, ctx, settings, retrain))
            trainer.register_op("eval", _gap_hook(frozen, trained, fed["val"], section.weights(cost)[0], ctx))
            return trainer

        return trained, _fit(make_trainer, stage, ctx)

    return _rebuilt(run_dir, stage, train)


def _alpha_dir(run_dir: Path, alpha: float) -> Path:
    return run_dir / f"alpha_{alpha:g}"


def _cvar_choice(run_dir: Path, alphas: list[float], selection: SelectionSection) -> tuple[float, dict[str, float]]:
    """The tail mass ``risk_cvar`` keeps: of its stages at ``alphas`` (each ``run_dir/alpha_<a>``), the one whose
    selected epoch has the lowest val ``selection`` metric (ties: the first listed), and each one's value."""
    scores = {}
    for alpha in alphas:
        history = _history(_alpha_dir(run_dir, alpha))
        chosen = history[-1]["best_epoch"]
        scores[f"{alpha:g}"] = next(r for r in history if r["epoch"] == chosen)["val/" + selection.planner_metric]
    best = min(alphas, key=lambda a: scores[f"{a:g}"])
    return best, scores


def train_risk_planner(planner_id: ModelId, forecaster: TensorDictModuleBase, planner: TensorDictModuleBase,
                       section: GameSection, cost: CostSection, baselines: RiskBaselinesSection,
                       selection: SelectionSection, data: dict[str, TensorDictBase], run_dir: str | Path,
                       ctx: StageContext, *, retrain: bool = False) -> tuple[TensorDictModuleBase, int, dict]:
    """A risk-aware planner (:data:`~gtfp.model_ids.RISK_PLANNERS`): the Cost-Planner's stage
    (:func:`train_cost_planner`, from the Nom-Planner ``planner`` on the frozen K-mode ``forecaster``) with its cost
    over the modes taken as ``planner_id.risk``, so that it differs from the Cost- and Safe-Planners only in how it
    treats the modes. ``risk_cvar`` trains at every ``baselines.cvar_alphas`` (``run_dir/alpha_<a>``) and keeps the
    alpha the shared val rule scores best.

    Returns ``(planner, selected epoch, record)``; the record holds the risk, its alpha and, for CVaR, each alpha's
    val score.
    """
    run_dir, risk = Path(run_dir), planner_id.risk
    if risk is None:
        raise ValueError(f"train_risk_planner: {planner_id} is not one of {[str(p) for p in RISK_PLANNERS]}")
    if risk != "cvar":
        trained, epoch = train_cost_planner(forecaster, planner, section, cost.with_risk(risk), selection, data,
                                            run_dir, ctx, retrain=retrain, stage=str(planner_id))
        return trained, epoch, {"risk": risk, "alpha": None}
    trained = {alpha: train_cost_planner(forecaster, planner, section, cost.with_risk(risk, alpha), selection, data,
                                         _alpha_dir(run_dir, alpha), ctx, retrain=retrain,
                                         stage=f"{planner_id} alpha {alpha:g}") for alpha in baselines.cvar_alphas}
    alpha, scores = _cvar_choice(run_dir, baselines.cvar_alphas, selection)
    return *trained[alpha], {"risk": risk, "alpha": alpha, "val": {"metric": selection.planner_metric, **scores}}


def risk_planners(modes: int, baselines: RiskBaselinesSection) -> tuple[ModelId, ...]:
    """The risk-aware planners a run trains: those of ``baselines.risks`` with K > 1 ``modes`` (with one mode each
    would be the Cost-Planner)."""
    return tuple(p for p in RISK_PLANNERS if p.risk in baselines.risks) if modes > 1 else ()


def train_game(forecaster: TensorDictModuleBase, planner: TensorDictModuleBase, section: GameSection,
               cost: CostSection, selection: SelectionSection, data: dict[str, TensorDictBase], run_dir: str | Path,
               ctx: StageContext, *, objective: str | None = None,
               retrain: bool = False) -> tuple[TensorDictModuleBase, TensorDictModuleBase, int]:
    """Algorithm 1 from copies of the MLE-Forecaster and Nom-Planner; the val-selected epoch.

    Every epoch's val record holds the Safe-Planner's gap to the demonstrator on the true futures
    (``planner/*``, which ``selection``'s rule reads) and the paper's O1 on val (``o1/*``), from
    :func:`gtfp.eval.open_loop.game_validation`. ``objective`` overrides ``section.objective``
    (the ablation games; the record holds the one played). Its checkpoints record both upstream
    models' digests; ``retrain`` as for :func:`train_mle_forecaster`.
    """
    weights = section.weights(cost)[0]
    objective = section.objective if objective is None else objective
    stage = "game" if objective == section.objective else f"game_{objective}"
    run_dir = Path(run_dir)
    settings = {"game": {**dataclasses.asdict(section), "objective": objective}, "cost": dataclasses.asdict(cost),
                "selection": dataclasses.asdict(selection)}
    inputs = {"mle_forecaster": tensor_digest(forecaster.state_dict()), "nom_planner": tensor_digest(planner.state_dict())}

    def train():
        adv, safe = copy.deepcopy(forecaster), copy.deepcopy(planner)
        frozen = {}  # the MLE-Forecaster's and Nom-Planner's val predictions, made at the first validation

        def validation(epoch: int) -> dict[str, float]:
            if not frozen:
                frozen["val"] = mle_side(data["val"], forecaster, planner, ctx.eval_batch_size)
            return game_validation(data["val"], mle_forecaster=forecaster, nom_planner=planner, adv_forecaster=adv,
                                   safe_planner=safe, batch_size=ctx.eval_batch_size, frozen=frozen["val"], **weights)

        def make_trainer():
            trainer = game_trainer(
                adv, safe, section, cost, objective, selection_metric=selection.planner_metric,
                constraint_metric="forecaster/ade", constraint_tolerance=section.constraint_tolerance, inputs=inputs,
                **_trainer_kwargs(section, data, run_dir, ctx, settings, retrain))
            trainer.register_op("eval", validation)
            return trainer

        return adv, safe, _fit(make_trainer, stage, ctx)

    return _rebuilt(run_dir, stage, train)


@dataclasses.dataclass
class TrainedGame:
    """The five models of one game of a seed: what moves between stages (training, the on-policy rounds,
    evaluation, a run folder's policies).

    Attributes:
        objective: the game's ``AdvForecasterLoss`` objective; ``stage`` its folder (``game`` or ``game_<objective>``).
        mle, nom, cost, adv, safe: the MLE-Forecaster, Nom-Planner, Cost-Planner (shared by every game of the
            seed), Adv-Forecaster and Safe-Planner.
        selected_epoch: the epoch each stage kept (``mle_forecaster``, ``nom_planner``, ``cost_planner``, ``game``,
            and each risk-aware planner's id).
        risk: ``{planner id: planner}`` of the risk-aware planners (on the MLE-Forecaster), empty with one mode;
            ``risk_record`` each one's risk and alpha (:func:`train_risk_planner`).
    """

    objective: str
    stage: str
    mle: TensorDictModuleBase
    nom: TensorDictModuleBase
    cost: TensorDictModuleBase
    adv: TensorDictModuleBase
    safe: TensorDictModuleBase
    selected_epoch: dict[str, int]
    risk: dict[str, TensorDictModuleBase] = dataclasses.field(default_factory=dict)
    risk_record: dict[str, dict] = dataclasses.field(default_factory=dict)

    def __getitem__(self, model: ModelId | str) -> TensorDictModuleBase:
        model = ModelId(model)
        if model in RISK_PLANNERS:
            if str(model) not in self.risk:
                raise KeyError(f"this game has no {model} (risk-aware planners are trained with model.modes > 1); "
                               f"it has {[str(m) for m in self.models()]}")
            return self.risk[str(model)]
        return getattr(self, model.short)

    def models(self) -> tuple[ModelId, ...]:
        """Every model of the game: :data:`~gtfp.model_ids.MODELS`, then its risk-aware planners."""
        return (*MODELS, *(ModelId(p) for p in self.risk))

    def risk_by_short(self) -> dict[str, TensorDictModuleBase]:
        """``{short name: planner}`` of the risk-aware planners (``risk_mean``, ...): their rows of the matrix."""
        return {ModelId(p).short: planner for p, planner in self.risk.items()}

    def cost_of(self, planner: ModelId | str, cost: CostSection) -> CostSection:
        """The run's ``cost`` as ``planner`` trains under it: a risk-aware planner's with its own risk and alpha."""
        record = self.risk_record.get(str(ModelId(planner)))
        return cost if record is None else cost.with_risk(record["risk"], record["alpha"])

    def planners(self) -> tuple[ModelId, ...]:
        """Its planners in report order: :data:`~gtfp.model_ids.PLANNERS`, then its risk-aware ones."""
        return (*PLANNERS, *(ModelId(p) for p in self.risk))

    def pair(self, planner: ModelId | str) -> tuple[TensorDictModuleBase, TensorDictModuleBase]:
        """``(forecaster, planner)``: a planner and the forecaster it plans on."""
        planner = ModelId(planner)
        if not planner.is_planner:
            raise ValueError(f"pair: {planner} is not a planner; one of {[str(p) for p in self.planners()]}")
        return self[planner.forecaster], self[planner]

    def pairs(self) -> dict[str, tuple[TensorDictModuleBase, TensorDictModuleBase]]:
        """``{planner id: (forecaster, planner)}`` of every planner, in report order."""
        return {str(p): self.pair(p) for p in self.planners()}

    def settings(self) -> dict[str, Any]:
        """Each model's :func:`~gtfp.modules.network_spec.network_spec`: the config that shapes it."""
        return {str(model): network_spec(self[model]) for model in self.models()}


def load_trained_game(seed_dir: str | Path, objective: str, stage: str = "game", *,
                      cfg: Any | None = None) -> TrainedGame:
    """The :class:`TrainedGame` a finished seed folder holds: each model from its stage's verified ``best.pt``
    (:func:`~gtfp.trainers.checkpoint.load_network`; no loss is rebuilt), in eval mode.

    ``cfg``: the run's pipeline config, whose risk-aware planners (:func:`risk_planners`) are loaded too;
    ``risk_cvar``'s alpha is chosen again from its stages' verified histories, as in training. None loads the five.
    """
    seed_dir = Path(seed_dir)
    folders = {model: seed_dir / (stage if model.adversarial else model.stage) for model in MODELS}
    records = {}
    risk = () if cfg is None else risk_planners(cfg.model.modes, cfg.risk_baselines)
    for planner in risk:
        folders[planner], records[str(planner)] = seed_dir / planner.stage, {"risk": planner.risk, "alpha": None}
        if planner.risk == "cvar":
            alpha, scores = _cvar_choice(folders[planner], cfg.risk_baselines.cvar_alphas, cfg.selection)
            folders[planner] = _alpha_dir(folders[planner], alpha)
            records[str(planner)] = {"risk": "cvar", "alpha": alpha,
                                     "val": {"metric": cfg.selection.planner_metric, **scores}}
    missing = sorted({str(f) for f in folders.values() if not (f / "best.pt").is_file()})
    if missing:
        raise FileNotFoundError(f"{seed_dir} has no trained {', '.join(Path(m).name for m in missing)} (no best.pt); "
                                "run the pipeline first")
    states = {folder: load_checkpoint(folder / "best.pt") for folder in set(folders.values())}  # each file once
    models = {model: network_from(states[folders[model]], "planner" if model.is_planner else "forecaster",
                                  folders[model] / "best.pt").eval() for model in folders}
    epochs = {name: int(states[folders[model]]["epoch"]) for name, model in (
        ("mle_forecaster", ModelId.MLE_FORECASTER), ("nom_planner", ModelId.NOM_PLANNER),
        ("cost_planner", ModelId.COST_PLANNER), ("game", ModelId.SAFE_PLANNER), *((str(p), p) for p in risk))}
    return TrainedGame(objective, stage, *(models[m] for m in (ModelId.MLE_FORECASTER, ModelId.NOM_PLANNER,
                                                                 ModelId.COST_PLANNER, ModelId.ADV_FORECASTER,
                                                                 ModelId.SAFE_PLANNER)), epochs,
                       {str(p): models[p] for p in risk}, records)


def trained_games(cfg: Any, make_forecaster: Callable[[], TensorDictModuleBase],
                  make_planner: Callable[[], TensorDictModuleBase], data: dict[str, TensorDictBase],
                  run_dir: str | Path, ctx: StageContext, timing: dict[str, float],
                  pool: StagePool | None = None) -> Iterator[TrainedGame]:
    """Every training stage of one seed: the MLE-Forecaster, the Nom-Planner, the Cost-Planner, the risk-aware
    planners (K > 1 modes, :func:`risk_planners`), and one game per objective (``cfg.game.objective``, then
    ``cfg.ablations``), each game yielded as soon as it and the planners it is tested beside are trained.

    ``cfg`` is a pipeline config (its ``model.modes``, ``mle``, ``nom``, ``game``, ``risk_baselines``,
    ``selection``, ``cost``, ``ablations`` and ``retrain``); each stage's folder is under ``run_dir`` and its time
    (the timing rule) goes into ``timing`` (a CVaR planner's: all its alphas). ``pool``: where the stages that
    start from the Nom-Planner run beside the main game (:class:`~gtfp.pipeline.stage_pool.StagePool`; None: all
    here, in the order above); the models are the same either way.
    """
    run_dir, retrain = Path(run_dir), cfg.retrain
    pool = StagePool(0, threads=1) if pool is None else pool
    side = dataclasses.replace(ctx, progress_bar=False) if pool.workers else ctx  # one set of bars on the terminal
    mle, mle_epoch = train_mle_forecaster(make_forecaster, cfg.mle, data, run_dir / "mle_forecaster", ctx,
                                          retrain=retrain)
    nom, nom_epoch = train_nom_planner(make_planner, mle, cfg.nom, data, run_dir / "nom_planner", ctx,
                                       selection=cfg.selection, game=cfg.game, cost=cfg.cost, retrain=retrain)
    timing.update({stage: train_time(run_dir / stage) for stage in ("mle_forecaster", "nom_planner")})
    cost_stage = pool.submit(train_cost_planner, mle, nom, cfg.game, cfg.cost, cfg.selection, data,
                             run_dir / "cost_planner", side, retrain=retrain)
    risk_stages = {planner: pool.submit(train_risk_planner, planner, mle, nom, cfg.game, cfg.cost, cfg.risk_baselines,
                                        cfg.selection, data, run_dir / planner.stage, side, retrain=retrain)
                   for planner in risk_planners(cfg.model.modes, cfg.risk_baselines)}
    stages = {objective: "game" if objective == cfg.game.objective else f"game_{objective}"
              for objective in (cfg.game.objective, *cfg.ablations)}
    if pool.workers:
        beside = ["cost_planner", *(p.stage for p in risk_stages), *(stages[o] for o in cfg.ablations)]
        print(f"{run_dir.name}: {', '.join(beside)} in a side process, beside the game", flush=True)
    games = {objective: pool.submit(train_game, mle, nom, cfg.game, cfg.cost, cfg.selection, data,
                                    run_dir / stage, side, objective=objective, retrain=retrain)
             for objective, stage in stages.items() if objective != cfg.game.objective}
    games[cfg.game.objective] = Deferred(train_game, (mle, nom, cfg.game, cfg.cost, cfg.selection, data,
                                                      run_dir / "game", ctx), {"retrain": retrain})
    games = {objective: games[objective] for objective in stages}  # the main game first
    planners: dict[str, Any] = {}  # the Cost-Planner and the risk-aware planners, once taken
    risk, risk_epochs, risk_records = {}, {}, {}

    def take_planners() -> None:
        if planners:
            return
        planners["cost"], *taken = pool.take_all([cost_stage, *risk_stages.values()])
        timing["cost_planner"] = train_time(run_dir / "cost_planner")
        for planner, result in zip(risk_stages, taken):
            risk[str(planner)], risk_epochs[str(planner)], risk_records[str(planner)] = result
            timing[planner.stage] = (sum(train_time(_alpha_dir(run_dir / planner.stage, a))
                                         for a in cfg.risk_baselines.cvar_alphas) if planner.risk == "cvar"
                                     else train_time(run_dir / planner.stage))

    if not pool.workers:  # all here, in the order of the docstring: a refused Cost-Planner stops the run first
        take_planners()
    for objective, stage in stages.items():
        adv, safe, game_epoch = pool.take(games[objective])
        timing[stage] = train_time(run_dir / stage)
        take_planners()
        cost, cost_epoch = planners["cost"]
        yield TrainedGame(objective, stage, mle, nom, cost, adv, safe,
                          {"mle_forecaster": mle_epoch, "nom_planner": nom_epoch, "cost_planner": cost_epoch,
                           "game": game_epoch, **risk_epochs}, risk, risk_records)
