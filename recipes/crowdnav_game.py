"""The paper's CrowdNav pipeline end to end: expert demonstrations, the five models, open- and closed-loop evaluation.

Usage::

    python recipes/crowdnav_game.py                          # paper scale, seed 0, into runs/crowdnav_game
    python recipes/crowdnav_game.py --quick --out /tmp/quick # minute-scale smoke run
    python recipes/crowdnav_game.py --seeds 0 1 2 3 4        # means and 95 % CIs over seeds
    python recipes/crowdnav_game.py --ablation released game.cost_coeff=0.2
    python recipes/crowdnav_game.py --seeds 0 1 2 3 4 --ray          # each seed a Ray task, local cluster
    python recipes/crowdnav_game.py --seeds 0 1 2 3 4 --ray auto     # ... on the running cluster of this node

Stages, per seed (every one resumable: re-running with the same ``--out`` continues interrupted
training from its last checkpoint and reuses whatever is finished):

1. **Demonstrations**: ``demo.episodes`` episodes of the expert (the committed SARL by default)
   with execution noise, cached under ``<out>/demos``; split by episode into train / val / test
   and cut into 8 + 8-step windows. The same episodes for every seed, or with ``demo.per_seed`` each
   seed's own, so that the intervals over seeds cover the data too.
2. **MLE-Forecaster** (Eq. 2), then the **Nom-Planner** (Eq. 3) on its frozen forecasts, then the
   **Cost-Planner** (Eq. 3 with its cost term: the Safe-Planner's training with the frozen MLE
   forecasts in place of an adversary's), the game's control; with ``model.modes`` > 1, also the
   risk-aware planners (``risk_baselines``: the Cost-Planner's stage under the expected cost, CVaR or the
   worst of the MLE modes), the baselines a game over K modes must beat.
3. **Game** (Algorithm 1, lambda = ``game.cost_coeff``) from the MLE-Forecaster and Nom-Planner:
   Adv-Forecaster and Safe-Planner, among the epochs whose Adv-Forecaster ADE stays within
   ``game.constraint_tolerance`` of the MLE one. Every planner's epoch is picked by the one val rule
   ``selection``. With ``--ablation released`` a second game uses the released code's forecaster sign; its
   Safe-Planner is tested on every case set too, beside the same Nom- and Cost-Planner outcomes.
4. **Evaluation** on the test windows (the plan x forecast matrix, ADE / FDE with baselines) and in
   closed loop, where the Nom-, Cost- and Safe-Planner drive the robot on CrowdNav's fixed test cases and
   on the stress suite's (``eval.stress_episodes`` each), replanning every step, next to the expert;
   with ``eval.refine.steps``, also as ``<planner>_refined``, refining each plan against its forecasts.

Outputs in ``--out``: ``results.json`` (``cost[plan][forecast]``, ``collision_rate[plan][forecast]``,
``ade[model]``, ``fde[model]``, ``closed_loop[policy]``, ``closed_loop_stress[scenario][policy]``,
``claims[objective][claim]`` with the paired ``adversary_gain`` / ``cost_gain`` (and ``game_vs_risk_*``), ``ablations``; with
several seeds every number is ``{mean, ci95, std, n, values}``; paths relative to ``--out``),
``results.md``, ``plots/`` (Fig. 3), ``seed_<n>/`` (checkpoints, histories, per-seed results,
logger runs and, for the first seed of an invocation, ``plots/`` with Fig. 4-6 and a GIF per
planner) and ``config.yaml``. Seeds may run one after the other as separate commands into one ``--out``
(one process holds it at a time; ``--ray`` runs several at once); ``--seeds ...`` then only gathers them. The stages are library
functions of :mod:`gtfp.pipeline`; this script wires config -> factories -> stages -> report.

Scale-out (the ``ray`` extra): ``--ray [ADDRESS]`` runs each seed's :func:`run_seed` as a Ray task
of ``num_threads`` CPUs (:mod:`gtfp.pipeline.sweep`), the demonstration windows shared through
Ray's object store, and gathers the same report; with ``demo.per_seed`` the seeds' demonstrations are collected
side by side first, one Ray task each. ``--demo-workers N`` collects each set of demonstrations through a
``RayCollector`` of N workers instead, into the same episodes.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import os
import time
from pathlib import Path
from typing import Callable

import torch

from gtfp.command import run_command
from gtfp.config import config_dict
from gtfp.eval.plots import plot_matrix
from gtfp.loggers import run_group
from gtfp.pipeline.cli import config_from_args, game_parser, ray_session, require_ray_for
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.crowdnav import case_counts, case_sets, seed_demonstrations, start_expert_closed_loop
from gtfp.pipeline.factories import make_expert, make_forecaster, make_planner
from gtfp.pipeline.crowdnav_seed import SeedResult, game_figures, online_rounds, online_rounds_figure, test_game
from gtfp.pipeline.report import crowdnav_claims, crowdnav_markdown, means, seed_summary, write_report
from gtfp.pipeline.run_folder import load_results, open_run_folder, results_key
from gtfp.pipeline.stage_pool import StagePool, side_workers
from gtfp.pipeline.sweep import SweepTask, run_sweep
from gtfp.pipeline.training import StageContext, stage_loggers, trained_games

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")


def run_seed(cfg: CrowdNavGameConfig, seed: int, data: dict, sets: dict, expert_metrics: Callable[[], dict],
             out: Path, make_plots: bool, pool: StagePool | None = None) -> dict:
    """Train (or resume) the five models of one seed and test them; reuse a finished test.

    ``expert_metrics()``: the expert's closed loop, asked for when first needed (it may still be running in
    ``pool``, where the side stages run). Plot paths are relative to the run folder ``out`` (which may have
    moved since)."""
    seed_dir = out / f"seed_{seed}"

    def key() -> str:  # the expert's metrics are part of it
        return results_key(cfg, seed=seed, expert=expert_metrics())

    saved = load_results(seed_dir / "results.json", key, episodes=case_counts(sets, cfg.online),
                         windows=int(data["test"].shape[0]))
    if saved is not None:
        print(f"seed {seed}: reusing {seed_dir / 'results.json'}")
        return saved
    ctx = StageContext(seed, stage_loggers(cfg.logger, run_group(out), f"seed{seed}", config_dict(cfg)),
                       cfg.eval.batch_size, cfg.progress_bar)
    result, main_test = SeedResult(main=cfg.game.objective), None
    for game in trained_games(cfg, functools.partial(make_forecaster, cfg.model),
                              functools.partial(make_planner, cfg.model), data, seed_dir, ctx, result.timing, pool):
        main = game.objective == cfg.game.objective  # the main game comes first; an ablation shares its test
        tested = test_game(game, data["test"], sets, expert_metrics(), cfg, timing=result.timing, pool=pool,
                           shared=None if main else main_test)
        result.entries[game.objective] = tested.entry
        if main:
            offline, main_test = game, tested
            if make_plots:
                result.plots += game_figures(tested, data["test"], sets, cfg, seed_dir / "plots", pool)
    if cfg.online.rounds:  # the game on-policy, and its control: the Nom-Planner with the same aggregation
        result.online = online_rounds(offline, cfg, data, sets, seed_dir, ctx, result.timing, pool)
        if make_plots:
            result.plots.append(online_rounds_figure(result.online, seed_dir / "plots" / "online_rounds.png", seed))
    return result.save(seed_dir / "results.json", key(), out)


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    parser = game_parser("python recipes/crowdnav_game.py", __doc__.splitlines()[0], DEFAULT_CONFIG)
    parser.add_argument("--demo-workers", type=int, default=0, metavar="N",
                        help="collect the demonstrations through a RayCollector of N workers, into the same "
                             "episodes (default 0: in this process; needs the ray extra)")
    args = parser.parse_intermixed_args(argv)
    cfg = config_from_args(parser, args, CrowdNavGameConfig)
    if args.demo_workers < 0:
        parser.error(f"--demo-workers must be >= 0, got {args.demo_workers}")
    if args.demo_workers:
        require_ray_for(parser, "--demo-workers")
    torch.set_num_threads(cfg.num_threads)
    os.environ["GTFP_COMPILE"] = "1" if cfg.compile else "0"
    with open_run_folder(cfg) as out:
        return run(cfg, parser, args, out, start)


def run(cfg: CrowdNavGameConfig, parser: argparse.ArgumentParser, args: argparse.Namespace, out: Path,
        start: float) -> dict:
    """Every stage of every seed into the run folder ``out`` (held by :func:`main`), then the report."""
    workers = 0 if args.ray is not None else side_workers(cfg.stage_workers, cfg.num_threads)  # a task's CPUs are its own
    with ray_session(parser, args, needed=args.demo_workers > 0), StagePool(workers, cfg.num_threads) as pool:
        expert, expert_id = make_expert(cfg.expert, cfg.env, threads=cfg.expert_thread_count())
        data = seed_demonstrations(cfg, expert, expert_id, out / "demos", workers=args.demo_workers,
                                   tasks=args.ray is not None)
        run_timing = {"demos": time.perf_counter() - start}
        sets = case_sets(cfg.env, cfg.eval.closed_loop_episodes, cfg.eval.stress_episodes)
        expert_run = start_expert_closed_loop(pool, out / "expert_closed_loop.json", cfg, expert, expert_id, sets)

        def expert_metrics() -> dict:  # waits for a side process's
            metrics, run_timing["expert_closed_loop"] = expert_run()
            return metrics

        if args.ray is None:
            per_seed = [run_seed(cfg, seed, data[seed], sets, expert_metrics, out, make_plots=(i == 0), pool=pool)
                        for i, seed in enumerate(cfg.seeds)]
            expert_metrics()
        else:  # the same calls, each a Ray task; what they share goes into the object store once, with the function
            task_cfg = dataclasses.replace(cfg, progress_bar=False, eval_threads=cfg.num_threads)  # a task's own CPUs
            task_out, metrics = out.resolve(), expert_metrics()
            per_seed = run_sweep(
                lambda seed, make_plots: run_seed(task_cfg, seed, data[seed], sets, lambda: metrics, task_out,
                                                  make_plots),
                [SweepTask(f"seed {seed}", out / f"seed_{seed}", {"seed": seed, "make_plots": i == 0})
                 for i, seed in enumerate(cfg.seeds)], num_cpus=cfg.num_threads)
    plots = [out / p for p in per_seed[0].pop("plots", [])]
    timing = [r.pop("timing_s") for r in per_seed]
    summary = seed_summary([{k: v for k, v in r.items() if k != "plots"} for r in per_seed])
    several = len(per_seed) > 1
    fig3 = plot_matrix(means(summary["cost"]) if several else summary["cost"],
                       means(summary["collision_rate"]) if several else summary["collision_rate"],
                       out / "plots" / "fig3_matrix.png", cost_ci=means(summary["cost"], "ci95") if several else None,
                       collision_ci=means(summary["collision_rate"], "ci95") if several else None,
                       title=f"CrowdNav test windows, seeds {cfg.seeds}")
    windows = {seed: {k: int(w.shape[0]) for k, w in data[seed].items()} for seed in cfg.seeds}
    report = {"seeds": cfg.seeds, "expert": expert_id, "num_windows": windows[cfg.seeds[0]],
              **({"num_windows_per_seed": windows} if cfg.demo.per_seed else {}),
              **summary, "claims": crowdnav_claims(per_seed, cfg.game.objective, cfg.ablations),
              "closed_loop_stress_episodes": cfg.eval.stress_episodes,
              "plots": [fig3, *plots], "timing_s": {"run": run_timing, "seeds": timing},
              "wall_time_s": time.perf_counter() - start}
    markdown = crowdnav_markdown(report, expert=cfg.expert.policy, episodes=cfg.demo.episodes,
                                 cost_coeff=cfg.game.cost_coeff, closed_loop_episodes=cfg.eval.closed_loop_episodes,
                                 epochs={"mle": cfg.mle.epochs, "nom": cfg.nom.epochs, "game": cfg.game.epochs})
    report = write_report(out, report, markdown, logger=cfg.logger, config=config_dict(cfg))
    print(markdown)
    return report


if __name__ == "__main__":
    run_command("crowdnav_game", main)
