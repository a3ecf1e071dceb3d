"""Validation-based model selection: which epoch's weights a run hands on.

The released code hand-picked its checkpoints (game epoch 10 of 200, MLE-planner epoch 40 in eval).
A :class:`SelectionRule` replaces that with a stated criterion over the per-epoch history: the best
value of one val ``metric``, optionally only among epochs whose val ``constraint`` metric (lower is
better) stays within a relative ``tolerance`` of its value at epoch 0, the untrained / initial
models, and from ``min_epoch`` on. Epoch 0 always satisfies its own constraint, so a run can always
fall back to its starting point, e.g. a game never returns a forecaster whose ADE drifted more than
10 % above the MLE one; with ``min_epoch=1`` it does so only when no trained epoch qualifies.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

__all__ = ["SelectionRule"]

VAL = "val/"


@dataclass(frozen=True)
class SelectionRule:
    """Pick the epoch with the best val ``metric`` among those satisfying the ``constraint``.

    Metric names are the val metric names without the ``"val/"`` prefix (e.g. ``"ade"``, or
    ``"planner/loss_planner"`` in a two-player run); records are history rows keyed ``"val/<name>"``
    plus ``"epoch"``. Non-finite values are never selected; ties go to the earliest epoch. Epochs
    before ``min_epoch`` are chosen only when no later one qualifies.

    Examples:
        >>> rule = SelectionRule("cost", constraint="ade", tolerance=0.1)
        >>> rows = [{"epoch": 0, "val/cost": 5.0, "val/ade": 1.0},
        ...         {"epoch": 1, "val/cost": 3.0, "val/ade": 1.05},
        ...         {"epoch": 2, "val/cost": 1.0, "val/ade": 1.5}]
        >>> rule.best_epoch(rows)
        1
        >>> SelectionRule("cost", min_epoch=1).best_epoch([{"epoch": 0, "val/cost": 1.0}, {"epoch": 1, "val/cost": 2.0}])
        1
    """

    metric: str
    mode: Literal["min", "max"] = "min"
    constraint: str | None = None
    tolerance: float = 0.1
    min_epoch: int = 0

    def __post_init__(self) -> None:
        if self.mode not in ("min", "max"):
            raise ValueError(f"SelectionRule.mode must be 'min' or 'max', got {self.mode!r}")
        if not (self.tolerance >= 0 and math.isfinite(self.tolerance)):
            raise ValueError(f"SelectionRule.tolerance must be finite and >= 0, got {self.tolerance}")
        if isinstance(self.min_epoch, bool) or not isinstance(self.min_epoch, int) or self.min_epoch < 0:
            raise ValueError(f"SelectionRule.min_epoch must be an int >= 0, got {self.min_epoch!r}")

    def check(self, record: Mapping[str, float]) -> None:
        """Raise a clear error if ``record`` lacks the metrics this rule reads."""
        for name in (self.metric, self.constraint):
            if name is not None and VAL + name not in record:
                available = sorted(k[len(VAL):] for k in record if k.startswith(VAL))
                raise KeyError(f"selection metric {name!r} is not among the val metrics {available}")

    def best_epoch(self, records: Sequence[Mapping[str, float]]) -> int | None:
        """The selected epoch, or ``None`` if no record qualifies. ``records[0]`` is the reference."""
        if not records:
            return None
        bound = math.inf
        if self.constraint is not None:
            ref = records[0][VAL + self.constraint]
            bound = ref + self.tolerance * abs(ref)
        sign = 1.0 if self.mode == "min" else -1.0
        best = {True: (None, math.inf), False: (None, math.inf)}  # from min_epoch on / before it
        for record in records:
            value = sign * record[VAL + self.metric]
            if not math.isfinite(value):
                continue
            if self.constraint is not None and not record[VAL + self.constraint] <= bound:
                continue
            late = int(record["epoch"]) >= self.min_epoch
            if value < best[late][1]:
                best[late] = (int(record["epoch"]), value)
        return best[True][0] if best[True][0] is not None else best[False][0]
