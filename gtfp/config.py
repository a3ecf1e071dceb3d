"""Typed recipe configs from YAML (BenchMARL's ``get_from_yaml`` style) and run-folder checks.

Every recipe describes its config as nested dataclasses; :func:`load_config` builds one from a
YAML file, applies the file's ``quick:`` overrides when asked and then ``section.field=value``
overrides from the command line, and rejects unknown, missing or mistyped fields with the path of
the field, before any work starts. :func:`check_run_folder` keeps a run folder tied to one config.
The sections both game recipes use (training stages, the game's weights, the CHOMP cost, logging)
live here too, checked by :func:`check_field`, whose messages :func:`build` prefixes with the path.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import typing
from pathlib import Path
from typing import Any, Sequence, TypeVar

import torch
import yaml

from gtfp.objectives.errors import FORECAST_LOSSES
from gtfp.trainers import reduce_on_plateau
from gtfp.atomic import save_text_atomic

T = TypeVar("T")

_SCALARS = {int: (int,), float: (int, float), str: (str,), bool: (bool,)}


def _typed(kind, value: Any, key: str):
    """``value`` checked against the annotation ``kind`` (scalars, ``list[scalar]``, ``dict``, dataclasses)."""
    if dataclasses.is_dataclass(kind):
        return build(kind, value, key)
    if typing.get_origin(kind) is list:
        if not isinstance(value, list):
            raise ValueError(f"{key} must be a list, got {value!r}")
        (item,) = typing.get_args(kind)
        return [_typed(item, v, f"{key}[{i}]") for i, v in enumerate(value)]
    if kind is dict:
        if not isinstance(value, dict):
            raise ValueError(f"{key} must be a mapping, got {value!r}")
        return dict(value)
    if not isinstance(value, _SCALARS[kind]) or (kind is not bool and isinstance(value, bool)):
        raise ValueError(f"{key} must be a {kind.__name__}, got {value!r}")
    return kind(value)


def build(cls: type[T], values: Any, where: str = "") -> T:
    """``cls`` from a mapping with every field given, none unknown, each of its annotated type."""
    if not isinstance(values, dict):
        raise ValueError(f"{where or 'config'}: expected a mapping, got {type(values).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(names))
    missing = [n for n in names if n not in values]
    if unknown or missing:
        raise ValueError(f"{where or 'config'}: unknown field(s) {unknown}, missing field(s) {missing}")
    fields = {n: _typed(hints[n], values[n], f"{where}.{n}" if where else n) for n in names}
    try:
        return cls(**fields)
    except ValueError as err:  # a section's own checks name the field; the path comes from here
        raise ValueError(f"{where}.{err}" if where else str(err)) from None


def apply_override(values: dict, item: str, free_sections: Sequence[str] = ()) -> None:
    """Apply one ``section.field=value`` (value parsed as YAML) to the raw mapping.

    Fields of ``free_sections`` (free-form mappings checked later, e.g. a ``CrowdNavConfig``) may be
    new; everywhere else an unknown field is an error.
    """
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise ValueError(f"override {item!r}: expected section.field=value")
    *parents, leaf = key.split(".")
    node = values
    for part in parents:
        if not isinstance(node.get(part), dict):
            raise ValueError(f"override {item!r}: {part!r} is not a section")
        node = node[part]
    if leaf not in node and ".".join(parents) not in free_sections:
        raise ValueError(f"override {item!r}: unknown field {key!r}")
    node[leaf] = yaml.safe_load(raw)


def load_config(cls: type[T], path: str | Path, overrides: Sequence[str] = (), *, quick: bool = False,
                free_sections: Sequence[str] = ()) -> T:
    """The ``cls`` config at ``path``, with its ``quick:`` overrides when ``quick``, then ``overrides``."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config: no such file {path}")
    values = yaml.safe_load(path.read_text()) or {}
    if not isinstance(values, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    quick_overrides = values.pop("quick", {}) or {}
    try:
        for key, value in (quick_overrides.items() if quick else ()):
            apply_override(values, f"{key}={json.dumps(value)}", free_sections)
        for item in overrides:
            apply_override(values, item, free_sections)
        return build(cls, values)
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from None


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-able object (cache and run keys)."""
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def check_run_folder(cfg: Any, out: str | Path, run_local: Sequence[str]) -> Path:
    """Create ``out`` or check it holds a run of the same config; write ``config.yaml`` atomically.

    Fields named in ``run_local`` may differ between runs into one folder (nothing trained
    depends on them); any other difference is an error naming the fields.
    """
    out = Path(out)
    saved_path = out / "config.yaml"

    def trained(values: dict) -> dict:
        return {k: v for k, v in values.items() if k not in run_local}

    if saved_path.is_file():
        saved, now = trained(yaml.safe_load(saved_path.read_text())), trained(dataclasses.asdict(cfg))
        diff = sorted(k for k in set(saved) | set(now) if saved.get(k) != now.get(k))
        if diff:
            raise ValueError(f"{out} holds a run with a different config in {diff} (see {saved_path}); "
                             "use a new --out or the same settings")
    save_text_atomic(yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False), saved_path)
    return out


# ----------------------------------------------------------------------------- shared recipe sections


def check_field(name: str, ok: bool, rule: str, value: Any) -> None:
    """Raise ``ValueError("name must be rule, got value")`` unless ``ok``; :func:`build` prefixes the section."""
    if not ok:
        raise ValueError(f"{name} must be {rule}, got {value!r}")


@dataclasses.dataclass
class CostSection:
    """The CHOMP cost (Eq. 7) and collision test, in training and evaluation."""

    radius_sum: float
    epsilon: float

    def __post_init__(self):
        check_field("radius_sum", self.radius_sum >= 0, ">= 0", self.radius_sum)
        check_field("epsilon", self.epsilon > 0, "> 0", self.epsilon)


SCHEDULERS = ("plateau", "exponential", "none")


@dataclasses.dataclass
class TrainSection:
    """One training stage: epochs, minibatch, Adam learning rate and its per-epoch schedule."""

    epochs: int
    batch_size: int
    lr: float
    scheduler: str
    lr_decay: float

    def __post_init__(self):
        check_field("epochs", self.epochs >= 1, ">= 1", self.epochs)
        check_field("batch_size", self.batch_size >= 1, ">= 1", self.batch_size)
        check_field("lr", self.lr > 0, "> 0", self.lr)
        check_field("scheduler", self.scheduler in SCHEDULERS, f"one of {SCHEDULERS}", self.scheduler)
        check_field("lr_decay", 0 < self.lr_decay <= 1, "in (0, 1]", self.lr_decay)

    def make_scheduler(self):
        """The per-epoch schedule: the released plateau rule, ``lr *= lr_decay`` every epoch, or none."""
        if self.scheduler == "plateau":
            return reduce_on_plateau
        if self.scheduler == "exponential":
            return lambda optimizer: torch.optim.lr_scheduler.ExponentialLR(optimizer, gamma=self.lr_decay)
        return None


@dataclasses.dataclass
class GameSection(TrainSection):
    """Algorithm 1: the weights of both players' losses and the rule that picks the epoch."""

    cost_coeff: float
    forecaster_cost_coeff: float
    mle_coeff: float
    mle_loss: str
    objective: str
    through_planner: bool
    selection_metric: str
    constraint_tolerance: float

    def __post_init__(self):
        super().__post_init__()
        for name in ("cost_coeff", "forecaster_cost_coeff", "mle_coeff", "constraint_tolerance"):
            check_field(name, getattr(self, name) >= 0, ">= 0", getattr(self, name))
        check_field("mle_loss", self.mle_loss in FORECAST_LOSSES, " | ".join(FORECAST_LOSSES), self.mle_loss)
        check_field("objective", self.objective in ("paper", "released"), "'paper' or 'released'",
                    self.objective)
        check_field("selection_metric", self.selection_metric.split("/")[0] in ("planner", "forecaster"),
                    "'planner/<metric>' or 'forecaster/<metric>'", self.selection_metric)

    def weights(self, cost: CostSection) -> tuple[dict, dict]:
        """``(planner, forecaster)`` keyword arguments of ``SafePlannerLoss`` / ``AdvForecasterLoss``."""
        planner = dict(cost_coeff=self.cost_coeff, mle_coeff=self.mle_coeff, radius_sum=cost.radius_sum,
                       epsilon=cost.epsilon)
        return planner, {**planner, "cost_coeff": self.forecaster_cost_coeff, "mle_loss": self.mle_loss,
                         "through_planner": self.through_planner}


@dataclasses.dataclass
class LoggerSection:
    """Offline wandb logging."""

    wandb: bool
    project: str
