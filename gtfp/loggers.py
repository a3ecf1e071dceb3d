"""The one way gtfp logs: a ``torchrl.record.loggers`` logger per stage, grouped per run folder.

:func:`make_logger` builds it with ``torchrl.record.loggers.get_logger`` from a
:class:`LoggerSection` (the ``logger:`` section of every recipe's YAML): wandb in offline mode
(the default), CSV or TensorBoard. Every stage of one pipeline is its own run, and the runs of a
pipeline are grouped: wandb's ``group`` is the run folder's name, ``job_type`` the stage. The run
id is kept in the stage's folder (``logger.json``), so a resumed stage continues its own run.
Scalars go through ``log_metrics``; :func:`log_media` adds figures, animations and tables
(wandb images, videos and tables; TensorBoard images; file paths as text elsewhere).
"""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import uuid
from pathlib import Path
from typing import Any, Mapping, Sequence

from gtfp.atomic import DamagedArtifact, load_json, save_json_atomic
from gtfp.config import check_field

__all__ = ["BACKENDS", "LoggerSection", "close_logger", "log_media", "make_logger", "run_group", "summary_scalars"]

BACKENDS = ("wandb", "csv", "tensorboard", "none")


@dataclasses.dataclass
class LoggerSection:
    """Where a recipe's metrics go.

    Attributes:
        backend: ``wandb`` (offline: ``wandb sync`` uploads later), ``csv``, ``tensorboard``
            (needs the ``tensorboard`` package) or ``none``.
        project: the wandb project.
    """

    backend: str
    project: str

    def __post_init__(self):
        check_field("backend", self.backend in BACKENDS, " | ".join(BACKENDS), self.backend)
        package = {"wandb": "wandb", "tensorboard": "tensorboard"}.get(self.backend)
        check_field("backend", package is None or importlib.util.find_spec(package) is not None,
                    f"a backend whose package is installed ({package} is not: pip install {package}, or use "
                    f"{' | '.join(b for b in BACKENDS if b != self.backend)})", self.backend)
        check_field("project", bool(self.project), "a non-empty name", self.project)


def _run_id(log_dir: Path) -> str:
    """The wandb id of the stage in ``log_dir``: created once, then reused by every resumed run."""
    path = log_dir / "logger.json"
    if path.exists():
        try:
            return load_json(path)["id"]
        except (DamagedArtifact, KeyError, TypeError) as err:
            print(f"{path} is damaged ({err}); the stage logs to a new run", flush=True)
    run_id = f"gtfp-{uuid.uuid4().hex[:16]}"
    save_json_atomic({"id": run_id}, path)
    return run_id


def make_logger(section: LoggerSection, log_dir: str | os.PathLike, *, exp_name: str, group: str, job_type: str,
                config: Mapping[str, Any] | None = None):
    """A torchrl ``Logger`` writing under ``log_dir`` (``None`` for ``backend: none``).

    Args:
        section: the recipe's logger section.
        log_dir: the stage's folder; wandb's offline run and its id live there.
        exp_name: the run's name, e.g. ``game-seed0``.
        group: the pipeline's name (its run folder's name).
        job_type: the stage, e.g. ``mle_forecaster``.
        config: hyper-parameters to record with the run.
    """
    if section.backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    if section.backend == "wandb":
        logger = get_logger("wandb", logger_name=str(log_dir), experiment_name=exp_name, wandb_kwargs=dict(
            offline=True, project=section.project, group=group, job_type=job_type, id=_run_id(log_dir),
            resume="allow", log_env_packages=False))
    elif section.backend == "tensorboard":
        try:
            logger = get_logger("tensorboard", logger_name=str(log_dir), experiment_name=exp_name)
        except ImportError as err:
            raise RuntimeError(f"logger.backend=tensorboard needs the tensorboard package ({err}); "
                               "pip install tensorboard, or use logger.backend=wandb|csv") from None
    else:
        logger = get_logger("csv", logger_name=str(log_dir), experiment_name=exp_name)
    if config is not None:
        logger.log_hparams(dict(config))
    return logger


def run_group(out: str | os.PathLike) -> str:
    """The logger group of the run folder ``out``: its name and an id made once and kept in it
    (``out/logger.json``), so two folders of one name never share a group and a moved folder keeps its own."""
    out = Path(out)
    return f"{out.name}-{_run_id(out).removeprefix('gtfp-')[:8]}"


def summary_scalars(tree: Mapping[str, Any], prefix: str) -> dict[str, float]:
    """The numbers of a nested result as flat scalars ``<prefix>/<key>/...``: a ``{mean, ci95, ...}`` summary
    as its mean (and ``.../ci95``), a bool as 0 / 1; strings, lists and ``None`` are left out."""
    out: dict[str, float] = {}
    for key, value in tree.items():
        name = f"{prefix}/{key}"
        if isinstance(value, Mapping) and "mean" in value and "ci95" in value:
            out.update({f"{name}{suffix}": float(value[field]) for field, suffix in (("mean", ""), ("ci95", "/ci95"))
                        if isinstance(value[field], (int, float))})
        elif isinstance(value, Mapping):
            out.update(summary_scalars(value, name))
        elif isinstance(value, (bool, int, float)):
            out[name] = float(value)
    return out


def log_media(logger, *, images: Mapping[str, str | os.PathLike] = (), videos: Mapping[str, str | os.PathLike] = (),
              tables: Mapping[str, tuple[Sequence[str], Sequence[Sequence[Any]]]] = ()) -> None:
    """Log figures (PNG paths), animations (GIF paths) and tables (``name -> (columns, rows)``) to the run."""
    if logger is None:
        return
    images, videos, tables = dict(images), dict(videos), dict(tables)
    kind = type(logger).__name__
    if kind == "WandbLogger":
        import wandb

        payload: dict[str, Any] = {name: wandb.Image(str(path)) for name, path in images.items()}
        payload.update({name: wandb.Video(str(path), format=Path(path).suffix.lstrip(".")) for name, path in videos.items()})
        payload.update({name: wandb.Table(columns=list(cols), data=[list(r) for r in rows])
                        for name, (cols, rows) in tables.items()})
        if payload:
            logger.experiment.log(payload)
        return
    if kind == "TensorboardLogger":
        import numpy as np
        from PIL import Image

        for name, path in images.items():
            logger.experiment.add_image(name, np.asarray(Image.open(path).convert("RGB")), dataformats="HWC")
    else:
        for name, path in images.items():
            logger.experiment.add_text(name, str(path))
    for name, path in videos.items():
        logger.experiment.add_text(name, str(path))
    for name, (cols, rows) in tables.items():
        logger.experiment.add_text(name, "\n".join(",".join(map(str, r)) for r in [cols, *rows]))


def close_logger(logger) -> None:
    """Finish the run (wandb writes its summary), if there is one."""
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "finish"):
        logger.experiment.finish()
