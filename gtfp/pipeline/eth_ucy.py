"""The ETH-UCY stages of the game pipeline: leave-one-scene-out windows, the Trajectron++-style models, the test.

Per held-out scene (``<data>/<scene>/{train,val,test}``: trained on the other four scenes, selected
on their val part, tested on the held-out one) the training stages are
:mod:`gtfp.pipeline.training`'s, with :func:`gtfp.data.augment.augment` as their batch hook; these
are the ones only ETH-UCY has: :func:`load_scene`, the model factories, :func:`evaluate_scene`,
:func:`replay_scene` (closed loop among the scene's replayed pedestrians), :func:`replay_gifs` and :func:`scene_key`, which
names the scene's results after the config and the scene's files.
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase

from gtfp.data.augment import augment
from gtfp.data.eth_ucy import eth_ucy_files, forecastable, load_eth_ucy
from gtfp.data.replay_tracks import replay_episodes
from gtfp.envs.replay import ReplayConfig
from gtfp.envs.render import recorded_modes, render_episode
from gtfp.eval.attribution import collided, decode_events, encode_events, paired_verdict
from gtfp.eval.open_loop import evaluate_open_loop
from gtfp.eval.protocol import best_of_modes_errors, standard_errors
from gtfp.eval.replay import evaluate_replay, replay_baselines, replay_planners, replay_transform
from gtfp.eval.plots import pick_contrast_case
from gtfp.model_ids import MODELS, PLANNERS, RISK_PLANNERS, ModelId
from gtfp.pipeline.config import CostSection, EthUcyEvalSection, EthUcyGameConfig, EthUcyModelSection, WindowsSection
from gtfp.pipeline.factories import make_refiner
from gtfp.pipeline.run_folder import CASES_KEY, REPLAY_SET, results_key
from gtfp.pipeline.training import TrainedGame

__all__ = ["REPLAY_PAIRS", "REPORTED", "SPLITS", "batch_hook", "combine_scenes", "evaluate_scene", "load_scene",
           "random_windows", "replay_gifs", "replay_paired", "replay_policies", "replay_scene", "scene_key"]

SPLITS = ("train", "val", "test")
REPORTED = (*(str(m) for m in MODELS), "constant_velocity")
"""The models of the ADE / FDE table, in its order."""
_GIF_MARGIN = 2.0
"""Metres of the scene a replay GIF shows around the robot's path and goal."""
REPLAY_PAIRS = {"safe_minus_nom": ("safe_planner", "nom_planner"), "safe_minus_cost": ("safe_planner", "cost_planner"),
                "cost_minus_nom": ("cost_planner", "nom_planner"),
                **{f"safe_minus_{p.short}": ("safe_planner", str(p)) for p in RISK_PLANNERS}}
"""``name: (a, b)``: the replay's paired collision comparisons, rate(a) - rate(b) on the same episodes (those
against a risk-aware planner only in a K-mode run, which has them)."""


def load_scene(root: str | Path, scene: str, windows: WindowsSection, model: EthUcyModelSection,
               ) -> dict[str, TensorDictBase]:
    """Train / val / test windows with ``scene`` held out (``windows.max_windows`` random ones each when set).

    Humans absent at the current step have their futures masked (:func:`~gtfp.data.eth_ucy.forecastable`).
    The random subset, when asked for, is the same for every seed.
    """
    data = {}
    for split in SPLITS:
        neighbors = windows.train_max_neighbors if split == "train" else windows.max_neighbors
        found = forecastable(load_eth_ucy(root, scene, split, history=model.HISTORY, horizon=model.HORIZON,
                                          dt=model.DT, max_neighbors=neighbors))
        if found.shape[0] == 0:
            raise RuntimeError(f"{root}/{scene}/{split} has no window of {model.HISTORY} + {model.HORIZON} steps")
        data[split] = random_windows(found, windows.max_windows)
    return data


def random_windows(windows: TensorDictBase, count: int) -> TensorDictBase:
    """``count`` random windows (``windows.max_windows``: the same for every seed), or all when 0 or more."""
    if 0 < count < windows.shape[0]:
        g = torch.Generator().manual_seed(0)
        return windows[torch.randperm(windows.shape[0], generator=g)[:count]]
    return windows


def batch_hook(windows: WindowsSection):
    """The training stages' augmentation: a rotation per window and history jitter (:func:`gtfp.data.augment.augment`)."""
    return functools.partial(augment, rotation=windows.rotation, jitter=windows.jitter)


def evaluate_scene(test: TensorDictBase, cost: CostSection, eval_section: EthUcyEvalSection,
                   game: TrainedGame) -> dict:
    """The open-loop matrix and the standard-protocol ADE / FDE of every model of ``game`` on the held-out scene's
    test windows (the claims are read from them at report time, :func:`gtfp.pipeline.report.eth_ucy_claims`)."""
    result, per_window = evaluate_open_loop(test, mle_forecaster=game.mle, adv_forecaster=game.adv,
                                            nom_planner=game.nom, safe_planner=game.safe, cost_planner=game.cost,
                                            risk_planners=game.risk_by_short(), radius_sum=cost.radius_sum,
                                            epsilon=cost.epsilon, batch_size=eval_section.batch_size)
    errors_ade, errors_fde = standard_errors(
        test, {"mle_forecaster": game.mle, "adv_forecaster": game.adv},
        {str(p): per_window.get(("plan", p.short)) for p in game.planners()}, eval_section.batch_size)
    reported = (*REPORTED, *game.risk)
    entry = {"ade": {m: errors_ade[m] for m in reported}, "fde": {m: errors_fde[m] for m in reported},
             "cost": result.cost, "collision_rate": result.collision_rate, "open_loop": result.to_json()}
    if game.mle.config.modes > 1:
        entry["min_ade"], entry["min_fde"] = best_of_modes_errors(
            test, {"mle_forecaster": game.mle, "adv_forecaster": game.adv}, eval_section.batch_size)
    return entry


def replay_policies(game: TrainedGame | None, episodes: TensorDictBase, eval_section: EthUcyEvalSection,
                    model: EthUcyModelSection, cost: CostSection, windows: WindowsSection) -> dict:
    """``{name: (policy, ReplayConfig)}``: the baselines (:func:`~gtfp.eval.replay.replay_baselines`) and, with a
    ``game``, its planners raw and refined by ``eval.replay.refine`` (:func:`~gtfp.eval.replay.replay_planners`),
    seeing the ``windows.max_neighbors`` nearest humans as the test windows do."""
    config = ReplayConfig(time_step=model.DT)
    refiner = make_refiner(eval_section.replay.refine, cost)
    policies = replay_baselines(episodes, config, refiner=refiner, max_humans=windows.max_neighbors,
                                horizon=model.HORIZON)
    if game is not None:
        planners = replay_planners(game.pairs(), time_step=model.DT, horizon=model.HORIZON, refiner=refiner,
                                   max_humans=windows.max_neighbors)
        policies.update({name: (policy, config) for name, policy in planners.items()})
    return policies


def replay_scene(root: str | Path, scene: str, eval_section: EthUcyEvalSection, model: EthUcyModelSection,
                 cost: CostSection, windows: WindowsSection, game: TrainedGame, *, progress_bar: bool = False) -> dict:
    """The scene's closed loop among its replayed test pedestrians (:mod:`gtfp.eval.replay`), every policy of
    :func:`replay_policies` on the same ``eval.replay.episodes`` episodes (seed 0; all when fewer are eligible).

    Returns ``closed_loop_replay[policy]`` (:class:`~gtfp.eval.replay.ReplayMetrics`), the per-episode outcomes
    ``closed_loop_cases["replay"][policy]`` and ``replay_episodes``: how many ran, were eligible and each rule
    of :func:`~gtfp.data.replay_tracks.replay_episodes` excluded.
    """
    found = replay_episodes(root, scene, "test", count=eval_section.replay.episodes, seed=0, at_most=True)
    rows, letters = {}, {}
    for name, (policy, config) in replay_policies(game, found.episodes, eval_section, model, cost, windows).items():
        metrics, outcomes = evaluate_replay(policy, found.episodes, config=config,
                                            transform=replay_transform(model.HISTORY),
                                            progress=f"{scene} replay {name}" if progress_bar else None)
        rows[name], letters[name] = metrics.to_json(), encode_events(outcomes["event"])
    counts = {"episodes": int(found.episodes.batch_size[0]), "eligible": found.eligible, "too_fast": found.too_fast,
              "stationary": found.stationary, "in_contact": found.in_contact}
    return {"closed_loop_replay": rows, CASES_KEY: {REPLAY_SET: letters}, "replay_episodes": counts}


def replay_gifs(root: str | Path, scene: str, eval_section: EthUcyEvalSection, model: EthUcyModelSection,
                cost: CostSection, windows: WindowsSection, game: TrainedGame, letters: dict[str, str],
                plots: Path) -> list[Path]:
    """One replay episode of ``scene``, where the Nom-Planner collides and the Safe-Planner arrives when one does
    (:func:`~gtfp.eval.plots.pick_contrast_case` on :func:`replay_scene`'s ``letters``), animated for each raw
    planner with its forecasts and plan: ``plots/<scene>_replay_<planner>.gif``, framed on the robot's path."""
    found = replay_episodes(root, scene, "test", count=eval_section.replay.episodes, seed=0, at_most=True)
    k = pick_contrast_case(decode_events(letters[str(ModelId.NOM_PLANNER)]),
                           decode_events(letters[str(ModelId.SAFE_PLANNER)]))
    episode = found.episodes[k:k + 1]
    policies = replay_policies(game, episode, eval_section, model, cost, windows)
    written = []
    for planner in PLANNERS:
        policy, config = policies[str(planner)]
        _, _, rollout = evaluate_replay(policy, episode, config=config,
                                        transform=replay_transform(model.HISTORY), record=True)
        path = rollout["robot", "position"][0]
        lo = torch.minimum(path.min(0).values, episode["robot", "goal"][0]) - _GIF_MARGIN
        hi = torch.maximum(path.max(0).values, episode["robot", "goal"][0]) + _GIF_MARGIN
        centre, half = (lo + hi) / 2, float((hi - lo).max()) / 2
        written.append(render_episode(
            rollout, plots / f"{scene}_replay_{planner.short}.gif", batch_index=0, time_step=config.time_step,
            trail=model.HISTORY,
            plans={planner.short: rollout["robot", "plan"][0]},
            forecasts={planner.forecaster.short: rollout["humans", "forecast"][0]},
            forecast_modes=recorded_modes(rollout, planner.forecaster.short),
            radius_sum=config.robot_radius + config.human_radius,
            limits=tuple((c - half, c + half) for c in centre.tolist()),
            title=f"{planner}, {scene} replay episode {k}"))
    return written


def replay_paired(per_seed: list[dict], scenes: list[str]) -> dict:
    """``{scene | "all": {pair: {"raw" | "refined": entry}}}``: :func:`~gtfp.eval.attribution.paired_verdict` of
    each :data:`REPLAY_PAIRS` comparison's collisions on the same replay episodes, over the seeds (each a
    :func:`combine_scenes` report holding ``closed_loop_cases``); ``"all"`` (with several scenes) pools every
    scene's episodes, so each counts once, not each scene; a scene or form some seed lacks is left out."""
    per_scene = {scene: [seed.get(CASES_KEY, {}).get(scene, {}).get(REPLAY_SET) for seed in per_seed]
                 for scene in scenes}
    per_scene = {scene: cases for scene, cases in per_scene.items() if all(c is not None for c in cases)}
    if len(scenes) > 1 and len(per_scene) == len(scenes):
        names = set.intersection(*(set(c) for cases in per_scene.values() for c in cases))
        per_scene["all"] = [{name: "".join(per_scene[scene][k][name] for scene in scenes) for name in names}
                            for k in range(len(per_seed))]
    block: dict = {}
    for scene, cases in per_scene.items():
        for pair, (a, b) in REPLAY_PAIRS.items():
            for form, suffix in (("raw", ""), ("refined", "_refined")):
                names = (a + suffix, b + suffix)
                if all(n in c for c in cases for n in names):
                    flags = [np.stack([collided(c[n]) for c in cases]) for n in names]
                    block.setdefault(scene, {}).setdefault(pair, {})[form] = paired_verdict(*flags)
    return block


def scene_key(cfg: EthUcyGameConfig, scene: str, seed: int) -> str:
    """What one scene's results depend on: the config (minus what changes no number), the seed and the
    names and contents of the scene's files (:func:`~gtfp.pipeline.run_folder.results_key`)."""
    files = {split: {p.name: hashlib.sha1(p.read_bytes()).hexdigest()[:16] for p in eth_ucy_files(cfg.data, scene, split)}
             for split in SPLITS}
    return results_key(cfg, scene=scene, seed=seed, files=files)


def combine_scenes(per_scene: dict[str, dict]) -> dict:
    """One seed's report over the held-out scenes.

    ``ade[model][scene]`` / ``fde[model][scene]`` (and a K-mode run's ``min_ade`` / ``min_fde`` of its
    forecasters, best of K) gain the scene mean as ``average``; the other
    fields become ``field[scene]``, ``closed_loop_replay[scene][policy]`` with the scene mean of each metric as
    ``average`` (None where a scene's is, ``episodes`` their sum); each ablation's entry is combined the same way.
    """
    report: dict = {}
    first = next(iter(per_scene.values()))
    for metric in ("ade", "fde", *(("min_ade", "min_fde") if "min_ade" in first else ())):
        table = {model: {scene: r[metric][model] for scene, r in per_scene.items()} for model in first[metric]}
        for row in table.values():
            row["average"] = sum(row.values()) / len(row)
        report[metric] = table
    for field in ("cost", "collision_rate", "open_loop", "selected_epoch", "num_windows", "closed_loop_replay",
                  "replay_episodes", CASES_KEY):
        if all(field in r for r in per_scene.values()):
            report[field] = {scene: r[field] for scene, r in per_scene.items()}
    if "closed_loop_replay" in report:
        rows = list(report["closed_loop_replay"].values())
        report["closed_loop_replay"]["average"] = {policy: {
            metric: (sum(r[policy][metric] for r in rows) if metric == "episodes"
                     else None if any(r[policy][metric] is None for r in rows)
                     else sum(r[policy][metric] for r in rows) / len(rows)) for metric in row}
            for policy, row in rows[0].items()}
    names = next(iter(per_scene.values())).get("ablations", {})
    if names:
        report["ablations"] = {name: combine_scenes({scene: r["ablations"][name] for scene, r in per_scene.items()})
                               for name in names}
    return report
