"""The one atomic writer, and the check that what it wrote is still whole when it is read back.

A file is written to a temporary sibling in its destination directory, flushed to disk and moved
into place with ``os.replace``, so a crash, a kill or a diverged run never leaves a half-written
file: the previous version stays readable until the new one is complete. Checkpoints, JSON,
reports, figures and animations all go through :func:`atomic_path`.

Every artifact written with :func:`write_atomic` (and the ``save_*`` helpers) also gets a
checksum record, a hidden sibling ``.<name>.sha256`` (:func:`record_path`) holding its size and
SHA-256. File and record change as a pair: the record first names both the new content and the
previous one, then the file is replaced, then the record drops the previous one, so a kill at any
instant leaves a file that verifies, the old version or the new. A directory of files written by
another library (a TensorDict memmap) is sealed with :func:`seal_directory`. The ``load_*``
helpers and :func:`verify` refuse a file that is missing, truncated, altered or without its
record with :class:`DamagedArtifact`, which names the path and what to delete; callers that can
rebuild the artifact catch it and recompute, so a damaged cache never turns into a silent wrong
result.

A write to a symlink replaces the file it points to, not the link; a destination that exists and is
not a regular file (a directory, a device such as ``/dev/full``, a fifo) is refused by name
(:func:`write_target`), never replaced. A write that fails (a full disk: torch's zip writer then says
``unexpected pos ...``) raises an ``OSError`` naming the destination, the writer's error as its cause.

:func:`plain_directory` refuses a folder another library wrote (a TensorDict memmap, a replay-buffer
dump) that holds anything but tensors, JSON and checksum records: a pickle there would run code on load.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

import torch

__all__ = [
    "DamagedArtifact",
    "WriteFailed",
    "atomic_path",
    "blocking_file",
    "plain_directory",
    "load_json",
    "load_torch",
    "record_path",
    "save_atomic",
    "save_json_atomic",
    "save_text_atomic",
    "seal_directory",
    "verify",
    "verify_directory",
    "write_atomic",
    "write_target",
]

SEAL = "gtfp-seal.json"
"""The file :func:`seal_directory` writes: every other file's size and SHA-256."""


class DamagedArtifact(RuntimeError):
    """A stored artifact is missing, truncated, altered or was never completed.

    Attributes:
        path: the damaged file or directory.
        why: what is wrong with it.
    """

    def __init__(self, path: str | os.PathLike, why: str, remedy: str | None = None) -> None:
        self.path, self.why, self.remedy = Path(path), why, remedy
        super().__init__(f"{self.path} is damaged: {why}; {remedy or f'delete {self.path} and re-run to rebuild it'}")

    def __reduce__(self):  # raised in a side process, it reaches this one whole (pickle)
        return type(self), (self.path, self.why, self.remedy)


_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
          (stat.S_ISFIFO, "a fifo"), (stat.S_ISSOCK, "a socket"))


class WriteFailed(OSError):
    """A write to ``path`` failed (a full disk, a read-only file system, a file where a folder should be);
    the message names the destination, ``errno`` and ``__cause__`` are the writer's."""


def _resolved(path: str | os.PathLike) -> Path:
    """``path``, or the file its symlinks lead to: a write replaces that file and keeps the link."""
    path = Path(path)
    if not path.is_symlink():
        return path
    try:
        return path.resolve()
    except (OSError, RuntimeError) as err:  # a symlink loop (RuntimeError before Python 3.13)
        raise ValueError(f"refusing to write {path}: its symlinks do not lead to a file ({err})") from None


def write_target(path: str | os.PathLike) -> Path:
    """The file a write to ``path`` replaces: ``path`` itself, or the file its symlinks point to.

    Raises ``ValueError`` naming ``path`` when that exists and is not a regular file (a directory, a
    device, a fifo): replacing it would destroy it, and writing into it is not what the caller asked.
    Call it early to fail before any work; every writer here calls it too.

    >>> write_target("/dev/null")
    Traceback (most recent call last):
    ...
    ValueError: refusing to write /dev/null: it is a character device, not a regular file
    """
    target = _resolved(path)
    try:
        mode = target.stat().st_mode
    except OSError:
        return target  # absent (or unreachable: creating it fails by name)
    if stat.S_ISREG(mode):
        return target
    kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
    via = f" (the target of the symlink {path})" if target != Path(path) else ""
    raise ValueError(f"refusing to write {target}{via}: it is {kind}, not a regular file")


def blocking_file(path: str | os.PathLike) -> Path | None:
    """The nearest existing ancestor of ``path`` that is not a directory (``/etc/passwd`` of
    ``/etc/passwd/x``): nothing can be created under it. None when there is none."""
    return next((p for p in Path(path).parents if p.exists() and not p.is_dir()), None)


def _write_failed(path: Path, err: BaseException) -> WriteFailed:
    """``err`` of a writer as an ``OSError`` naming ``path`` (errno kept: ENOSPC stays ENOSPC)."""
    blocker = blocking_file(path) if isinstance(err, (FileExistsError, NotADirectoryError)) else None
    if blocker is not None:
        reason = f"{blocker} is a file, not a directory"
    elif isinstance(err, OSError) and err.strerror:
        reason = err.strerror
    else:
        reason = (str(err).strip() or type(err).__name__).splitlines()[0]
        if "unexpected pos" in reason:  # torch's zip writer on a short write
            reason += " (a short write: is the file system full?)"
    failed = WriteFailed(f"could not write {path}: {reason}")
    failed.errno = getattr(err, "errno", None)
    return failed


def _make_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise _write_failed(path, err) from err


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """A temporary sibling of ``path`` (same suffix) to write to; it replaces ``path`` on success.

    For writers that want a file name rather than a stream (matplotlib's ``savefig``, animation
    writers). On an exception the temporary file is removed and ``path`` is left as it was. A symlink
    ``path`` writes through to its file; anything but a regular file is refused (:func:`write_target`);
    an ``OSError`` or ``RuntimeError`` of the writer (a full disk) is raised as an ``OSError`` naming
    ``path``, with the writer's error as its cause.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> target = Path(tempfile.mkdtemp()) / "note.txt"
        >>> with atomic_path(target) as tmp:
        ...     _ = tmp.write_text("done")
        >>> target.read_text(), sorted(p.name for p in target.parent.iterdir())
        ('done', ['note.txt'])
    """
    path = write_target(path)
    _make_parent(path)
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=path.suffix or ".tmp")
    except OSError as err:
        raise _write_failed(path, err) from err
    os.close(fd)
    tmp = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    tmp.chmod(0o666 & ~umask)  # what open() would give a new file, not mkstemp's owner-only 0600
    try:
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, (OSError, RuntimeError)) and not isinstance(err, (WriteFailed, DamagedArtifact)):
            raise _write_failed(path, err) from err
        raise


def record_path(path: str | os.PathLike) -> Path:
    """The checksum record of the artifact at ``path``: its hidden sibling ``.<name>.sha256`` (beside the
    file a symlink ``path`` points to, where :func:`write_atomic` wrote it)."""
    path = _resolved(path)
    return path.with_name(f".{path.name}.sha256")


def _read_record(path: Path) -> dict[str, Any] | None:
    try:
        record = json.loads(record_path(path).read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _accepted(record: dict[str, Any]) -> list[dict[str, Any]]:
    """The fingerprints (size, SHA-256) a record accepts: its own, and the previous one mid-write."""
    records = [record, *([record["previous"]] if isinstance(record.get("previous"), dict) else [])]
    return [{"size": r.get("size"), "sha256": r.get("sha256")} for r in records]


def _fingerprint(path: Path) -> dict[str, Any]:
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            sha.update(block)
    return {"size": path.stat().st_size, "sha256": sha.hexdigest()}


def write_atomic(path: str | os.PathLike, write: Callable[[BinaryIO], Any]) -> Path:
    """Call ``write(stream)`` on a binary stream whose bytes replace ``path`` atomically, with the
    file's size and checksum recorded next to it (:func:`verify` reads them).

    The record names the new content before the file is replaced, and keeps the previous content's
    fingerprint until it is, so no instant leaves a whole file that its record disowns.

    Examples:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "history.json"
        >>> _ = write_atomic(target, lambda f: f.write(b"[1]"))
        >>> _ = write_atomic(target, lambda f: f.write(b"[1, 2]"))
        >>> verify(target).read_text(), sorted(p.name for p in target.parent.iterdir())
        ('[1, 2]', ['.history.json.sha256', 'history.json'])
    """
    given, path = Path(path), write_target(path)
    record = _read_record(path)
    previous = _fingerprint(path) if record is not None and path.is_file() else None
    if previous not in _accepted(record or {}):  # only a whole file (a write cut off earlier included)
        previous = None
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            write(f)
        record = _fingerprint(tmp)
        _write_record(path, record if previous is None else {**record, "previous": previous})
    if previous is not None:
        _write_record(path, record)
    return given


def _write_record(path: Path, record: dict[str, Any]) -> None:
    with atomic_path(record_path(path)) as tmp:
        tmp.write_text(json.dumps(record))


def verify(path: str | os.PathLike, remedy: str | None = None) -> Path:
    """``path`` if it is whole: present, with its checksum record, of the recorded size and checksum
    (or, when a write was cut off before the file was replaced, of the previous ones it recorded).

    Raises :class:`DamagedArtifact` otherwise (``remedy`` replaces the default advice to delete it).
    """
    path = Path(path)
    if not path.is_file():
        raise DamagedArtifact(path, "the file is missing", remedy)
    record = _read_record(path)
    if record is None:
        raise DamagedArtifact(path, f"its checksum record {record_path(path).name} is missing or unreadable "
                                    "(the write never completed)", remedy)
    accepted = _accepted(record)
    size = path.stat().st_size
    if size not in [r["size"] for r in accepted]:
        raise DamagedArtifact(path, f"{size} bytes, {record.get('size')} were written", remedy)
    sha = _fingerprint(path)["sha256"]
    if {"size": size, "sha256": sha} not in accepted:
        raise DamagedArtifact(path, "its content differs from what was written (checksum mismatch)", remedy)
    return path


def save_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj, path)`` that either fully replaces ``path`` or leaves it untouched."""
    return write_atomic(path, lambda f: torch.save(obj, f))


def _non_finite(obj: Any, where: str = "") -> str | None:
    """The dotted path of the first NaN or infinite number in a JSON-able tree, or None."""
    if isinstance(obj, float) and (obj != obj or obj in (float("inf"), float("-inf"))):
        return where or "<root>"
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    for key, value in items:
        found = _non_finite(value, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def save_json_atomic(obj: Any, path: str | os.PathLike) -> Path:
    """Atomically write ``obj`` as JSON. A NaN or infinite number is refused, by name: JSON has none,
    and a non-finite metric is a bug to stop at, not a value to store.

    >>> import tempfile
    >>> save_json_atomic({"ade": {"mle": float("nan")}}, Path(tempfile.mkdtemp()) / "r.json")
    Traceback (most recent call last):
    ...
    ValueError: refusing to write .../r.json: ade.mle is nan, not a finite number
    """
    bad = _non_finite(obj)
    if bad is not None:
        value = obj
        for part in bad.split(".") if bad != "<root>" else ():
            value = value[int(part)] if isinstance(value, (list, tuple)) else value[part]
        raise ValueError(f"refusing to write {path}: {bad} is {value}, not a finite number")
    text = json.dumps(obj, indent=1, allow_nan=False)
    return write_atomic(path, lambda f: f.write(text.encode()))


def save_text_atomic(text: str, path: str | os.PathLike) -> Path:
    """Atomically write ``text`` (UTF-8): reports, configs."""
    return write_atomic(path, lambda f: f.write(text.encode()))


def load_json(path: str | os.PathLike, remedy: str | None = None) -> Any:
    """The JSON at ``path``, verified (:func:`verify`) first."""
    path = verify(path, remedy)
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise DamagedArtifact(path, f"not valid JSON ({err})", remedy) from None


def load_torch(path: str | os.PathLike, map_location: Any = "cpu", remedy: str | None = None) -> Any:
    """``torch.load(path, weights_only=True)``, verified (:func:`verify`) first."""
    path = verify(path, remedy)
    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:
        raise DamagedArtifact(path, f"torch.load failed ({err})", remedy) from None


def seal_directory(directory: str | os.PathLike) -> Path:
    """Record the size and checksum of every file under ``directory`` in its :data:`SEAL` file.

    For directories written by another library (e.g. ``TensorDict.memmap``): seal the finished
    directory before moving it into place, and :func:`verify_directory` it when reading it back.
    """
    directory = Path(directory)
    files = {str(p.relative_to(directory)): _fingerprint(p) for p in sorted(directory.rglob("*"))
             if p.is_file() and p.name != SEAL}
    save_json_atomic(files, directory / SEAL)
    return directory


def verify_directory(directory: str | os.PathLike, remedy: str | None = None) -> Path:
    """``directory`` if every file sealed by :func:`seal_directory` is there, whole; :class:`DamagedArtifact` if not."""
    directory = Path(directory)
    files = load_json(directory / SEAL, remedy)
    for name, record in files.items():
        path = directory / name
        if not path.is_file():
            raise DamagedArtifact(path, "the file is missing", remedy)
        if path.stat().st_size != record["size"] or _fingerprint(path)["sha256"] != record["sha256"]:
            raise DamagedArtifact(path, "its size or content differs from what was sealed", remedy)
    return directory


PLAIN_SUFFIXES = (".memmap", ".json", ".sha256")
"""What a TensorDict memmap gtfp reads may hold: memory-mapped tensors, JSON metadata, checksum records."""


def plain_directory(directory: str | os.PathLike, remedy: str) -> Path:
    """``directory`` if every file under it ends in one of :data:`PLAIN_SUFFIXES`.

    tensordict pickles a non-tensor field it cannot write as JSON (``other.pickle``, ``pickle.pkl``)
    and unpickles it on load, which can run any code; gtfp writes no such field, so a folder with
    one (or any other file) is refused with a ValueError naming the file, before anything reads it.
    """
    directory = Path(directory)
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.suffix not in PLAIN_SUFFIXES:
            raise ValueError(f"{path}: not a memory-mapped tensor, JSON or checksum file, refused because a "
                             f"pickled field could run code when loaded; {remedy}")
    return directory
