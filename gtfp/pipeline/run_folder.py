"""A pipeline's run folder (``--out``): tied to one config, holding finished results under keys.

Re-running a pipeline into the same folder resumes it: every trainer continues from its last
checkpoint, and every finished result whose key still matches is reused. A key is the
:func:`~gtfp.config.digest` of everything the result depends on: the code's :data:`RESULTS_SCHEMA`,
the config minus the settings that change no number (the config class's ``RUN_LOCAL``) plus
whatever else the caller names (the seed, the expert's closed-loop metrics, a scene's files).

A result about to be reused is checked against itself first (:func:`check_results`): a file edited
by hand, its checksum record recomputed, is refused rather than published.
"""
from __future__ import annotations

import contextlib
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping

from gtfp.atomic import DamagedArtifact, load_json, record_path, save_json_atomic
from gtfp.config import check_run_folder, digest, lock_run_folder, trained_settings
from gtfp.loggers import run_group
from gtfp.model_ids import FORECASTS, MODELS, PLANS

__all__ = ["CASES_KEY", "REPLAY_SET", "RESULTS_SCHEMA", "InconsistentResults", "check_results", "load_results",
           "open_run_folder", "relative_to", "results_key", "save_results"]

RESULTS_SCHEMA = 4
"""The version of what finished results hold and how they are computed; part of every result key.

Bump it with every change that would change a saved result (a number, a field, how a path is
stored): results saved by older code then match no key and are recomputed instead of reused.
2: plot paths relative to the run folder, the schema in the keys. 3: the Cost-Planner, per-case
closed-loop outcomes (:data:`CASES_KEY`), path length and jerk. 4: an ablation's game on every closed-loop
case set (the stress suite too), its shared planners' outcomes the main game's.
"""
CASES_KEY = "closed_loop_cases"
"""A seed entry's ``{set: {policy: letters}}``: each closed-loop case's outcome
(:func:`gtfp.eval.attribution.encode_events`), what paired comparisons read; kept out of the seeds' summary."""

REPLAY_SET = "replay"
"""The :data:`CASES_KEY` set of an ETH-UCY scene's episodes among replayed pedestrians (rows: ``closed_loop_replay``)."""

RATES = ("success", "collision", "timeout")
"""The closed-loop outcomes: every episode ends in exactly one (``<outcome>_rate`` fields)."""


class InconsistentResults(ValueError):
    """A saved result disagrees with itself or with the run (edited by hand, or written by broken code).

    Attributes:
        path: the results file.
        field: the dotted field that disagrees.
        why: how.
    """

    def __init__(self, path: str | os.PathLike, field: str, why: str) -> None:
        self.path, self.field, self.why = Path(path), field, why
        super().__init__(f"{self.path}: {field}: {why}; refusing to reuse it (delete {self.path} to recompute it)")

    def __reduce__(self):  # Ray sends a task's exception back pickled
        return type(self), (self.path, self.field, self.why)


@contextlib.contextmanager
def open_run_folder(cfg: Any) -> Iterator[Path]:
    """``cfg.out`` for the block (``with open_run_folder(cfg) as out:``), held against other processes:
    created, or checked to hold a run of the same trained settings; its ``config.yaml`` written.

    The settings that may differ are the config's ``RUN_LOCAL`` (change no number) and
    ``EVALUATION`` (change what is evaluated, not what is trained: finished results are keyed on them).
    A second process into the same folder while the block runs fails at once, naming the holder
    (:func:`~gtfp.config.lock_run_folder`); the block's own Ray tasks write into it freely. The folder's
    logger group (:func:`~gtfp.loggers.run_group`) is made here, by the holder, so every task reads the same.
    """
    with lock_run_folder(cfg.out) as out:
        check_run_folder(cfg, out, (*cfg.RUN_LOCAL, *cfg.EVALUATION))
        run_group(out)
        yield out


def results_key(cfg: Any | None, **parts: Any) -> str:
    """The key of a result made by this code (:data:`RESULTS_SCHEMA`) that depends on ``cfg`` (minus its
    ``RUN_LOCAL`` settings; None: on no config) and ``parts``."""
    config = {} if cfg is None else {"config": trained_settings(cfg, cfg.RUN_LOCAL)}
    return digest({"schema": RESULTS_SCHEMA, **config, **parts})


def load_results(path: str | os.PathLike, key: str | Callable[[], str], *,
                 episodes: Mapping[str, int] | None = None, windows: int | None = None) -> dict | None:
    """The results saved at ``path`` under ``key``, checked by :func:`check_results` (``episodes``,
    ``windows``: what the run asks for); None when there are none, they belong to another key, or
    they are damaged (then they are recomputed, and a message names the file). A callable ``key`` is
    computed only where there are results to check (what it depends on may still be in the making).

    Raises :class:`InconsistentResults` when they disagree with themselves or the run.
    """
    path = Path(path)
    if not (path.exists() or record_path(path).exists()):
        return None
    try:
        saved = load_json(path)
    except DamagedArtifact as err:
        print(f"{err.path} is damaged ({err.why}); recomputing it", flush=True)
        return None
    if not (isinstance(saved, dict) and saved.get("key") == (key() if callable(key) else key)):
        return None
    check_results(saved["results"], path, episodes=episodes, windows=windows)
    return saved["results"]


def save_results(path: str | os.PathLike, key: str, results: dict) -> Path:
    """Save ``results`` at ``path`` under ``key`` (atomically)."""
    return save_json_atomic({"key": key, "results": results}, path)


def relative_to(out: str | os.PathLike, paths: list[str | os.PathLike]) -> list[str]:
    """``paths`` relative to the run folder ``out``, as ``results.json`` stores them (the folder may move)."""
    root = Path(out).resolve()
    return [str(Path(p).resolve().relative_to(root)) for p in paths]


def _closed_loop_rows(tree: Any, field: tuple[str, ...] = ()) -> Iterator[tuple[tuple[str, ...], Mapping]]:
    """Every closed-loop metrics row of ``tree`` (a mapping with ``success_rate``) and its field."""
    if isinstance(tree, Mapping):
        if "success_rate" in tree:
            yield field, tree
            return
        for key, value in tree.items():
            yield from _closed_loop_rows(value, (*field, str(key)))


def check_results(results: Mapping[str, Any], path: str | os.PathLike, *, episodes: Mapping[str, int] | None = None,
                  windows: int | None = None) -> None:
    """Refuse results that disagree with themselves or with the run (:class:`InconsistentResults`).

    * every closed-loop row (a mapping with ``success_rate``): its outcome rates are whole numbers of
      its episodes that sum to 1, and with ``episodes`` (``{case set: count}``) its episode count is
      its case set's (the last key of its field that names a set; ``standard`` when none does);
    * every test entry (the results and each ablation, when they hold a ``cost`` matrix): it holds a
      number for every plan x forecast of ``cost`` and ``collision_rate`` and every model of ``ade`` and
      ``fde`` (what the claims are read from), an ETH-UCY entry's ``cost`` and ``collision_rate`` are its open-loop result's, and its test windows number
      ``windows`` (by default the results' ``num_windows.test``, when they have one);
    * every per-case record (:data:`CASES_KEY`) holds one outcome letter per case of its set, with as many
      collisions as its closed-loop row (``closed_loop`` for the standard set, ``closed_loop_replay`` for
      :data:`REPLAY_SET`, ``closed_loop_stress.<set>``);
    * every plot path lies inside the run folder (relative, as :func:`relative_to` stores it).
    """
    for field, row in _closed_loop_rows(results):
        name = ".".join(field)
        missing = [k for k in (*(f"{r}_rate" for r in RATES), "episodes") if k not in row]
        if missing:
            raise InconsistentResults(path, name, f"no {', '.join(missing)}")
        rates, count = [row[f"{r}_rate"] for r in RATES], row["episodes"]
        if not (all(isinstance(v, (int, float)) for v in rates) and isinstance(count, int) and count > 0):
            raise InconsistentResults(path, name, f"rates {rates} of {count!r} episodes are not numbers and a count")
        total = sum(rates)
        if not math.isclose(total, 1.0, abs_tol=1e-6):
            raise InconsistentResults(path, name, " + ".join(f"{r} {v}" for r, v in zip(RATES, rates))
                                      + f" = {total}, not 1")
        for outcome, rate in zip(RATES, rates):
            if not (0 <= rate <= 1 and math.isclose(rate * count, round(rate * count), abs_tol=1e-6)):
                raise InconsistentResults(path, name, f"{outcome} {rate} is not a whole number of its {count} episodes")
        case_set = next((k for k in reversed(field) if k in (episodes or {})), "standard")
        if episodes and case_set in episodes and count != episodes[case_set]:
            raise InconsistentResults(path, name, f"{count} episodes, but the run's {case_set} case set has "
                                      f"{episodes[case_set]}")
    expected = windows if windows is not None else results.get("num_windows", {}).get("test")
    entries = {"": results, **{f"ablations.{n}.": e for n, e in results.get("ablations", {}).items()}}
    for prefix, entry in entries.items():
        if "cost" not in entry:
            continue
        try:
            count = entry["open_loop"]["windows"] if "open_loop" in entry else entry["windows"]
            for field in ("cost", "collision_rate"):
                for plan in PLANS:
                    for forecast in FORECASTS:
                        float(entry[field][plan][forecast])
            for field in ("ade", "fde"):
                for model in MODELS:
                    float(entry[field][model])
        except (KeyError, TypeError, ValueError) as err:
            raise InconsistentResults(path, prefix.rstrip(".") or "results", f"lacks a field or holds a wrong one "
                                      f"({type(err).__name__}: {err})") from None
        if "open_loop" in entry:
            for field in ("cost", "collision_rate"):
                if entry[field] != entry["open_loop"][field]:
                    raise InconsistentResults(path, f"{prefix}{field}", f"differs from {prefix}open_loop.{field}")
        if expected is not None and count != expected:
            raise InconsistentResults(path, f"{prefix}windows", f"{count} test windows, but the run has {expected}")
    for prefix, entry in entries.items():
        for case_set, policies in entry.get(CASES_KEY, {}).items():
            rows = (entry.get("closed_loop", {}) if case_set == "standard"
                    else entry.get("closed_loop_replay", {}) if case_set == REPLAY_SET
                    else entry.get("closed_loop_stress", {}).get(case_set, {}))
            for policy, letters in policies.items():
                name = f"{prefix}{CASES_KEY}.{case_set}.{policy}"
                row = rows.get(policy)
                if not isinstance(letters, str) or row is None:
                    raise InconsistentResults(path, name, "is not an outcome string beside a closed-loop row")
                if len(letters) != row["episodes"] or set(letters) - set("SCT") or not math.isclose(
                        letters.count("C"), row["collision_rate"] * row["episodes"], abs_tol=1e-6):
                    raise InconsistentResults(path, name, f"{len(letters)} outcomes with {letters.count('C')} "
                                              f"collisions, but its row has {row['episodes']} episodes at collision "
                                              f"rate {row['collision_rate']}")
    for plot in results.get("plots", []):
        if Path(plot).is_absolute() or ".." in Path(plot).parts:
            raise InconsistentResults(path, "plots", f"{plot} is not a path inside the run folder")
