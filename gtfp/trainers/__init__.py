"""gtfp.trainers: offline epoch trainers for the paper's four models and the Cost-Planner control.

:class:`SupervisedTrainer` fits the MLE-Forecaster and the Nom-Planner; :class:`GameTrainer` runs
Algorithm 1 (alternating Safe-Planner / Adv-Forecaster steps). Both share the loop in
:mod:`gtfp.trainers.base` (why it is not ``torchrl.trainers.Trainer`` is explained there): named
hooks, torchrl loggers, val-based model selection, atomic per-epoch checkpoints with bitwise-exact
resume, and a :class:`TrainingDiverged` stop on NaN/inf or exploding losses. :class:`ValueLearner` is
the resumable value learning under the SARL expert (its schedule: :class:`gtfp.pipeline.sarl.SARLTraining`).
"""
from __future__ import annotations

from gtfp.trainers.base import EpochTrainer, Player, TrainingDiverged, reduce_on_plateau
from gtfp.trainers.checkpoint import load_checkpoint, load_network
from gtfp.trainers.game import GameTrainer
from gtfp.trainers.hooks import STAGES, HookRegistry
from gtfp.trainers.sarl_config import SARLConfig
from gtfp.trainers.selection import SelectionRule
from gtfp.trainers.supervised import SupervisedTrainer
from gtfp.trainers.value_learning import ValueLearner

__all__ = [
    "EpochTrainer",
    "GameTrainer",
    "HookRegistry",
    "Player",
    "SARLConfig",
    "STAGES",
    "SelectionRule",
    "SupervisedTrainer",
    "TrainingDiverged",
    "ValueLearner",
    "load_checkpoint",
    "load_network",
    "reduce_on_plateau",
]
