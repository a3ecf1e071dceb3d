"""A pipeline's run folder (``--out``): tied to one config, holding finished results under keys.

Re-running a pipeline into the same folder resumes it: every trainer continues from its last
checkpoint, and every finished result whose key still matches is reused. A key is the
:func:`~gtfp.config.digest` of everything the result depends on: the config minus the settings
that change no number (the config class's ``RUN_LOCAL``) plus whatever else the caller names (the
seed, the expert's closed-loop metrics, a scene's files).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from gtfp.atomic import DamagedArtifact, load_json, record_path, save_json_atomic
from gtfp.config import check_run_folder, digest, trained_settings

__all__ = ["load_results", "open_run_folder", "relative_to", "results_key", "save_results"]


def open_run_folder(cfg: Any) -> Path:
    """Create ``cfg.out``, or check it holds a run of the same trained settings; write its ``config.yaml``.

    The settings that may differ are the config's ``RUN_LOCAL`` (change no number) and
    ``EVALUATION`` (change what is evaluated, not what is trained: finished results are keyed on them).
    """
    return check_run_folder(cfg, cfg.out, (*cfg.RUN_LOCAL, *cfg.EVALUATION))


def results_key(cfg: Any, **parts: Any) -> str:
    """The key of a result that depends on ``cfg`` (minus its ``RUN_LOCAL`` settings) and ``parts``."""
    return digest({"config": trained_settings(cfg, cfg.RUN_LOCAL), **parts})


def load_results(path: str | os.PathLike, key: str) -> dict | None:
    """The results saved at ``path`` under ``key``; None when there are none, they belong to another
    key, or they are damaged (then they are recomputed, and a message names the file)."""
    path = Path(path)
    if not (path.exists() or record_path(path).exists()):
        return None
    try:
        saved = load_json(path)
    except DamagedArtifact as err:
        print(f"{err.path} is damaged ({err.why}); recomputing it", flush=True)
        return None
    return saved["results"] if isinstance(saved, dict) and saved.get("key") == key else None


def save_results(path: str | os.PathLike, key: str, results: dict) -> Path:
    """Save ``results`` at ``path`` under ``key`` (atomically)."""
    return save_json_atomic({"key": key, "results": results}, path)


def relative_to(out: str | os.PathLike, paths: list[str | os.PathLike]) -> list[str]:
    """``paths`` relative to the run folder ``out``, as ``results.json`` stores them (the folder may move)."""
    root = Path(out).resolve()
    return [str(Path(p).resolve().relative_to(root)) for p in paths]
