"""Typed configs on OmegaConf structured configs, and the run folder that is tied to one config.

A recipe describes its config as nested dataclasses whose values live in its YAML (BenchMARL's
style): :func:`load_config` merges ``OmegaConf.structured(cls)`` with the YAML, then with the
YAML's ``quick:`` overrides when asked, then with ``section.field=value`` overrides from the
command line, and builds the dataclasses with ``OmegaConf.to_object`` so that every
``__post_init__`` check runs. Unknown, missing or mistyped fields, malformed YAML and malformed
overrides all fail before any work starts, with a message that names the file or override and the
full key (``game.cost_coeff``). Interpolations (``${cost.radius_sum}``) resolve there too;
``${add:a,b}`` sums numbers.

:func:`check_run_folder` keeps a run folder tied to the settings that its artifacts depend on,
:func:`lock_run_folder` keeps it to one run at a time, and :func:`digest` is the one short hash of a
JSON-able value that names caches and result keys.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import math
import os
import socket
from pathlib import Path
from typing import Any, Iterator, Sequence, TypeVar

import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from gtfp.atomic import DamagedArtifact, blocking_file, save_text_atomic, verify

__all__ = ["LOCK", "changed_fields", "check_field", "check_number", "check_run_folder", "config_dict", "digest",
           "load_config", "lock_run_folder", "trained_settings"]

T = TypeVar("T")

if not OmegaConf.has_resolver("add"):
    OmegaConf.register_resolver("add", lambda *values: sum(values))


def check_field(name: str, ok: bool, rule: str, value: Any) -> None:
    """Raise ``ValueError("name must be rule, got value")`` unless ``ok``; :func:`load_config` adds the section."""
    if not ok:
        raise ValueError(f"{name} must be {rule}, got {value!r}")


def check_number(name: str, value: float, *, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> None:
    """A finite number within ``[low, high]`` (``(low, ...`` when ``low_open``, ``..., high)`` when ``high_open``).

    ``inf`` and ``nan`` are never accepted, so a value meant to be finite fails before any work.

    >>> check_number("lr", 1e-3, low=0, low_open=True)
    >>> check_number("lr", float("inf"), low=0, low_open=True)
    Traceback (most recent call last):
    ...
    ValueError: lr must be a finite number > 0, got inf
    """
    rules = []
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if low is not None:
        rules.append(f"{'>' if low_open else '>='} {low:g}")
        ok = ok and (value > low if low_open else value >= low)
    if high is not None:
        rules.append(f"{'<' if high_open else '<='} {high:g}")
        ok = ok and (value < high if high_open else value <= high)
    check_field(name, ok, " and ".join(["a finite number", *rules]).replace("number and", "number"), value)


def _first_line(err: Exception) -> str:
    return str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__


def _omegaconf_error(err: OmegaConfBaseException) -> str:
    """``full.key: message`` from an OmegaConf error (its own text repeats the key on later lines)."""
    key = getattr(err, "full_key", None)
    return f"{key}: {_first_line(err)}" if key else _first_line(err)


def _locate(node: DictConfig, path: str) -> str | None:
    """The dotted path of the innermost section of ``node`` whose ``__post_init__`` rejects it."""
    for key in node:
        child = node._get_node(key)
        if isinstance(child, DictConfig) and OmegaConf.get_type(child) not in (None, dict):
            found = _locate(child, f"{path}.{key}" if path else str(key))
            if found is not None:
                return found
    try:
        OmegaConf.to_object(node)
    except ValueError:
        return path
    return None


def _missing_section(cfg: DictConfig, key: str) -> str | None:
    """The first section on the way to ``key`` that the YAML leaves out: OmegaConf cannot set a field
    inside one (it fails with an ``AttributeError``)."""
    node, parts = cfg, key.split(".")
    for i, part in enumerate(parts[:-1]):
        if not isinstance(node, DictConfig):
            return None
        if OmegaConf.is_missing(node, part):
            return ".".join(parts[: i + 1])
        node = node._get_node(part, validate_access=False)
    return None


def _build(cls: type[T], cfg: DictConfig, path: Path, sources: dict[str, str]) -> T:
    """``OmegaConf.to_object`` with errors naming where the offending value came from.

    ``sources`` maps the full keys set by ``quick:`` entries and overrides to their description;
    any other key's value came from the YAML at ``path``.
    """
    try:
        missing = sorted(OmegaConf.missing_keys(cfg))
        if missing:
            raise ValueError(f"{path}: missing field(s) {missing}")
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or ""
        raise ValueError(f"{sources.get(key, str(path))}: {_omegaconf_error(err)}") from None
    except ValueError as err:
        if str(err).startswith(f"{path}: missing"):
            raise
        section = _locate(cfg, "")
        node = OmegaConf.select(cfg, section) if section else cfg
        message = str(err).removeprefix(f"{OmegaConf.get_type(node).__name__}.")  # a class that names itself
        key = f"{section}.{message}" if section else message
        field = key.split(" ", 1)[0]
        parts = field.split(".")  # the field, or the section an override set whole ({eth: [...]})
        source = next((sources[f] for f in (".".join(parts[:i]) for i in range(len(parts), 0, -1)) if f in sources),
                      str(path))
        raise ValueError(f"{source}: {key}") from None


def load_config(cls: type[T], path: str | Path, overrides: Sequence[str] = (), *, quick: bool = False) -> T:
    """The ``cls`` config of the YAML at ``path``, with its ``quick:`` overrides when ``quick``, then ``overrides``.

    Raises ``ValueError`` naming the file, the ``quick:`` entry or the override, and the full key.

    >>> import dataclasses, tempfile
    >>> @dataclasses.dataclass
    ... class Train:
    ...     lr: float
    ...     epochs: int
    ...     final_lr: float
    ...     def __post_init__(self):
    ...         check_number("lr", self.lr, low=0, low_open=True)
    >>> path = Path(tempfile.mkdtemp()) / "train.yaml"
    >>> _ = path.write_text("lr: 1e-3\\nepochs: 5\\nfinal_lr: ${lr}\\nquick: {epochs: 1}\\n")
    >>> load_config(Train, path, ["lr=0.01"], quick=True)
    Train(lr=0.01, epochs=1, final_lr=0.01)
    >>> load_config(Train, path, ["lr=-1"])
    Traceback (most recent call last):
    ...
    ValueError: override 'lr=-1': lr must be a finite number > 0, got -1.0
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"--config: no such file {path}")
    try:
        values = OmegaConf.load(path)
    except (yaml.YAMLError, OmegaConfBaseException) as err:
        raise ValueError(f"{path}: {err}") from None
    if not isinstance(values, DictConfig):
        raise ValueError(f"{path}: expected a mapping at the top level")
    quick_overrides = values.pop("quick", None) or {}
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(cls), values)
    except OmegaConfBaseException as err:
        raise ValueError(f"{path}: {_omegaconf_error(err)}") from None
    items = [(f"{path} (quick: {key})", str(key), value) for key, value in quick_overrides.items()] if quick else []
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ValueError(f"override {item!r}: expected section.field=value")
        try:
            value = OmegaConf.from_dotlist([f"value={raw}"]).value if raw else ""
        except (yaml.YAMLError, OmegaConfBaseException) as err:
            raise ValueError(f"override {item!r}: malformed value ({_first_line(err)})") from None
        items.append((f"override {item!r}", key, value))
    for where, key, value in items:
        section = _missing_section(cfg, key)
        if section is not None:
            source = "" if where.startswith(str(path)) else f" from {path}"
            raise ValueError(f"{where}: section {section} is missing{source}, so {key} cannot be set (a --config "
                             "file gives every section: start from a copy of the recipe's YAML)")
        try:
            OmegaConf.update(cfg, key, value, merge=True)
        except (OmegaConfBaseException, ValueError) as err:  # ValueError: a list index that is not a number
            raise ValueError(f"{where}: {_omegaconf_error(err)}") from None
    return _build(cls, cfg, path, {key: where for where, key, _ in items})


def config_dict(cfg: Any) -> dict:
    """A config dataclass as plain nested dicts and lists (tuples become lists), JSON- and YAML-ready."""
    return json.loads(json.dumps(OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)))


def digest(obj: Any) -> str:
    """A short stable hash of a JSON-able value: the one key of caches and finished results.

    >>> digest({"b": 1, "a": [1, 2]}) == digest({"a": [1, 2], "b": 1})
    True
    """
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _flatten(values: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(values, dict):
        out: dict[str, Any] = {}
        for key, value in values.items():
            out.update(_flatten(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: values}


def changed_fields(saved: dict, now: dict) -> list[str]:
    """Each dotted field whose value differs between two config dicts, with both values.

    >>> changed_fields({"game": {"lr": 0.1, "epochs": 2}}, {"game": {"lr": 0.5, "epochs": 2}})
    ['game.lr (saved 0.1, now 0.5)']
    """
    old, new = _flatten(saved), _flatten(now)
    return [f"{k} (saved {old.get(k, '<absent>')!r}, now {new.get(k, '<absent>')!r})"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def trained_settings(cfg: Any, run_local: Sequence[str]) -> dict:
    """The config's fields minus the top-level ones in ``run_local``: what trained artifacts depend on."""
    return {k: v for k, v in config_dict(cfg).items() if k not in run_local}


LOCK = ".lock"
"""The lock file of a run folder (:func:`lock_run_folder`): it holds the holder's pid and host."""


def _make_folder(folder: Path, flag: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise ValueError(f"{flag} {folder} is a file, not a run folder") from None
    except OSError as err:
        blocker = blocking_file(folder)
        why = f"{blocker} is a file, not a directory" if blocker is not None else err.strerror or str(err)
        raise ValueError(f"{flag} {folder}: cannot create the run folder ({why})") from None


@contextlib.contextmanager
def lock_run_folder(folder: str | Path, flag: str = "--out") -> Iterator[Path]:
    """``folder`` (created if needed) held by this process for the block: two runs into one folder
    at once would mix their checkpoints, logs and results.

    The lock is ``fcntl.flock`` on ``<folder>/.lock`` (:data:`LOCK`), which names its holder; the
    kernel drops it when the holder exits, however it exits, so runs one after another need no care.
    A second process fails at once with a ``ValueError`` naming the folder (``flag``: how the user
    gave it) and the holder. Only the driver takes it: its Ray tasks and worker processes write into
    the folder without it.
    """
    folder = Path(folder)
    _make_folder(folder, flag)
    try:
        fd = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        raise ValueError(f"{flag} {folder}: cannot open its lock file {folder / LOCK} ({err.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 256, 0).decode(errors="replace").strip() or "another process"
            raise ValueError(f"{flag} {folder} is in use by {holder} (see {folder / LOCK}); wait for that run "
                             f"to end or give another {flag}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        try:
            yield folder
        finally:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)


def check_run_folder(cfg: Any, out: str | Path, run_local: Sequence[str]) -> Path:
    """Create ``out`` or check that it holds a run of the same trained settings; write ``config.yaml``.

    Top-level fields named in ``run_local`` may differ between runs into one folder (nothing
    trained depends on them); any other difference is an error naming each differing field with
    its saved and current value, as is a damaged ``config.yaml``. With ``cfg.retrain`` (the
    pipelines' opt-in) both are announced instead and ``config.yaml`` takes the current settings.
    It is a convenience, an early message for the whole run: the guard is each stage, which checks
    its checkpoint's own record (:mod:`gtfp.trainers.base`) and refuses, or with ``retrain``
    retrains, one trained under other settings or data, with or without ``config.yaml``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a run folder")
    saved_path = out / "config.yaml"
    now = trained_settings(cfg, run_local)
    retrain = bool(getattr(cfg, "retrain", False))
    if saved_path.exists():
        remedy = ("use a new --out, or re-run with retrain=true to write it from the current settings (each stage "
                  "checks its own checkpoint and then retrains one trained under other settings)")
        try:
            verify(saved_path, remedy)
            try:
                saved = yaml.safe_load(saved_path.read_text())
            except yaml.YAMLError as err:
                raise DamagedArtifact(saved_path, f"not valid YAML ({_first_line(err)})", remedy) from None
            if not isinstance(saved, dict):
                raise DamagedArtifact(saved_path, "it does not hold a config", remedy)
        except DamagedArtifact as err:
            if not retrain:
                raise
            print(f"{err.path} is damaged ({err.why}); retrain=true: writing it from the current settings", flush=True)
            saved = now
        diff = changed_fields({k: v for k, v in saved.items() if k not in run_local}, now)
        if diff and not retrain:
            raise ValueError(f"{out} holds a run with different trained settings: {'; '.join(diff)} "
                             f"(see {saved_path}); use a new --out, the same settings, or retrain=true to retrain "
                             "the stages they change")
        if diff:
            print(f"retrain=true: {out} held a run with other trained settings ({'; '.join(diff)}); every stage "
                  "trained under them is trained again", flush=True)
    save_text_atomic(yaml.safe_dump(config_dict(cfg), sort_keys=False), saved_path)
    return out

