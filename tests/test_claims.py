"""The claims' verdicts on synthetic per-seed values, and their values on a known matrix."""
from __future__ import annotations

import pytest
from scipy import stats

from gtfp.eval.claims import CLAIMS, claim_values, claims_block, verdict
from gtfp.pipeline.report import claims_markdown


@pytest.mark.parametrize("values, side, expected", [
    ([1.2, 1.3, 1.25, 1.22, 1.28], "above", "holds"),
    ([0.8, 0.9, 0.85, 0.82, 0.88], "above", "fails"),
    ([0.9, 1.3, 1.1, 0.95, 1.2], "above", "not shown"),    # the interval straddles 1
    ([0.8, 0.9, 0.85, 0.82, 0.88], "below", "holds"),
    ([1.2, 1.3, 1.25, 1.22, 1.28], "below", "fails"),
    ([0.9, 1.3, 1.1, 0.95, 1.2], "below", "not shown"),
])
def test_the_verdict_reads_the_95_percent_interval(values, side, expected):
    claim = CLAIMS["o1_cost"] if side == "above" else CLAIMS["o2_cost_gt"]
    entry = verdict(values, claim)
    mean = sum(values) / len(values)
    half = stats.t.ppf(0.975, len(values) - 1) * stats.tstd(values) / len(values) ** 0.5
    assert entry["mean"] == pytest.approx(mean) and entry["ci95"] == pytest.approx([mean - half, mean + half])
    assert entry["verdict"] == expected and entry["basis"] == "95 % interval over 5 seeds"
    assert entry["values"] == values


def test_a_mean_on_the_claimed_side_is_not_enough():
    values = [1.01, 0.99, 1.05, 0.98, 1.04]  # mean 1.014 > 1, interval [0.97, 1.05]
    assert sum(values) / len(values) > 1 and verdict(values, CLAIMS["o1_cost"])["verdict"] == "not shown"


def test_one_seed_is_judged_by_value_and_says_so():
    for value, expected in ((1.2, "holds"), (0.8, "fails"), (1.0, "not shown")):
        entry = verdict([value], CLAIMS["o1_cost"])
        assert (entry["verdict"], entry["basis"], entry["ci95"]) == (expected, "value (one seed)", None)


def test_an_undefined_regret_ratio_falls_back_to_the_regret_difference():
    grid = lambda nom_mle: {"demo": {"gt": 0.0, "mle": 0.2, "adv": 0.1},  # noqa: E731
                            "nom": {"gt": 0.4, "mle": nom_mle, "adv": 0.5}, "safe": {"gt": 0.2, "mle": 0.3, "adv": 0.3}}
    ade = {"mle_forecaster": 1.0, "adv_forecaster": 1.05, "nom_planner": 0.2, "safe_planner": 0.21}
    seeds = [claim_values(grid(m), grid(m), ade) for m in (0.2, 0.25, 0.15)]  # R(nom, mle) = 0, 0.05, -0.05
    assert [s["o1_nom_regret"] for s in seeds] == [None, pytest.approx(8.0), None]
    block = claims_block(seeds)
    entry = block["o1_nom_regret"]
    assert entry["basis"].startswith("regret difference") and entry["verdict"] == "holds"
    assert entry["difference"]["values"] == pytest.approx([0.4, 0.35, 0.45])
    row = next(line for line in claims_markdown({"paper": block}) if "`o1_nom_regret`" in line)
    assert "ratio undefined; difference 0.4 [" in row and "**holds**" in row  # not the one seed's ratio, 8
    assert block["o3_planner_ade"]["difference_m"]["mean"] == pytest.approx(0.01)
    assert "closed_loop_collisions" not in block  # no closed loop was given


def test_the_game_regret_is_the_safe_planners_and_a_denominator_within_the_noise_reads_the_difference():
    """``o1_game_regret`` is R(safe, adv) / R(safe, mle), what the game maximises; where some seed's R(safe, mle)
    is no larger than the difference's 95 % half-width, the ratio is noise and the verdict reads the difference."""
    def grid(safe_mle, safe_adv):
        return {"demo": {"gt": 0.0, "mle": 0.1, "adv": 0.1}, "nom": {"gt": 0.4, "mle": 0.3, "adv": 0.5},
                "safe": {"gt": 0.2, "mle": safe_mle, "adv": safe_adv}}

    ade = {"mle_forecaster": 1.0, "adv_forecaster": 1.05, "nom_planner": 0.2, "safe_planner": 0.21}
    one = claim_values(grid(0.3, 0.5), grid(0.3, 0.5), ade)
    assert one["o1_game_regret"] == pytest.approx(2.0) and one["o1_game_regret_base"] == pytest.approx(0.2)
    # R(safe, mle) = 0.001, 0.2, 0.2 and a difference of 0.1 +- 0.05: seed 0's ratio (101) is noise
    seeds = [claim_values(grid(0.101, 0.201), grid(0.101, 0.201), ade),
             claim_values(grid(0.3, 0.35), grid(0.3, 0.35), ade), claim_values(grid(0.3, 0.45), grid(0.3, 0.45), ade)]
    entry = claims_block(seeds)["o1_game_regret"]
    assert entry["mean"] > 30 and entry["basis"].startswith("regret difference")
    assert entry["difference"]["values"] == pytest.approx([0.1, 0.05, 0.15])
    assert entry["verdict"] == verdict([0.1, 0.05, 0.15], CLAIMS["o1_cost"].__class__("", 0.0, "above"))["verdict"]
    clear = [claim_values(grid(0.3, m), grid(0.3, m), ade) for m in (0.5, 0.52, 0.48)]  # bases 0.2 >> noise
    assert claims_block(clear)["o1_game_regret"]["basis"] == "95 % interval over 3 seeds"


def test_the_deterministic_expert_is_reported_with_its_binomial_interval():
    """SARL's 2 collisions in 500 cases read 0.004 [0.0005, 0.0144] (Clopper-Pearson); the planners, whose spread
    is over seeds, keep their plain rates."""
    from gtfp.pipeline.report import _closed_md, rate_cell

    expert = {"success_rate": 0.996, "collision_rate": 0.004, "timeout_rate": 0.0, "nav_time": 10.5,
              "discomfort_freq": 0.01, "episodes": 500}
    planner = {**expert, "success_rate": 0.9, "collision_rate": 0.1}
    assert rate_cell(expert, "collision_rate", 3, interval=True) == "0.004 [0.0005, 0.0144]"
    lines = _closed_md({"expert": expert, "safe_planner": planner}, "sarl")
    row = next(line for line in lines if line.startswith("| expert (sarl)"))
    assert "1.00 [0.986, 1.000]" in row and "0.00 [0.000, 0.014]" in row and "Clopper-Pearson" in lines[0]
    assert "| safe_planner | 0.90 | 0.10 | 0.00 |" in "\n".join(lines)
    summary = {k: {"mean": v, "ci95": 0.0, "std": 0.0, "n": 5, "values": [v] * 5} for k, v in expert.items()}
    assert rate_cell(summary, "collision_rate", 3, interval=True) == "0.004 [0.0005, 0.0144]"  # a five-seed summary
    assert not any("Clopper" in line for line in _closed_md({"safe_planner": planner}, "sarl"))
