"""The ETH-UCY stages of the game pipeline: leave-one-scene-out windows, the Trajectron++-style models, the test.

Per held-out scene (``<data>/<scene>/{train,val,test}``: trained on the other four scenes, selected
on their val part, tested on the held-out one) the training stages are
:mod:`gtfp.pipeline.training`'s, with :func:`gtfp.data.augment.augment` as their batch hook; these
are the ones only ETH-UCY has: :func:`load_scene`, the model factories, :func:`evaluate_scene` and
:func:`scene_key`, which names the scene's results after the config and the scene's files.
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import torch
from tensordict import TensorDictBase

from gtfp.data.augment import augment
from gtfp.data.eth_ucy import eth_ucy_files, forecastable, load_eth_ucy
from gtfp.eval.open_loop import evaluate_open_loop
from gtfp.eval.protocol import standard_errors
from gtfp.model_ids import MODELS, PLANNERS
from gtfp.pipeline.config import CostSection, EthUcyEvalSection, EthUcyGameConfig, EthUcyModelSection, WindowsSection
from gtfp.pipeline.run_folder import results_key
from gtfp.pipeline.training import TrainedGame

__all__ = ["REPORTED", "SPLITS", "batch_hook", "combine_scenes", "evaluate_scene", "load_scene", "scene_key"]

SPLITS = ("train", "val", "test")
REPORTED = (*(str(m) for m in MODELS), "constant_velocity")
"""The models of the ADE / FDE table, in its order."""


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
        if 0 < windows.max_windows < found.shape[0]:
            g = torch.Generator().manual_seed(0)
            found = found[torch.randperm(found.shape[0], generator=g)[: windows.max_windows]]
        data[split] = found
    return data


def batch_hook(windows: WindowsSection):
    """The training stages' augmentation: a rotation per window and history jitter (:func:`gtfp.data.augment.augment`)."""
    return functools.partial(augment, rotation=windows.rotation, jitter=windows.jitter)


def evaluate_scene(test: TensorDictBase, cost: CostSection, eval_section: EthUcyEvalSection,
                   game: TrainedGame) -> dict:
    """The open-loop matrix and the standard-protocol ADE / FDE of every model of ``game`` on the held-out scene's
    test windows (the claims are read from them at report time, :func:`gtfp.pipeline.report.eth_ucy_claims`)."""
    result, per_window = evaluate_open_loop(test, mle_forecaster=game.mle, adv_forecaster=game.adv,
                                            nom_planner=game.nom, safe_planner=game.safe, cost_planner=game.cost,
                                            radius_sum=cost.radius_sum, epsilon=cost.epsilon,
                                            batch_size=eval_section.batch_size)
    errors_ade, errors_fde = standard_errors(
        test, {"mle_forecaster": game.mle, "adv_forecaster": game.adv},
        {str(p): per_window.get(("plan", p.short)) for p in PLANNERS}, eval_section.batch_size)
    return {"ade": {m: errors_ade[m] for m in REPORTED}, "fde": {m: errors_fde[m] for m in REPORTED},
            "cost": result.cost, "collision_rate": result.collision_rate, "open_loop": result.to_json()}


def scene_key(cfg: EthUcyGameConfig, scene: str, seed: int) -> str:
    """What one scene's results depend on: the config (minus what changes no number), the seed and the
    names and contents of the scene's files (:func:`~gtfp.pipeline.run_folder.results_key`)."""
    files = {split: {p.name: hashlib.sha1(p.read_bytes()).hexdigest()[:16] for p in eth_ucy_files(cfg.data, scene, split)}
             for split in SPLITS}
    return results_key(cfg, scene=scene, seed=seed, files=files)


def combine_scenes(per_scene: dict[str, dict]) -> dict:
    """One seed's report over the held-out scenes.

    ``ade[model][scene]`` / ``fde[model][scene]`` gain the scene mean as ``average``; the other
    fields become ``field[scene]``; each ablation's entry is combined the same way.
    """
    report: dict = {}
    for metric in ("ade", "fde"):
        table = {model: {scene: r[metric][model] for scene, r in per_scene.items()} for model in REPORTED}
        for row in table.values():
            row["average"] = sum(row.values()) / len(row)
        report[metric] = table
    for field in ("cost", "collision_rate", "open_loop", "selected_epoch", "num_windows"):
        if all(field in r for r in per_scene.values()):
            report[field] = {scene: r[field] for scene, r in per_scene.items()}
    names = next(iter(per_scene.values())).get("ablations", {})
    if names:
        report["ablations"] = {name: combine_scenes({scene: r["ablations"][name] for scene, r in per_scene.items()})
                               for name in names}
    return report
