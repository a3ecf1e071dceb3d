"""What the adversary adds beyond a cost term: closed-loop collisions of two planners, paired on the same cases.

The Safe-Planner differs from the Nom-Planner in a cost term *and* in the adversary. The Cost-Planner
(:data:`~gtfp.model_ids.ModelId.COST_PLANNER`: the Safe-Planner's loss, init, epochs and selection rule
against the frozen MLE forecasts) takes the adversary away, so the claims below split the gain:

==================  =========================================  ==========
claim               value (closed-loop collision rate)         holds when
==================  =========================================  ==========
``adversary_gain``  Safe-Planner minus Cost-Planner            < 0
``cost_gain``       Cost-Planner minus Nom-Planner             < 0
``game_vs_<risk>``  Safe-Planner minus a risk-aware planner    < 0
==================  =========================================  ==========

With K-mode forecasts the game must also beat likelihood-based risk handling: ``game_vs_risk_mean`` /
``_cvar`` / ``_max`` set the Safe-Planner against the planners that guard against the MLE modes' expected
cost, CVaR or worst mode with no adversary (:data:`~gtfp.model_ids.RISK_PLANNERS`); a run with one mode has
none of them, so it has none of these claims.

Each is measured per case set (CrowdNav's test cases and each stress scenario) and per policy form
(``raw``, and ``refined`` when the run refines plans), from the per-case outcomes a seed stores
(:func:`encode_events`). Both planners drive the very same cases, so the comparison is paired
(:func:`~gtfp.eval.stats.paired_rates`): the difference carries a bootstrap interval over the cases
within each seed and McNemar's p on the discordant cases. With several seeds the per-seed differences
also get their Student-t interval, which covers the training noise the case bootstrap does not. The
verdict is ``holds`` (``fails``) only when every interval lies below (above) 0 and McNemar's p is below
0.05 (the percentile bootstrap is optimistic on a few discordant cases); ``not shown`` otherwise.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch

from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.eval.stats import mean_ci, paired_rates
from gtfp.model_ids import RISK_PLANNERS, ModelId

__all__ = ["ALPHA", "EVENT_LETTERS", "PAIRED_CLAIMS", "collided", "decode_events", "encode_events", "paired_claims",
           "paired_verdict"]

_RISK_WORDS = {"mean": "expected cost", "cvar": "CVaR", "max": "worst mode"}
ALPHA = 0.05
"""McNemar's level a paired verdict also needs."""
EVENT_LETTERS = {SUCCESS: "S", COLLISION: "C", TIMEOUT: "T"}
"""One letter per ended episode: how a seed's ``closed_loop_cases`` records each case's outcome."""
PAIRED_CLAIMS = {
    "adversary_gain": ("safe_planner", "cost_planner",
                       "closed-loop collisions, Safe-Planner minus Cost-Planner, paired: what the adversary adds"),
    "cost_gain": ("cost_planner", "nom_planner",
                  "closed-loop collisions, Cost-Planner minus Nom-Planner, paired: what a cost term adds"),
    **{f"game_vs_{p.short}": (str(ModelId.SAFE_PLANNER), str(p),
                              f"closed-loop collisions, Safe-Planner minus {p.label}, paired: what the game adds "
                              f"beyond guarding against the MLE modes' {_RISK_WORDS[p.risk]}") for p in RISK_PLANNERS},
}
"""``claim: (planner a, planner b, description)``: the claim is rate(a) - rate(b) < 0."""


def encode_events(events: torch.Tensor) -> str:
    """``[E]`` CrowdNav event codes of ended episodes as one letter each (:data:`EVENT_LETTERS`).

    >>> encode_events(torch.tensor([SUCCESS, COLLISION, TIMEOUT]))
    'SCT'
    """
    codes = events.tolist()
    unknown = sorted({c for c in codes if c not in EVENT_LETTERS})
    if unknown:
        raise ValueError(f"encode_events: event codes {unknown} are not an ended episode's {sorted(EVENT_LETTERS)}")
    return "".join(EVENT_LETTERS[c] for c in codes)


def decode_events(cases: str) -> torch.Tensor:
    """``[E]`` int64 CrowdNav event codes of an :func:`encode_events` string, its inverse.

    >>> decode_events("SCT").tolist() == [SUCCESS, COLLISION, TIMEOUT]
    True
    """
    codes = {letter: code for code, letter in EVENT_LETTERS.items()}
    unknown = sorted(set(cases) - set(codes))
    if unknown:
        raise ValueError(f"decode_events: {cases[:20]!r}... holds letters {unknown}, none of {sorted(codes)}")
    return torch.tensor([codes[c] for c in cases], dtype=torch.int64)


def collided(cases: str) -> np.ndarray:
    """``[E]`` bool: which cases of an :func:`encode_events` string ended in a collision."""
    if set(cases) - set(EVENT_LETTERS.values()):
        raise ValueError(f"collided: {cases[:20]!r}... holds letters other than {sorted(EVENT_LETTERS.values())}")
    return np.frombuffer(cases.encode(), dtype=np.uint8) == ord("C")


def paired_verdict(a: np.ndarray, b: np.ndarray, **kwargs: Any) -> dict[str, Any]:
    """:func:`~gtfp.eval.stats.paired_rates` of collisions ``a``, ``b`` (``[S, E]``, the same cases) with the
    per-seed differences, their Student-t interval over seeds (None for one seed) and the verdict.

    >>> a = np.zeros((2, 100), bool); b = np.zeros((2, 100), bool); b[:, :20] = True  # b collides on 20 more
    >>> out = paired_verdict(a, b)
    >>> out["difference"], out["per_seed"], out["verdict"]
    (-0.2, [-0.2, -0.2], 'holds')
    """
    a, b = np.atleast_2d(a), np.atleast_2d(b)
    entry = paired_rates(a, b, **kwargs)
    per_seed = (a.mean(-1) - b.mean(-1)).tolist()
    entry["per_seed"] = per_seed
    intervals = [entry["ci95"]]
    if len(per_seed) > 1:
        mean, half = mean_ci(per_seed)
        entry["seeds_ci95"] = [mean - half, mean + half] if np.isfinite(half) else [mean, mean]
        intervals.append(entry["seeds_ci95"])
        entry["basis"] = f"paired over {a.shape[1]} cases x {len(per_seed)} seeds: case bootstrap and seeds' t-interval"
    else:
        entry["seeds_ci95"] = None
        entry["basis"] = f"paired over {a.shape[1]} cases, one seed: case bootstrap only"
    significant = entry["p_value"] < ALPHA
    entry["verdict"] = ("holds" if significant and all(high < 0 for _, high in intervals)
                        else "fails" if significant and all(low > 0 for low, _ in intervals) else "not shown")
    return entry


def paired_claims(per_seed: Sequence[Mapping[str, Mapping[str, str]]]) -> dict[str, dict[str, dict[str, Any]]]:
    """``{claim: {case set: {"raw" | "refined": entry}}}`` (:func:`paired_verdict`) from each seed's
    ``closed_loop_cases`` (``{set: {policy: letters}}``); a claim, set or form some seed lacks is left out."""
    block: dict[str, dict[str, dict[str, Any]]] = {}
    sets = [s for s in per_seed[0] if all(s in seed for seed in per_seed)]
    for claim, (a, b, _) in PAIRED_CLAIMS.items():
        for case_set in sets:
            for form, suffix in (("raw", ""), ("refined", "_refined")):
                names = (a + suffix, b + suffix)
                if not all(n in seed[case_set] for seed in per_seed for n in names):
                    continue
                flags = [np.stack([collided(seed[case_set][n]) for seed in per_seed]) for n in names]
                if flags[0].shape != flags[1].shape:
                    raise ValueError(f"paired_claims: {names[0]} and {names[1]} ran different cases of {case_set}")
                block.setdefault(claim, {}).setdefault(case_set, {})[form] = paired_verdict(*flags)
    return block
