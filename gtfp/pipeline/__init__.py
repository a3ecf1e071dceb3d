"""gtfp.pipeline: the stages both game recipes run, as library functions of typed configs.

* :mod:`~gtfp.pipeline.config`: the typed configs (values in the recipes' YAML), data only;
* :mod:`~gtfp.pipeline.factories`: the ``make_*`` factories (expert, networks, schedule, refiner);
* :mod:`~gtfp.pipeline.training`: the MLE-Forecaster, Nom-Planner and game stages, with one seeding,
  timing, logging, damage and provenance rule, their trainers, and the :class:`TrainedGame` they hand on;
* :mod:`~gtfp.pipeline.crowdnav` and :mod:`~gtfp.pipeline.eth_ucy`: each benchmark's data and test;
* :mod:`~gtfp.pipeline.crowdnav_seed`: one CrowdNav seed's test and the result tree it adds up to;
* :mod:`~gtfp.pipeline.online`: the game on-policy (DAgger-style rounds of the planners' own states,
  labelled by the expert, ``online.rounds``);
* :mod:`~gtfp.pipeline.sarl`: the SARL expert's schedule (imitation learning, then RL);
* :mod:`~gtfp.pipeline.run_folder`: ``--out`` tied to one config, finished results under keys;
* :mod:`~gtfp.pipeline.report`: ``results.json``, ``results.md`` and the plots, on disk and in the logger;
* :mod:`~gtfp.pipeline.eval_command`: ``python -m gtfp.eval``, the CLI that reads run folders;
* :mod:`~gtfp.pipeline.results_diff`: every number two ``results.json`` disagree on (a change's before / after);
* :mod:`~gtfp.pipeline.cli`: the command line both recipes share;
* :mod:`~gtfp.pipeline.sweep`: a recipe's seeds (and scenes) as Ray tasks (``--ray``, the ``ray`` extra);
* :mod:`~gtfp.pipeline.stage_pool`: within one run, the stages that wait on nothing still running (the Cost-Planner,
  the ablation games, the expert's closed loop, the evaluation's case sets) in a side process on the CPUs the
  chain of stages leaves idle (``stage_workers``; the same values).
"""
from gtfp.pipeline.config import CrowdNavGameConfig, EthUcyGameConfig
from gtfp.pipeline.run_folder import load_results, open_run_folder, results_key, save_results
from gtfp.pipeline.stage_pool import StagePool
from gtfp.pipeline.training import (StageContext, TrainedGame, load_trained_game, stage_loggers, train_game,
                                    train_mle_forecaster, train_nom_planner)

__all__ = [
    "CrowdNavGameConfig",
    "EthUcyGameConfig",
    "StageContext",
    "StagePool",
    "TrainedGame",
    "load_results",
    "load_trained_game",
    "open_run_folder",
    "results_key",
    "save_results",
    "stage_loggers",
    "train_game",
    "train_mle_forecaster",
    "train_nom_planner",
]
