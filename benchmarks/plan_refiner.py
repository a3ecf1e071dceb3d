"""What the test-time plan refinement costs: a closed-loop evaluation with and without it.

A run folder's Safe-Planner (after its on-policy rounds when it has them) drives CrowdNav's first
``--episodes`` test cases twice, raw (the reference, measured in the same run) and refining each
plan by the run's ``eval.refine`` (:class:`gtfp.modules.plan_refiner.PlanRefiner`). Prints both
wall times, the decisions per second and the ratio, best of ``--repeats``. Needs a finished run
folder (``python recipes/crowdnav_game.py`` writes one).

    python benchmarks/plan_refiner.py --run runs/crowdnav_game
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from gtfp.envs.cases import crowdnav_cases
from gtfp.envs.transforms import PositionHistory
from gtfp.eval.closed_loop import evaluate_cases
from gtfp.pipeline.crowdnav import trained_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished CrowdNav pipeline run folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policy", default="safe", choices=["nom", "safe", "nom_online", "safe_online"])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = {}
    for label, refine in (("raw", False), ("refined", True)):
        policy, cfg = trained_policy(args.run, args.policy, args.seed, refine=refine)
        cases = crowdnav_cases(cfg.env.scenario, "test", args.episodes, config=cfg.env)
        best, metrics = float("inf"), None
        for _ in range(args.repeats):
            start = time.perf_counter()
            metrics, outcomes, _ = evaluate_cases(policy, cases, config=cfg.env,
                                                  transform=PositionHistory(window=cfg.model.history))
            best = min(best, time.perf_counter() - start)
        decisions = int(outcomes["steps"].sum())
        rows[label] = {"seconds": best, "decisions_per_s": decisions / best, "success_rate": metrics.success_rate,
                       "collision_rate": metrics.collision_rate}
        print(f"{label:8s} {best:6.2f} s  {decisions / best:8.0f} decisions/s  success {metrics.success_rate:.3f}  "
              f"collisions {metrics.collision_rate:.3f}")
    ratio = rows["refined"]["seconds"] / rows["raw"]["seconds"]
    print(f"refined / raw wall time: {ratio:.2f}x ({args.episodes} test cases, {args.policy}, seed {args.seed})")
    print(json.dumps({**rows, "ratio": ratio}))


if __name__ == "__main__":
    main()
