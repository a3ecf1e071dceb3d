"""A game recipe's seeds (and ETH-UCY's scene x seed pairs) as Ray tasks, gathered in order.

Each task is one call of the recipe's per-seed function (``run_seed``, ``run_scene``) with the
arguments the sequential loop would pass, so its results are the sequential ones: it runs with
the torch thread count it was given (``num_cpus``, declared to Ray), and every stage trains from
its seed and inputs only (:mod:`gtfp.pipeline.training`). The function goes into Ray's object
store once, with what it binds (the CrowdNav demonstration windows): every node fetches one copy,
whatever its file system.

A task whose worker dies (a node lost, a killed process) is run again, up to :data:`RETRIES`
times, and resumes from what its folder holds: every stage continues from its ``last.pt`` and
every finished result is reused by key (:mod:`gtfp.pipeline.run_folder`). That needs the run
folder on a file system the nodes share; a Python exception in a task is not retried (it would
fail again) and stops the sweep. The driver holds the run folder's lock for the whole sweep
(:func:`~gtfp.pipeline.run_folder.open_run_folder`); tasks write into the folder without taking it,
so a sweep never waits on itself while another invocation into the same folder is refused. Progress is one line per task whenever its stage or epoch
changes, read from the ``history.json`` its stages write.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from gtfp.cluster import check_fits

__all__ = ["RETRIES", "SweepTask", "run_sweep", "stage_progress"]

RETRIES = 3
"""Times a task is run again after its worker died."""


@dataclasses.dataclass(frozen=True)
class SweepTask:
    """One call of the sweep's function.

    Attributes:
        label: how progress names it (``"seed 1"``, ``"zara1, seed 0"``).
        folder: where its stages write (``<out>/seed_<n>``): progress reads it.
        kwargs: its arguments (the seed, ...).
    """

    label: str
    folder: Path
    kwargs: dict[str, Any]


def _run(fn: Callable[..., Any], **kwargs: Any) -> Any:
    """A task: ``fn(**kwargs)`` with as many torch threads as the CPUs Ray gave it."""
    import ray

    torch.set_num_threads(max(1, int(ray.get_runtime_context().get_assigned_resources().get("CPU", 1))))
    return fn(**kwargs)


def stage_progress(folder: str | Path) -> tuple[str, int] | None:
    """``(stage, epoch)`` of the stage in ``folder`` that wrote its history last; None before any."""
    histories = sorted(Path(folder).glob("*/history.json"), key=lambda p: p.stat().st_mtime_ns)
    for path in reversed(histories):
        try:
            return path.parent.name, int(json.loads(path.read_text())[-1]["epoch"])
        except (OSError, ValueError, LookupError, TypeError):
            continue
    return None


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{seconds:02d}"


def _original(err: Exception) -> Exception:
    """The task's own exception inside Ray's wrapper (so the recipe reports it as it would sequentially)."""
    cause = getattr(err, "cause", None)
    return cause if isinstance(cause, Exception) else err


def run_sweep(fn: Callable[..., Any], tasks: Sequence[SweepTask], *, num_cpus: int,
              poll_s: float = 5.0) -> list[Any]:
    """``[fn(**task.kwargs) for task in tasks]``, each call a Ray task of ``num_cpus`` CPUs.

    Needs a connected Ray cluster (:func:`gtfp.cluster.ray_cluster`). ``fn`` may be a closure or a
    function of the recipe's ``__main__`` (Ray sends it by value). Raises the first task's exception, or a
    ``RuntimeError`` naming the task whose worker died more than :data:`RETRIES` times; re-running
    the same command then resumes every task.
    """
    import ray

    check_fits(num_cpus, 1, f"num_threads={num_cpus} (the CPUs of each --ray task)")
    remote = ray.remote(num_cpus=num_cpus, max_retries=RETRIES, retry_exceptions=False)(_run)
    fn_ref = ray.put(fn)
    start = time.perf_counter()
    pending = {remote.options(name=f"gtfp {task.label}").remote(fn_ref, **task.kwargs): i
               for i, task in enumerate(tasks)}
    results: list[Any] = [None] * len(tasks)
    shown: dict[int, tuple[str, int] | None] = {}
    print(f"{len(tasks)} Ray tasks of {num_cpus} CPU(s) on a cluster of {ray.cluster_resources().get('CPU', 0):g}",
          flush=True)
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=poll_s)
        for ref in ready:
            i = pending.pop(ref)
            try:
                results[i] = ray.get(ref)
            except ray.exceptions.RayTaskError as err:
                raise _original(err) from None
            except ray.exceptions.RayError as err:
                raise RuntimeError(f"{tasks[i].label}: its Ray worker died ({type(err).__name__}) and its {RETRIES} "
                                   "retries are spent; re-running the same command resumes it") from None
            print(f"{tasks[i].label}: done ({_clock(time.perf_counter() - start)})", flush=True)
        for i in pending.values():
            now = stage_progress(tasks[i].folder)
            if now is not None and now != shown.get(i):
                shown[i] = now
                print(f"{tasks[i].label}: {now[0]} epoch {now[1]} ({_clock(time.perf_counter() - start)})", flush=True)
    return results
