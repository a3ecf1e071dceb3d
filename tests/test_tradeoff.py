"""The trade-off sweep's quick form, as a user runs it: one pipeline per lambda on shared demonstrations, then
every planner raw and refined at each margin on the three case sets, with the figure and the Pareto fronts."""
from __future__ import annotations

import json

import pytest

from conftest import run_recipe
from gtfp.model_ids import PLANNERS
from gtfp.pipeline.tradeoff import TRADEOFF_SETS


@pytest.mark.slow
def test_the_quick_sweep_writes_every_point_and_the_figure(tmp_path):
    out = tmp_path / "sweep"
    args = ["--quick", "expert.policy=orca", "logger.backend=none", "progress_bar=false", "--lambdas", "0.1", "0.4",
            "--margins", "0.1", "0.3", "--out", str(out)]
    done = run_recipe("crowdnav_tradeoff.py", *args, tmp=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads((out / "tradeoff.json").read_text())
    keys = {(p["planner"], p["lambda"], p["margin"]) for p in report["points"]}
    assert keys == {(str(pl), lam, m) for pl in PLANNERS for lam in (0.1, 0.4) for m in (None, 0.1, 0.3)}
    for point in report["points"]:
        for case_set in TRADEOFF_SETS:
            rate = point[case_set]["collision_rate"]
            assert 0 <= rate["mean"] <= 1 and point[case_set]["episodes"] == (16 if case_set == "standard" else 4)
    assert set(report["pareto_front"]) == set(TRADEOFF_SETS) and all(report["pareto_front"].values())
    assert (out / "plots" / "tradeoff.png").stat().st_size > 5000
    assert len(list((out / "demos").iterdir())) == 1  # collected once, for both lambdas
    shared = out / "lambda_0.4" / "seed_0" / "mle_forecaster"  # trained once, for both lambdas
    assert shared.is_symlink() and shared.resolve() == (out / "lambda_0.1" / "seed_0" / "mle_forecaster").resolve()
    first, second = (json.loads((out / f"lambda_{lam}" / "seed_0" / "results.json").read_text())["results"]
                     for lam in ("0.1", "0.4"))
    assert first["ade"]["mle_forecaster"] == second["ade"]["mle_forecaster"]
    assert first["cost"]["safe"] != second["cost"]["safe"]  # the lambda-dependent stages are each run's own
    lam = json.loads((out / "lambda_0.4" / "results.json").read_text())
    assert "closed_loop_stress" not in lam and json.loads((out / "lambda_0.4" / "seed_0" / "results.json").read_text())
    refused = run_recipe("crowdnav_tradeoff.py", *args[:-2], "--margins", "0", "--out", str(out), tmp=tmp_path)
    assert refused.returncode != 0 and "--margins must be > 0" in refused.stderr
