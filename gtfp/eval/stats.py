"""Means and 95 % confidence intervals over seeds (Student's t, since a handful of seeds is typical).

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

from scipy import stats as _scipy_stats

__all__ = ["mean_ci", "summarize"]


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
    is None everywhere stays None.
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
            std = math.sqrt(math.fsum((v - mean) ** 2 for v in numbers) / (n - 1)) if n > 1 else math.nan
            out[key] = {"mean": mean, "ci95": half, "std": std, "n": n, "values": numbers}
            if all(isinstance(v, bool) for v in leaves):  # a verdict: also how many runs it holds on
                out[key]["count"] = sum(leaves)
        elif all(v == value for v in leaves):
            out[key] = value
        else:
            raise ValueError(f"summarize: {where} differs across runs ({leaves}) and is not a number")
    return out
