"""The paper's ETH-UCY experiment: leave-one-scene-out, a Trajectron++-style unimodal base, the five models.

Usage::

    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy                 # all five scenes
    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy --scene hotel --seed 1
    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy --seeds 0 1 2 3 4 --ablation released
    python recipes/eth_ucy_game.py --data ../shared/data/eth_ucy --scene zara1 --quick --out /tmp/q
    python recipes/eth_ucy_game.py --data ... game.cost_coeff=0.3 mle.epochs=8  # YAML overrides
    python recipes/eth_ucy_game.py --data /shared/eth_ucy --seeds 0 1 2 3 4 --ray auto  # scene x seed Ray tasks

Per seed and held-out scene (``<data>/<scene>/{train,val,test}``: trained on the other four scenes,
selected on their val part, tested on the held-out one), every stage resumable (re-running with
the same ``--out`` continues from the last checkpoint and reuses whatever is finished):

1. **Windows**: every pedestrian fully observed for 8 + 12 steps is the "robot" of one window, the
   other pedestrians its humans (:func:`gtfp.data.eth_ucy.load_eth_ucy`); a human not observed at
   the current step has its future masked out (:func:`gtfp.data.eth_ucy.forecastable`). Training
   minibatches are rotated by a random angle each (Trajectron++'s augmentation) and their
   histories jittered by Gaussian noise of a per-window std in ``[0, windows.jitter]`` m: the biwi
   scenes are raw detections with centimetre jitter, the UCY ones spline-interpolated tracks.
2. **MLE-Forecaster** (Eq. 2, likelihood ``mle.loss``), then the **Nom-Planner** (Eq. 3) on its
   frozen forecasts, then the **Cost-Planner** (Eq. 3 with its cost term: the Safe-Planner's training
   against the frozen MLE forecasts, the control of the game), with ``model.modes`` > 1 the risk-aware
   planners (``risk_baselines``); each planner's epoch by ``selection``.
3. **Game** (Algorithm 1) from copies of the MLE-Forecaster and Nom-Planner (and one game per ``--ablation``).
4. **Test**: the plan x forecast matrix, the paper's observations O1-O3, and ADE / FDE by the
   standard protocol (:mod:`gtfp.eval.protocol`), constant velocity alongside.
5. **Closed loop among replayed pedestrians** (``eval.replay``, beyond the paper): the robot takes
   a recorded test pedestrian's start and goal among everyone else replayed as recorded
   (:mod:`gtfp.eval.replay`); the planners raw and refined, replanning every step, beside the recorded
   pedestrian itself, the straight line, ORCA and constant-velocity forecasts + the refiner.

Outputs in ``--out``: ``results.json`` (``ade[model][scene]`` and ``fde`` with ``average`` = scene
mean, ``cost[scene][plan][forecast]``, ``collision_rate``, ``observations``, ``open_loop``,
``selected_epoch``, ``num_windows`` per scene, ``closed_loop_replay[scene | average][policy]``,
``replay_episodes[scene]`` (how many ran and were excluded), ``closed_loop_replay_paired[scene][pair][form]``
(Safe - Nom, Safe - Cost, Cost - Nom and Safe - each risk-aware planner, collisions paired on the same episodes),
``ablations``, ``timing_s`` per seed,
scene and stage; mean and 95 % CI over seeds when several), ``results.md``, ``plots/<scene>_matrix.png``,
``plots/<scene>_replay_<planner>.gif`` (the first seed's raw planners on one replay episode, the same for
each), ``seed_<n>/<scene>/`` (checkpoints, histories, per-scene results, logger runs) and ``config.yaml``.

Scale-out (the ``ray`` extra): ``--ray [ADDRESS]`` runs every scene x seed :func:`run_scene` as
a Ray task of ``num_threads`` CPUs (:mod:`gtfp.pipeline.sweep`) and gathers the same report; each
task reads ``--data`` itself, so every node needs it at the same path.

Timing: the shipped YAML (MLE 5, Nom 3, Cost and game 2 epochs of 64-window minibatches, 4 humans
per training window, the replay test) took 97 min of stage time for the five scenes of one seed
(17-22 min a scene: the game about half, univ's test and replay 10 min) with one torch thread, two
Ray tasks at a time on 2 cores with other work beside them (2026-12-21, BENCHMARKS.md).
Each window forecasts every one of its humans, so a window epoch is several passes over the
pedestrians; the epoch counts are what that budget affords, not convergence.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import time
from pathlib import Path

import torch
from tqdm.auto import tqdm

from gtfp.command import run_command
from gtfp.config import config_dict
from gtfp.data.eth_ucy import eth_ucy_files
from gtfp.eval.plots import plot_matrix
from gtfp.loggers import run_group
from gtfp.pipeline.cli import config_from_args, game_parser, ray_session, scene_configs
from gtfp.pipeline.config import ETH_UCY_SCENES, EthUcyGameConfig
from gtfp.pipeline.eth_ucy import (REPORTED, SPLITS, batch_hook, combine_scenes, evaluate_scene, load_scene,
                                   replay_gifs, replay_paired, replay_scene, scene_key)
from gtfp.pipeline.factories import make_forecaster, make_planner
from gtfp.pipeline.report import eth_ucy_claims, eth_ucy_markdown, means, seed_summary, write_report
from gtfp.pipeline.run_folder import CASES_KEY, REPLAY_SET, load_results, open_run_folder, save_results
from gtfp.pipeline.stage_pool import StagePool, side_workers
from gtfp.pipeline.sweep import SweepTask, run_sweep
from gtfp.pipeline.training import StageContext, load_trained_game, risk_planners, stage_loggers, trained_games

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")


def run_scene(cfg: EthUcyGameConfig, seed: int, scene: str, out: Path, pool: StagePool | None = None) -> dict:
    """Train (or resume) the five models of one seed with ``scene`` held out and test them; reuse a finished test.
    ``cfg``: the scene's config (:func:`~gtfp.pipeline.cli.scene_configs`); ``pool``: where the stages beside the
    main game run (:func:`~gtfp.pipeline.training.trained_games`)."""
    scene_dir = out / f"seed_{seed}" / scene
    key = scene_key(cfg, scene, seed)
    saved = load_results(scene_dir / "results.json", key)
    if saved is not None:
        print(f"{scene}, seed {seed}: reusing {scene_dir / 'results.json'}")
        return saved
    start = time.perf_counter()
    data = load_scene(cfg.data, scene, cfg.windows, cfg.model)
    timing = {"load": time.perf_counter() - start}
    print(f"{scene}, seed {seed}: {', '.join(f'{k} {v.shape[0]}' for k, v in data.items())} windows", flush=True)
    ctx = StageContext(seed, stage_loggers(cfg.logger, run_group(out), f"{scene}-seed{seed}", config_dict(cfg)),
                       cfg.eval.batch_size, cfg.progress_bar, batch_hook(cfg.windows))
    results: dict = {}
    for game in trained_games(cfg, functools.partial(make_forecaster, cfg.model),
                              functools.partial(make_planner, cfg.model), data, scene_dir, ctx, timing, pool):
        objective, start = game.objective, time.perf_counter()
        entry = evaluate_scene(data["test"], cfg.cost, cfg.eval, game)
        timing[f"eval_{objective}"] = time.perf_counter() - start
        entry["selected_epoch"] = game.selected_epoch
        if objective == cfg.game.objective:
            if cfg.eval.replay.episodes:
                start = time.perf_counter()
                entry.update(replay_scene(cfg.data, scene, cfg.eval, cfg.model, cfg.cost, cfg.windows, game,
                                          progress_bar=cfg.progress_bar))
                timing["replay"] = time.perf_counter() - start
            results.update(entry)
        else:
            results.setdefault("ablations", {})[objective] = entry
    results["num_windows"] = {k: int(v.shape[0]) for k, v in data.items()}
    results["timing_s"] = timing
    save_results(scene_dir / "results.json", key, results)
    return results


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    parser = game_parser("python recipes/eth_ucy_game.py", __doc__.splitlines()[0], DEFAULT_CONFIG)
    parser.add_argument("--data", required=True, help="the ETH-UCY folder with <scene>/{train,val,test}/*.txt")
    parser.add_argument("--scene", choices=[*ETH_UCY_SCENES, "all"], default="all", help="the held-out scene")
    args = parser.parse_intermixed_args(argv)
    extra = [f"data={json.dumps(args.data)}"] + ([f"scenes=[{args.scene}]"] if args.scene != "all" else [])
    cfg = config_from_args(parser, args, EthUcyGameConfig, extra)
    scenes = scene_configs(parser, args, cfg, extra)
    for scene in cfg.scenes:
        for split in SPLITS:
            eth_ucy_files(cfg.data, scene, split)  # a missing folder fails now, not after hours of training
    torch.set_num_threads(cfg.num_threads)
    with open_run_folder(cfg) as out:
        return run(cfg, scenes, parser, args, out, start)


def run(cfg: EthUcyGameConfig, scenes: dict[str, EthUcyGameConfig], parser: argparse.ArgumentParser,
        args: argparse.Namespace, out: Path, start: float) -> dict:
    """Every scene x seed (each under its config of ``scenes``) into the run folder ``out`` (held by :func:`main`),
    then the report."""
    pairs = [(seed, scene) for seed in cfg.seeds for scene in cfg.scenes]
    if args.ray is None:
        with StagePool(side_workers(cfg.stage_workers, cfg.num_threads), cfg.num_threads) as pool:
            done = {(seed, scene): run_scene(scenes[scene], seed, scene, out, pool) for seed, scene in pairs}
    else:  # the same calls, each a Ray task; paths absolute, as the tasks may start anywhere
        task_cfgs = {scene: dataclasses.replace(c, progress_bar=False, data=str(Path(c.data).resolve()))
                     for scene, c in scenes.items()}
        with ray_session(parser, args):
            results = run_sweep(lambda seed, scene: run_scene(task_cfgs[scene], seed, scene, out.resolve()),
                                [SweepTask(f"{scene}, seed {seed}", out / f"seed_{seed}" / scene,
                                           {"seed": seed, "scene": scene}) for seed, scene in pairs],
                                num_cpus=cfg.num_threads)
        done = dict(zip(pairs, results))
    per_seed, timing = [], {}
    for seed in cfg.seeds:
        per_scene = {scene: done[seed, scene] for scene in cfg.scenes}
        timing[f"seed_{seed}"] = {scene: r.pop("timing_s") for scene, r in per_scene.items()}
        per_seed.append(combine_scenes(per_scene))
    summary = seed_summary(per_seed)
    several = len(per_seed) > 1
    plots = [plot_matrix(means(summary["cost"][s]) if several else summary["cost"][s],
                         means(summary["collision_rate"][s]) if several else summary["collision_rate"][s],
                         out / "plots" / f"{s}_matrix.png",
                         cost_ci=means(summary["cost"][s], "ci95") if several else None,
                         collision_ci=means(summary["collision_rate"][s], "ci95") if several else None,
                         title=f"ETH-UCY {s} (held out), test windows, seeds {cfg.seeds}") for s in cfg.scenes]
    if cfg.eval.replay.episodes:  # the first seed's GIFs, drawn from its checkpoints (seconds a scene)
        for scene in tqdm(cfg.scenes, desc="replay GIFs", unit="scene", disable=not cfg.progress_bar):
            game = load_trained_game(out / f"seed_{cfg.seeds[0]}" / scene, cfg.game.objective, cfg=scenes[scene])
            plots += replay_gifs(cfg.data, scene, cfg.eval, cfg.model, cfg.cost, scenes[scene].windows, game,
                                 done[cfg.seeds[0], scene][CASES_KEY][REPLAY_SET], out / "plots")
    paired = replay_paired(per_seed, cfg.scenes)
    report = {"seeds": cfg.seeds, **({"modes": cfg.model.modes} if cfg.model.modes > 1 else {}),
              **({"scene_overrides": cfg.scene_overrides} if cfg.scene_overrides else {}), **summary, **({"closed_loop_replay_paired": paired} if paired else {}),
              "claims": eth_ucy_claims(per_seed, cfg.game.objective, cfg.ablations, cfg.scenes),
              "plots": plots, "timing_s": timing,
              "pipeline_time_s": sum(sum(t.values()) for scenes in timing.values() for t in scenes.values()),
              "wall_time_s": time.perf_counter() - start}
    reported = (*REPORTED, *(str(p) for p in risk_planners(cfg.model.modes, cfg.risk_baselines)))
    markdown = eth_ucy_markdown(report, reported=reported, cost_coeff=cfg.game.cost_coeff,
                                epochs={"mle": cfg.mle.epochs, "nom": cfg.nom.epochs, "game": cfg.game.epochs})
    report = write_report(out, report, markdown, logger=cfg.logger, config=config_dict(cfg))
    print(markdown)
    return report


if __name__ == "__main__":
    run_command("eth_ucy_game", main)
