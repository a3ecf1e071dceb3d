"""The one atomic writer: every artifact gtfp writes appears whole or not at all.

A file is written to a temporary sibling in its destination directory, flushed to disk and moved
into place with ``os.replace``, so a crash, a kill or a diverged run never leaves a half-written
file: the previous version stays readable until the new one is complete. Checkpoints, JSON,
reports, figures and animations all go through :func:`atomic_path`.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

import torch

__all__ = ["atomic_path", "save_atomic", "save_json_atomic", "save_text_atomic", "write_atomic"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary sibling of ``path`` (same suffix) to write to; it replaces ``path`` on success.

    For writers that want a file name rather than a stream (matplotlib's ``savefig``, animation
    writers). On an exception the temporary file is removed and ``path`` is left as it was.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> target = Path(tempfile.mkdtemp()) / "note.txt"
        >>> with atomic_path(target) as tmp:
        ...     _ = tmp.write_text("done")
        >>> target.read_text(), sorted(p.name for p in target.parent.iterdir())
        ('done', ['note.txt'])
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix or ".tmp")
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> Path:
    """Call ``write(stream)`` on a binary stream whose bytes replace ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            write(f)
    return Path(path)


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` that either fully replaces ``path`` or leaves it untouched."""
    return write_atomic(path, lambda f: torch.save(obj, f))


def save_json_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """Atomically write ``obj`` as JSON."""
    return write_atomic(path, lambda f: f.write(json.dumps(obj, indent=1).encode()))


def save_text_atomic(text: str, path: str | os.PathLike) -> Path:
    """Atomically write ``text`` (UTF-8): reports, configs."""
    return write_atomic(path, lambda f: f.write(text.encode()))
