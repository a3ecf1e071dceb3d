"""Nested leave-one-scene-out: ETH-UCY's forecaster settings chosen on the training scenes only.

The shipped settings of the MLE-Forecaster (its loss, the history jitter, the minimum steps) were chosen
on the held-out scenes' test numbers, which makes the margin over constant velocity optimistic. Here the
held-out scene ``T`` gets its settings without a look at ``T``: for each other scene ``V``, a forecaster
trained on the training files of the scenes other than ``T`` and ``V`` (its epoch selected on their val
files, as the pipeline selects) forecasts ``V``'s windows of ``T``'s training and val folders. Candidate
``c`` scores the mean of ``V``'s ADE over the four ``V`` (the benchmark's measure is the scene mean), and
``T`` gets the candidate of the lowest (:func:`choose`).

The inner training files of ``(T, V)`` are those of ``(V, T)``, so one run serves both folds
(:func:`inner_pairs`): it lives in ``<out>/<candidate>/seed_<n>/without_<a>_<b>``, and the stage's
provenance (its windows' digest, :mod:`gtfp.pipeline.training`) refuses it if the two folders' files
differed. The inner runs train on three of the outer fold's four scenes, a known bias of nested
selection: it chooses for a slightly smaller training set.
"""
from __future__ import annotations

import functools
import itertools
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from gtfp.data.eth_ucy import forecastable, load_eth_ucy
from gtfp.eval.protocol import standard_errors
from gtfp.eval.stats import mean_ci
from gtfp.pipeline.config import ETH_UCY_SCENES, EthUcyGameConfig
from gtfp.pipeline.eth_ucy import batch_hook, random_windows
from gtfp.pipeline.factories import make_forecaster
from gtfp.pipeline.run_folder import load_results, results_key, save_results
from gtfp.pipeline.training import StageContext, train_mle_forecaster

__all__ = ["SOURCE_SCENES", "choose", "file_scene", "grid_candidates", "inner_pairs", "inner_windows", "run_pair",
           "selection_markdown"]

SOURCE_SCENES = {"biwi_eth": "eth", "biwi_hotel": "hotel", "crowds_zara01": "zara1", "crowds_zara02": "zara2",
                 "students001": "univ", "students003": "univ"}
"""The recording a standard-split file comes from -> its benchmark scene. The other training files
(``crowds_zara03``, ``uni_examples``) belong to no held-out scene and are always trained on."""


def file_scene(path: str | Path) -> str | None:
    """The benchmark scene of an ETH-UCY file (``biwi_hotel_train.txt`` -> ``hotel``), or None for an extra one.

    >>> file_scene("eth/train/students001_train.txt"), file_scene("crowds_zara03_val.txt")
    ('univ', None)
    """
    stem = Path(path).stem
    for suffix in ("_train", "_val"):
        stem = stem.removesuffix(suffix)
    return SOURCE_SCENES.get(stem)


def grid_candidates(grid: Sequence[str]) -> list[tuple[str, ...]]:
    """The overrides of every candidate of a grid of ``section.field=v1,v2,...`` entries, first values first.

    >>> grid_candidates(["mle.loss=ade,mse", "windows.jitter=0.02"])
    [('mle.loss=ade', 'windows.jitter=0.02'), ('mle.loss=mse', 'windows.jitter=0.02')]
    """
    axes = []
    for entry in grid:
        key, sep, values = entry.partition("=")
        options = [v.strip() for v in values.split(",")]
        if not sep or not key or not all(options) or len(set(options)) != len(options):
            raise ValueError(f"--grid {entry!r}: expected section.field=v1,v2,... with distinct values")
        axes.append([f"{key}={v}" for v in options])
    if len({a[0].partition("=")[0] for a in axes}) != len(axes):
        raise ValueError(f"--grid {list(grid)}: a field appears twice")
    return list(itertools.product(*axes))


def inner_pairs(held_out: Sequence[str]) -> dict[tuple[str, str], list[tuple[str, str]]]:
    """``{(a, b): [(T, V), ...]}``: each inner training set (every scene but ``a`` and ``b``) and the folds it
    serves, ``T`` a held-out scene asked for and ``V`` the inner val scene.

    >>> inner_pairs(["eth"])[("eth", "hotel")]
    [('eth', 'hotel')]
    >>> len(inner_pairs(list(ETH_UCY_SCENES))), inner_pairs(list(ETH_UCY_SCENES))[("eth", "hotel")]
    (10, [('eth', 'hotel'), ('hotel', 'eth')])
    """
    pairs: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for t in held_out:
        for v in ETH_UCY_SCENES:
            if v != t:
                pairs.setdefault(tuple(sorted((t, v))), []).append((t, v))
    return pairs


def inner_windows(root: str | Path, held_out: str, inner: str, cfg: EthUcyGameConfig) -> dict[str, TensorDictBase]:
    """One fold's windows, none of ``held_out``: ``train`` / ``val`` from ``held_out``'s training / val folder
    without ``inner``'s files, and ``test``: ``inner``'s windows of both folders (with ``max_neighbors``
    humans, as a test scene's; ``windows.max_windows`` random ones of each when set)."""
    model, windows = cfg.model, cfg.windows
    load = functools.partial(load_eth_ucy, root, held_out, history=model.HISTORY, horizon=model.HORIZON, dt=model.DT)
    data = {split: load(split, max_neighbors=windows.train_max_neighbors if split == "train" else windows.max_neighbors,
                        keep=lambda f: file_scene(f) != inner) for split in ("train", "val")}
    test = [load(split, max_neighbors=windows.max_neighbors, keep=lambda f: file_scene(f) == inner)
            for split in ("train", "val")]
    data["test"] = torch.cat(test) if test[0].shape[0] and test[1].shape[0] else max(test, key=lambda t: t.shape[0])
    for split, found in data.items():
        if found.shape[0] == 0:
            raise RuntimeError(f"{root}/{held_out} without {inner}: no {split} window of "
                               f"{model.HISTORY} + {model.HORIZON} steps")
    return {split: random_windows(forecastable(found), windows.max_windows) for split, found in data.items()}


def run_pair(cfg: EthUcyGameConfig, seed: int, pair: tuple[str, str], folds: Sequence[tuple[str, str]],
             folder: Path) -> dict[str, dict[str, float]]:
    """Train (or resume, or reuse) the MLE-Forecaster of ``cfg`` on every scene but the two of ``pair`` and
    score it on each fold ``(T, V)`` it serves: ``{"T/V": {ade, fde, cv_ade, cv_fde, windows, selected_epoch}}``
    (``cv_``: constant velocity on the same windows). Each fold's score is saved beside the run, keyed by
    the config and the fold."""
    folder = Path(folder) / f"without_{pair[0]}_{pair[1]}"
    ctx = StageContext(seed, lambda stage, run_dir: None, cfg.eval.batch_size, cfg.progress_bar,
                       batch_hook(cfg.windows))
    scores: dict[str, dict[str, float]] = {}
    for held_out, inner in folds:
        path = folder / f"score_{held_out}_{inner}.json"
        key = results_key(cfg, seed=seed, held_out=held_out, inner=inner)
        saved = load_results(path, key)
        if saved is not None:
            scores[f"{held_out}/{inner}"] = saved
            continue
        data = inner_windows(cfg.data, held_out, inner, cfg)
        # the first fold trains it; the other reuses it only if its windows have the same digests (else it refuses)
        forecaster, epoch = train_mle_forecaster(functools.partial(make_forecaster, cfg.model), cfg.mle, data,
                                                 folder / "mle_forecaster", ctx, retrain=cfg.retrain)
        forecaster.eval()
        with torch.no_grad():
            ade, fde = standard_errors(data["test"], {"mle": forecaster}, {}, cfg.eval.batch_size)
        scores[f"{held_out}/{inner}"] = score = {
            "ade": ade["mle"], "fde": fde["mle"], "cv_ade": ade["constant_velocity"],
            "cv_fde": fde["constant_velocity"], "windows": int(data["test"].shape[0]), "selected_epoch": int(epoch)}
        save_results(path, key, score)
    return scores


def choose(scores: Mapping[str, Mapping[int, Mapping[str, Mapping[str, float]]]], held_out: Sequence[str],
           ) -> dict[str, Any]:
    """Per held-out scene, each candidate's inner ADE / FDE (the mean over its four inner scenes; over seeds, mean
    and 95 % half-width), constant velocity's, and the candidate of the lowest mean ADE (the first on a tie).

    ``scores``: ``{candidate: {seed: {"T/V": score}}}`` (:func:`run_pair`).

    >>> s = lambda a: {"ade": a, "fde": 2 * a, "cv_ade": 0.5, "cv_fde": 1.0}
    >>> folds = lambda a, b: {f"eth/{v}": s(a if v == "hotel" else b) for v in ("hotel", "univ", "zara1", "zara2")}
    >>> out = choose({"x": {0: folds(0.3, 0.4)}, "y": {0: folds(0.2, 0.45)}}, ["eth"])
    >>> out["eth"]["chosen"], round(out["eth"]["candidates"]["x"]["ade"], 4), out["eth"]["candidates"]["y"]["inner"]
    ('x', 0.375, {'hotel': 0.2, 'univ': 0.45, 'zara1': 0.45, 'zara2': 0.45})
    """
    out: dict[str, Any] = {}
    for t in held_out:
        inner = [v for v in ETH_UCY_SCENES if v != t]
        rows, cv = {}, None
        for name, per_seed in scores.items():
            ade = [np.mean([per_seed[s][f"{t}/{v}"]["ade"] for v in inner]) for s in per_seed]
            fde = [np.mean([per_seed[s][f"{t}/{v}"]["fde"] for v in inner]) for s in per_seed]
            (ade_m, ade_h), (fde_m, fde_h) = mean_ci(ade), mean_ci(fde)
            first = next(iter(per_seed.values()))
            cv = {"ade": float(np.mean([first[f"{t}/{v}"]["cv_ade"] for v in inner])),
                  "fde": float(np.mean([first[f"{t}/{v}"]["cv_fde"] for v in inner]))}
            rows[name] = {"ade": float(ade_m), "fde": float(fde_m),
                          **({"ade_ci95": float(ade_h), "fde_ci95": float(fde_h)} if len(ade) > 1 else {}),
                          "inner": {v: float(np.mean([per_seed[s][f"{t}/{v}"]["ade"] for s in per_seed]))
                                    for v in inner}}
        chosen = min(rows, key=lambda n: rows[n]["ade"])
        out[t] = {"chosen": chosen, "candidates": rows, "constant_velocity": cv}
    return out


def selection_markdown(choice: Mapping[str, Any], candidates: Mapping[str, Sequence[str]], seeds: Sequence[int],
                       ) -> str:
    """The selection as a Markdown table: inner mean ADE / FDE per held-out scene and candidate, the chosen bold."""
    scenes = list(choice)
    lines = [f"# ETH-UCY settings chosen on the training scenes (nested leave-one-scene-out, seeds {list(seeds)})", "",
             "Inner ADE / FDE (m): for each held-out scene, the mean over the four other scenes of a forecaster "
             "trained on the remaining three, never on the held-out one. **Bold**: the candidate chosen.", "",
             "| candidate | " + " | ".join(scenes) + " |", "|---|" + "---:|" * len(scenes)]
    for name in candidates:
        cells = []
        for t in scenes:
            row = choice[t]["candidates"][name]
            cell = f"{row['ade']:.3f} / {row['fde']:.3f}"
            cells.append(f"**{cell}**" if choice[t]["chosen"] == name else cell)
        lines.append(f"| `{name}` | " + " | ".join(cells) + " |")
    lines.append("| constant velocity | " + " | ".join(
        f"{choice[t]['constant_velocity']['ade']:.3f} / {choice[t]['constant_velocity']['fde']:.3f}"
        for t in scenes) + " |")
    lines += ["", "Chosen overrides per held-out scene:", ""]
    lines += [f"- {t}: `{' '.join(candidates[choice[t]['chosen']])}`" for t in scenes]
    return "\n".join(lines) + "\n"
