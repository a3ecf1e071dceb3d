"""Atomic checkpoint files and the process-wide RNG state they carry.

A checkpoint is written to a temporary file in its destination directory and moved into place with
``os.replace``, so a crash (or a diverged run) never leaves a half-written or missing file: the
previous checkpoint stays readable until the new one is complete. RNG states are stored as tensors
and plain Python values so every file loads with ``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import json
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

__all__ = ["save_atomic", "save_json_atomic", "save_text_atomic", "load_checkpoint", "capture_rng_state",
           "restore_rng_state"]


def _write_atomic(path: str | os.PathLike, write: Callable[[Any], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
    return path


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` that either fully replaces ``path`` or leaves it untouched.

    Examples:
        >>> import tempfile, torch
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "ckpt.pt"
        >>> _ = save_atomic({"w": torch.ones(2)}, path)
        >>> load_checkpoint(path)["w"]
        tensor([1., 1.])
    """
    return _write_atomic(path, lambda f: torch.save(obj, f))


def save_json_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """Atomically write ``obj`` as JSON (used for the plottable training history)."""
    return _write_atomic(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def save_text_atomic(text: str, path: str | os.PathLike) -> Path:
    """Atomically write ``text`` (UTF-8): reports, configs."""
    return _write_atomic(path, lambda f: f.write(text.encode()))


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict:
    """Load a checkpoint written by :func:`save_atomic` (``weights_only=True``: no arbitrary pickles)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise RuntimeError(f"checkpoint {path} could not be read: {err}") from err


def capture_rng_state() -> dict:
    """The global Python, NumPy, torch-CPU and (if initialised) CUDA generator states."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {
        "python": random.getstate(),
        "numpy": (kind, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict) -> None:
    """Inverse of :func:`capture_rng_state`.

    Examples:
        >>> s = capture_rng_state()
        >>> a = torch.rand(3)
        >>> restore_rng_state(s)
        >>> bool((torch.rand(3) == a).all())
        True
    """
    python = state["python"]
    random.setstate((python[0], tuple(python[1]), python[2]))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
