"""Checkpoint files and the process-wide RNG state they carry.

Checkpoints are written with :func:`gtfp.atomic.save_atomic` (a crash never leaves a half-written
file) and verified against their checksum record when loaded. RNG states are stored as tensors and plain Python values so every file loads with
``torch.load(weights_only=True)``.

Each checkpoint also records what its run was trained under (:mod:`gtfp.trainers.base`): the code's
:data:`STAGE_SCHEMA`, plain settings, and the :func:`tensor_digest` of its data and starting models.
"""
from __future__ import annotations

import hashlib
import os
import random
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

from gtfp.atomic import load_torch
from gtfp.modules.network_spec import build_network
from gtfp.config import digest

__all__ = ["STAGE_SCHEMA", "load_checkpoint", "load_network", "network_from", "capture_rng_state", "restore_rng_state", "tensor_digest"]

STAGE_SCHEMA = 1
"""What a training run trains, as this code defines it. Bump it whenever the same settings, data and
starting models would train something else (a loss, a network or the loop changed): every checkpoint
records it, and one written under another schema is never resumed or reused."""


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


def load_network(path: str | os.PathLike, player: str, into: nn.Module | None = None) -> nn.Module:
    """The network of ``player`` (``"forecaster"``, ``"planner"``, ...) a trainer's checkpoint at ``path`` holds,
    verified: loaded into ``into`` when given, else rebuilt from its spec (:func:`~gtfp.modules.network_spec.build_network`).

    No loss is rebuilt: a checkpoint keeps each trained network's ``state_dict`` and the config that shapes it.
    """
    return network_from(load_checkpoint(path), player, path, into)


def network_from(state: dict, player: str, path: str | os.PathLike, into: nn.Module | None = None) -> nn.Module:
    """:func:`load_network` from a checkpoint already loaded (``state``, read from ``path``)."""
    networks = state.get("networks")
    if not isinstance(networks, dict) or player not in networks:
        held = sorted(networks) if isinstance(networks, dict) else "none (written by an older gtfp)"
        raise KeyError(f"{path}: no {player!r} network; it holds {held}")
    entry = networks[player]
    if into is not None:
        into.load_state_dict(entry["state_dict"])
        return into
    if entry["spec"] is None:
        raise ValueError(f"{path}: the {player!r} network is not one gtfp can rebuild; build it and pass it as into=")
    return build_network(entry["spec"], entry["state_dict"])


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


def _leaf(tensor: torch.Tensor) -> list:
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    return [str(flat.dtype), list(tensor.shape), hashlib.sha1(flat.view(torch.uint8).numpy()).hexdigest()]


def tensor_digest(obj: torch.Tensor | TensorDictBase | Mapping[str, torch.Tensor]) -> str:
    """The :func:`gtfp.config.digest` of tensor contents: each tensor's dtype, shape and bytes, under its key
    for a TensorDict (with its batch size) or a state dict. How a checkpoint names its data and models.

    >>> w = torch.arange(6.0).reshape(2, 3)
    >>> tensor_digest({"w": w}) == tensor_digest({"w": w.clone()}) != tensor_digest({"w": 3 * w})
    True
    """
    if isinstance(obj, torch.Tensor):
        return digest(_leaf(obj))
    if isinstance(obj, TensorDictBase):
        leaves = {"/".join(key) if isinstance(key, tuple) else key: _leaf(value)
                  for key, value in obj.items(include_nested=True, leaves_only=True)}
        return digest({"batch_size": list(obj.batch_size), "leaves": leaves})
    return digest({str(key): _leaf(value) if isinstance(value, torch.Tensor) else value for key, value in obj.items()})
