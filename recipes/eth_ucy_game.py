"""The paper's ETH-UCY experiment: leave-one-scene-out, a Trajectron++-style unimodal base, the four models.

Usage::

    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy                 # all five scenes
    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy --scene hotel --seed 1
    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy --scene zara1 --quick --out /tmp/q
    python recipes/eth_ucy_game.py --data ... game.cost_coeff=0.3 mle.epochs=8  # YAML overrides

Per held-out scene (``<data>/<scene>/{train,val,test}``: trained on the other four scenes, selected
on their val part, tested on the held-out one), every stage resumable (re-running with the same
``--out`` continues from the last checkpoint and reuses whatever is finished):

1. **Windows**: every pedestrian fully observed for 8 + 12 steps is the "robot" of one window, the
   other pedestrians its humans (:func:`gtfp.data.eth_ucy.load_eth_ucy`). A human not observed at
   the current step has no state to forecast from, so its future is masked out of losses, costs
   and errors (Trajectron++ forecasts only nodes present at t). Training minibatches are rotated
   by a random angle each (Trajectron++'s augmentation) and their *histories* jittered by
   Gaussian noise of a per-window std in ``[0, windows.jitter]`` m: the biwi scenes (eth, hotel)
   are raw detections with centimetre jitter, the UCY ones spline-interpolated tracks, so a model
   trained on one kind must not over-trust the last displacement of the other.
2. **MLE-Forecaster** (Eq. 2: ``mle.loss`` = ``ade``, the mean Euclidean error, i.e. the likelihood
   of an isotropic Laplace-type density, whose optimum is the point the benchmark's ADE / FDE
   score; ``mse``, a fixed-variance Gaussian, whose conditional mean shortens every forecast whose
   heading is uncertain; or ``nll`` with the learned std, of
   :class:`~gtfp.modules.trajectron.TrajectronForecaster`), then the
   **Nom-Planner** (Eq. 3, :class:`~gtfp.modules.trajectron.TrajectronPlanner`) on its frozen
   forecasts; each keeps its best val-loss epoch.
3. **Game** (Algorithm 1) from copies of both: Adv-Forecaster and Safe-Planner, the epoch chosen
   on val by ``game.selection_metric`` among those whose Adv-Forecaster ADE stays within
   ``game.constraint_tolerance`` of the MLE one.
4. **Test**: the plan x forecast matrix (:func:`gtfp.eval.open_loop.evaluate_open_loop`; Nom on
   MLE forecasts, Safe on adversarial ones), the paper's observations O1-O3, and ADE / FDE by the
   standard protocol: each window's robot (every fully observed pedestrian once) forecast by the
   forecaster with the window's humans as neighbours, the planners' plans against the same
   futures, constant velocity alongside.

Outputs in ``--out``: ``results.json`` (``ade[model][scene]``, ``fde[model][scene]`` with
``average`` = scene mean, ``cost[scene][plan][forecast]``, ``collision_rate[scene][plan][forecast]``,
``observations[scene]``, ``open_loop[scene]`` (the full open-loop result, human-slot errors included),
``selected_epoch``, ``num_windows``, ``timing_s`` per scene and stage, ``pipeline_time_s`` their sum,
``wall_time_s`` of this invocation), ``results.md``, ``plots/<scene>_matrix.png``,
``<scene>/`` (checkpoints, histories, per-scene results), one offline wandb run and ``config.yaml``.

Timing: the shipped YAML (MLE 5, Nom 3, game 2 epochs of 64-window minibatches, 4 humans per
training window) runs all five scenes in ~25 min on 2 shared CPU cores with one torch thread
(measured 23.7 min with another job on the second core; per scene 4-7 min, univ 4 min of which
2 min is its 24k test windows; ``mle.min_steps`` gives univ's small training set 13 MLE epochs).
Each window forecasts every one of its humans, so a window epoch is several passes over the
pedestrians; the epoch counts are what that budget affords, not convergence (Trajectron++ trains
~10k steps of 256).
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import sys
import time
import typing
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from gtfp.config import check_run_folder as _check_run_folder
from gtfp.config import CostSection, GameSection, LoggerSection, TrainSection, check_field, digest, load_config
from gtfp.data.eth_ucy import eth_ucy_files, load_eth_ucy, random_rotation
from gtfp.eval.open_loop import evaluate_open_loop, game_validation, paper_observations
from gtfp.eval.plots import plot_matrix
from gtfp.keys import HUMANS_FUTURE_MASK, HUMANS_HISTORY, HUMANS_HISTORY_MASK, ROBOT_FUTURE, ROBOT_HISTORY
from gtfp.modules.constant_velocity import constant_velocity_forecast
from gtfp.modules.trajectron import TrajectronConfig, TrajectronForecaster, TrajectronPlanner
from gtfp.objectives import (FORECAST_LOSSES, AdvForecasterLoss, MLEForecasterLoss, NominalPlannerLoss, SafePlannerLoss,
                             ade, fde)
from gtfp.trainers import GameTrainer, SupervisedTrainer
from gtfp.atomic import save_json_atomic, save_text_atomic

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")
HISTORY, HORIZON, DT = 8, 12, 0.4
"""The benchmark protocol: 8 observed steps (3.2 s), 12 forecast steps (4.8 s), 0.4 s apart."""
REPORTED = ("mle_forecaster", "adv_forecaster", "nom_planner", "safe_planner", "constant_velocity")
PAPER_ERRORS = {"mle_forecaster": (0.387, 0.947), "adv_forecaster": (0.405, 0.950),
                "nom_planner": (0.387, 0.947), "safe_planner": (0.391, 0.956)}
"""The paper's ETH-UCY ADE / FDE (Table I, scene average), shown next to ours in ``results.md``."""
RUN_LOCAL = ("scenes", "out", "num_threads", "progress_bar", "eval", "logger")
"""Fields that may change between runs into the same ``--out`` (nothing trained depends on them)."""


# ============================================================================ Config


@dataclasses.dataclass
class WindowsSection:
    max_neighbors: int
    train_max_neighbors: int
    rotation: bool
    jitter: float
    max_windows: int

    def __post_init__(self):
        for name in ("max_neighbors", "train_max_neighbors"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("jitter", self.jitter >= 0, ">= 0", self.jitter)
        check_field("max_windows", self.max_windows >= 0, ">= 0 (0 keeps every window)", self.max_windows)


@dataclasses.dataclass
class ModelSection:
    history_hidden: int
    edge_hidden: int
    decoder_hidden: int
    attention_radius: float

    def trajectron(self) -> TrajectronConfig:
        return TrajectronConfig(history_len=HISTORY, horizon=HORIZON, dt=DT, **dataclasses.asdict(self))

    def __post_init__(self):
        self.trajectron()  # TrajectronConfig's own checks





@dataclasses.dataclass
class MLESection(TrainSection):
    loss: str
    min_steps: int

    def __post_init__(self):
        super().__post_init__()
        check_field("loss", self.loss in FORECAST_LOSSES, " | ".join(FORECAST_LOSSES), self.loss)
        check_field("min_steps", self.min_steps >= 0, ">= 0 (0: the epochs alone)", self.min_steps)

    def for_windows(self, num_windows: int) -> "MLESection":
        """This stage stretched to at least ``min_steps`` optimizer steps on ``num_windows`` windows.

        The leave-one-out training sets differ threefold (univ held out: 9,874 windows, the others
        26-30k), so a fixed epoch count gives the smallest a third of the updates. It gets more
        epochs instead, with the per-epoch decay spread so that the learning rate ends where
        ``epochs`` epochs would leave it.

        >>> s = MLESection(epochs=5, batch_size=64, lr=1e-3, scheduler="exponential", lr_decay=0.7, loss="ade",
        ...                min_steps=2000)
        >>> s.for_windows(28577).epochs, s.for_windows(9874).epochs, round(s.for_windows(9874).lr_decay ** 13, 4)
        (5, 13, 0.1681)
        """
        epochs = max(self.epochs, math.ceil(self.min_steps / math.ceil(num_windows / self.batch_size)))
        return dataclasses.replace(self, epochs=epochs, lr_decay=self.lr_decay ** (self.epochs / epochs))



@dataclasses.dataclass
class EvalSection:
    batch_size: int

    def __post_init__(self):
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)



@dataclasses.dataclass
class PipelineConfig:
    data: str
    scenes: list[str]
    seed: int
    out: str
    num_threads: int
    progress_bar: bool
    windows: WindowsSection
    model: ModelSection
    cost: CostSection
    mle: MLESection
    nom: TrainSection
    game: GameSection
    eval: EvalSection
    logger: LoggerSection

    def __post_init__(self):
        check_field("data", bool(self.data), "the ETH-UCY folder (--data)", self.data)
        unknown = [s for s in self.scenes if s not in SCENES]
        check_field("scenes", bool(self.scenes) and not unknown and len(set(self.scenes)) == len(self.scenes),
                    f"a non-empty list of distinct scenes from {SCENES}", self.scenes)
        check_field("seed", self.seed >= 0, ">= 0", self.seed)
        check_field("out", bool(self.out), "a non-empty path", self.out)
        check_field("num_threads", self.num_threads >= 1, ">= 1", self.num_threads)


def get_from_yaml(path: str | Path = DEFAULT_CONFIG, overrides: typing.Sequence[str] = (), *,
                  quick: bool = False) -> PipelineConfig:
    """The config at ``path``, with its ``quick:`` overrides when ``quick``, then ``overrides``; validated."""
    return load_config(PipelineConfig, path, overrides, quick=quick, free_sections=())


def check_run_folder(cfg: PipelineConfig) -> Path:
    """Create ``cfg.out`` or check it holds a run of the same trained config; write ``config.yaml``."""
    return _check_run_folder(cfg, cfg.out, RUN_LOCAL)


# ============================================================================ Data


def forecastable(windows: TensorDictBase) -> TensorDictBase:
    """The windows with each human's future masked unless the human is observed at the current step."""
    windows.set(HUMANS_FUTURE_MASK, windows.get(HUMANS_FUTURE_MASK) & windows.get(HUMANS_HISTORY_MASK)[..., -1:])
    return windows


def load_scene(cfg: PipelineConfig, scene: str) -> dict[str, TensorDictBase]:
    """Train / val / test windows of one held-out scene (``max_windows`` random ones each when set)."""
    data = {}
    for split in ("train", "val", "test"):
        neighbors = cfg.windows.train_max_neighbors if split == "train" else cfg.windows.max_neighbors
        windows = forecastable(load_eth_ucy(cfg.data, scene, split, history=HISTORY, horizon=HORIZON, dt=DT,
                                            max_neighbors=neighbors))
        if windows.shape[0] == 0:
            raise RuntimeError(f"{cfg.data}/{scene}/{split} has no window of {HISTORY} + {HORIZON} steps")
        if 0 < cfg.windows.max_windows < windows.shape[0]:
            g = torch.Generator().manual_seed(cfg.seed)
            windows = windows[torch.randperm(windows.shape[0], generator=g)[: cfg.windows.max_windows]]
        data[split] = windows
    return data


def augment(batch: TensorDictBase, *, rotation: bool, jitter: float) -> TensorDictBase:
    """Rotate each training window about its robot and jitter its histories (global RNG: restored on resume)."""
    if rotation:
        batch = random_rotation(batch)
    if jitter > 0:
        std = jitter * torch.rand(batch.shape)
        for key in (ROBOT_HISTORY, HUMANS_HISTORY):
            value = batch.get(key)
            batch.set(key, value + std.reshape(-1, *[1] * (value.ndim - 1)) * torch.randn_like(value))
    return batch


# ============================================================================ Models, loggers, trainers


class StageLogger:
    """One stage's scalars into the run's single wandb run, as ``<scene>/<stage>/<name>`` (one run, not 15)."""

    def __init__(self, logger, prefix: str) -> None:
        self.logger, self.prefix = logger, prefix

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        self.logger.log_scalar(f"{self.prefix}/{name}", value, step=step)


def make_logger(cfg: PipelineConfig, out: Path):
    if not cfg.logger.wandb:
        return None
    from torchrl.record.loggers import WandbLogger

    logger = WandbLogger(exp_name=f"eth_ucy_game-seed{cfg.seed}", offline=True, save_dir=str(out),
                         project=cfg.logger.project, log_env_packages=False)
    logger.log_hparams(dataclasses.asdict(cfg))
    return logger


def _trainer_kwargs(cfg: PipelineConfig, section: TrainSection, data: dict, run_dir: Path) -> dict:
    return dict(train_data=data["train"], val_data=data["val"], run_dir=run_dir, epochs=section.epochs,
                batch_size=section.batch_size, val_batch_size=cfg.eval.batch_size, lr=section.lr,
                scheduler=section.make_scheduler(),
                seed=cfg.seed, progress_bar=cfg.progress_bar, resume=True)


def _fit(cfg: PipelineConfig, trainer) -> int:
    trainer.register_op("batch", augment, rotation=cfg.windows.rotation, jitter=cfg.windows.jitter)
    trainer.fit()
    return trainer.load_best()


def _stage_logger(logger, scene: str, stage: str):
    return None if logger is None else StageLogger(logger, f"{scene}/{stage}")


def train_mle_forecaster(cfg: PipelineConfig, data: dict, run_dir: Path, logger, scene: str):
    """Eq. 2: the forecaster's likelihood of the observed human futures; best val loss."""
    torch.manual_seed(cfg.seed)
    forecaster = TrajectronForecaster(cfg.model.trajectron())
    trainer = SupervisedTrainer(MLEForecasterLoss(forecaster, loss=cfg.mle.loss), forecaster,
                                logger=_stage_logger(logger, scene, "mle_forecaster"),
                                **_trainer_kwargs(cfg, cfg.mle.for_windows(data["train"].shape[0]), data, run_dir))
    return forecaster, _fit(cfg, trainer)


def train_nom_planner(cfg: PipelineConfig, data: dict, forecaster, run_dir: Path, logger, scene: str):
    """Eq. 3 as trained in the released code: MSE to the demonstrated future, on frozen MLE forecasts."""
    torch.manual_seed(cfg.seed + 1)
    planner = TrajectronPlanner(cfg.model.trajectron())
    trainer = SupervisedTrainer(NominalPlannerLoss(planner, forecaster), planner,
                                logger=_stage_logger(logger, scene, "nom_planner"),
                                **_trainer_kwargs(cfg, cfg.nom, data, run_dir))
    return planner, _fit(cfg, trainer)


def train_game(cfg: PipelineConfig, data: dict, forecaster, planner, run_dir: Path, logger, scene: str):
    """Algorithm 1 from copies of the MLE-Forecaster and Nom-Planner; the val-selected epoch."""
    adv, safe = copy.deepcopy(forecaster), copy.deepcopy(planner)
    game = cfg.game
    weights, adv_weights = game.weights(cfg.cost)

    def val_gap(epoch: int) -> dict[str, float]:
        return game_validation(data["val"], mle_forecaster=forecaster, nom_planner=planner, adv_forecaster=adv,
                               safe_planner=safe, batch_size=cfg.eval.batch_size, **weights)

    trainer = GameTrainer(
        AdvForecasterLoss(adv, safe, objective=game.objective, **adv_weights),
        SafePlannerLoss(safe, adv, **weights), forecaster_params=adv, planner_params=safe,
        selection_metric=game.selection_metric, constraint_metric="forecaster/ade",
        constraint_tolerance=game.constraint_tolerance, logger=_stage_logger(logger, scene, "game"),
        **_trainer_kwargs(cfg, game, data, run_dir))
    trainer.register_op("eval", val_gap)
    return adv, safe, _fit(cfg, trainer)


# ============================================================================ Evaluation


@torch.no_grad()
def robot_forecast(forecaster: TrajectronForecaster, windows: TensorDictBase, batch_size: int) -> torch.Tensor:
    """``[W, Tf, 2]``: the forecaster's forecast of each window's robot, the humans its neighbours.

    The robot of a window is a pedestrian fully observed for 8 + 12 steps and every such
    pedestrian is the robot of exactly one window, so this is the standard ETH-UCY protocol.
    """
    mode = forecaster.training
    forecaster.eval()
    try:
        out = []
        for chunk in windows.split(batch_size):
            humans = chunk.get(HUMANS_HISTORY_MASK)
            agents = torch.cat([chunk.get(ROBOT_HISTORY).unsqueeze(1), chunk.get(HUMANS_HISTORY)], dim=1)
            masks = torch.cat([humans.new_ones(humans.shape[0], 1, humans.shape[-1]), humans], dim=1)
            out.append(forecaster.forecast_agents(agents, masks)[0][:, 0])
        return torch.cat(out)
    finally:
        forecaster.train(mode)


def evaluate_scene(cfg: PipelineConfig, test: TensorDictBase, mle, nom, adv, safe) -> dict:
    """The open-loop matrix, O1-O3 and the standard-protocol ADE / FDE on the held-out scene."""
    result, _ = evaluate_open_loop(test, mle_forecaster=mle, adv_forecaster=adv, nom_planner=nom, safe_planner=safe,
                                   radius_sum=cfg.cost.radius_sum, epsilon=cfg.cost.epsilon,
                                   batch_size=cfg.eval.batch_size)
    future = test.get(ROBOT_FUTURE)
    predictions = {
        "mle_forecaster": robot_forecast(mle, test, cfg.eval.batch_size),
        "adv_forecaster": robot_forecast(adv, test, cfg.eval.batch_size),
        "constant_velocity": constant_velocity_forecast(test.get(ROBOT_HISTORY), HORIZON),
    }
    errors_ade = {name: ade(p, future).item() for name, p in predictions.items()}
    errors_fde = {name: fde(p, future).item() for name, p in predictions.items()}
    for planner in ("nom_planner", "safe_planner"):  # plans vs the robot's future: the same windows
        errors_ade[planner], errors_fde[planner] = result.ade[planner], result.fde[planner]
    observations = paper_observations(result)
    observations["O3_adv_ade_ratio_standard"] = errors_ade["adv_forecaster"] / errors_ade["mle_forecaster"]
    observations["mle_beats_constant_velocity"] = (errors_ade["mle_forecaster"] < errors_ade["constant_velocity"]
                                                   and errors_fde["mle_forecaster"] < errors_fde["constant_velocity"])
    return {"ade": errors_ade, "fde": errors_fde, "cost": result.cost, "collision_rate": result.collision_rate,
            "observations": observations, "open_loop": result.to_json()}


def scene_key(cfg: PipelineConfig, scene: str) -> str:
    """What a scene's results depend on: the trained config and the scene's files."""
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in RUN_LOCAL}
    files = [p.name for split in ("train", "val", "test") for p in eth_ucy_files(cfg.data, scene, split)]
    return digest({"config": settings, "scene": scene, "files": files})


def finished_results(cfg: PipelineConfig, scene: str, out: Path) -> dict | None:
    """The saved results of ``scene`` if they belong to this config, else None."""
    path = out / scene / "results.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    return saved["results"] if saved.get("eval_key") == scene_key(cfg, scene) else None


def run_scene(cfg: PipelineConfig, scene: str, out: Path, logger) -> dict:
    """Train (or resume) the four models with ``scene`` held out and test them; reuse a finished evaluation."""
    scene_dir = out / scene
    saved = finished_results(cfg, scene, out)
    if saved is not None:
        print(f"{scene}: reusing {scene_dir / 'results.json'}")
        return saved
    timing = {}
    start = time.perf_counter()
    data = load_scene(cfg, scene)
    timing["load"] = time.perf_counter() - start
    print(f"{scene}: {', '.join(f'{k} {v.shape[0]}' for k, v in data.items())} windows", flush=True)
    start = time.perf_counter()
    mle, mle_epoch = train_mle_forecaster(cfg, data, scene_dir / "mle_forecaster", logger, scene)
    timing["mle_forecaster"] = time.perf_counter() - start
    start = time.perf_counter()
    nom, nom_epoch = train_nom_planner(cfg, data, mle, scene_dir / "nom_planner", logger, scene)
    timing["nom_planner"] = time.perf_counter() - start
    start = time.perf_counter()
    adv, safe, game_epoch = train_game(cfg, data, mle, nom, scene_dir / "game", logger, scene)
    timing["game"] = time.perf_counter() - start
    start = time.perf_counter()
    results = evaluate_scene(cfg, data["test"], mle, nom, adv, safe)
    timing["eval"] = time.perf_counter() - start
    results["selected_epoch"] = {"mle_forecaster": mle_epoch, "nom_planner": nom_epoch, "game": game_epoch}
    results["num_windows"] = {k: int(v.shape[0]) for k, v in data.items()}
    results["timing_s"] = timing
    save_json_atomic({"eval_key": scene_key(cfg, scene), "results": results}, scene_dir / "results.json")
    return results


# ============================================================================ Report


def combine(per_scene: dict[str, dict]) -> dict:
    """``ade[model][scene]`` / ``fde[model][scene]`` with the scene mean as ``average``; the rest per scene."""
    report: dict[str, Any] = {}
    for metric in ("ade", "fde"):
        table = {model: {scene: r[metric][model] for scene, r in per_scene.items()} for model in REPORTED}
        for row in table.values():
            row["average"] = sum(row.values()) / len(row)
        report[metric] = table
    for field in ("cost", "collision_rate", "observations", "open_loop", "selected_epoch", "num_windows", "timing_s"):
        report[field] = {scene: r[field] for scene, r in per_scene.items()}
    return report


def _fmt(x: Any, digits: int = 3) -> str:
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def results_markdown(report: dict, cfg: PipelineConfig) -> str:
    """``results.md``: ADE/FDE per model and scene with the paper's averages, the matrices, O1-O3."""
    scenes = list(report["cost"])
    lines = ["# ETH-UCY game pipeline (leave one scene out)", "",
             f"Seed {cfg.seed}; Trajectron++-style unimodal base; lambda = {cfg.game.cost_coeff}; epochs MLE "
             f"{cfg.mle.epochs}, Nom {cfg.nom.epochs}, game {cfg.game.epochs}; training + test time "
             f"{report['pipeline_time_s'] / 60:.1f} min (this invocation {report['wall_time_s'] / 60:.1f} min). "
             "ADE / FDE (m) by the standard protocol (every fully observed pedestrian once, causal derivatives, "
             "no future leak).", "",
             "## ADE / FDE (m) on the held-out scenes", "",
             "| model | " + " | ".join(scenes) + " | average | paper average |",
             "|---|" + "---|" * (len(scenes) + 2)]
    for model in REPORTED:
        cells = [f"{_fmt(report['ade'][model][s])} / {_fmt(report['fde'][model][s])}" for s in [*scenes, "average"]]
        paper = PAPER_ERRORS.get(model)
        lines.append(f"| {model} | " + " | ".join(cells) + f" | {'-' if paper is None else f'{paper[0]} / {paper[1]}'} |")
    for scene in scenes:
        lines += ["", f"## {scene}: CHOMP cost / collision rate (plan x forecast, {report['num_windows'][scene]['test']} "
                  "test windows)", "", "| plan | vs gt | vs mle | vs adv |", "|---|---|---|---|"]
        for plan, row in report["cost"][scene].items():
            lines.append(f"| {plan} | " + " | ".join(
                f"{_fmt(row[f])} / {_fmt(report['collision_rate'][scene][plan][f])}" for f in ("gt", "mle", "adv")) + " |")
        obs = report["observations"][scene]
        lines += ["", "| check | value |", "|---|---|"] + [f"| {k} | {_fmt(v)} |" for k, v in obs.items()]
    return "\n".join(lines) + "\n"


# ============================================================================ Main


def parse_args(argv: list[str] | None) -> PipelineConfig:
    parser = argparse.ArgumentParser(prog="python recipes/eth_ucy_game.py", description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides of the YAML (values as YAML)")
    parser.add_argument("--data", required=True, help="the ETH-UCY folder with <scene>/{train,val,test}/*.txt")
    parser.add_argument("--scene", choices=[*SCENES, "all"], default="all", help="the held-out scene (default all)")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--quick", action="store_true", help="apply the YAML's quick: overrides (a smoke run)")
    parser.add_argument("--seed", type=int, help="model init and minibatch order (default: the YAML's)")
    parser.add_argument("--out", help="run folder (re-running with the same one resumes)")
    args = parser.parse_args(argv)
    overrides = [f"data={json.dumps(args.data)}", *args.overrides]
    if args.scene != "all":
        overrides.append(f"scenes={json.dumps([args.scene])}")
    if args.seed is not None:
        overrides.append(f"seed={args.seed}")
    if args.out is not None:
        overrides.append(f"out={json.dumps(args.out)}")
    try:
        return get_from_yaml(args.config, overrides, quick=args.quick)
    except ValueError as err:
        parser.error(str(err))


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    cfg = parse_args(argv)
    for scene in cfg.scenes:
        for split in ("train", "val", "test"):
            eth_ucy_files(cfg.data, scene, split)  # a missing folder fails now, not after hours of training
    torch.set_num_threads(cfg.num_threads)
    out = check_run_folder(cfg)
    pending = [scene for scene in cfg.scenes if finished_results(cfg, scene, out) is None]
    logger = make_logger(cfg, out) if pending else None
    try:
        per_scene = {scene: run_scene(cfg, scene, out, logger) for scene in cfg.scenes}
    finally:
        if logger is not None:
            logger.experiment.finish()
    report = {"seed": cfg.seed, **combine(per_scene), "wall_time_s": time.perf_counter() - start}
    report["pipeline_time_s"] = sum(sum(t.values()) for t in report["timing_s"].values())
    report["plots"] = [str(plot_matrix(report["cost"][s], report["collision_rate"][s], out / "plots" / f"{s}_matrix.png",
                                       title=f"ETH-UCY {s} (held out), test windows")) for s in cfg.scenes]
    save_json_atomic(report, out / "results.json")
    print(save_text_atomic(results_markdown(report, cfg), out / "results.md").read_text())
    return report


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        sys.exit(f"eth_ucy_game: {err}")
