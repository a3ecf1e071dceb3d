"""``torch.compile`` for hot paths: who switches it, and where compiled graphs are kept.

On small CPUs eager torch is bound by per-op overhead, so hot paths (ORCA, the env step) are
fused with the inductor backend; the price is the compile, once per process and shape. Whether a
call of a :func:`maybe_compile` function runs compiled is decided at call time, first rule that
applies:

* ``GTFP_COMPILE`` in the environment: ``0`` (or ``false`` / empty) runs every hot path eagerly
  (the test-suite does this), any other value compiles them all;
* the innermost :func:`compiling` context: :class:`~gtfp.envs.CrowdNavEnv` opens one around its
  ``_step`` / ``_reset`` from its ``compile`` argument, so each env decides for its own calls;
* compiled (callers outside an env, e.g. the ORCA robot policy).

Compiled graphs persist across processes (:func:`persistent_cache`): a second process reuses
the first one's kernels instead of rebuilding them. gtfp's compile settings hold only inside its
own compiled calls (:func:`compile_settings`): the user's process keeps its own.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import os
import types
from pathlib import Path
from typing import Callable, Iterator, TypeVar

import torch

__all__ = ["compile_enabled", "compile_settings", "compiling", "maybe_compile", "own_code", "persistent_cache", "require"]

F = TypeVar("F", bound=Callable)

_CONTEXT: contextvars.ContextVar[bool | None] = contextvars.ContextVar("gtfp_compile", default=None)


def compile_enabled() -> bool:
    """Whether a hot path called now runs compiled (the rules of the module docstring)."""
    forced = os.environ.get("GTFP_COMPILE")
    if forced is not None:
        return forced not in ("0", "false", "False", "")
    context = _CONTEXT.get()
    return True if context is None else context


@contextlib.contextmanager
def compiling(enabled: bool) -> Iterator[None]:
    """Hot paths called inside run compiled iff ``enabled`` (unless ``GTFP_COMPILE`` forces a mode)."""
    token = _CONTEXT.set(bool(enabled))
    try:
        yield
    finally:
        _CONTEXT.reset(token)


def _cache_dir() -> tuple[Path, bool]:
    """Inductor's cache directory for gtfp's compiles, and whether it is the user's own.

    The user's when ``TORCHINDUCTOR_CACHE_DIR`` names a directory of theirs; otherwise
    ``$XDG_CACHE_HOME/gtfp/inductor`` (``~/.cache/gtfp/inductor`` without an absolute
    ``XDG_CACHE_HOME``), absolute so processes started from any directory share it. torch's own
    default, a temp dir that importing ``torch._dynamo`` writes into the environment, does not count
    as the user's.
    """
    env = os.environ
    return _resolved_cache_dir(env.get("TORCHINDUCTOR_CACHE_DIR"), env.get("XDG_CACHE_HOME", ""), env.get("HOME"))


@functools.lru_cache(maxsize=16)
def _resolved_cache_dir(current: str | None, xdg: str, home: str | None) -> tuple[Path, bool]:
    """:func:`_cache_dir` of these environment values, worked out once: every compiled call asks."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    if current is not None and os.path.abspath(current) != os.path.abspath(default_cache_dir()):
        return Path(current), True
    return (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache") / "gtfp" / "inductor", False


def persistent_cache() -> Path:
    """The directory gtfp's compiled graphs persist in across processes (:func:`compile_settings`)."""
    return _cache_dir()[0]


@contextlib.contextmanager
def compile_settings() -> Iterator[Path]:
    """gtfp's settings for its own compiled calls, in force only inside the block; returns the cache dir.

    * inductor's cache is :func:`persistent_cache`, so a second process reuses the first one's
      kernels (``TORCHINDUCTOR_CACHE_DIR`` is set for the block and then restored);
    * precompiled headers are off unless ``TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS`` is set:
      they go to the temp dir whatever the cache dir says, and a warm cache without them rebuilds
      the header (seconds) in every new process;
    * dynamo's ``recompile_limit`` is at least 32: one static graph per batch size and agent count
      adds up (a benchmark sweeping five env counts needs ten for ORCA alone), and the default of 8
      would drop to eager.

    Nothing of it outlives the block, so a user's own ``torch.compile`` in the same process runs
    under the user's settings, not gtfp's. Every compiled call of an env step enters it, so it sets
    and restores the fields directly (about 20 us) rather than through the configs' ``patch``
    (about 130 us with the cache dir worked out anew).
    """
    import torch._dynamo.config as dynamo_config
    import torch._inductor.config as inductor_config

    directory, users = _cache_dir()
    environ = os.environ
    previous = environ.get("TORCHINDUCTOR_CACHE_DIR")
    headers = "TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS" not in environ
    old_headers, old_limit = inductor_config.cpp_cache_precompile_headers, dynamo_config.recompile_limit
    if not users:
        environ["TORCHINDUCTOR_CACHE_DIR"] = str(directory)
    if headers:
        inductor_config.cpp_cache_precompile_headers = False
    dynamo_config.recompile_limit = max(old_limit, 32)
    try:
        yield directory
    finally:
        dynamo_config.recompile_limit = old_limit
        if headers:
            inductor_config.cpp_cache_precompile_headers = old_headers
        if previous is None:
            environ.pop("TORCHINDUCTOR_CACHE_DIR", None)
        else:
            environ["TORCHINDUCTOR_CACHE_DIR"] = previous


def maybe_compile(fn: F, **compile_kwargs) -> F:
    """``fn``, run compiled or eagerly per call as :func:`compile_enabled` says.

    The compiled version is built on the first compiled call, so importing gtfp stays cheap; it
    is keyed on nothing but the function, so shapes are left to dynamo. Every compiled call runs
    under :func:`compile_settings`. ``wrapper.eager`` is ``fn`` itself.
    """
    compiled = None

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        nonlocal compiled
        if not compile_enabled():
            return fn(*args, **kwargs)
        if compiled is None:
            compiled = torch.compile(fn, **compile_kwargs)
        with compile_settings():
            return compiled(*args, **kwargs)

    wrapper.eager = fn  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]


def own_code(fn: F, name: str) -> F:
    """``fn`` under a code object of its own, named ``name``, to compile apart from ``fn``.

    Dynamo caches compiled graphs per code object, so one code compiled twice (static sizes and
    generic rows, or other static sizes) would share, replace or slow the other's graphs. Calling
    a :func:`maybe_compile` function from inside another one does not do it: the outer compile
    would trace into the inner switch (a graph break).
    """
    code = fn.__code__.replace(co_name=name)
    return types.FunctionType(code, fn.__globals__, name, fn.__defaults__, fn.__closure__)  # type: ignore[return-value]


def require(condition: torch.Tensor, message: str, error: type[Exception] = ValueError) -> None:
    """Raise ``error(message)`` unless every element of ``condition`` holds: an input check that compiles.

    In eager code it is ``if not bool(condition.all())``. Under ``torch.compile`` that data-dependent
    branch would split the graph (and ``fullgraph=True`` would fail), so there it is an in-graph
    assertion, ``torch._assert_async``, which raises a ``RuntimeError`` with the same message.

    >>> require(torch.tensor([True, False]), "x has non-finite values")
    Traceback (most recent call last):
    ...
    ValueError: x has non-finite values
    """
    if torch.compiler.is_compiling():
        torch._assert_async(condition.all(), message)
    elif not bool(condition.all()):
        raise error(message)
