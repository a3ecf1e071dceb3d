"""Demonstration collection: the one-process torchrl ``Collector`` against a ``RayCollector`` of N workers.

Both collect the same ``DemoConfig`` with the same expert (the committed SARL by default) and are
checked bit-equal, key by key. The Ray row is split into starting a local Ray cluster, building the
``RayCollector`` (its actors, each importing torch and building its env) and collecting; the
collector's start is paid once per collection, the cluster's once per process. Eager env
(``GTFP_COMPILE=0`` unless set), one torch thread per process, as the game recipe collects.

    python benchmarks/demo_collection.py --episodes 5000 --num-envs 500 --workers 2   # the paper's set
    python benchmarks/demo_collection.py --episodes 60 --num-envs 60 --workers 2      # --quick's set
"""
from __future__ import annotations

import argparse
import json
import os
import time

import torch

from gtfp.cluster import ray_cluster
from gtfp.data import DemoConfig, collect_episodes
from gtfp.envs.config import CrowdNavConfig
from gtfp.modules.robot_policies import ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=5000)
    parser.add_argument("--num-envs", type=int, default=500)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--expert", choices=("sarl", "orca"), default="sarl")
    parser.add_argument("--json", help="also write the timings here")
    args = parser.parse_args(argv)
    os.environ.setdefault("GTFP_COMPILE", "0")  # as the game recipe runs it (compile: false)
    torch.set_num_threads(1)
    env = CrowdNavConfig()
    policy = (SARLPolicy.from_checkpoint(EXPERT_WEIGHTS, config=env) if args.expert == "sarl"
              else ORCARobotPolicy(0.15, time_step=env.time_step))
    config = DemoConfig(args.episodes, args.num_envs, 0.2, 0)

    start = time.perf_counter()
    local = collect_episodes(policy, config, env, progress=False)
    times = {"local": time.perf_counter() - start}
    start = time.perf_counter()
    with ray_cluster():
        times["ray start"] = time.perf_counter() - start
        start = time.perf_counter()
        ray = collect_episodes(policy, config, env, progress=False, workers=args.workers)
        times["ray collector"] = time.perf_counter() - start
    times["ray total"] = times["ray start"] + times["ray collector"]
    keys = sorted(local.keys(True, True), key=str)
    equal = keys == sorted(ray.keys(True, True), key=str) and all(
        local.get(k).shape == ray.get(k).shape and torch.equal(local.get(k), ray.get(k)) for k in keys)
    steps = int(local.get("length").sum())
    print(f"{args.episodes} episodes on {args.num_envs} envs ({steps} expert steps), expert {args.expert}, "
          f"{args.workers} Ray workers; bit-equal: {'yes' if equal else 'NO'}")
    print("| collector | wall s | x local |\n|---|---:|---:|")
    print(f"| local `Collector`, 1 process | {times['local']:.1f} | 1.00 |")
    print(f"| `RayCollector`, {args.workers} workers (collector start + collection) | {times['ray collector']:.1f} | "
          f"{times['local'] / times['ray collector']:.2f} |")
    print(f"| ... plus starting the local Ray cluster | {times['ray total']:.1f} | "
          f"{times['local'] / times['ray total']:.2f} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"args": vars(args), "equal": equal, "times_s": times}, f, indent=1)
    if not equal:
        raise SystemExit("the two collections differ")


if __name__ == "__main__":
    main()
