"""Checkpoint files and the process-wide RNG state they carry.

Checkpoints are written with :func:`gtfp.atomic.save_atomic` (a crash never leaves a half-written
file) and verified against their checksum record when loaded. RNG states are stored as tensors and plain Python values so every file loads with
``torch.load(weights_only=True)``.
"""
from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import torch

from gtfp.atomic import load_torch

__all__ = ["load_checkpoint", "capture_rng_state", "restore_rng_state"]


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict:
    """A checkpoint written by :func:`gtfp.atomic.save_atomic`, verified against its checksum record
    (``weights_only=True``: no arbitrary pickles).

    Raises FileNotFoundError when there is none and :class:`gtfp.atomic.DamagedArtifact` when it is
    truncated, altered or was never completed.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return load_torch(path, map_location=map_location)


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
