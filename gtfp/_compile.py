"""Opt-in ``torch.compile`` for hot paths, with the eager function always available.

On small CPUs eager torch is bound by per-op overhead, so hot paths (ORCA, the env step, SARL
scoring) are fused with the inductor backend. ``GTFP_COMPILE=0`` in the environment turns
compilation off everywhere (the test-suite does this); callers can also ask for the eager
function explicitly.
"""
from __future__ import annotations

import functools
import os
from typing import Callable, TypeVar

import torch

F = TypeVar("F", bound=Callable)


def compile_enabled() -> bool:
    """Whether hot paths are compiled (``GTFP_COMPILE`` unset or not ``0``)."""
    return os.environ.get("GTFP_COMPILE", "1") not in ("0", "false", "False", "")


def maybe_compile(fn: F, **compile_kwargs) -> F:
    """Return ``fn`` compiled lazily on first call when compilation is enabled, else ``fn``.

    The compiled version is built on the first call so importing gtfp stays cheap; it is keyed
    on nothing but the function, so dynamic shapes are left to dynamo.
    """
    compiled = None

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        nonlocal compiled
        if not compile_enabled():
            return fn(*args, **kwargs)
        if compiled is None:
            # One static graph per batch size and agent count adds up (a benchmark sweeping five
            # env counts needs ten for ORCA alone); dynamo's default of 8 would drop to eager.
            torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 32)
            compiled = torch.compile(fn, **compile_kwargs)
        return compiled(*args, **kwargs)

    wrapper.eager = fn  # type: ignore[attr-defined]
    return wrapper  # type: ignore[return-value]
