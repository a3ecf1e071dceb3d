"""What one on-policy round's data costs: the planner's rollout against the expert's labels.

One round of :func:`gtfp.pipeline.online.train_online` at the shipped sizes: a run folder's
Safe-Planner drives ``--envs`` training cases for one episode's worth of steps (the torchrl
collector of :func:`gtfp.data.onpolicy.rollout`), ``--states`` visited states are drawn, and the
SARL expert labels each with its ``horizon``-step continuation from that exact state
(:func:`gtfp.data.onpolicy.expert_continuation`). Prints both times, the expert's decisions per
second, and the labels' cost per state relative to a rollout step (the reference, measured in the
same run). Needs a finished run folder (``python recipes/crowdnav_game.py`` writes one).

    python benchmarks/online_labels.py --run runs/crowdnav_game
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from gtfp.data.onpolicy import expert_continuation, rollout, visited_states
from gtfp.pipeline.crowdnav import trained_policy
from gtfp.pipeline.factories import make_expert


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True, help="a finished CrowdNav pipeline run folder")
    parser.add_argument("--seed", type=int, default=0, help="which of its seeds drives the rollout")
    parser.add_argument("--envs", type=int, default=100, help="training cases of the rollout (online.num_envs)")
    parser.add_argument("--states", type=int, default=1500, help="visited states labelled (online.states)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policy, cfg = trained_policy(args.run, "safe", args.seed)
    expert, _ = make_expert(cfg.expert, cfg.env)
    start = time.perf_counter()
    batch = rollout(policy, cfg.env, num_envs=args.envs, seed=12345, history=cfg.model.history)
    rolled = time.perf_counter() - start
    states = visited_states(batch, args.states, torch.Generator().manual_seed(0))
    start = time.perf_counter()
    expert_continuation(states, expert, cfg.env, cfg.model.horizon)
    labelled = time.perf_counter() - start
    steps, count = batch.numel(), states.shape[0]
    out = {"rollout_s": rolled, "rollout_steps": steps, "label_s": labelled, "labelled_states": count,
           "expert_decisions_per_s": count * cfg.model.horizon / labelled,
           "label_cost_per_state_vs_rollout_step": (labelled / count) / (rolled / steps)}
    print(f"rollout: {steps} steps of {args.envs} envs in {rolled:.1f} s; labels: {count} states x "
          f"{cfg.model.horizon} expert steps in {labelled:.1f} s ({out['expert_decisions_per_s']:.0f} decisions/s); "
          f"a label costs {out['label_cost_per_state_vs_rollout_step']:.0f}x a rollout step")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
