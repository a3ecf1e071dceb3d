"""Means and 95 % confidence intervals over seeds (Student's t, since a handful of seeds is typical), binomial
intervals of a deterministic policy's rates, and paired comparisons of two policies on the same cases.

:func:`summarize` turns a list of per-seed result trees (nested dicts of numbers, as written to
``results.json``) into one tree of the same shape whose number leaves are ``{"mean", "ci95",
"std", "n", "values"}``, so a table can print ``mean ± ci95`` for any entry.

Example:
    >>> out = summarize([{"ade": {"mle": 0.30}}, {"ade": {"mle": 0.32}}, {"ade": {"mle": 0.31}}])
    >>> round(out["ade"]["mle"]["mean"], 4), round(out["ade"]["mle"]["ci95"], 4), out["ade"]["mle"]["n"]
    (0.31, 0.0248, 3)
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from scipy import stats as _scipy_stats

__all__ = ["binomial_ci", "mean_ci", "paired_rates", "summarize"]


def mean_ci(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float]:
    """``(mean, half_width)`` of the two-sided Student-t interval of the mean.

    ``half_width = t_{(1 + confidence) / 2, n - 1} * s / sqrt(n)`` with ``s`` the sample standard
    deviation; it is NaN for a single value (no spread to estimate) and the mean is NaN when a value
    is. Raises on an empty sequence.

    >>> mean, half = mean_ci([1.0, 2.0, 3.0])  # s = 1, t_{0.975, 2} = 4.3027
    >>> mean, round(half, 4)
    (2.0, 2.4841)
    >>> mean_ci([5.0])
    (5.0, nan)
    """
    values = [float(v) for v in values]
    if not values:
        raise ValueError("mean_ci: no values")
    if not 0 < confidence < 1:
        raise ValueError(f"mean_ci: confidence must be in (0, 1), got {confidence!r}")
    n = len(values)
    mean = math.fsum(values) / n
    if n == 1:
        return mean, math.nan
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    return mean, float(_scipy_stats.t.ppf((1 + confidence) / 2, n - 1)) * std / math.sqrt(n)


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float))


def summarize(runs: Sequence[Mapping[str, Any]], _path: str = "") -> dict[str, Any]:
    """One tree with ``{"mean", "ci95", "std", "n", "values"}`` at every number leaf of ``runs`` (95 % t-interval).

    Every run must have the same keys. Bools count as 0 / 1, so a verdict's mean is the fraction of
    runs where it holds (and ``count`` the number of them); other leaves (strings) must agree across runs and are kept as they are.
    ``None`` among numbers (e.g. an undefined metric) is left out of the statistics; a leaf that
    is None everywhere stays None, and one defined on a single run has no spread (``ci95`` and ``std`` None,
    which JSON can hold: a path length when only one seed's planner reached the goal).
    """
    if not runs:
        raise ValueError("summarize: no runs")
    first = runs[0]
    for i, run in enumerate(runs[1:], start=1):
        if set(run) != set(first):
            raise ValueError(f"summarize: run {i} has keys {sorted(run)} at {_path or '<root>'}, "
                             f"run 0 has {sorted(first)}")
    out: dict[str, Any] = {}
    for key, value in first.items():
        where = f"{_path}.{key}" if _path else str(key)
        leaves = [run[key] for run in runs]
        if isinstance(value, Mapping):
            out[key] = summarize(leaves, where)
        elif all(v is None or _is_number(v) for v in leaves) and any(_is_number(v) for v in leaves):
            numbers = [float(v) for v in leaves if v is not None]
            mean, half = mean_ci(numbers)
            n = len(numbers)
            std = math.sqrt(math.fsum((v - mean) ** 2 for v in numbers) / (n - 1)) if n > 1 else None
            out[key] = {"mean": mean, "ci95": half if n > 1 else None, "std": std, "n": n, "values": numbers}
            if all(isinstance(v, bool) for v in leaves):  # a verdict: also how many runs it holds on
                out[key]["count"] = sum(leaves)
        elif all(v == value for v in leaves):
            out[key] = value
        else:
            raise ValueError(f"summarize: {where} differs across runs ({leaves}) and is not a number")
    return out


BINOMIAL_METHODS = {"clopper-pearson": "exact", "wilson": "wilson"}


def binomial_ci(events: int, n: int, *, method: str = "clopper-pearson", confidence: float = 0.95) -> tuple[float, float]:
    """The two-sided interval of a rate of ``events`` in ``n`` episodes (a deterministic policy, e.g. SARL or
    ORCA, has no seed spread: its rate's uncertainty is the cases'): Clopper-Pearson (exact) or Wilson.

    >>> [round(x, 4) for x in binomial_ci(2, 500)]  # SARL's 2 collisions in CrowdNav's 500 test cases
    [0.0005, 0.0144]
    >>> [round(x, 4) for x in binomial_ci(2, 500, method="wilson")]
    [0.0011, 0.0145]
    """
    if method not in BINOMIAL_METHODS:
        raise ValueError(f"binomial_ci: method must be one of {sorted(BINOMIAL_METHODS)}, got {method!r}")
    if not (isinstance(n, int) and n >= 1 and isinstance(events, int) and 0 <= events <= n):
        raise ValueError(f"binomial_ci: need whole numbers 0 <= events <= n, n >= 1; got {events!r} of {n!r}")
    ci = _scipy_stats.binomtest(events, n).proportion_ci(confidence_level=confidence, method=BINOMIAL_METHODS[method])
    return float(ci.low), float(ci.high)


def paired_rates(a: Any, b: Any, *, resamples: int = 10_000, seed: int = 0, confidence: float = 0.95) -> dict[str, Any]:
    """Two policies' binary outcomes (e.g. collided) on the same cases, compared case by case.

    ``a``, ``b``: ``[E]`` (one seed) or ``[S, E]`` (seeds x the same cases), case ``e`` of seed ``s`` the same
    case for both. Returns ``difference`` = rate(a) - rate(b) (the mean over seeds of each seed's
    difference), its ``ci95`` from a paired bootstrap over cases within each seed (``resamples`` draws
    from ``numpy.random.default_rng(seed)``, percentile interval), McNemar's exact two-sided ``p_value``
    on the discordant cases pooled over seeds (a binomial test of ``a_only`` against ``b_only``), and
    ``a_only`` / ``b_only`` / ``n``.

    >>> a = np.array([1] * 10 + [0] * 2 + [1] * 5 + [0] * 83, dtype=bool)  # a alone on 10 cases, b alone on 2
    >>> b = np.array([0] * 10 + [1] * 2 + [1] * 5 + [0] * 83, dtype=bool)
    >>> out = paired_rates(a, b)
    >>> out["difference"], out["a_only"], out["b_only"], round(out["p_value"], 5)
    (0.08, 10, 2, 0.03857)
    """
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.ndim not in (1, 2) or a.shape[-1] < 1:
        raise ValueError(f"paired_rates: a and b must be [E] or [S, E] of the same cases, got {a.shape} and {b.shape}")
    if not 0 < confidence < 1:
        raise ValueError(f"paired_rates: confidence must be in (0, 1), got {confidence!r}")
    a, b = a.reshape(-1, a.shape[-1]), b.reshape(-1, b.shape[-1])
    per_case = a.astype(np.float64) - b.astype(np.float64)  # [S, E]
    seeds, cases = per_case.shape
    rng, boot = np.random.default_rng(seed), np.zeros(resamples)
    for row in per_case:  # the cases resampled within each seed, [resamples, E] at a time
        boot += row[rng.integers(0, cases, size=(resamples, cases), dtype=np.int32)].mean(-1) / seeds
    tail = (1 - confidence) / 2 * 100
    a_only, b_only = int((a & ~b).sum()), int((b & ~a).sum())
    p_value = 1.0 if a_only + b_only == 0 else float(_scipy_stats.binomtest(a_only, a_only + b_only).pvalue)
    return {"difference": float(per_case.mean(-1).mean()), "ci95": [float(np.percentile(boot, tail)),
            float(np.percentile(boot, 100 - tail))], "p_value": p_value, "a_only": a_only, "b_only": b_only,
            "n": int(a.size)}
