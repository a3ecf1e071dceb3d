"""gtfp.pipeline: the stages both game recipes run, as library functions of typed configs.

* :mod:`~gtfp.pipeline.config`: the typed configs (values in the recipes' YAML);
* :mod:`~gtfp.pipeline.training`: the MLE-Forecaster, Nom-Planner and game stages, with one seeding,
  timing and logging rule;
* :mod:`~gtfp.pipeline.crowdnav` and :mod:`~gtfp.pipeline.eth_ucy`: each benchmark's data and test;
* :mod:`~gtfp.pipeline.run_folder`: ``--out`` tied to one config, finished results under keys;
* :mod:`~gtfp.pipeline.report`: ``results.json``, ``results.md`` and the plots, on disk and in the logger;
* :mod:`~gtfp.pipeline.cli`: the command line both recipes share;
* :mod:`~gtfp.pipeline.sweep`: a recipe's seeds (and scenes) as Ray tasks (``--ray``, the ``ray`` extra).
* :mod:`~gtfp.pipeline.online`: the game on-policy (DAgger-style rounds of the planners' own states,
  labelled by the expert, ``online.rounds``).
"""
from gtfp.pipeline.config import CrowdNavGameConfig, EthUcyGameConfig
from gtfp.pipeline.run_folder import load_results, open_run_folder, results_key, save_results
from gtfp.pipeline.training import StageContext, stage_loggers, train_game, train_mle_forecaster, train_nom_planner

__all__ = [
    "CrowdNavGameConfig",
    "EthUcyGameConfig",
    "StageContext",
    "load_results",
    "open_run_folder",
    "results_key",
    "save_results",
    "stage_loggers",
    "train_game",
    "train_mle_forecaster",
    "train_nom_planner",
]
