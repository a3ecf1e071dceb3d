"""One CrowdNav seed's test, stage by stage, and the result tree it adds up to (``seed_<n>/results.json``).

The recipe's seed loop is: every trained game (:func:`~gtfp.pipeline.training.trained_games`) is
tested (:func:`test_game`), the main one drawn (:func:`game_figures`), then played on-policy with its
control (:func:`online_rounds`); :class:`SeedResult` gathers the entries into the tree
:func:`~gtfp.pipeline.run_folder.check_results` checks and :mod:`gtfp.pipeline.report` summarises.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Mapping

from tensordict import TensorDictBase

from gtfp.envs import CrowdNavConfig
from gtfp.eval.attribution import encode_events
from gtfp.eval.open_loop import OpenLoopResult
from gtfp.eval.plots import plot_rounds
from gtfp.model_ids import PLANNERS, ModelId
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.crowdnav import (closed_loop_gifs, closed_loop_sets, evaluate_game, panel_figures,
                                    planning_policies)
from gtfp.pipeline.factories import make_expert, make_refiner
from gtfp.pipeline.online import train_online
from gtfp.pipeline.run_folder import CASES_KEY, relative_to, save_results
from gtfp.pipeline.stage_pool import StagePool
from gtfp.pipeline.training import StageContext, TrainedGame

__all__ = ["GameTest", "SeedResult", "game_figures", "online_rounds", "online_rounds_figure", "test_game"]

CaseSets = Mapping[str, tuple[CrowdNavConfig, TensorDictBase]]


@dataclasses.dataclass
class GameTest:
    """One game's test: its ``results.json`` entry and what its figures are drawn from.

    Attributes:
        entry: the open-loop result, ``selected_epoch``, ``closed_loop`` (the expert beside the planners),
            ``closed_loop_stress`` (with stress sets), and ``closed_loop_cases`` (each planner's outcome on each
            case of each set tested, :func:`~gtfp.eval.attribution.encode_events`: what the paired claims read).
        result, per_window: :func:`~gtfp.eval.open_loop.evaluate_open_loop`'s.
        closed, events: each case set's closed-loop metrics and events, ``[set][planner]``.
        policies: the closed-loop policies driven here (the GIFs).
    """

    entry: dict[str, Any]
    result: OpenLoopResult
    per_window: TensorDictBase
    closed: dict
    events: dict
    policies: dict


def test_game(game: TrainedGame, windows: TensorDictBase, sets: CaseSets, expert_metrics: Mapping[str, dict],
              cfg: CrowdNavGameConfig, *, timing: dict[str, float], pool: StagePool | None = None,
              shared: GameTest | None = None) -> GameTest:
    """``game`` on the test windows and in closed loop on every case set, next to the expert; its seconds go into
    ``timing[eval_<objective>]``. An ablation's game (``shared``: the main game's test) drives only its own
    planner, the Safe-Planner: its Nom- and Cost-Planner (and risk-aware planners) are the main game's, so their
    outcomes are ``shared``'s, case for case, and the paired claims of both signs read the same cases.
    ``pool``: a side process to share the work with (:func:`~gtfp.pipeline.crowdnav.evaluate_game`)."""
    start = time.perf_counter()
    result, per_window, closed, events, policies = evaluate_game(
        windows, sets, cfg.model, cfg.cost, cfg.eval, game, progress_bar=cfg.progress_bar,
        threads=cfg.eval_thread_count(), pool=pool, planners=None if shared is None else [str(ModelId.SAFE_PLANNER)])
    if shared is not None:  # in the main test's order, its Safe-Planner's outcomes replaced by this game's
        closed = {name: {k: closed[name].get(k, v) for k, v in shared.closed[name].items()} for name in sets}
        events = {name: {k: events[name].get(k, v) for k, v in shared.events[name].items()} for name in sets}
    timing[f"eval_{game.objective}"] = time.perf_counter() - start
    entry = {**result.to_json(), "selected_epoch": game.selected_epoch,
             **({"risk_baselines": game.risk_record} if game.risk_record else {}),
             "closed_loop": {"expert": expert_metrics["standard"], **closed["standard"]},
             CASES_KEY: {name: {policy: encode_events(e) for policy, e in by_policy.items()}
                         for name, by_policy in events.items()}}
    if len(sets) > 1:
        entry["closed_loop_stress"] = {name: {"expert": expert_metrics[name], **closed[name]}
                                       for name in sets if name != "standard"}
    return GameTest(entry, result, per_window, closed, events, policies)


def game_figures(test: GameTest, windows: TensorDictBase, sets: CaseSets, cfg: CrowdNavGameConfig,
                 plots: Path, pool: StagePool | None = None) -> list[Path]:
    """The paper's Fig. 4-6 of a tested game and, with ``eval.gif``, one animated case per set and planner (with a
    ``pool``, drawn beside the figures)."""
    gifs = (closed_loop_gifs(test.policies, test.events, sets, cfg.model, plots, progress_bar=cfg.progress_bar,
                             pool=pool) if cfg.eval.gif else list)
    written = panel_figures(windows, test.per_window, test.result, cfg.eval.panels, cfg.cost, plots)
    return written + gifs()


def _online_stage(planner: ModelId, game: TrainedGame, cfg: CrowdNavGameConfig, data: dict[str, TensorDictBase],
                  run_dir: Path, ctx: StageContext) -> tuple[Any, Any, dict]:
    """One planner's on-policy rounds (:func:`~gtfp.pipeline.online.train_online`), the expert that labels them
    built here: a stage of its own, which a side process can run."""
    expert, _ = make_expert(cfg.expert, cfg.env)
    section = cfg.game if planner.section == "game" else cfg.nom
    return train_online(planner, game, cfg.online, section, cfg.cost, data, run_dir, ctx, expert=expert, env=cfg.env,
                        history=cfg.model.history, horizon=cfg.model.horizon)


def online_rounds(game: TrainedGame, cfg: CrowdNavGameConfig, data: dict[str, TensorDictBase], sets: CaseSets,
                  seed_dir: Path, ctx: StageContext, timing: dict[str, float],
                  pool: StagePool | None = None) -> dict[str, dict]:
    """The offline ``game`` played on-policy (``online.rounds`` rounds) and its controls, the Nom- and Cost-Planner
    and the risk-aware planners (K > 1 modes), with the same aggregation: ``{planner: {selected_round, val_rounds, closed_loop[, closed_loop_refined]}}``, each
    planner at its selected round on every case set; each one's round seconds in ``timing[online_<planner>]``.
    Each planner's rounds are a stage of their own, shared with ``pool``'s side processes when it has them."""
    pool = StagePool(0, threads=1) if pool is None else pool
    side = dataclasses.replace(ctx, progress_bar=False) if pool.workers else ctx
    planners = (*reversed(PLANNERS), *game.planners()[len(PLANNERS):])  # the game, then its controls
    stages = [pool.submit(_online_stage, planner, game, cfg, data, seed_dir / f"online_{planner}", side)
              for planner in planners]
    pairs, records = {}, {}
    for planner, (forecaster, trained, record) in zip(planners, pool.take_all(stages)):
        pairs[str(planner)], records[str(planner)] = (forecaster, trained), record
        timing[f"online_{planner}"] = sum(r["time_s"] for r in record["rounds"])
    policies = planning_policies(pairs, cfg.env, make_refiner(cfg.eval.refine, cfg.cost))
    runs = closed_loop_sets(policies, sets, cfg.model.history, "online closed loop" if cfg.progress_bar else None)
    block = {}
    for planner, record in records.items():
        block[planner] = {
            "selected_round": record["selected_round"],
            "val_rounds": {str(r["round"]): r["val"] for r in record["rounds"]},
            **{"closed_loop" + suffix: {s: per_set[planner + suffix][0] for s, per_set in runs.items()}
               for suffix in ("", "_refined") if planner + suffix in policies}}
    return block


@dataclasses.dataclass
class SeedResult:
    """One seed's ``results.json`` as its stages fill it.

    Attributes:
        main: the objective of the main game (``cfg.game.objective``); the others are ablations.
        entries: ``{objective: entry}`` of :func:`test_game`.
        online: :func:`online_rounds`' block, when the run plays on-policy.
        plots: the figures written (stored relative to the run folder).
        timing: seconds per stage (the timing rule of :mod:`gtfp.pipeline.training`).
    """

    main: str
    entries: dict[str, dict] = dataclasses.field(default_factory=dict)
    online: dict | None = None
    plots: list[Path] = dataclasses.field(default_factory=list)
    timing: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_json(self, out: str | Path) -> dict[str, Any]:
        """The tree: the main game's entry, ``ablations``, ``online``, ``plots`` (relative to ``out``), ``timing_s``."""
        results = dict(self.entries[self.main])
        ablations = {objective: e for objective, e in self.entries.items() if objective != self.main}
        if ablations:
            results["ablations"] = ablations
        if self.online is not None:
            results["online"] = self.online
        if self.plots:
            results["plots"] = relative_to(out, self.plots)
        results["timing_s"] = self.timing
        return results

    def save(self, path: str | Path, key: str, out: str | Path) -> dict[str, Any]:
        """Write the tree at ``path`` under ``key`` (:func:`~gtfp.pipeline.run_folder.save_results`); return it."""
        results = self.to_json(out)
        save_results(path, key, results)
        return results


def online_rounds_figure(online: Mapping[str, dict], path: Path, seed: int) -> Path:
    """Each on-policy round's val collision and success rates, the selected rounds marked."""
    return plot_rounds({k: v["val_rounds"] for k, v in online.items()}, path,
                       selected={k: v["selected_round"] for k, v in online.items()},
                       title=f"On-policy rounds, seed {seed}: CrowdNav val cases")
