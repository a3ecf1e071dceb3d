"""``python -m gtfp.envs``: one CrowdNav test episode with CrowdNav's ORCA robot, optionally animated.

Example::

    python -m gtfp.envs --render demo.gif
"""
from __future__ import annotations

import argparse
from pathlib import Path

import torch
from tensordict import TensorDictBase

from gtfp._compile import compiling
from gtfp.atomic import write_target
from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.render import EVENT_NAMES, render_episode
from gtfp.envs.cases import SPLITS, crowdnav_cases
from gtfp.envs.transition import robot_orca_action

__all__ = ["main"]


def main(argv: list[str] | None = None) -> None:
    """One episode of CrowdNav test case ``--case`` with the ORCA robot; optionally an animation."""
    parser = argparse.ArgumentParser(prog="python -m gtfp.envs", description=main.__doc__)
    parser.add_argument("--render", type=Path, default=None, help="write the episode to this .gif/.mp4")
    parser.add_argument("--case", type=int, default=0,
                        help=f"CrowdNav test case index in [0, {SPLITS['test'][1]}) (seed 1000 + case)")
    parser.add_argument("--safety-space", type=float, default=0.0)
    args = parser.parse_args(argv)
    if not 0 <= args.case < SPLITS["test"][1]:
        parser.error(f"--case must be in [0, {SPLITS['test'][1]}) (CrowdNav's test cases), got {args.case}")
    if args.render is not None:
        try:
            write_target(args.render)
        except ValueError as err:
            parser.error(f"--render: {err}")
    config = CrowdNavConfig()
    cases = crowdnav_cases(config.scenario, "test", args.case + 1, config=config)[args.case : args.case + 1]
    env = CrowdNavEnv(config, dtype=torch.float64)

    def policy(td: TensorDictBase) -> TensorDictBase:
        return td.set(("robot", "action"), robot_orca_action(
            td, args.safety_space, time_step=config.time_step, neighbor_dist=config.neighbor_dist,
            max_neighbors=config.max_neighbors, time_horizon=config.time_horizon))

    with compiling(False):  # one episode of one case: compiling would never pay back
        rollout = env.rollout(100, policy, auto_reset=False, tensordict=env.reset(cases=cases))
    last = rollout[0, -1]["next"]
    steps = int(last["episode_step"])
    print(f"test case {args.case}: {EVENT_NAMES[int(last['event'])]} after {steps} steps ({steps * config.time_step:.2f} s)")
    if args.render is not None:
        print(render_episode(rollout, args.render, batch_index=0, time_step=config.time_step))


if __name__ == "__main__":
    main()
