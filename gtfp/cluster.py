"""Ray, an optional dependency: the one place that checks for it and starts or joins a cluster.

Everything that runs on Ray (the recipes' ``--ray`` sweeps, demonstration and SARL collection
through ``torchrl.collectors.distributed.RayCollector``) comes through :func:`ray_cluster`, so the
cluster is quiet the same way everywhere: no dashboard unless asked for, no worker output on the
driver, Ray's own log lines at ERROR only. ``import gtfp`` never imports Ray.
"""
from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
from typing import Iterator

__all__ = ["INSTALL", "cluster_cpus", "check_fits", "ray_cluster", "require_ray"]

INSTALL = 'pip install -e ".[ray]"'
"""The install command of the ``ray`` extra (run from the checkout)."""
DASHBOARD_INSTALL = 'pip install "ray[default]==2.60.0"'
FORWARDED_ENV = ("GTFP_", "WANDB_")
"""Prefixes of the driver's environment variables every task sees, on any node (``GTFP_COMPILE``, wandb's mode)."""


def require_ray(what: str) -> None:
    """Raise at once, naming ``what`` needs Ray and the install command, when Ray is not installed."""
    if importlib.util.find_spec("ray") is None:
        raise RuntimeError(f"{what} needs Ray, which is not installed: {INSTALL}")


def _forwarded_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k.startswith(FORWARDED_ENV)}


@contextlib.contextmanager
def ray_cluster(address: str | None = None, *, dashboard: bool = False, what: str = "Ray") -> Iterator[None]:
    """Connected to Ray for the block: the running cluster at ``address`` (``"auto"``, ``host:port``
    or ``ray://host:port``), or with ``address`` None the one ``$RAY_ADDRESS`` names, else a new
    local cluster over this machine's CPUs (never one a ``ray start`` left on this machine).

    Reuses a connection already made (and leaves it open); otherwise shuts its own down on exit.
    """
    require_ray(what)
    import ray

    if ray.is_initialized():
        yield
        return
    options = dict(include_dashboard=dashboard, log_to_driver=False, logging_level=logging.ERROR,
                   runtime_env={"env_vars": _forwarded_env()})
    try:
        ray.init(address=address or os.environ.get("RAY_ADDRESS") or "local", **options)
    except Exception as err:
        if dashboard and "dashboard" in str(err).lower():
            raise RuntimeError(f"the Ray dashboard needs Ray's dashboard packages: {DASHBOARD_INSTALL}") from None
        if address is not None:
            raise RuntimeError(f"could not join the Ray cluster at {address!r} ({err}); start it with "
                               "`ray start --head` and pass the address it prints; a cluster with token "
                               "authentication (Ray 2.60's `ray start` default) also needs RAY_AUTH_MODE=token "
                               "and its token (~/.ray/auth_token or RAY_AUTH_TOKEN) here") from None
        raise
    try:
        yield
    finally:
        ray.shutdown()


def cluster_cpus() -> tuple[float, float]:
    """``(total, largest node)`` CPUs of the connected Ray cluster."""
    import ray

    nodes = [n["Resources"].get("CPU", 0.0) for n in ray.nodes() if n.get("Alive")]
    return float(sum(nodes)), float(max(nodes, default=0.0))


def check_fits(num_cpus: int, count: int, what: str) -> None:
    """Raise when ``count`` tasks of ``num_cpus`` CPUs each could never all be placed at once on the
    connected cluster (Ray would wait for them forever), naming ``what`` asks for them."""
    total, largest = cluster_cpus()
    if num_cpus > largest:
        raise ValueError(f"{what} asks {num_cpus} CPUs per task, but the largest node of the Ray cluster has "
                         f"{largest:g}")
    if count * num_cpus > total:
        raise ValueError(f"{what} asks {count} x {num_cpus} CPUs at once, but the Ray cluster has {total:g}")
