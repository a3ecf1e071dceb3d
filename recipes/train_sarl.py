"""Train SARL from scratch with CrowdNav's schedule, in parallel envs; write ``run_dir/sarl.pt``.

Usage::

    python recipes/train_sarl.py [--config recipes/train_sarl.yaml] [section.field=value ...]
    python recipes/train_sarl.py rl.episodes=2000 env.num_envs=32 env.num_collectors=2
    python recipes/train_sarl.py env.backend=ray env.num_collectors=2   # two Ray workers

The schedule (imitation learning from the ORCA robot, then epsilon-greedy RL), its mapping onto
parallel envs and its resume are :class:`gtfp.pipeline.sarl.SARLTraining`'s. Re-running the same
command resumes from ``run_dir/checkpoint.pt``; a changed trained setting is refused.
``env.num_collectors`` is the number of collector workers: processes of a torchrl
MultiSyncCollector when > 1, or, with ``env.backend=ray``, Ray workers of a
``torchrl.collectors.distributed.RayCollector`` (the ``ray`` extra; a local Ray cluster, or the
running one ``RAY_ADDRESS`` names). The shipped YAML keeps CrowdNav's numbers except ``rl.batches_per_episode: 15``
(CrowdNav: 100, hours on 2 cores), and trains in about 25 min on 2 cores.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from gtfp.cluster import require_ray
from gtfp.command import run_command
from gtfp.config import config_dict, load_config, lock_run_folder
from gtfp.eval.closed_loop import policy_evaluator
from gtfp.loggers import close_logger, make_logger
from gtfp.pipeline.sarl import SARLTraining
from gtfp.trainers.sarl_config import SARLConfig

DEFAULT_CONFIG = Path(__file__).with_suffix(".yaml")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(prog="python recipes/train_sarl.py", description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="YAML config (default: %(default)s)")
    parser.add_argument("overrides", nargs="*", help="section.field=value overrides, e.g. rl.episodes=2000")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(SARLConfig, args.config, args.overrides)
        if cfg.env.backend == "ray":
            require_ray("env.backend=ray")
    except (ValueError, RuntimeError) as err:
        parser.error(str(err))
    with lock_run_folder(cfg.run_dir, "run_dir") as run_dir:  # one training at a time in run_dir
        logger = make_logger(cfg.logger, run_dir, exp_name="train_sarl", group=run_dir.name, job_type="sarl",
                             config=config_dict(cfg))
        try:
            return SARLTraining(cfg, evaluate=policy_evaluator(cfg.env_config()), logger=logger).run()
        finally:
            close_logger(logger)


if __name__ == "__main__":
    run_command("train_sarl", main)
