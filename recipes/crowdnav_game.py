"""The paper's CrowdNav pipeline end to end: expert demonstrations, the four models, open- and closed-loop evaluation.

Usage::

    python recipes/crowdnav_game.py                          # paper scale, seed 0, into runs/crowdnav_game
    python recipes/crowdnav_game.py --quick --out /tmp/quick # minute-scale smoke run
    python recipes/crowdnav_game.py --seeds 0 1 2 3 4        # means and 95 % CIs over seeds
    python recipes/crowdnav_game.py --ablation released game.cost_coeff=0.2

Stages, per seed (every one resumable: re-running with the same ``--out`` continues interrupted
training from its last checkpoint and reuses whatever is finished):

1. **Demonstrations**: ``demo.episodes`` episodes of the expert (the committed SARL by default)
   with execution noise, cached under ``<out>/demos``; split by episode into train / val / test
   and cut into 8 + 8-step windows.
2. **MLE-Forecaster** (Eq. 2), then the **Nom-Planner** (Eq. 3) on its frozen forecasts; each
   keeps its best val epoch.
3. **Game** (Algorithm 1, lambda = ``game.cost_coeff``) from those two: Adv-Forecaster and
   Safe-Planner. The epoch is chosen on val by ``game.selection_metric`` among the epochs whose
   Adv-Forecaster ADE stays within ``game.constraint_tolerance`` of the MLE one. With
   ``--ablation released`` a second game uses the released code's forecaster sign.
4. **Evaluation** on the test windows: the plan x forecast matrix (CHOMP cost, collision rate),
   ADE / FDE with constant-velocity and straight-to-goal baselines; and closed loop, where the
   Nom- and Safe-Planner drive the robot on CrowdNav's fixed test cases, replanning every step,
   next to the expert.

Outputs in ``--out``: ``results.json`` (``cost[plan][forecast]``, ``collision_rate[plan][forecast]``,
``ade[model]``, ``fde[model]``, ``closed_loop[policy]``, ``observations``, ``ablations``; with
several seeds every number is ``{mean, ci95, std, n, values}``), ``results.md``, ``plots/`` (Fig. 3
bars over the seeds), ``seed_<n>/`` (checkpoints, histories, per-seed results, offline wandb runs
and, for the first seed of an invocation, ``plots/`` with the Fig. 4-6 scenes and a GIF per
planner of one closed-loop test case) and ``config.yaml``. Seeds may run as separate processes
into one ``--out`` (``--seed 1`` and ``--seed 2`` side by side) once the demonstrations are
cached; ``--seeds ...`` then only gathers them.
"""
from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
import typing
from pathlib import Path
from typing import Any

import torch

from gtfp.config import check_run_folder as _check_run_folder
from gtfp.config import CostSection, GameSection, LoggerSection, TrainSection, check_field, digest, load_config
from gtfp.data.demonstrations import DemoConfig, load_demonstrations, make_windows, split_episodes
from gtfp.envs.crowd_nav import CrowdNavConfig, crowdnav_cases
from gtfp.envs.outcome import SUCCESS
from gtfp.envs.render import render_episode
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.eval.open_loop import MODELS, evaluate_open_loop, game_validation, paper_observations
from gtfp.eval.plots import SCENE_KINDS, pick_contrast_case, plot_matrix, plot_scenes, select_scenes
from gtfp.eval.stats import summarize
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy
from gtfp.objectives import AdvForecasterLoss, MLEForecasterLoss, NominalPlannerLoss, SafePlannerLoss
from gtfp.trainers import GameTrainer, SupervisedTrainer
from gtfp.atomic import save_json_atomic, save_text_atomic

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")
ABLATIONS = {"released": "released"}
"""``--ablation`` name -> the ``AdvForecasterLoss`` objective of that extra game."""
PAPER_ERRORS = {"mle_forecaster": (0.268, 0.371), "adv_forecaster": (0.274, 0.383),
                "nom_planner": (0.184, 0.268), "safe_planner": (0.193, 0.283)}
"""The paper's CrowdNav ADE / FDE (Table I), shown next to ours in ``results.md``."""
RUN_LOCAL = ("seeds", "out", "num_threads", "progress_bar", "ablations", "eval", "logger")
"""Fields that may change between runs into the same ``--out`` (nothing trained depends on them)."""


# ============================================================================ Config


@dataclasses.dataclass
class ExpertSection:
    policy: str
    orca_safety_space: float
    low_precision: bool

    def __post_init__(self):
        check_field("policy", self.policy in ("sarl", "orca") or self.policy.endswith(".pt"),
                    "'sarl', 'orca' or the path of a SARL checkpoint (.pt)", self.policy)
        check_field("orca_safety_space", self.orca_safety_space >= 0, ">= 0", self.orca_safety_space)


@dataclasses.dataclass
class DemoSection:
    episodes: int
    num_envs: int
    noise: float
    seed: int
    split: list[float]
    split_seed: int
    keep_failed: bool

    def __post_init__(self):
        for name in ("episodes", "num_envs"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))
        check_field("noise", self.noise >= 0, ">= 0", self.noise)
        for name in ("seed", "split_seed"):
            check_field(name, getattr(self, name) >= 0, ">= 0", getattr(self, name))
        check_field("split", len(self.split) == 3 and min(self.split) > 0 and abs(sum(self.split) - 1) < 1e-6,
                    "three fractions > 0 summing to 1 (train, val, test)", self.split)


@dataclasses.dataclass
class ModelSection:
    history: int
    horizon: int
    hidden: int
    forecaster_robot_context: bool

    def __post_init__(self):
        check_field("history", self.history >= 2, ">= 2", self.history)
        for name in ("horizon", "hidden"):
            check_field(name, getattr(self, name) >= 1, ">= 1", getattr(self, name))





@dataclasses.dataclass
class EvalSection:
    closed_loop_episodes: int
    batch_size: int
    scenes: int
    gif: bool

    def __post_init__(self):
        check_field("closed_loop_episodes", 1 <= self.closed_loop_episodes <= 500, "in [1, 500]",
                    self.closed_loop_episodes)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_field("scenes", self.scenes >= 0, ">= 0", self.scenes)



@dataclasses.dataclass
class PipelineConfig:
    seeds: list[int]
    out: str
    num_threads: int
    compile: bool
    progress_bar: bool
    ablations: list[str]
    env: dict
    expert: ExpertSection
    demo: DemoSection
    model: ModelSection
    cost: CostSection
    mle: TrainSection
    nom: TrainSection
    game: GameSection
    eval: EvalSection
    logger: LoggerSection

    def __post_init__(self):
        distinct = len(set(self.seeds)) == len(self.seeds)
        check_field("seeds", len(self.seeds) >= 1 and min(self.seeds) >= 0 and distinct,
                    "a non-empty list of distinct ints >= 0", self.seeds)
        check_field("out", bool(self.out), "a non-empty path", self.out)
        check_field("num_threads", self.num_threads >= 1, ">= 1", self.num_threads)
        unknown = sorted(set(self.ablations) - set(ABLATIONS))
        check_field("ablations", not unknown, f"a list of {sorted(ABLATIONS)}", self.ablations)
        try:
            CrowdNavConfig.from_dict(self.env)
        except (ValueError, TypeError) as err:
            raise ValueError(f"env: {err}") from None

    def env_config(self) -> CrowdNavConfig:
        return CrowdNavConfig.from_dict(self.env)


def get_from_yaml(path: str | Path = DEFAULT_CONFIG, overrides: typing.Sequence[str] = (), *,
                  quick: bool = False) -> PipelineConfig:
    """The config at ``path``, with its ``quick:`` overrides when ``quick``, then ``overrides``; validated."""
    return load_config(PipelineConfig, path, overrides, quick=quick, free_sections=("env",))


def check_run_folder(cfg: PipelineConfig) -> Path:
    """Create ``cfg.out`` or check it holds a run of the same trained config; write ``config.yaml``."""
    return _check_run_folder(cfg, cfg.out, RUN_LOCAL)


# ============================================================================ Expert and data


def make_expert(cfg: PipelineConfig, env_config: CrowdNavConfig):
    """``(policy, policy_id)``: the demonstrator and a string that identifies its behaviour."""
    if cfg.expert.policy == "orca":
        return (ORCARobotPolicy(cfg.expert.orca_safety_space, time_step=env_config.time_step),
                f"orca:{cfg.expert.orca_safety_space}")
    path = EXPERT_WEIGHTS if cfg.expert.policy == "sarl" else Path(cfg.expert.policy)
    if not path.is_file():
        raise FileNotFoundError(f"expert.policy={cfg.expert.policy!r}: no SARL weights at {path}; train them with "
                                "recipes/train_sarl.py or pass expert.policy=orca")
    policy = SARLPolicy.from_checkpoint(path, config=env_config)
    policy.low_precision = cfg.expert.low_precision
    weights = hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    return policy, f"sarl:{weights}:{'bf16' if cfg.expert.low_precision else 'fp32'}"


def make_windows_splits(cfg: PipelineConfig, episodes) -> dict:
    """Train / val / test windows, split by episode."""
    ids = split_episodes(episodes.batch_size[0], tuple(cfg.demo.split), seed=cfg.demo.split_seed)
    return {name: make_windows(episodes, idx, history=cfg.model.history, horizon=cfg.model.horizon,
                               keep_failed=cfg.demo.keep_failed) for name, idx in ids.items()}


# ============================================================================ Models, loggers, trainers


def make_forecaster(cfg: PipelineConfig) -> Forecaster:
    return Forecaster(history_len=cfg.model.history, horizon=cfg.model.horizon, hidden=cfg.model.hidden,
                      robot_context=cfg.model.forecaster_robot_context)


def make_planner(cfg: PipelineConfig) -> Planner:
    return Planner(history_len=cfg.model.history, horizon=cfg.model.horizon, hidden=cfg.model.hidden)


def _train_time(run_dir: Path) -> float:
    """Seconds its trainer spent on the stage in ``run_dir``, over all the runs that resumed it."""
    return sum(r["time/epoch_s"] for r in json.loads((run_dir / "history.json").read_text()))


def _finished(run_dir: Path, epochs: int) -> bool:
    history = run_dir / "history.json"
    return history.is_file() and json.loads(history.read_text())[-1]["epoch"] >= epochs


def make_logger(cfg: PipelineConfig, run_dir: Path, name: str, seed: int):
    """An offline wandb run for one stage under its run folder (None when disabled)."""
    if not cfg.logger.wandb:
        return None
    from torchrl.record.loggers import WandbLogger

    logger = WandbLogger(exp_name=f"{name}-seed{seed}", offline=True, save_dir=str(run_dir),
                         project=cfg.logger.project, log_env_packages=False)
    logger.log_hparams(dataclasses.asdict(cfg))
    return logger


def _close(logger) -> None:
    if logger is not None:
        logger.experiment.finish()


def _trainer_kwargs(cfg: PipelineConfig, section: TrainSection, data: dict, run_dir: Path, seed: int) -> dict:
    return dict(train_data=data["train"], val_data=data["val"], run_dir=run_dir, epochs=section.epochs,
                batch_size=section.batch_size, lr=section.lr,
                scheduler=section.make_scheduler(),
                seed=seed, progress_bar=cfg.progress_bar, resume=True)


def _fit(cfg: PipelineConfig, make_trainer, run_dir: Path, epochs: int, name: str, seed: int):
    """Build the trainer (with a logger unless the stage is done), fit, keep the selected epoch."""
    logger = None if _finished(run_dir, epochs) else make_logger(cfg, run_dir, name, seed)
    try:
        trainer = make_trainer(logger)
        trainer.fit()
    finally:
        _close(logger)
    return trainer.load_best()


def train_mle_forecaster(cfg: PipelineConfig, data: dict, run_dir: Path, seed: int) -> tuple[Forecaster, int]:
    """Eq. 2: masked MSE to the observed human futures; best val loss."""
    torch.manual_seed(seed)
    forecaster = make_forecaster(cfg)
    epoch = _fit(cfg, lambda logger: SupervisedTrainer(
        MLEForecasterLoss(forecaster), forecaster, logger=logger,
        **_trainer_kwargs(cfg, cfg.mle, data, run_dir, seed)), run_dir, cfg.mle.epochs, "mle_forecaster", seed)
    return forecaster, epoch


def train_nom_planner(cfg: PipelineConfig, data: dict, forecaster: Forecaster, run_dir: Path,
                      seed: int) -> tuple[Planner, int]:
    """Eq. 3 as trained in the released code: MSE to the demonstrated future, on frozen MLE forecasts."""
    torch.manual_seed(seed)
    planner = make_planner(cfg)
    epoch = _fit(cfg, lambda logger: SupervisedTrainer(
        NominalPlannerLoss(planner, forecaster), planner, logger=logger,
        **_trainer_kwargs(cfg, cfg.nom, data, run_dir, seed)), run_dir, cfg.nom.epochs, "nom_planner", seed)
    return planner, epoch


def train_game(cfg: PipelineConfig, data: dict, forecaster: Forecaster, planner: Planner, objective: str,
               run_dir: Path, seed: int) -> tuple[Forecaster, Planner, int]:
    """Algorithm 1 from copies of the MLE-Forecaster and Nom-Planner; the val-selected epoch."""
    adv, safe = copy.deepcopy(forecaster), copy.deepcopy(planner)
    game = cfg.game
    weights, adv_weights = game.weights(cfg.cost)

    def val_gap(epoch: int) -> dict[str, float]:
        return game_validation(data["val"], mle_forecaster=forecaster, nom_planner=planner, adv_forecaster=adv,
                               safe_planner=safe, batch_size=cfg.eval.batch_size, **weights)

    def make_trainer(logger):
        trainer = GameTrainer(
            AdvForecasterLoss(adv, safe, objective=objective, **adv_weights),
            SafePlannerLoss(safe, adv, **weights),
            forecaster_params=adv, planner_params=safe, selection_metric=game.selection_metric,
            constraint_metric="forecaster/ade", constraint_tolerance=game.constraint_tolerance, logger=logger,
            **_trainer_kwargs(cfg, game, data, run_dir, seed))
        trainer.register_op("eval", val_gap)
        return trainer

    epoch = _fit(cfg, make_trainer, run_dir, game.epochs, f"game_{objective}", seed)
    return adv, safe, epoch


# ============================================================================ Evaluation


def closed_loop(policy, cases, env_config: CrowdNavConfig, history: int | None) -> tuple[dict, torch.Tensor]:
    """CrowdNav's metrics of ``policy`` on ``cases`` and each case's event (position histories when ``history``)."""
    transform = PositionHistory(window=history) if history is not None else None
    metrics, outcomes, _ = evaluate_cases(policy, cases, config=env_config, transform=transform)
    return metrics.to_json(), outcomes["event"]


def expert_closed_loop(cfg: PipelineConfig, out: Path, expert, expert_id: str, cases,
                       env_config: CrowdNavConfig) -> dict:
    """The expert on the test cases, computed once per run folder."""
    path = out / "expert_closed_loop.json"
    key = {"expert": expert_id, "episodes": cfg.eval.closed_loop_episodes}
    if path.is_file():
        saved = json.loads(path.read_text())
        if saved["key"] == key:
            return saved["metrics"]
    metrics, _ = closed_loop(expert, cases, env_config, None)
    save_json_atomic({"key": key, "metrics": metrics}, path)
    return metrics


def evaluate_game(cfg: PipelineConfig, data: dict, cases, env_config: CrowdNavConfig, mle, nom, adv, safe):
    """Open-loop result and per-window values on the test windows, and both planners in closed loop."""
    result, per_window = evaluate_open_loop(
        data["test"], mle_forecaster=mle, adv_forecaster=adv, nom_planner=nom, safe_planner=safe,
        radius_sum=cfg.cost.radius_sum, epsilon=cfg.cost.epsilon,
        goal_step=env_config.robot_v_pref * env_config.time_step, batch_size=cfg.eval.batch_size)
    policies = {"nom_planner": PlanningPolicy(mle, nom, time_step=env_config.time_step),
                "safe_planner": PlanningPolicy(adv, safe, time_step=env_config.time_step)}
    closed, events = {}, {}
    for name, policy in policies.items():
        closed[name], events[name] = closed_loop(policy, cases, env_config, cfg.model.history)
    return result, per_window, closed, events, policies


def write_scene_plots(cfg: PipelineConfig, data: dict, per_window, plots: Path) -> list[str]:
    if cfg.eval.scenes == 0:
        return []
    names = {"o1": "fig4_o1.png", "o2": "fig5_o2.png", "o3": "fig6_o3.png"}
    written = []
    for kind in SCENE_KINDS:
        idx = select_scenes(per_window, kind, cfg.eval.scenes, episode=data["test"].get("episode"),
                            eligible=data["test"].get(("humans", "history_mask")).flatten(1).all(-1))
        written.append(str(plot_scenes(data["test"], per_window, idx, plots / names[kind], kind,
                                       radius_sum=cfg.cost.radius_sum)))
    return written


def write_gifs(cfg: PipelineConfig, policies: dict, events: dict, cases, env_config: CrowdNavConfig,
               plots: Path) -> list[str]:
    """One test case where Nom collides and Safe succeeds (when there is one), animated for both planners."""
    k = pick_contrast_case(events["nom_planner"], events["safe_planner"])
    forecast_names = {"nom_planner": "mle", "safe_planner": "adv"}
    written = []
    for name, policy in policies.items():
        _, _, rollout = evaluate_cases(policy, cases[k:k + 1], config=env_config, record=True,
                                       transform=PositionHistory(window=cfg.model.history))
        plan_name = name.removesuffix("_planner")
        written.append(str(render_episode(
            rollout, plots / f"closed_loop_{plan_name}.gif", batch_index=0, time_step=env_config.time_step,
            plans={plan_name: rollout["robot", "plan"][0]},
            forecasts={forecast_names[name]: rollout["humans", "forecast"][0]},
            title=f"{name}, test case {k}")))
    return written


def run_seed(cfg: PipelineConfig, seed: int, data: dict, cases, env_config: CrowdNavConfig, expert_metrics: dict,
             out: Path, make_plots: bool) -> dict:
    """Train (or resume) the four models of one seed and evaluate them; reuse a finished evaluation."""
    seed_dir = out / f"seed_{seed}"
    results_path = seed_dir / "results.json"
    settings = {k: v for k, v in dataclasses.asdict(cfg).items()
                if k not in ("seeds", "out", "num_threads", "compile", "progress_bar", "logger")}
    eval_key = digest({"config": settings, "seed": seed, "expert": expert_metrics})
    if results_path.is_file():
        saved = json.loads(results_path.read_text())
        if saved.get("eval_key") == eval_key:
            print(f"seed {seed}: reusing {results_path}")
            return saved["results"]
    mle, mle_epoch = train_mle_forecaster(cfg, data, seed_dir / "mle_forecaster", seed)
    nom, nom_epoch = train_nom_planner(cfg, data, mle, seed_dir / "nom_planner", seed)
    timing = {"mle_forecaster": _train_time(seed_dir / "mle_forecaster"),
              "nom_planner": _train_time(seed_dir / "nom_planner")}
    games = {"paper": cfg.game.objective, **{name: ABLATIONS[name] for name in cfg.ablations}}
    results: dict[str, Any] = {}
    for name, objective in games.items():
        run_dir = seed_dir / ("game" if name == "paper" else f"game_{name}")
        adv, safe, game_epoch = train_game(cfg, data, mle, nom, objective, run_dir, seed)
        timing[f"game_{name}"] = _train_time(run_dir)
        start = time.perf_counter()
        result, per_window, closed, events, policies = evaluate_game(cfg, data, cases, env_config, mle, nom, adv, safe)
        timing[f"eval_{name}"] = time.perf_counter() - start
        entry = {**result.to_json(), "observations": paper_observations(result), "selected_epoch": {
            "mle_forecaster": mle_epoch, "nom_planner": nom_epoch, "game": game_epoch},
            "closed_loop": {"expert": expert_metrics, **closed}}
        entry["observations"]["closed_loop_collision_safe_minus_nom"] = (
            closed["safe_planner"]["collision_rate"] - closed["nom_planner"]["collision_rate"])
        if name == "paper":
            results.update(entry)
            if make_plots:
                plots = seed_dir / "plots"
                results["plots"] = write_scene_plots(cfg, data, per_window, plots)
                if cfg.eval.gif:
                    results["plots"] += write_gifs(cfg, policies, events, cases, env_config, plots)
        else:
            results.setdefault("ablations", {})[name] = entry
    results["timing_s"] = timing
    save_json_atomic({"eval_key": eval_key, "results": results}, results_path)
    return results


# ============================================================================ Report


def _fmt(x: Any, digits: int = 3) -> str:
    if isinstance(x, dict) and "mean" in x:
        ci = x["ci95"]
        return f"{x['mean']:.{digits}f}" + ("" if ci is None or math.isnan(ci) else f" ± {ci:.{digits}f}")
    if isinstance(x, bool):
        return "yes" if x else "no"
    if x is None:
        return "-"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def _matrix_md(title: str, values: dict) -> list[str]:
    rows = [f"| {title} | vs gt | vs mle | vs adv |", "|---|---|---|---|"]
    rows += [f"| {p} | " + " | ".join(_fmt(values[p][f]) for f in ("gt", "mle", "adv")) + " |" for p in values]
    return rows + [""]


def _closed_md(closed: dict, expert: str) -> list[str]:
    rows = ["| policy | success | collision | timeout | nav time (s) | discomfort freq |", "|---|---|---|---|---|---|"]
    for name, m in closed.items():
        label = f"expert ({expert})" if name == "expert" else name
        rows.append(f"| {label} | " + " | ".join(_fmt(m[k], 2) for k in (
            "success_rate", "collision_rate", "timeout_rate", "nav_time", "discomfort_freq")) + " |")
    return rows + [""]


def results_markdown(report: dict, cfg: PipelineConfig) -> str:
    """``results.md``: the matrices, the ADE/FDE table with the paper's numbers and baselines, closed loop."""
    lines = ["# CrowdNav game pipeline", "",
             f"Seeds {report['seeds']}; expert `{cfg.expert.policy}`; {cfg.demo.episodes} demonstration episodes; "
             f"{report['num_windows']['test']} test windows; lambda = {cfg.game.cost_coeff}; "
             f"epochs MLE {cfg.mle.epochs}, Nom {cfg.nom.epochs}, game {cfg.game.epochs}; "
             f"wall time {report['wall_time_s'] / 60:.1f} min. Values are mean ± 95 % CI over seeds when several.", "",
             "## Open loop: CHOMP cost (plan x forecast)", ""]
    lines += _matrix_md("plan", report["cost"])
    lines += ["## Open loop: collision rate (per frame)", ""] + _matrix_md("plan", report["collision_rate"])
    lines += ["## ADE / FDE (m) on the test windows", "", "| model | ADE | FDE | paper ADE | paper FDE |",
              "|---|---|---|---|---|"]
    for model in report["ade"]:
        paper = PAPER_ERRORS.get(model, (None, None))
        lines.append(f"| {model} | {_fmt(report['ade'][model])} | {_fmt(report['fde'][model])} | "
                     f"{_fmt(paper[0])} | {_fmt(paper[1])} |")
    lines += ["", f"## Closed loop ({cfg.eval.closed_loop_episodes} CrowdNav test cases, replanning every step)", ""]
    lines += _closed_md(report["closed_loop"], cfg.expert.policy)
    stages = {**report["timing_s"]["run"], **report["timing_s"]["seeds"][0]}
    lines += [f"Minutes per stage (collection and expert: this invocation; training: its trainer; "
              f"evaluation: when computed; seed {report['seeds'][0]}): "
              + ", ".join(f"{k} {v / 60:.1f}" for k, v in stages.items()) + ".", ""]
    lines += ["## Paper observations", "", "| check | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in report["observations"].items()] + [""]
    for name, entry in report.get("ablations", {}).items():
        lines += [f"## Ablation: {name}", ""] + _matrix_md("cost", entry["cost"])
        lines += _matrix_md("collision rate", entry["collision_rate"])
        lines += ["| model | ADE | FDE |", "|---|---|---|"]
        lines += [f"| {m} | {_fmt(entry['ade'][m])} | {_fmt(entry['fde'][m])} |" for m in MODELS] + [""]
        lines += _closed_md({k: v for k, v in entry["closed_loop"].items() if k != "expert"}, cfg.expert.policy)
        lines += ["| check | value |", "|---|---|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in entry["observations"].items()] + [""]
    return "\n".join(lines)


def _means(tree: dict, field: str) -> dict:
    return {k: _means(v, field) if "mean" not in v else v[field] for k, v in tree.items()}


# ============================================================================ Main


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, PipelineConfig]:
    parser = argparse.ArgumentParser(prog="python recipes/crowdnav_game.py", description=__doc__.splitlines()[0])
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides of the YAML (values as YAML)")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--quick", action="store_true", help="apply the YAML's quick: overrides (minute-scale run)")
    seeds = parser.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, help="run one seed")
    seeds.add_argument("--seeds", type=int, nargs="+", help="run these seeds and report means with 95 %% CIs")
    parser.add_argument("--out", help="run folder (re-running with the same one resumes)")
    parser.add_argument("--ablation", action="append", choices=sorted(ABLATIONS), default=[],
                        help="also train and report this game variant")
    args = parser.parse_intermixed_args(argv)
    overrides = list(args.overrides)
    if args.seed is not None or args.seeds is not None:
        overrides.append(f"seeds={json.dumps([args.seed] if args.seed is not None else args.seeds)}")
    if args.out is not None:
        overrides.append(f"out={json.dumps(args.out)}")
    try:
        cfg = get_from_yaml(args.config, overrides, quick=args.quick)
    except ValueError as err:
        parser.error(str(err))
    cfg.ablations = sorted(set(cfg.ablations) | set(args.ablation))
    return args, cfg


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    _, cfg = parse_args(argv)
    torch.set_num_threads(cfg.num_threads)
    os.environ["GTFP_COMPILE"] = "1" if cfg.compile else "0"
    env_config = cfg.env_config()
    expert, expert_id = make_expert(cfg, env_config)
    out = check_run_folder(cfg)
    episodes = load_demonstrations(expert, expert_id, DemoConfig(cfg.demo.episodes, cfg.demo.num_envs, cfg.demo.noise,
                                                                 cfg.demo.seed),
                                   env_config, cache_dir=out / "demos", progress=cfg.progress_bar)
    data = make_windows_splits(cfg, episodes)
    empty = [name for name, w in data.items() if w.shape[0] == 0]
    if empty:
        raise RuntimeError(f"no windows in split(s) {empty}: too few successful demonstration episodes "
                           f"({int((episodes['event'] == SUCCESS).sum())} of {episodes.batch_size[0]})")
    run_timing = {"demos": time.perf_counter() - start}
    cases = crowdnav_cases(env_config.scenario, "test", cfg.eval.closed_loop_episodes, config=env_config)
    expert_metrics = expert_closed_loop(cfg, out, expert, expert_id, cases, env_config)
    run_timing["expert_closed_loop"] = time.perf_counter() - start - run_timing["demos"]

    per_seed = [run_seed(cfg, seed, data, cases, env_config, expert_metrics, out, make_plots=(i == 0))
                for i, seed in enumerate(cfg.seeds)]
    plots = [p for p in per_seed[0].pop("plots", [])]
    for r in per_seed[1:]:
        r.pop("plots", None)
    timing = [r.pop("timing_s") for r in per_seed]
    summary = per_seed[0] if len(per_seed) == 1 else summarize(per_seed)
    multi = len(per_seed) > 1
    fig3 = plot_matrix(_means(summary["cost"], "mean") if multi else summary["cost"],
                       _means(summary["collision_rate"], "mean") if multi else summary["collision_rate"],
                       out / "plots" / "fig3_matrix.png",
                       cost_ci=_means(summary["cost"], "ci95") if multi else None,
                       collision_ci=_means(summary["collision_rate"], "ci95") if multi else None,
                       title=f"CrowdNav test windows, seeds {cfg.seeds}")
    report = {"seeds": cfg.seeds, "expert": expert_id,
              "num_windows": {name: int(w.shape[0]) for name, w in data.items()}, **summary,
              "plots": [str(fig3), *plots], "timing_s": {"run": run_timing, "seeds": timing}, "wall_time_s": time.perf_counter() - start}
    save_json_atomic(report, out / "results.json")
    print(save_text_atomic(results_markdown(report, cfg), out / "results.md").read_text())
    return report


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except (ValueError, FileNotFoundError, RuntimeError) as err:
        sys.exit(f"crowdnav_game: {err}")
