"""Episode-steps/s of the closed loop among replayed ETH-UCY pedestrians, batched against one episode at a time.

A scene's replay test episodes (``--scene``, ``--episodes``; univ has 706 eligible) run through
:func:`gtfp.eval.replay.evaluate_replay` all at once, one env row per episode as the pipeline runs
them, and, the reference measured in the same run, the first ``--loop`` of them one at a time
(batch 1, as a per-episode loop would). An episode-step is one decision of the robot's policy and
one :class:`~gtfp.envs.replay.ReplayEnv` step of one episode. The policies:

* ``straight``: straight to the goal, so the row is the env's own cost;
* ``orca``: CrowdNav's ORCA robot among the recorded pedestrians;
* ``nom`` / ``nom_refined``: the recipe YAML's Trajectron++-style forecaster and planner (untrained
  weights: the same arithmetic as trained ones) fed by :class:`~gtfp.modules.replay_policies.WindowPlanningPolicy`,
  raw and refined by ``eval.replay.refine``.

Best of ``--repeats``; ``--threads 1`` on a shared machine.

    python benchmarks/replay_env.py --data ../shared/data/eth_ucy
    python benchmarks/replay_env.py --data ../shared/data/eth_ucy --scene zara1 --policies straight nom --threads 2
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch

from gtfp.config import load_config
from gtfp.data.replay_tracks import replay_episodes
from gtfp.envs.replay import ReplayConfig
from gtfp.eval.replay import evaluate_replay, replay_baselines, replay_planners, replay_transform
from gtfp.pipeline.config import EthUcyGameConfig
from gtfp.pipeline.factories import make_forecaster, make_planner, make_refiner

YAML = Path(__file__).resolve().parents[1] / "recipes" / "eth_ucy_game.yaml"
POLICIES = ("straight", "orca", "nom", "nom_refined")


def _policies(episodes, cfg: EthUcyGameConfig) -> dict:
    """``{name: (policy, ReplayConfig)}`` of :data:`POLICIES` on ``episodes``, built as the pipeline builds them."""
    config = ReplayConfig(time_step=cfg.model.DT)
    refiner = make_refiner(cfg.eval.replay.refine, cfg.cost)
    built = replay_baselines(episodes, config, max_humans=cfg.windows.max_neighbors, horizon=cfg.model.HORIZON)
    torch.manual_seed(0)
    pair = {"nom": (make_forecaster(cfg.model).eval(), make_planner(cfg.model).eval())}
    planners = replay_planners(pair, time_step=cfg.model.DT, horizon=cfg.model.HORIZON, refiner=refiner,
                               max_humans=cfg.windows.max_neighbors)
    return {**built, **{name: (policy, config) for name, policy in planners.items()}}


def _rate(policy, episodes, config, cfg: EthUcyGameConfig, repeats: int) -> tuple[float, int]:
    """``(best episode-steps/s, episode-steps)`` of one :func:`evaluate_replay` of ``episodes``."""
    best, steps = float("inf"), 0
    for _ in range(repeats):
        start = time.perf_counter()
        _, outcomes = evaluate_replay(policy, episodes, config=config, transform=replay_transform(cfg.model.HISTORY))
        best, steps = min(best, time.perf_counter() - start), int(outcomes["steps"].sum())
    return steps / best, steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="the ETH-UCY folder with <scene>/{train,val,test}/*.txt")
    parser.add_argument("--scene", default="univ")
    parser.add_argument("--episodes", type=int, default=200, help="the batch (the YAML's eval.replay.episodes)")
    parser.add_argument("--loop", type=int, default=20, help="episodes of the one-at-a-time reference")
    parser.add_argument("--policies", nargs="+", choices=POLICIES, default=list(POLICIES))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load_config(EthUcyGameConfig, YAML, [f"data={json.dumps(args.data)}"])
    episodes = replay_episodes(args.data, args.scene, "test", count=args.episodes, seed=0, at_most=True).episodes
    n, loop = episodes.batch_size[0], min(args.loop, episodes.batch_size[0])
    print(f"{args.scene}: {n} replay test episodes batched, the first {loop} one at a time; torch "
          f"{torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}")
    print(f"{'policy':12s} {'batched /s':>11s} {'one at a time /s':>17s} {'ratio':>7s}")
    rows = {}
    for name in args.policies:
        policy, config = _policies(episodes, cfg)[name]
        batched, steps = _rate(policy, episodes, config, cfg, args.repeats)
        single = [_rate(_policies(episodes[k:k + 1], cfg)[name][0], episodes[k:k + 1], config, cfg, 1)
                  for k in range(loop)]
        alone = sum(s for _, s in single) / sum(s / r for r, s in single)
        rows[name] = {"batched_steps_per_s": batched, "single_steps_per_s": alone, "ratio": batched / alone,
                      "episode_steps": steps}
        print(f"{name:12s} {batched:11.0f} {alone:17.0f} {batched / alone:6.1f}x", flush=True)
    print(json.dumps({"scene": args.scene, "episodes": n, "threads": args.threads, "rows": rows}))


if __name__ == "__main__":
    main()
