"""ETH-UCY's forecaster settings chosen on the training scenes only: nested leave-one-scene-out selection.

Usage::

    python recipes/eth_ucy_select.py --data ../shared/data/eth_ucy                        # the default grid, seed 0
    python recipes/eth_ucy_select.py --data ../shared/data/eth_ucy --seeds 0 1 --ray      # runs as Ray tasks
    python recipes/eth_ucy_select.py --data ../shared/data/eth_ucy --grid mle.loss=ade,mse windows.jitter=0,0.02
    python recipes/eth_ucy_select.py --data ../shared/data/eth_ucy --quick --scene eth --out /tmp/select  # minutes

Each candidate is ``recipes/eth_ucy_game.yaml`` (``--config``, with the overrides given) plus one combination
of ``--grid``; only its MLE-Forecaster trains. For every held-out scene ``T`` and every other scene ``V``, a
forecaster trained on the scenes other than ``T`` and ``V`` forecasts ``V``'s windows of ``T``'s training and
val folders; ``T`` gets the candidate of the lowest mean ADE over its four ``V``, without a look at ``T``
(:mod:`gtfp.pipeline.eth_ucy_selection`). The ten inner training sets serve the twenty folds, so a
candidate costs ten MLE runs per seed: the default grid (12 candidates) is 120 runs, a median 2.7 min each on
one core of this repo's 2-core machines (measured on eth's 48: 144 core-min, RESULTS.md section 4); ``--ray``
runs them as tasks of ``num_threads`` CPUs each.

Outputs in ``--out``: ``selection.json`` (per held-out scene each candidate's inner ADE / FDE and per inner
scene, constant velocity's, the chosen candidate and its overrides), ``selection.md``,
``plots/selection.png`` and the runs, ``<candidate>/seed_<n>/without_<a>_<b>/`` (re-running resumes them).
It ends with the override that trains the five models of every scene under its choice (``selection.json``'s
``scene_overrides``): ``python recipes/eth_ucy_game.py --data D "scene_overrides={eth: [...], ...}"``.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import time
from pathlib import Path

from tqdm.auto import tqdm

from gtfp.atomic import save_json_atomic, save_text_atomic
from gtfp.command import run_command
from gtfp.config import lock_run_folder
from gtfp.data.eth_ucy import eth_ucy_files
from gtfp.eval.plots import plot_selection
from gtfp.pipeline.cli import config_from_args, game_parser, ray_session
from gtfp.pipeline.config import ETH_UCY_SCENES, EthUcyGameConfig
from gtfp.pipeline.eth_ucy_selection import choose, grid_candidates, inner_pairs, run_pair, selection_markdown
from gtfp.pipeline.sweep import SweepTask, run_sweep

DEFAULT_CONFIG = Path(__file__).with_name("eth_ucy_game.yaml")
GRID = ("mle.loss=ade,mse", "windows.jitter=0.02,0,0.05", "mle.min_steps=2000,0")
"""The settings RESULTS.md section 4 chose on test-scene numbers, the shipped value first."""


def candidate_name(overrides: tuple[str, ...]) -> str:
    """A folder-safe name of a candidate: ``loss=ade_jitter=0.02_min_steps=2000``."""
    return "_".join(f"{key.rsplit('.', 1)[-1]}={value}" for key, _, value in (o.partition("=") for o in overrides))


def main(argv: list[str] | None = None) -> dict:
    start = time.perf_counter()
    parser = game_parser("python recipes/eth_ucy_select.py", __doc__.splitlines()[0], DEFAULT_CONFIG)
    parser.add_argument("--data", required=True, help="the ETH-UCY folder with <scene>/{train,val,test}/*.txt")
    parser.add_argument("--scene", choices=[*ETH_UCY_SCENES, "all"], default="all", help="the held-out scene")
    parser.add_argument("--grid", nargs="+", default=list(GRID), metavar="FIELD=V1,V2",
                        help="the candidates: every combination of these values (default: %(default)s)")
    args = parser.parse_intermixed_args(argv)
    if args.ablation:
        parser.error("--ablation: the selection trains the MLE-Forecaster only")
    try:
        grid = grid_candidates(args.grid)
    except ValueError as err:
        parser.error(str(err))
    fields = {o.partition("=")[0] for o in grid[0]}
    clash = [o for o in args.overrides if o.partition("=")[0] in fields]
    if clash:
        parser.error(f"{clash[0]!r} sets a field --grid varies; give its values in --grid")
    if args.out is None:
        args.out = "runs/eth_ucy_select"
    extra = [f"data={json.dumps(args.data)}"] + ([f"scenes=[{args.scene}]"] if args.scene != "all" else [])
    configs = {}
    for overrides in grid:  # every candidate's config is checked before any trains
        with_grid = copy.copy(args)
        with_grid.overrides = [*args.overrides, *overrides]
        configs[candidate_name(overrides)] = config_from_args(parser, with_grid, EthUcyGameConfig, extra)
    base = next(iter(configs.values()))
    if base.scene_overrides:
        parser.error("scene_overrides: the selection is what chooses them")
    for scene in ETH_UCY_SCENES:
        for split in ("train", "val"):
            eth_ucy_files(base.data, scene, split)  # a missing folder fails now, not after hours of training
    pairs = inner_pairs(base.scenes)
    tasks = [(name, seed, pair) for name in configs for seed in base.seeds for pair in pairs]
    with lock_run_folder(base.out) as out:
        folder = lambda name, seed: out.resolve() / name / f"seed_{seed}"  # noqa: E731
        if args.ray is None:
            results = [run_pair(configs[name], seed, pair, pairs[pair], folder(name, seed))
                       for name, seed, pair in tqdm(tasks, desc="inner MLE runs", unit="run",
                                                    disable=not base.progress_bar)]
        else:
            quiet = {name: dataclasses.replace(cfg, progress_bar=False, data=str(Path(cfg.data).resolve()))
                     for name, cfg in configs.items()}
            with ray_session(parser, args):
                results = run_sweep(lambda name, seed, pair: run_pair(quiet[name], seed, pair, pairs[pair],
                                                                      folder(name, seed)),
                                    [SweepTask(f"{name}, seed {seed}, without {a} and {b}",
                                               folder(name, seed) / f"without_{a}_{b}",
                                               {"name": name, "seed": seed, "pair": (a, b)})
                                     for name, seed, (a, b) in tasks], num_cpus=base.num_threads)
        scores: dict = {}
        for (name, seed, _), result in zip(tasks, results):
            scores.setdefault(name, {}).setdefault(seed, {}).update(result)
        choice = choose(scores, base.scenes)
        named = {candidate_name(o): o for o in grid}
        for entry in choice.values():
            entry["overrides"] = list(named[entry["chosen"]])
        chosen = {scene: entry["overrides"] for scene, entry in choice.items()}
        entries = ", ".join(f"{t}: [{', '.join(o)}]" for t, o in chosen.items())
        command = f'"scene_overrides={{{entries}}}"'
        figure = plot_selection(choice, out / "plots" / "selection.png",
                                title=f"ETH-UCY settings chosen on the training scenes, seeds {base.seeds}")
        markdown = selection_markdown(choice, named, base.seeds)
        report = {"grid": list(args.grid), "seeds": base.seeds, "selection": choice, "scene_overrides": chosen,
                  "plots": ["plots/selection.png"], "wall_time_s": time.perf_counter() - start}
        save_json_atomic(report, out / "selection.json")
        save_text_atomic(markdown, out / "selection.md")
    print(markdown)
    print(f"wrote {out / 'selection.json'}, {out / 'selection.md'} and {figure}")
    print(f"train every scene under its choice: python recipes/eth_ucy_game.py --data {args.data} {command}")
    return report


if __name__ == "__main__":
    run_command("eth_ucy_select", main)
