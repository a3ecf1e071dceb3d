"""The paper's claims, measured as its objective defines them, with a verdict over seeds.

With ``C(pi, y)`` the CHOMP cost of plan ``pi`` against forecast set ``y`` (the evaluation matrix of
:func:`gtfp.eval.open_loop.evaluate_open_loop`) and ``R(pi, y) = C(pi, y) - C(demo, y)`` the plan's
regret against the demonstrator, each claim is one number per seed:

=========================  ==============================================  ============
claim                      value                                           holds when
=========================  ==============================================  ============
``o1_nom_regret``          R(nom, adv) / R(nom, mle): the Nom-Planner's    > 1
                           regret (the paper's O1 paragraph)
``o1_game_regret``         R(safe, adv) / R(safe, mle): the co-trained     > 1
                           Safe-Planner's regret, what the game's
                           Adv-Forecaster maximises
``o1_cost``                C(nom, adv) / C(nom, mle): Fig. 3               > 1
``o2_cost_gt``             C(safe, gt) / C(nom, gt)                        < 1
``o2_collisions_gt``       collision rate vs gt, safe minus nom            < 0
``o3_forecaster_ade``      ADE Adv-Forecaster / MLE-Forecaster             < 1.1
``o3_planner_ade``         ADE Safe-Planner / Nom-Planner (and the         < 1.1
                           difference in metres beside it)
``closed_loop_collisions`` closed-loop collision rate, safe minus nom      < 0
=========================  ==============================================  ============

O3's 10 % is the paper's plausibility tolerance. This is gtfp's one encoding of the claims: the
report, the game's val record and the figures' titles all read :func:`claim_values`, and its ratio
rule (:func:`ratio`) is the only one.
:func:`claims_block` turns per-seed values into entries with the mean, the per-seed values, the
95 % Student-t interval and a verdict: ``holds`` when the interval lies entirely on the claimed
side, ``fails`` when it lies entirely on the other, ``not shown`` otherwise. One seed has no
interval; its verdict is by value, and says so (``basis``). A ratio whose denominator is not
positive is undefined (``None``) for that seed. A regret claim's verdict reads the regret difference
(``R(pi, adv) - R(pi, mle)`` against 0, which says the same wherever the ratio exists) when some seed's
ratio is undefined, or when some seed's denominator ``R(pi, mle)`` is no larger than the half-width of
the difference's 95 % interval: a denominator within the difference's noise turns a small difference
into a wide ratio.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Mapping, Sequence

from gtfp.eval.stats import mean_ci

__all__ = ["CLAIMS", "Claim", "claim_values", "claims_block", "ratio", "spread", "verdict"]


@dataclasses.dataclass(frozen=True)
class Claim:
    """One claim: what holds means (``value`` ``side`` ``threshold``)."""

    description: str
    threshold: float
    side: str  # "above" or "below"


CLAIMS = {
    "o1_nom_regret": Claim("R(nom, adv) / R(nom, mle): adversarial forecasts raise the Nom-Planner's regret", 1.0,
                           "above"),
    "o1_game_regret": Claim("R(safe, adv) / R(safe, mle): the Adv-Forecaster raises its co-trained Safe-Planner's "
                            "regret, what the game maximises", 1.0, "above"),
    "o1_cost": Claim("C(nom, adv) / C(nom, mle): adversarial forecasts are costlier for the Nom-Planner", 1.0, "above"),
    "o2_cost_gt": Claim("C(safe, gt) / C(nom, gt): the Safe-Planner is cheaper against what happened", 1.0, "below"),
    "o2_collisions_gt": Claim("collision rate vs gt, safe minus nom: the Safe-Planner collides less", 0.0, "below"),
    "o3_forecaster_ade": Claim("ADE adv / mle: the adversarial forecasts stay plausible (within 10 %)", 1.1, "below"),
    "o3_planner_ade": Claim("ADE safe / nom: the Safe-Planner stays close to the demonstrations (within 10 %)", 1.1,
                            "below"),
    "closed_loop_collisions": Claim("closed-loop collision rate, safe minus nom", 0.0, "below"),
}
"""Every claim, in report order."""
REGRET_CLAIMS = {"o1_nom_regret": "nom", "o1_game_regret": "safe"}
"""The regret claims and the planner whose regret each measures."""


def ratio(a: float, b: float) -> float | None:
    """``a / b``, undefined (None) when ``b`` is not positive: a cost or an ADE of 0 leaves no ratio to claim on.

    >>> ratio(1.0, 2.0), ratio(0.0, 0.0), ratio(1.0, 0.0)
    (0.5, None, None)
    """
    return a / b if b > 0 else None


def claim_values(cost: Mapping[str, Mapping[str, float]], collision_rate: Mapping[str, Mapping[str, float]],
                 ade: Mapping[str, float], closed_loop: Mapping[str, Mapping[str, float]] | None = None) -> dict:
    """One seed's claim values from its open-loop result (``cost[plan][forecast]``, ``collision_rate``,
    ``ade[model]``) and, on CrowdNav, its closed-loop metrics (``closed_loop[planner]``).

    Besides the claims, each regret claim's ``<claim>_difference`` = R(pi, adv) - R(pi, mle) and
    ``<claim>_base`` = R(pi, mle), and ``o3_planner_ade_m`` = ADE(safe) - ADE(nom) in metres.

    >>> grid = {"demo": {"gt": 0.0, "mle": 0.1, "adv": 0.1}, "nom": {"gt": 0.4, "mle": 0.3, "adv": 0.5},
    ...         "safe": {"gt": 0.2, "mle": 0.3, "adv": 0.3}}
    >>> v = claim_values(grid, grid, {"mle_forecaster": 1.0, "adv_forecaster": 1.05, "nom_planner": 0.2,
    ...                               "safe_planner": 0.21})
    >>> round(v["o1_nom_regret"], 3), round(v["o1_game_regret"], 3), round(v["o1_cost"], 3), round(v["o2_cost_gt"], 3)
    (2.0, 1.0, 1.667, 0.5)
    """
    out = {}
    for name, plan in REGRET_CLAIMS.items():
        regret = {f: cost[plan][f] - cost["demo"][f] for f in ("adv", "mle")}
        out.update({name: ratio(regret["adv"], regret["mle"]), f"{name}_difference": regret["adv"] - regret["mle"],
                    f"{name}_base": regret["mle"]})
    out.update({
        "o1_cost": ratio(cost["nom"]["adv"], cost["nom"]["mle"]),
        "o2_cost_gt": ratio(cost["safe"]["gt"], cost["nom"]["gt"]),
        "o2_collisions_gt": collision_rate["safe"]["gt"] - collision_rate["nom"]["gt"],
        "o3_forecaster_ade": ratio(ade["adv_forecaster"], ade["mle_forecaster"]),
        "o3_planner_ade": ratio(ade["safe_planner"], ade["nom_planner"]),
        "o3_planner_ade_m": ade["safe_planner"] - ade["nom_planner"],
    })
    if closed_loop is not None:
        out["closed_loop_collisions"] = (closed_loop["safe_planner"]["collision_rate"]
                                         - closed_loop["nom_planner"]["collision_rate"])
    return out


def spread(values: Sequence[float | None]) -> dict[str, Any]:
    """``{mean, values, ci95}`` of the defined per-seed values (``ci95`` = the 95 % Student-t interval, None for one)."""
    defined = [float(v) for v in values if v is not None]
    if not defined:
        return {"mean": None, "values": list(values), "ci95": None}
    mean, half = mean_ci(defined)
    return {"mean": mean, "values": list(values), "ci95": None if len(defined) == 1 else [mean - half, mean + half]}


def verdict(values: Sequence[float | None], claim: Claim) -> dict[str, Any]:
    """The entry of one claim over seeds: mean, per-seed values, 95 % interval, verdict and its basis.

    >>> verdict([1.2, 1.3, 1.25], CLAIMS["o1_cost"])["verdict"], verdict([0.9, 1.3, 1.1], CLAIMS["o1_cost"])["verdict"]
    ('holds', 'not shown')
    >>> one = verdict([0.9], CLAIMS["o1_cost"])
    >>> one["verdict"], one["basis"], one["ci95"]
    ('fails', 'value (one seed)', None)
    """
    entry = {**spread(values), "verdict": "undefined", "basis": "no seed defines it"}
    if entry["mean"] is None:
        return entry
    low, high = entry["ci95"] or (entry["mean"], entry["mean"])
    above, threshold = claim.side == "above", claim.threshold
    holds = low > threshold if above else high < threshold
    fails = high < threshold if above else low > threshold
    n = sum(v is not None for v in values)
    entry["verdict"] = "holds" if holds else "fails" if fails else "not shown"
    entry["basis"] = "value (one seed)" if n == 1 else f"95 % interval over {n} seeds"
    return entry


def claims_block(per_seed: Sequence[Mapping[str, float | None]]) -> dict[str, dict[str, Any]]:
    """``{claim: entry}`` (:func:`verdict`) from each seed's :func:`claim_values`.

    A regret claim carries its difference (``difference``) and reads it for its verdict when some seed's
    ratio is undefined or its denominator lies within the difference's noise (module docstring);
    ``o3_planner_ade`` carries the difference in metres as ``difference_m``.
    """
    block = {}
    for name, claim in CLAIMS.items():
        if not all(name in seed for seed in per_seed):
            continue
        entry = verdict([seed[name] for seed in per_seed], claim)
        if name in REGRET_CLAIMS:
            difference = verdict([seed[f"{name}_difference"] for seed in per_seed], Claim(claim.description, 0.0, "above"))
            ci = difference["ci95"]
            noise = 0.0 if ci is None else (ci[1] - ci[0]) / 2
            if any(seed[name] is None or abs(seed[f"{name}_base"]) <= noise for seed in per_seed):
                entry.update(verdict=difference["verdict"], basis=f"regret difference: {difference['basis']}")
            entry["difference"] = spread([seed[f"{name}_difference"] for seed in per_seed])
        if name == "o3_planner_ade":
            entry["difference_m"] = spread([seed["o3_planner_ade_m"] for seed in per_seed])
        block[name] = entry
    return block

