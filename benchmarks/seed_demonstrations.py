"""Per-seed demonstrations (``demo.per_seed``): one set after another in this process, against side by side as Ray tasks.

The game recipe collects every seed's own demonstrations (:func:`gtfp.pipeline.crowdnav.seed_demonstrations`)
before any seed trains: without ``--ray`` one after another, SARL scoring on every CPU of this process; with
``--ray`` each a Ray task of ``num_threads`` CPUs, side by side. Both write the same cache entries, checked
bit-equal key by key. The Ray row includes its tasks' start (each imports torch and builds its expert), not the
cluster's, which ``--ray`` pays once per run.

    python benchmarks/seed_demonstrations.py --seeds 0 1 --episodes 1000             # two seeds' sets
    python benchmarks/seed_demonstrations.py --seeds 0 1 --episodes 5000             # the study's size
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import torch

from gtfp.atomic import save_json_atomic
from gtfp.cluster import ray_cluster
from gtfp.config import load_config
from gtfp.pipeline.config import CrowdNavGameConfig
from gtfp.pipeline.crowdnav import seed_demonstrations
from gtfp.pipeline.factories import make_expert

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "crowdnav_game.yaml"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--episodes", type=int, default=1000, help="demo.episodes of each seed's set")
    parser.add_argument("--json", help="also write the timings here")
    args = parser.parse_args(argv)
    if len(args.seeds) < 2:
        parser.error("--seeds: at least two (one set gains nothing from a task)")
    os.environ.setdefault("GTFP_COMPILE", "0")  # as the game recipe runs it (compile: false)
    cfg = load_config(CrowdNavGameConfig, RECIPE, ["demo.per_seed=true", f"demo.episodes={args.episodes}",
                                                   "progress_bar=false"])
    cfg = dataclasses.replace(cfg, seeds=list(args.seeds))
    torch.set_num_threads(cfg.num_threads)
    expert, expert_id = make_expert(cfg.expert, cfg.env, threads=cfg.expert_thread_count())
    with tempfile.TemporaryDirectory() as tmp, ray_cluster():
        start = time.perf_counter()
        serial = seed_demonstrations(cfg, expert, expert_id, Path(tmp) / "serial")
        times = {"serial": time.perf_counter() - start}
        start = time.perf_counter()
        tasks = seed_demonstrations(cfg, expert, expert_id, Path(tmp) / "tasks", tasks=True)
        times["tasks"] = time.perf_counter() - start
    equal = all(sorted(map(str, serial[s][split].keys(True, True))) == sorted(map(str, tasks[s][split].keys(True, True)))
                and (serial[s][split] == tasks[s][split]).all() for s in args.seeds for split in serial[s])
    windows = sum(w.shape[0] for s in args.seeds for w in serial[s].values())
    print(f"{len(args.seeds)} seeds x {args.episodes} SARL episodes ({windows} windows), "
          f"{cfg.expert_thread_count()} CPUs, tasks of {cfg.num_threads}; bit-equal: {'yes' if equal else 'NO'}")
    print("| collection | wall s | x serial |\n|---|---:|---:|")
    print(f"| one after another, this process (SARL on {cfg.expert_thread_count()} threads) | {times['serial']:.1f} "
          f"| 1.00 |")
    print(f"| side by side, one Ray task each | {times['tasks']:.1f} | {times['serial'] / times['tasks']:.2f} |")
    if args.json:
        save_json_atomic({"args": vars(args), "equal": equal, "times_s": times}, args.json)
    if not equal:
        raise SystemExit("the two collections differ")


if __name__ == "__main__":
    main()
