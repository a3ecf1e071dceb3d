"""Stages that wait on nothing still running, in a second process beside the main chain of stages.

A seed's training is a chain, the MLE-Forecaster, then the Nom-Planner, then the game, with side
branches that only read what the chain has finished: the Cost-Planner, the risk-aware planners and
the ablation games (from the Nom-Planner on), and the expert's closed loop (from nothing). With one
torch thread per stage (``num_threads: 1``, the fastest on a small CPU and the thread count every
number was measured under) the chain leaves the other CPUs idle. :class:`StagePool` runs the side
branches there, each in a spawned process of the chain's thread count. A stage's result depends on
its seed and inputs only (the seeding rule of :mod:`gtfp.pipeline.training`), so a side stage computes
in its process what it would compute in this one: the pool changes when work runs, never what it gives.

With no workers (one CPU, or a Ray task, whose CPUs are its own) a submitted stage runs in this process
when its result is first asked for, so the stages run in the order the caller reads them.
"""
from __future__ import annotations

import collections
import concurrent.futures
import dataclasses
import functools
import multiprocessing
import threading
from typing import Any, Callable, Generic, TypeVar

import torch
from tensordict import TensorDictBase

from gtfp.threads import cpu_count

__all__ = ["Deferred", "StagePool", "shared", "side_workers"]

T = TypeVar("T")


def side_workers(requested: int, threads: int) -> int:
    """The side processes a run gets: ``requested``, or with -1 one per ``threads`` CPUs this process may use
    beyond the chain's own ``threads`` (none on a 1-CPU machine or share)."""
    if requested >= 0:
        return requested
    return max(0, cpu_count() // threads - 1)


class Deferred(Generic[T]):
    """``fn(*args, **kwargs)``, computed in this process on the first :meth:`result` (and kept, or its error
    raised again): a :class:`StagePool` stage with no worker to run it."""

    def __init__(self, fn: Callable[..., T], args: tuple, kwargs: dict) -> None:
        self._call: tuple | None = (fn, args, kwargs)
        self._value: Any = None
        self._error: BaseException | None = None

    def result(self) -> T:
        if self._call is not None:
            fn, args, kwargs = self._call
            self._call = None
            try:
                self._value = fn(*args, **kwargs)
            except BaseException as err:
                self._error = err
        if self._error is not None:
            raise self._error
        return self._value


def shared(value: Any) -> None:
    """Move every CPU tensor of a stage's arguments into shared memory now, in the caller's thread.

    The executor pickles a call in a thread of its own, and torch's pickler moves each tensor it sends into
    shared memory there, in place, freeing the old buffer while this thread may still be reading it (a hash
    that released the GIL read freed memory: a segmentation fault). A tensor already shared is sent as a
    handle and not moved. Walks tensors, TensorDicts, modules, dataclasses, dicts, lists and tuples."""
    if isinstance(value, TensorDictBase):
        if not (value.is_memmap() or value.is_shared()):
            value.share_memory_()
    elif isinstance(value, torch.Tensor):
        if value.device.type == "cpu" and not value.is_shared():
            value.share_memory_()
    elif isinstance(value, torch.nn.Module):  # tensor by tensor: Module.share_memory() rebuilds an LSTM's
        for tensor in (*value.parameters(), *value.buffers()):  # weight lists under a feeder pickling it
            shared(tensor)
    elif isinstance(value, dict):
        for item in value.values():
            shared(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            shared(item)
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        for field in dataclasses.fields(value):
            shared(getattr(value, field.name))


class StagePool:
    """``workers`` spawned processes of ``threads`` torch threads each for a run's side stages.

    :meth:`submit` queues a stage (a module-level function and picklable arguments: the configs, the
    windows, the upstream networks) and returns its future; a stage goes to a worker only when one is
    free. :meth:`take` gets its result back, running it here instead when it is still queued, so that
    the chain, once done, takes the side work no worker has begun rather than wait idle. An error in a
    worker is raised by :meth:`take`, as the stage run here would raise it. Spawned, not forked: a forked
    child of a process whose OpenMP pool is running can hang.

    >>> with StagePool(0, threads=1) as pool:
    ...     stage = pool.submit(sum, [1, 2, 3])
    ...     pool.take(stage)
    6
    """

    def __init__(self, workers: int, threads: int) -> None:
        if workers < 0 or threads < 1:
            raise ValueError(f"StagePool: workers must be >= 0 and threads >= 1, got {workers} and {threads}")
        self.workers = workers
        self._executor = (concurrent.futures.ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=torch.set_num_threads,
            initargs=(threads,)) if workers else None)
        self._lock = threading.Lock()
        self._queued: collections.OrderedDict[concurrent.futures.Future, tuple] = collections.OrderedDict()
        self._running = 0

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> concurrent.futures.Future | Deferred:
        """Queue ``fn(*args, **kwargs)`` for the next free worker (with none: defer it to :meth:`take`).

        Every tensor of the arguments moves into shared memory here, before this returns (:func:`shared`)."""
        if self._executor is None:
            return Deferred(fn, args, kwargs)
        shared((args, kwargs))
        stage: concurrent.futures.Future = concurrent.futures.Future()
        with self._lock:
            self._queued[stage] = (fn, args, kwargs)
        self._start_queued()
        return stage

    def _start_queued(self) -> None:
        """Hand queued stages to the free workers, each stage's outcome to its future when it ends."""
        with self._lock:
            while self._executor is not None and self._queued and self._running < self.workers:
                stage, (fn, args, kwargs) = self._queued.popitem(last=False)
                self._running += 1
                stage.set_running_or_notify_cancel()
                self._executor.submit(fn, *args, **kwargs).add_done_callback(functools.partial(self._ended, stage))

    def _ended(self, stage: concurrent.futures.Future, done: concurrent.futures.Future) -> None:
        with self._lock:
            self._running -= 1
        error = done.exception() if not done.cancelled() else concurrent.futures.CancelledError()
        if error is None:
            stage.set_result(done.result())
        else:
            stage.set_exception(error)
        self._start_queued()

    def take(self, stage: concurrent.futures.Future | Deferred) -> Any:
        """The stage's result: a worker's, or, where it is still queued, computed here now."""
        with self._lock:
            call = self._queued.pop(stage, None) if isinstance(stage, concurrent.futures.Future) else None
        if call is not None:
            fn, args, kwargs = call
            return fn(*args, **kwargs)
        return stage.result()

    def take_all(self, stages: list) -> list:
        """Every stage's result, in order. With workers they are taken from the last: this process runs the queue
        from its back while the workers run it from its front, so neither waits on a stage the other has only just
        begun; with none, in order."""
        if not self.workers:
            return [self.take(stage) for stage in stages]
        return [self.take(stage) for stage in reversed(stages)][::-1]

    def close(self, *, stop: bool = False) -> None:
        """Let the workers finish their stages and end (``stop``: end them now, as when the run fails or is
        interrupted: a stage resumes from its last epoch's checkpoint on a re-run); queued stages are dropped."""
        with self._lock:
            self._queued.clear()
            executor, self._executor = self._executor, None
        if executor is None:
            return
        if stop:  # ProcessPoolExecutor has no public way to end a running call before Python 3.14
            for process in list(getattr(executor, "_processes", {}).values()):
                process.terminate()
        executor.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> StagePool:
        return self

    def __exit__(self, kind: type | None, *exc: Any) -> None:
        self.close(stop=kind is not None)
