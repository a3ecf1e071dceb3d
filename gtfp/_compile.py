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
the first one's kernels instead of rebuilding them.
"""
from __future__ import annotations

import contextlib
import contextvars
import functools
import os
from pathlib import Path
from typing import Callable, Iterator, TypeVar

import torch

__all__ = ["compile_enabled", "compiling", "maybe_compile", "persistent_cache"]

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


def persistent_cache() -> Path:
    """Point inductor's cache at a persistent directory and make it self-contained; returns it.

    Unless ``TORCHINDUCTOR_CACHE_DIR`` names a directory of the user's, it becomes
    ``$XDG_CACHE_HOME/gtfp/inductor`` (``~/.cache/gtfp/inductor`` without an absolute
    ``XDG_CACHE_HOME``), absolute so processes started from any directory share it; torch's own
    default, a temp dir that importing ``torch._dynamo`` writes into the environment, does not
    count as the user's. Precompiled headers are turned off unless
    ``TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS`` is set: they go to the temp dir whatever the
    cache dir says, and a warm cache without them rebuilds the header (seconds) in every new
    process. Must run before the process's first compile (:func:`maybe_compile` calls it).
    """
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    current = os.environ.get("TORCHINDUCTOR_CACHE_DIR")
    if current is None or os.path.abspath(current) == os.path.abspath(default_cache_dir()):
        xdg = os.environ.get("XDG_CACHE_HOME", "")
        base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(base / "gtfp" / "inductor")
    if "TORCHINDUCTOR_CPP_CACHE_PRECOMPILE_HEADERS" not in os.environ:
        import torch._inductor.config

        torch._inductor.config.cpp_cache_precompile_headers = False
    return Path(os.environ["TORCHINDUCTOR_CACHE_DIR"])


def maybe_compile(fn: F, **compile_kwargs) -> F:
    """``fn``, run compiled or eagerly per call as :func:`compile_enabled` says.

    The compiled version is built on the first compiled call, so importing gtfp stays cheap; it
    is keyed on nothing but the function, so shapes are left to dynamo. ``wrapper.eager`` is
    ``fn`` itself.
    """
    compiled = None

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        nonlocal compiled
        if not compile_enabled():
            return fn(*args, **kwargs)
        if compiled is None:
            persistent_cache()
            # One static graph per batch size and agent count adds up (a benchmark sweeping five
            # env counts needs ten for ORCA alone); dynamo's default of 8 would drop to eager.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 32)
            compiled = torch.compile(fn, **compile_kwargs)
        return compiled(*args, **kwargs)

    wrapper.eager = fn  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]
