"""The typed configs of the game pipelines, loaded from each recipe's YAML by :func:`gtfp.config.load_config`.

Configs are data: what a run builds from them is :mod:`gtfp.pipeline.factories`'.

The values live in the YAML (``recipes/crowdnav_game.yaml``, ``recipes/eth_ucy_game.yaml``); these
dataclasses give them types and checks. Each section checks its own fields in ``__post_init__``
(finite numbers, ranges, names); each pipeline config checks what spans sections in ``validate``.
``RUN_LOCAL`` lists the top-level fields that change no number, ``EVALUATION`` those that change what
is evaluated but not what is trained: the run-folder check tolerates both, and the keys of finished
results (:mod:`gtfp.pipeline.run_folder`) leave out only the first.
"""
from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

from gtfp.config import check_field, check_number
from gtfp.data.collection import DemoConfig
from gtfp.envs.crowd_nav import CrowdNavConfig
from gtfp.loggers import LoggerSection
from gtfp.modules.trajectron import TrajectronConfig
from gtfp.objectives.errors import FORECAST_LOSSES
from gtfp.objectives.risk import RISKS
from gtfp.threads import cpu_count

__all__ = [
    "OBJECTIVES",
    "SCENE_TUNABLE",
    "SCHEDULERS",
    "CostSection",
    "CrowdNavEvalSection",
    "CrowdNavGameConfig",
    "CrowdNavModelSection",
    "ETH_UCY_SCENES",
    "EthUcyEvalSection",
    "EthUcyGameConfig",
    "EthUcyModelSection",
    "ExpertSection",
    "GameSection",
    "MLESection",
    "OnlineSection",
    "PLANNER_METRICS",
    "RefineSection",
    "RiskBaselinesSection",
    "ReplaySection",
    "SelectionSection",
    "TrainSection",
    "WindowsSection",
]

SCHEDULERS = ("plateau", "exponential", "none")
OBJECTIVES = ("paper", "released")
"""``AdvForecasterLoss`` objectives: the paper's (the default) and the released code's opposite sign."""
ETH_UCY_SCENES = ("eth", "hotel", "univ", "zara1", "zara2")


SEED_LIMIT = 2**32
"""Seeds are below it: every stage seeds NumPy with the run's seed (``np.random.seed``), which takes [0, 2**32)."""


def _check_seeds(seeds: list[int]) -> None:
    check_field("seeds", bool(seeds) and all(0 <= s < SEED_LIMIT for s in seeds) and len(set(seeds)) == len(seeds),
                "a non-empty list of distinct ints in [0, 2**32)", seeds)


def _check_modes(modes: int, mle_loss: str, game_mle_loss: str) -> None:
    """A K-mode forecaster trains by its mixture's likelihood, and only it does (in the MLE stage and the game)."""
    for field, loss in (("mle.loss", mle_loss), ("game.mle_loss", game_mle_loss)):
        if (modes > 1) != (loss == "mixture_nll"):
            rule = "mixture_nll with model.modes > 1" if modes > 1 else "not mixture_nll with model.modes = 1"
            check_field(field, False, f"{rule} (model.modes is {modes})", loss)


def _check_run(out: str, num_threads: int, stage_workers: int) -> None:
    check_field("out", bool(out), "a non-empty path", out)
    check_field("num_threads", num_threads >= 1, ">= 1", num_threads)
    check_field("stage_workers", stage_workers >= -1, ">= -1 (-1: one per CPU the main chain leaves free; 0: none)",
                stage_workers)


# ----------------------------------------------------------------------------- shared sections


@dataclasses.dataclass
class CostSection:
    """The CHOMP cost (Eq. 7) and the collision test, in training and evaluation, and with a K-mode forecaster the
    risk over its modes of the Cost- and Safe-Planner's and the Adv-Forecaster's costs (:mod:`gtfp.objectives.risk`)."""

    radius_sum: float
    epsilon: float
    risk: str
    alpha: float

    def __post_init__(self):
        check_number("radius_sum", self.radius_sum, low=0)
        check_number("epsilon", self.epsilon, low=0, low_open=True)
        check_field("risk", self.risk in RISKS, " | ".join(RISKS), self.risk)
        check_number("alpha", self.alpha, low=0, high=1, low_open=True)

    def risk_weights(self) -> dict:
        """The ``risk`` / ``alpha`` keyword arguments of the game losses."""
        return {"risk": self.risk, "alpha": self.alpha}

    def with_risk(self, risk: str, alpha: float | None = None) -> CostSection:
        """This cost with the planners' risk over the modes set to ``risk`` (and ``alpha``, else this one's)."""
        return dataclasses.replace(self, risk=risk, alpha=self.alpha if alpha is None else alpha)


@dataclasses.dataclass
class RiskBaselinesSection:
    """The risk-aware planners a K-mode run trains (K > 1) beside the game: each the Cost-Planner's stage with its cost
    over the MLE-Forecaster's frozen modes taken as ``risk_<risk>`` (:data:`~gtfp.model_ids.RISK_PLANNERS`).

    Attributes:
        risks: which of ``mean`` / ``cvar`` / ``max`` to train; ``[]`` trains none.
        cvar_alphas: the tail masses ``risk_cvar`` is trained at; the one whose selected epoch scores best on val by
            the shared selection rule is kept (the rule scores every planner against the true futures, so the
            alphas compare).
    """

    risks: list[str]
    cvar_alphas: list[float]

    def __post_init__(self):
        self.risks, self.cvar_alphas = list(self.risks), [float(a) for a in self.cvar_alphas]
        check_field("risks", all(r in RISKS for r in self.risks) and len(set(self.risks)) == len(self.risks),
                    f"distinct risks from {list(RISKS)}", self.risks)
        check_field("cvar_alphas", len(set(self.cvar_alphas)) == len(self.cvar_alphas)
                    and (bool(self.cvar_alphas) or "cvar" not in self.risks),
                    "distinct tail masses, at least one when risks has cvar", self.cvar_alphas)
        for alpha in self.cvar_alphas:
            check_number("cvar_alphas", alpha, low=0, high=1, low_open=True)


@dataclasses.dataclass
class TrainSection:
    """One training stage: epochs, minibatch, Adam learning rate and its per-epoch schedule."""

    epochs: int
    batch_size: int
    lr: float
    scheduler: str
    lr_decay: float

    def __post_init__(self):
        check_field("epochs", self.epochs >= 1, ">= 1", self.epochs)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_number("lr", self.lr, low=0, low_open=True)
        check_field("scheduler", self.scheduler in SCHEDULERS, f"one of {SCHEDULERS}", self.scheduler)
        check_number("lr_decay", self.lr_decay, low=0, high=1, low_open=True)


@dataclasses.dataclass
class MLESection(TrainSection):
    """The MLE-Forecaster's stage (Eq. 2): its likelihood term and a floor on its optimizer steps."""

    loss: str
    min_steps: int

    def __post_init__(self):
        super().__post_init__()
        check_field("loss", self.loss in FORECAST_LOSSES, " | ".join(FORECAST_LOSSES), self.loss)
        check_field("min_steps", self.min_steps >= 0, ">= 0 (0: the epochs alone)", self.min_steps)

    def for_windows(self, num_windows: int) -> "MLESection":
        """This stage stretched to at least ``min_steps`` optimizer steps on ``num_windows`` windows.

        The ETH-UCY leave-one-out training sets differ threefold (univ held out: 9,874 windows, the
        others 26-30k), so a fixed epoch count gives the smallest a third of the updates. It gets
        more epochs instead, with the per-epoch decay spread so that the learning rate ends where
        ``epochs`` epochs would leave it.

        >>> s = MLESection(epochs=5, batch_size=64, lr=1e-3, scheduler="exponential", lr_decay=0.7, loss="ade",
        ...                min_steps=2000)
        >>> s.for_windows(28577).epochs, s.for_windows(9874).epochs, round(s.for_windows(9874).lr_decay ** 13, 4)
        (5, 13, 0.1681)
        """
        epochs = max(self.epochs, math.ceil(self.min_steps / math.ceil(num_windows / self.batch_size)))
        if epochs == self.epochs:
            return self
        return dataclasses.replace(self, epochs=epochs, lr_decay=self.lr_decay ** (self.epochs / epochs))


@dataclasses.dataclass
class GameSection(TrainSection):
    """Algorithm 1: the weights of both players' losses and the rule that picks the epoch."""

    planner_lr: float
    cost_coeff: float
    forecaster_cost_coeff: float
    mle_coeff: float
    mle_loss: str
    objective: str
    through_planner: bool
    constraint_tolerance: float

    def __post_init__(self):
        super().__post_init__()
        check_number("planner_lr", self.planner_lr, low=0)
        for name in ("cost_coeff", "forecaster_cost_coeff", "mle_coeff", "constraint_tolerance"):
            check_number(name, getattr(self, name), low=0)
        check_field("mle_loss", self.mle_loss in FORECAST_LOSSES, " | ".join(FORECAST_LOSSES), self.mle_loss)
        check_field("objective", self.objective in OBJECTIVES, " or ".join(map(repr, OBJECTIVES)), self.objective)

    def weights(self, cost: CostSection) -> tuple[dict, dict]:
        """``(planner, forecaster)`` keyword arguments of ``SafePlannerLoss`` / ``AdvForecasterLoss``."""
        planner = dict(cost_coeff=self.cost_coeff, mle_coeff=self.mle_coeff, radius_sum=cost.radius_sum,
                       epsilon=cost.epsilon)
        return planner, {**planner, "cost_coeff": self.forecaster_cost_coeff, "mle_loss": self.mle_loss,
                         "through_planner": self.through_planner}


PLANNER_METRICS = ("gt_loss", "gt_regret", "gt_cost", "mse")
"""What :func:`gtfp.eval.open_loop.performance_gap` measures of a planner on the val windows, against what the
humans really did: a planner's epoch can be selected on any (the lowest)."""
NOM_SELECTION = ("shared", "imitation")


@dataclasses.dataclass
class SelectionSection:
    """The one val rule that picks the epoch of every planner: the Nom-, Cost- and Safe-Planner (and the ablation
    games'), so that no planner wins by being selected differently.

    Attributes:
        metric: a :data:`PLANNER_METRICS` entry, the lowest val value wins; ``gt_loss`` is each planner's own
            training loss (imitation + lambda * regret) scored against the true human futures instead of forecasts.
        nom: ``shared`` (the Nom-Planner by ``metric`` too, with the game's lambda and likelihood weight) or
            ``imitation`` (by its own val imitation loss: the asymmetric rule gtfp had before, kept as an ablation).
    """

    metric: str
    nom: str

    def __post_init__(self):
        check_field("metric", self.metric in PLANNER_METRICS, " | ".join(PLANNER_METRICS), self.metric)
        check_field("nom", self.nom in NOM_SELECTION, " | ".join(NOM_SELECTION), self.nom)

    @property
    def planner_metric(self) -> str:
        """The trainers' name of the metric (a two-player run's planner namespace)."""
        return f"planner/{self.metric}"


def _check_ablations(ablations: list[str], game: GameSection) -> None:
    others = [o for o in OBJECTIVES if o != game.objective]
    check_field("ablations", all(a in others for a in ablations) and len(set(ablations)) == len(ablations),
                f"distinct objectives other than game.objective, from {others}", ablations)


# ----------------------------------------------------------------------------- CrowdNav


@dataclasses.dataclass
class ExpertSection:
    """The demonstrator: the committed SARL, a SARL checkpoint, or the ORCA robot."""

    policy: str
    orca_safety_space: float
    low_precision: bool

    def __post_init__(self):
        check_field("policy", self.policy in ("sarl", "orca") or self.policy.endswith(".pt"),
                    "'sarl', 'orca' or the path of a SARL checkpoint (.pt)", self.policy)
        check_number("orca_safety_space", self.orca_safety_space, low=0)


@dataclasses.dataclass
class CrowdNavModelSection:
    """The window lengths, the width of the Forecaster and Planner and the forecasters' modes (1: unimodal)."""

    history: int
    horizon: int
    hidden: int
    forecaster_robot_context: bool
    modes: int

    def __post_init__(self):
        check_field("history", self.history >= 2, ">= 2", self.history)
        for name in ("horizon", "hidden", "modes"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))


@dataclasses.dataclass
class RefineSection:
    """The test-time plan refinement (:class:`~gtfp.modules.plan_refiner.PlanRefiner`, built by
    :func:`~gtfp.pipeline.factories.make_refiner`) of the refined closed-loop policies, reported next to the raw
    planners."""

    steps: int
    step_size: float
    weight: float

    def __post_init__(self):
        check_field("steps", self.steps >= 0, ">= 0 (0: no refined policies)", self.steps)
        check_number("step_size", self.step_size, low=0, low_open=True)
        check_number("weight", self.weight, low=0)


@dataclasses.dataclass
class CrowdNavEvalSection:
    """Test: the open-loop matrix's chunk size, the closed-loop cases, the refined policies and the pictures."""

    closed_loop_episodes: int
    stress_episodes: int
    batch_size: int
    panels: int
    gif: bool
    refine: RefineSection

    def __post_init__(self):
        check_field("closed_loop_episodes", 1 <= self.closed_loop_episodes <= 500, "in [1, 500]",
                    self.closed_loop_episodes)
        check_field("stress_episodes", 0 <= self.stress_episodes <= 500, "in [0, 500] (0: no stress suite)",
                    self.stress_episodes)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_field("panels", self.panels >= 0, ">= 0", self.panels)


@dataclasses.dataclass
class OnlineSection:
    """The game played on-policy (:mod:`gtfp.pipeline.online`): DAgger rounds of the planner's own rollouts."""

    rounds: int
    num_envs: int
    states: int
    epochs: int
    val_episodes: int

    def __post_init__(self):
        check_field("rounds", self.rounds >= 0, ">= 0 (0: no on-policy rounds)", self.rounds)
        for name in ("num_envs", "states", "epochs"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("val_episodes", 1 <= self.val_episodes <= 100, "in [1, 100] (CrowdNav's val cases)",
                    self.val_episodes)


@dataclasses.dataclass
class CrowdNavGameConfig:
    """``recipes/crowdnav_game.yaml``: the paper's CrowdNav pipeline."""

    seeds: list[int]
    out: str
    num_threads: int
    stage_workers: int
    expert_threads: int
    eval_threads: int
    compile: bool
    progress_bar: bool
    retrain: bool
    ablations: list[str]
    env: CrowdNavConfig
    expert: ExpertSection
    demo: DemoConfig
    model: CrowdNavModelSection
    cost: CostSection
    mle: MLESection
    nom: TrainSection
    game: GameSection
    risk_baselines: RiskBaselinesSection
    selection: SelectionSection
    online: OnlineSection
    eval: CrowdNavEvalSection
    logger: LoggerSection

    RUN_LOCAL: ClassVar[tuple[str, ...]] = ("seeds", "out", "num_threads", "stage_workers", "expert_threads",
                                            "eval_threads", "compile", "progress_bar", "retrain", "logger")
    """Fields that change no number (eager and compiled runs are bit-equal, so are SARL's look-ahead and the
    evaluation's model passes on any number of threads; a stage computes the same in a side process
    (``stage_workers``, :mod:`gtfp.pipeline.stage_pool`); a seed's results are its own;
    ``retrain`` only decides whether a stage trained under other settings is refused or trained again)."""
    EVALUATION: ClassVar[tuple[str, ...]] = ("ablations", "eval")
    """Fields that change what is evaluated, not what is trained (finished results are keyed on them)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """The checks that span fields (each section has checked its own)."""
        _check_seeds(self.seeds)
        _check_run(self.out, self.num_threads, self.stage_workers)
        for name in ("expert_threads", "eval_threads"):
            check_field(name, getattr(self, name) >= 0, ">= 0 (0: every CPU this process may use)", getattr(self, name))
        _check_ablations(self.ablations, self.game)
        _check_modes(self.model.modes, self.mle.loss, self.game.mle_loss)

    def expert_thread_count(self) -> int:
        """The threads of the run-level SARL stages (demonstrations, the expert's closed loop): ``expert_threads``,
        or with 0 every CPU this process may use."""
        return self.expert_threads or cpu_count()

    def eval_thread_count(self) -> int:
        """The threads of the evaluation's model passes (the open-loop matrix's forecasts and plans, the planners'
        calls in closed loop): ``eval_threads``, or with 0 every CPU this process may use."""
        return self.eval_threads or cpu_count()


# ----------------------------------------------------------------------------- ETH-UCY


@dataclasses.dataclass
class WindowsSection:
    """Which ETH-UCY windows each split keeps, and the training augmentation."""

    max_neighbors: int
    train_max_neighbors: int
    rotation: bool
    jitter: float
    max_windows: int

    def __post_init__(self):
        for name in ("max_neighbors", "train_max_neighbors"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_number("jitter", self.jitter, low=0)
        check_field("max_windows", self.max_windows >= 0, ">= 0 (0 keeps every window)", self.max_windows)


@dataclasses.dataclass
class EthUcyModelSection:
    """The Trajectron++-style forecaster (``modes`` futures per agent, 1: unimodal) and planner (history 8, horizon
    12, dt 0.4 are the benchmark's)."""

    history_hidden: int
    edge_hidden: int
    decoder_hidden: int
    attention_radius: float
    modes: int

    HISTORY: ClassVar[int] = 8
    HORIZON: ClassVar[int] = 12
    DT: ClassVar[float] = 0.4

    def trajectron(self) -> TrajectronConfig:
        return TrajectronConfig(history=self.HISTORY, horizon=self.HORIZON, dt=self.DT,
                                **dataclasses.asdict(self))

    def __post_init__(self):
        check_number("attention_radius", self.attention_radius, low=0, low_open=True)
        self.trajectron()  # TrajectronConfig's own checks


@dataclasses.dataclass
class ReplaySection:
    """The closed-loop test among the held-out scene's replayed pedestrians (:mod:`gtfp.eval.replay`): how many
    test episodes, and the refinement of the refined planners and of the constant-velocity baseline."""

    episodes: int
    refine: RefineSection

    def __post_init__(self):
        check_field("episodes", self.episodes >= 0, ">= 0 (0: no replay test)", self.episodes)


@dataclasses.dataclass
class EthUcyEvalSection:
    """Windows per forward pass in validation hooks and the test, and the closed loop among replayed pedestrians."""

    batch_size: int
    replay: ReplaySection

    def __post_init__(self):
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)


SCENE_TUNABLE = ("windows", "mle", "nom", "game")
"""The sections ``EthUcyGameConfig.scene_overrides`` may set per held-out scene: how the models train, not
which models there are or how they are scored (so the scenes' results still combine into one report)."""


@dataclasses.dataclass
class EthUcyGameConfig:
    """``recipes/eth_ucy_game.yaml``: the paper's ETH-UCY experiment, leave one scene out."""

    data: str
    scenes: list[str]
    seeds: list[int]
    out: str
    num_threads: int
    stage_workers: int
    progress_bar: bool
    retrain: bool
    ablations: list[str]
    windows: WindowsSection
    model: EthUcyModelSection
    cost: CostSection
    mle: MLESection
    nom: TrainSection
    game: GameSection
    risk_baselines: RiskBaselinesSection
    selection: SelectionSection
    eval: EthUcyEvalSection
    logger: LoggerSection
    scene_overrides: dict[str, list[str]]

    RUN_LOCAL: ClassVar[tuple[str, ...]] = ("data", "scenes", "seeds", "out", "num_threads", "stage_workers",
                                            "progress_bar", "retrain", "logger")
    """Fields that change no number (each scene's results are keyed by its files' names and contents,
    so ``data`` may move; a stage computes the same in a side process (``stage_workers``); a scene's and a
    seed's results are their own; ``retrain`` only decides whether
    a stage trained under other settings is refused or trained again)."""
    EVALUATION: ClassVar[tuple[str, ...]] = ("ablations", "eval")
    """Fields that change what is evaluated, not what is trained (finished results are keyed on them)."""

    def __post_init__(self):
        self.validate()

    def validate(self) -> None:
        """The checks that span fields (each section has checked its own)."""
        check_field("data", bool(self.data), "the ETH-UCY folder (--data)", self.data)
        unknown = [s for s in self.scenes if s not in ETH_UCY_SCENES]
        check_field("scenes", bool(self.scenes) and not unknown and len(set(self.scenes)) == len(self.scenes),
                    f"a non-empty list of distinct scenes from {ETH_UCY_SCENES}", self.scenes)
        _check_seeds(self.seeds)
        _check_run(self.out, self.num_threads, self.stage_workers)
        _check_ablations(self.ablations, self.game)
        _check_modes(self.model.modes, self.mle.loss, self.game.mle_loss)
        unknown = sorted(set(self.scene_overrides) - set(ETH_UCY_SCENES))
        check_field("scene_overrides", not unknown, f"held-out scenes of {ETH_UCY_SCENES} -> [section.field=value, ...]",
                    unknown)
        for scene, items in self.scene_overrides.items():
            keys = [item.partition("=")[0] for item in items]
            bad = [k for k in keys if k.split(".")[0] not in SCENE_TUNABLE or k == "game.objective"]
            check_field(f"scene_overrides.{scene}", not bad, f"fields of the sections {SCENE_TUNABLE} (not "
                        "game.objective: every scene's report must hold the same models)", bad)
