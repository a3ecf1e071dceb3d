"""``python -m gtfp.eval``: a robot policy on CrowdNav's fixed cases, with CrowdNav's metrics.

Examples::

    python -m gtfp.eval --policy orca --scenario circle_crossing --cases test --episodes 500
    python -m gtfp.eval --policy sarl --json sarl_test.json
    python -m gtfp.eval --policy runs/sarl/sarl.pt --scenario square_crossing --render renders/
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from tensordict.nn import TensorDictModuleBase

from gtfp.atomic import save_text_atomic
from gtfp.envs.config import SCENARIOS, CrowdNavConfig
from gtfp.envs.scenes import PHASES
from gtfp.eval.closed_loop import evaluate_policy
from gtfp.modules.robot_policies import LinearRobotPolicy, ORCARobotPolicy
from gtfp.modules.sarl import EXPERT_WEIGHTS, SARLPolicy

__all__ = ["main", "make_policy"]

BUILTIN = ("orca", "linear", "sarl")


def make_policy(name: str, config: CrowdNavConfig, *, safety_space: float = 0.0) -> TensorDictModuleBase:
    """``orca`` / ``linear`` / ``sarl`` (the committed expert) or the path of a SARL checkpoint."""
    if name == "orca":
        return ORCARobotPolicy(safety_space, time_step=config.time_step)
    if name == "linear":
        return LinearRobotPolicy()
    path = EXPERT_WEIGHTS if name == "sarl" else Path(name)
    if not path.is_file():
        raise SystemExit(f"--policy: {name!r} is neither one of {BUILTIN} nor an existing checkpoint file")
    return SARLPolicy.from_checkpoint(path, config=config)


def _render(rollout, directory: Path, count: int, prefix: str, time_step: float) -> list[Path]:
    from gtfp.envs.render import render_episode

    return [render_episode(rollout, directory / f"{prefix}_{k:03d}.gif", batch_index=k, time_step=time_step)
            for k in range(min(count, rollout.shape[0]))]


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m gtfp.eval", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--policy", default="sarl", help=f"one of {BUILTIN} or a SARL checkpoint path")
    parser.add_argument("--scenario", default="circle_crossing", choices=SCENARIOS)
    parser.add_argument("--cases", default="test", choices=[p for p in PHASES if p != "train"])
    parser.add_argument("--episodes", type=int, default=None, help="first N cases (all when omitted: 500 test, 100 val)")
    parser.add_argument("--robot-visible", action="store_true", help="humans react to the robot")
    parser.add_argument("--safety-space", type=float, default=0.0, help="ORCA robot's extra radius")
    parser.add_argument("--json", type=Path, default=None, help="write the metrics to this JSON file")
    parser.add_argument("--render", type=Path, default=None, help="write GIFs of the first episodes here")
    parser.add_argument("--render-count", type=int, default=5, help="how many episodes --render writes")
    args = parser.parse_args(argv)
    size = PHASES[args.cases][1]
    if args.episodes is not None and not 1 <= args.episodes <= size:
        parser.error(f"--episodes must be in [1, {size}] for --cases {args.cases}, got {args.episodes}")
    if args.render_count < 1:
        parser.error(f"--render-count must be >= 1, got {args.render_count}")
    if args.json is not None and args.json.is_dir():
        parser.error(f"--json {args.json} is a directory; give the path of a file to write")
    if args.render is not None and args.render.exists() and not args.render.is_dir():
        parser.error(f"--render {args.render} is a file; give a directory for the GIFs")

    config = dataclasses.replace(CrowdNavConfig(), scenario=args.scenario, robot_visible=args.robot_visible)
    try:
        policy = make_policy(args.policy, config, safety_space=args.safety_space)
    except ValueError as err:
        parser.error(f"--policy: {err}")
    metrics, _, rollout = evaluate_policy(policy, scenario=args.scenario, phase=args.cases, episodes=args.episodes,
                                          robot_visible=args.robot_visible, config=config,
                                          record=args.render is not None)
    visibility = "visible" if args.robot_visible else "invisible"
    print(f"policy {args.policy}, {args.scenario}, {metrics.episodes} {args.cases} cases, robot {visibility}")
    print(metrics.summary(args.cases.upper()))
    result = metrics.to_json()
    if args.json is not None:
        save_text_atomic(json.dumps(result, indent=2) + "\n", args.json)
    if args.render is not None:
        for path in _render(rollout, args.render, args.render_count, f"{args.scenario}_{args.cases}",
                            config.time_step):
            print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
