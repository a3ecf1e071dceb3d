"""Open-loop matrix and errors on hand-made windows, the closed-loop PlanningPolicy, stats and plot helpers."""
from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from gtfp import keys
from gtfp.envs import CrowdNavConfig
from gtfp.envs.outcome import COLLISION, SUCCESS, TIMEOUT
from gtfp.envs.cases import crowdnav_cases
from gtfp.envs.transforms import PositionHistory
from gtfp.envs.scenarios import scenario_cases, scenario_config
from gtfp.eval.closed_loop import evaluate_cases, evaluate_policies
from gtfp.eval.open_loop import (
    MLE_SIDE,
    evaluate_open_loop,
    game_validation,
    mle_side,
    performance_gap,
    predict,
    straight_to_goal,
)
from gtfp.eval.claims import claim_values, claims_block
from gtfp.model_ids import FORECASTS, MODELS, PLANS
from gtfp.eval.plots import PANEL_CLAIMS, panel_title, pick_contrast_case, plot_matrix, select_panels
from gtfp.eval.stats import binomial_ci, mean_ci, paired_rates, summarize
from gtfp.modules.constant_velocity import ConstantVelocityForecaster
from gtfp.modules.forecaster import Forecaster
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.modules.planner import Planner
from gtfp.modules.robot_policies import LinearRobotPolicy
from gtfp.objectives import chomp_cost, collisions

W, H, TH, TF = 7, 3, 4, 5
OFFSET = torch.tensor([0.3, -0.4])  # |OFFSET| = 0.5


def _windows() -> TensorDict:
    """Humans at constant velocity, the robot straight at its goal at 0.25 m/step; some future steps missing."""
    g = torch.Generator().manual_seed(0)
    steps = torch.arange(-TH + 1, TF + 1, dtype=torch.float32)  # [Th + Tf]
    h0 = torch.randn(W, H, 1, 2, generator=g)
    hv = 0.3 * torch.randn(W, H, 1, 2, generator=g)
    humans = h0 + hv * steps[:, None]
    r0 = torch.randn(W, 2, generator=g)
    goal = r0 + torch.tensor([0.0, 3.0])
    robot_hist = r0.unsqueeze(1) + torch.tensor([0.0, 0.25]) * steps[:TH, None]
    robot_fut = straight_to_goal(robot_hist, goal, TF, 0.25)
    future_mask = torch.ones(W, H, TF, dtype=torch.bool)
    future_mask[0, :, 3:] = False  # window 0's episode ends after 3 steps: every human masked
    future_mask[1, 2] = False  # human 2 of window 1 has no future at all
    human_fut = torch.where(future_mask.unsqueeze(-1), humans[:, :, TH:], torch.nan)  # padding may hold anything
    return TensorDict({
        keys.ROBOT_HISTORY: robot_hist, keys.ROBOT_FUTURE: robot_fut, keys.ROBOT_GOAL: goal,
        keys.HUMANS_HISTORY: humans[:, :, :TH], keys.HUMANS_HISTORY_MASK: torch.ones(W, H, TH, dtype=torch.bool),
        keys.HUMANS_FUTURE: human_fut, keys.HUMANS_FUTURE_MASK: future_mask,
        ("robot", "future_mask"): future_mask[:, 0],
        "episode": torch.tensor([0, 0, 1, 1, 2, 3, 3]),
    }, batch_size=[W])


def _copy(src, dst, shift=None) -> TensorDictModule:
    """A module writing ``src`` (optionally shifted by a constant) to ``dst``: an oracle forecaster or planner."""
    return TensorDictModule(lambda x: x if shift is None else x + shift, in_keys=[src], out_keys=[dst])


def _oracles():
    return dict(mle_forecaster=_copy(keys.HUMANS_FUTURE, keys.HUMANS_FORECAST),
                adv_forecaster=_copy(keys.HUMANS_FUTURE, keys.HUMANS_FORECAST, OFFSET),
                nom_planner=_copy(keys.ROBOT_FUTURE, keys.ROBOT_PLAN),
                cost_planner=_copy(keys.ROBOT_FUTURE, keys.ROBOT_PLAN, OFFSET),
                safe_planner=_copy(keys.ROBOT_FUTURE, keys.ROBOT_PLAN, -OFFSET))


def test_matrix_against_chomp_on_the_same_tensors():
    w = _windows()
    result, per_window = evaluate_open_loop(w, **_oracles(), goal_step=0.25, radius_sum=0.6, epsilon=0.2)
    mask = w[keys.HUMANS_FUTURE_MASK]
    demo, gt = w[keys.ROBOT_FUTURE], w[keys.HUMANS_FUTURE]
    plans = {"demo": demo, "nom": demo, "cost": demo + OFFSET, "safe": demo - OFFSET}
    forecasts = {"gt": gt, "mle": gt, "adv": gt + OFFSET}
    for p in PLANS:
        for f in FORECASTS:
            cost = chomp_cost(plans[p], torch.nan_to_num(forecasts[f]), mask=mask)
            hit = collisions(plans[p], torch.nan_to_num(forecasts[f]), mask=mask)
            torch.testing.assert_close(per_window["cost", p, f], cost)
            assert torch.equal(per_window["collision", p, f], hit)
            assert result.cost[p][f] == pytest.approx(cost.double().mean().item(), rel=1e-6)
            assert result.collision_rate[p][f] == pytest.approx(hit.double().mean().item())
    # The safe plan against the adversary is the demo against the truth shifted twice.
    assert result.cost["safe"]["adv"] == pytest.approx(
        chomp_cost(demo - 2 * OFFSET, torch.nan_to_num(gt), mask=mask).double().mean().item(), rel=1e-6)
    assert all(math.isfinite(result.cost[p][f]) for p in PLANS for f in FORECASTS)
    assert result.windows == W


def test_errors_of_oracles_and_baselines():
    result, per_window = evaluate_open_loop(_windows(), **_oracles(), goal_step=0.25)
    assert result.ade["mle_forecaster"] == 0 and result.fde["mle_forecaster"] == 0
    assert result.ade["nom_planner"] == 0 and result.fde["nom_planner"] == 0
    for model in ("adv_forecaster", "cost_planner", "safe_planner"):  # a constant 0.5 m offset everywhere valid
        assert result.ade[model] == pytest.approx(0.5, abs=1e-6)
        assert result.fde[model] == pytest.approx(0.5, abs=1e-6)
        torch.testing.assert_close(per_window["ade", model], torch.full((W,), 0.5))
    # The humans move at constant velocity and the robot straight at its goal: both baselines are exact.
    assert result.ade["cv_forecaster"] == pytest.approx(0, abs=1e-5)
    assert result.ade["goal_planner"] == pytest.approx(0, abs=1e-6)
    assert result.fde["goal_planner"] == pytest.approx(0, abs=1e-6)
    assert result.ade["cv_planner"] > 0  # the robot stops at its goal, so constant velocity overshoots
    assert set(MODELS) <= set(result.ade)


def test_masked_humans_and_steps_never_count():
    w = _windows()
    # Put human 2 of window 1 (no future) and window 0's missing steps right on the demonstrated plan.
    future = w[keys.HUMANS_FUTURE].clone()
    future[1, 2] = w[keys.ROBOT_FUTURE][1]
    future[0, :, 3:] = w[keys.ROBOT_FUTURE][0, 3:]
    w[keys.HUMANS_FUTURE] = future
    far = w.clone()
    far[keys.HUMANS_FUTURE] = torch.where(w[keys.HUMANS_FUTURE_MASK].unsqueeze(-1), future, 1e3)
    a, _ = evaluate_open_loop(w, **_oracles())
    b, _ = evaluate_open_loop(far, **_oracles())
    assert a.cost == b.cost and a.collision_rate == b.collision_rate and a.ade == b.ade and a.fde == b.fde


def test_predict_is_batch_size_invariant_and_leaves_the_windows_alone():
    torch.manual_seed(0)
    w = _windows()
    w[keys.HUMANS_FUTURE] = torch.nan_to_num(w[keys.HUMANS_FUTURE])
    models = dict(mle_forecaster=Forecaster(history=TH, horizon=TF),
                  adv_forecaster=Forecaster(history=TH, horizon=TF),
                  nom_planner=Planner(history=TH, horizon=TF), safe_planner=Planner(history=TH, horizon=TF))
    before = w.clone()
    whole = predict(w, **models, batch_size=4096)
    parts = predict(w, **models, batch_size=3)
    torch.testing.assert_close(whole, parts)
    assert (w == before).all() and keys.HUMANS_FORECAST not in w.keys(include_nested=True)
    assert whole["forecast", "mle"].shape == (W, H, TF, 2) and whole["plan", "safe"].shape == (W, TF, 2)
    with pytest.raises(TypeError, match="nom_planner must be a TensorDictModule"):
        predict(w, **{**models, "nom_planner": torch.nn.Linear(2, 2)})


@pytest.mark.parametrize("modes", [1, 3])
def test_predictions_reused_from_the_frozen_side_are_the_ones_predicted(modes):
    """A game's validation takes the MLE-Forecaster's and Nom-Planner's predictions made once (``mle_side``) and
    computes the rest, in the same batches: every entry of the matrix is bit for bit the one computed whole."""
    torch.manual_seed(0)
    w = _windows()
    w[keys.HUMANS_FUTURE] = torch.nan_to_num(w[keys.HUMANS_FUTURE])
    models = dict(mle_forecaster=Forecaster(history=TH, horizon=TF, modes=modes),
                  adv_forecaster=Forecaster(history=TH, horizon=TF, modes=modes),
                  nom_planner=Planner(history=TH, horizon=TF, modes=modes),
                  safe_planner=Planner(history=TH, horizon=TF, modes=modes),
                  cost_planner=Planner(history=TH, horizon=TF, modes=modes))
    whole, per_window = evaluate_open_loop(w, **models, batch_size=5)
    frozen = mle_side(w, models["mle_forecaster"], models["nom_planner"], batch_size=5)
    assert sorted(frozen.keys(include_nested=True, leaves_only=True)) == sorted(
        key for key in MLE_SIDE if key in per_window.keys(include_nested=True))
    reused, reused_per_window = evaluate_open_loop(w, **models, batch_size=5, frozen=frozen)
    assert reused == whole
    assert (reused_per_window == per_window).all()
    game = {k: v for k, v in models.items() if k != "cost_planner"}
    assert game_validation(w, **game, cost_coeff=0.1, batch_size=5, frozen=frozen) == game_validation(
        w, **game, cost_coeff=0.1, batch_size=5)
    with pytest.raises(ValueError, match="frozen holds"):
        predict(w, **models, frozen=frozen[:3])


def test_performance_gap_of_the_demonstrator_is_zero():
    w = _windows()
    oracle = _oracles()
    gap = performance_gap(w, oracle["mle_forecaster"], oracle["nom_planner"], cost_coeff=0.1)
    assert gap["gt_regret"] == 0 and gap["mse"] == 0 and gap["gt_loss"] == 0
    shifted = performance_gap(w, oracle["mle_forecaster"], oracle["safe_planner"], cost_coeff=0.1, mle_coeff=2.0)
    assert shifted["mse"] == pytest.approx(0.125)  # (0.3^2 + 0.4^2) / 2 per coordinate
    assert shifted["gt_loss"] == pytest.approx(2.0 * 0.125 + 0.1 * shifted["gt_regret"])


def _performance_gap_formula(windows, forecaster, planner, cost_coeff, mle_coeff, batch_size):
    """performance_gap as it was written before it reused SafePlannerLoss (its float64 sums)."""
    sums = {"gt_cost": 0.0, "gt_regret": 0.0, "mse": 0.0}
    with torch.no_grad():
        for chunk in windows.split(batch_size):
            plan = planner(forecaster(chunk.copy()))[keys.ROBOT_PLAN]
            demo, future = chunk[keys.ROBOT_FUTURE], chunk[keys.HUMANS_FUTURE]
            mask = chunk[keys.HUMANS_FUTURE_MASK] & chunk[keys.ROBOT_FUTURE_MASK].unsqueeze(-2)
            cost_plan, cost_demo = chomp_cost(plan, future, mask=mask), chomp_cost(demo, future, mask=mask)
            sums["gt_cost"] += cost_plan.double().sum().item()
            sums["gt_regret"] += (cost_plan - cost_demo).double().sum().item()
            sums["mse"] += (plan - demo).pow(2).double().mean(dim=(-2, -1)).sum().item()
    out = {k: v / windows.shape[0] for k, v in sums.items()}
    out["gt_loss"] = mle_coeff * out["mse"] + cost_coeff * out["gt_regret"]
    return out


def test_performance_gap_is_the_safe_planner_loss_on_the_true_futures():
    """Costs are bit-identical to the formula it replaced; the per-window MSE is now the loss's float32
    mean of Tf x 2 squared errors instead of a float64 one (relative error below ~1e-7), so ``mse`` and
    ``gt_loss`` agree to 1e-6 (windows are still accumulated in float64)."""
    torch.manual_seed(0)
    w = _windows()
    w[keys.HUMANS_FUTURE] = torch.where(w[keys.HUMANS_FUTURE_MASK].unsqueeze(-1), w[keys.HUMANS_FUTURE], torch.nan)
    w[keys.ROBOT_FUTURE] = w[keys.ROBOT_FUTURE] + 0.3 * torch.randn(W, TF, 2)
    forecaster, planner = Forecaster(history=TH, horizon=TF), Planner(history=TH, horizon=TF)
    planner.eval()  # performance_gap puts them in eval mode; the reference runs them as they are
    forecaster.eval()
    for batch_size in (3, 4096):
        gap = performance_gap(w, forecaster, planner, cost_coeff=0.4, mle_coeff=2.0, batch_size=batch_size)
        reference = _performance_gap_formula(w, forecaster, planner, 0.4, 2.0, batch_size)
        assert gap["gt_cost"] > 0 and gap["gt_regret"] != 0
        assert (gap["gt_cost"], gap["gt_regret"]) == (reference["gt_cost"], reference["gt_regret"])
        for key in ("mse", "gt_loss"):
            assert gap[key] == pytest.approx(reference[key], rel=1e-6, abs=0)


def test_game_validation_tracks_the_claims_of_the_matrix_each_epoch():
    w, oracle = _windows(), _oracles()
    result, _ = evaluate_open_loop(w, **oracle)
    oracle.pop("cost_planner")  # a game's val has no Cost-Planner: it is trained in its own stage
    val = game_validation(w, **oracle, cost_coeff=0.1, batch_size=3)
    gap = performance_gap(w, oracle["adv_forecaster"], oracle["safe_planner"], cost_coeff=0.1)
    assert {k: v for k, v in val.items() if k.startswith("planner/")} == {f"planner/{k}": v for k, v in gap.items()}
    assert val["o1/nom_adv_cost"] == pytest.approx(result.cost["nom"]["adv"], rel=1e-6)
    assert val["o1/ratio"] == pytest.approx(result.cost["nom"]["adv"] / result.cost["nom"]["mle"], rel=1e-6)
    regret = {f: result.cost["nom"][f] - result.cost["demo"][f] for f in ("adv", "mle")}
    assert val["claims/o1_nom_regret_difference"] == pytest.approx(regret["adv"] - regret["mle"], rel=1e-6)
    assert regret["mle"] <= 0 and "claims/o1_nom_regret" not in val  # no regret to compare against: undefined
    assert val["claims/o2_cost_gt"] == pytest.approx(result.cost["safe"]["gt"] / result.cost["nom"]["gt"], rel=1e-6)
    assert "claims/o3_forecaster_ade" not in val  # a perfect MLE-Forecaster: the ratio is undefined, left out
    # Humans forecast onto the Nom plan: the most hazardous forecasts for it.
    on_plan = TensorDictModule(lambda plan, m: plan.unsqueeze(-3).expand(*m.shape, 2),
                               in_keys=[keys.ROBOT_FUTURE, keys.HUMANS_FUTURE_MASK], out_keys=[keys.HUMANS_FORECAST])
    hazardous = game_validation(w, **{**oracle, "adv_forecaster": on_plan}, cost_coeff=0.1)
    assert hazardous["o1/ratio"] > 5 and hazardous["claims/o1_cost"] == hazardous["o1/ratio"]


# ----------------------------------------------------------------------------- closed loop


def _straight_to_goal_modules(horizon: int = 8):
    forecaster = TensorDictModule(lambda h: h[..., -1:, :].expand(*h.shape[:-2], horizon, 2),
                                  in_keys=[keys.HUMANS_HISTORY], out_keys=[keys.HUMANS_FORECAST])
    planner = TensorDictModule(lambda h, g: straight_to_goal(h, g, horizon, 0.25),
                               in_keys=[keys.ROBOT_HISTORY, keys.ROBOT_GOAL], out_keys=[keys.ROBOT_PLAN])
    return forecaster, planner


def test_planning_policy_with_a_straight_planner_is_crowdnavs_linear_policy():
    """Replanning straight at the goal at v_pref and taking the first step is CrowdNav's Linear robot."""
    cases = crowdnav_cases("circle_crossing", "test", 40)
    policy = PlanningPolicy(*_straight_to_goal_modules(), time_step=0.25)
    ours, ours_out, rollout = evaluate_cases(policy, cases, transform=PositionHistory(history=8), record=True)
    ref, ref_out, ref_rollout = evaluate_cases(LinearRobotPolicy(), cases, record=True)
    assert torch.equal(ours_out["event"], ref_out["event"]) and torch.equal(ours_out["steps"], ref_out["steps"])
    assert ours.collision_rate == ref.collision_rate and len(set(ref_out["steps"].tolist())) > 5
    running = torch.arange(rollout.shape[1]) < ours_out["steps"].unsqueeze(1)  # [E, T]
    torch.testing.assert_close(rollout["next", "robot", "position"][running],
                               ref_rollout["next", "robot", "position"][running], atol=1e-5, rtol=0)
    assert rollout["robot", "plan"].shape[:2] == rollout.shape and rollout["humans", "forecast"].shape[-2:] == (8, 2)


@pytest.mark.every_cpu
def test_the_models_passes_on_two_threads_give_the_numbers_of_one():
    """The evaluation runs the models' passes on every CPU (``eval_threads``) and its sums on one: CrowdNav's
    sizes, where the LSTMs split their work across threads, give the same matrix, means and closed-loop
    outcomes, and the caller's thread count is back after each."""
    torch.manual_seed(0)
    models = dict(mle_forecaster=Forecaster(), adv_forecaster=Forecaster(), nom_planner=Planner(), safe_planner=Planner())
    g = torch.Generator().manual_seed(1)
    w = TensorDict({
        "robot": {"history": torch.randn(600, 8, 2, generator=g), "goal": torch.randn(600, 2, generator=g),
                  "future": torch.randn(600, 8, 2, generator=g)},
        "humans": {"history": torch.randn(600, 5, 8, 2, generator=g), "history_mask": torch.ones(600, 5, 8, dtype=torch.bool),
                   "future": torch.randn(600, 5, 8, 2, generator=g), "future_mask": torch.ones(600, 5, 8, dtype=torch.bool)}},
        [600])
    cases = crowdnav_cases("circle_crossing", "test", 64)
    policy = PlanningPolicy(models["mle_forecaster"], models["nom_planner"], time_step=0.25)
    before = torch.get_num_threads()
    runs = {}
    for threads in (1, 2):
        result, per_window = evaluate_open_loop(w, **models, batch_size=256, threads=threads)
        assert torch.get_num_threads() == before
        metrics, outcomes, _ = evaluate_cases(policy, cases, transform=PositionHistory(history=8), policy_threads=threads)
        assert torch.get_num_threads() == before
        runs[threads] = (result, per_window, metrics, outcomes)
    (r1, w1, m1, o1), (r2, w2, m2, o2) = runs[1], runs[2]
    assert json.dumps(r1.to_json()) == json.dumps(r2.to_json()) and (w1 == w2).all()  # as text: NaN equals NaN
    assert json.dumps(m1.to_json()) == json.dumps(m2.to_json()) and (o1 == o2).all()


def test_a_refined_planning_policy_executes_the_refined_plan_and_collides_less():
    """A straight-to-goal planner crosses the circle's centre into the humans (nearly every case
    collides); refining its plans against constant-velocity forecasts steers around some of them. The humans'
    radii are CrowdNav's randomized ones (0.3 to 0.5 m), which the refinement reads."""
    config = CrowdNavConfig(randomize_attributes=True)
    cases = crowdnav_cases("circle_crossing", "test", 100, config=config)
    _, planner = _straight_to_goal_modules()
    refiner = PlanRefiner(steps=10, step_size=0.05, weight=1.0)
    raw, refined = (evaluate_cases(PlanningPolicy(ConstantVelocityForecaster(horizon=8), planner, time_step=0.25,
                                                  refiner=r), cases, config=config, transform=PositionHistory(history=8),
                                   record=True)
                    for r in (None, refiner))
    assert raw[0].collision_rate > 0.9 and refined[0].collision_rate < raw[0].collision_rate - 0.1
    running = torch.arange(refined[2].shape[1]) < refined[1]["steps"].unsqueeze(1)  # [E, T]
    rollout = refined[2][running]  # every decision taken: the plan written is the refined one
    straight = planner(rollout.clone())["robot", "plan"]
    radii = (rollout["robot", "radius"].unsqueeze(-2) + rollout["humans", "radius"]).squeeze(-1)  # [N, H]
    assert float(radii.max()) > 0.75  # some humans are well above the nominal 0.3 m
    expected = refiner(straight, rollout["humans", "forecast"], radii=radii)
    torch.testing.assert_close(rollout["robot", "plan"], expected)
    assert not torch.equal(expected, straight)
    assert not torch.equal(expected, refiner(straight, rollout["humans", "forecast"]))  # the radii were used


def test_planning_policy_clips_and_masks():
    forecaster, _ = _straight_to_goal_modules(horizon=2)
    fast = TensorDictModule(lambda h: h[..., -1:, :] + torch.tensor([[0.5, 0.0], [1.0, 0.0]]),  # 2 m/s, then more
                            in_keys=[keys.ROBOT_HISTORY], out_keys=[keys.ROBOT_PLAN])
    td = TensorDict({keys.ROBOT_HISTORY: torch.zeros(3, 4, 2), keys.ROBOT_GOAL: torch.ones(3, 2),
                     ("robot", "v_pref"): torch.tensor([[1.0], [1.0], [3.0]]),
                     keys.HUMANS_HISTORY: torch.zeros(3, 2, 4, 2), "episode_step": torch.tensor([[0], [2], [9]])}, [3])
    out = PlanningPolicy(forecaster, fast, time_step=0.25)(td)
    torch.testing.assert_close(out["robot", "action"], torch.tensor([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]))
    expected = torch.tensor([[False, False, False, True], [False, True, True, True], [True, True, True, True]])
    assert torch.equal(out[keys.HUMANS_HISTORY_MASK], expected.unsqueeze(1).expand(3, 2, 4))


# ----------------------------------------------------------------------------- stats and plots


def test_mean_ci_is_the_student_t_interval():
    values = [0.2, 0.25, 0.31, 0.22, 0.27]
    mean, half = mean_ci(values)
    std = torch.tensor(values, dtype=torch.float64).std().item()
    assert mean == pytest.approx(0.25) and half == pytest.approx(2.7764451051977987 * std / math.sqrt(5))
    out = summarize([{"a": {"x": 1.0, "ok": True, "name": "n"}}, {"a": {"x": 3.0, "ok": False, "name": "n"}}])
    assert out["a"]["x"]["mean"] == 2.0 and out["a"]["ok"]["mean"] == 0.5 and out["a"]["name"] == "n"
    assert out["a"]["ok"]["count"] == 1 and "count" not in out["a"]["x"]
    assert out["a"]["x"]["ci95"] == pytest.approx(12.706204736174707 * math.sqrt(2) / math.sqrt(2))
    one = summarize([{"path": None}, {"path": 8.5}])["path"]  # defined on one seed only: no spread, valid JSON
    assert one["mean"] == 8.5 and one["ci95"] is None and one["std"] is None and json.dumps(one, allow_nan=False)
    with pytest.raises(ValueError, match="a.name differs"):
        summarize([{"a": {"name": "n"}}, {"a": {"name": "m"}}])
    with pytest.raises(ValueError, match="run 1 has keys"):
        summarize([{"a": 1.0}, {"b": 1.0}])


def test_select_scenes_prefers_the_condition_and_distinct_episodes():
    w = _windows()
    result, per_window = evaluate_open_loop(w, **_oracles())
    per_window["collision", "nom", "adv"] = torch.tensor([True, True, False, True, True, False, True])
    per_window["collision", "safe", "adv"] = torch.tensor([False, False, False, True, False, False, False])
    per_window["collision", "nom", "gt"] = torch.tensor([False, False, False, False, False, False, True])
    per_window["cost", "nom", "adv"] = torch.tensor([1.0, 2.0, 9.0, 8.0, 0.5, 0.0, 3.0])
    per_window["cost", "safe", "adv"] = torch.zeros(W)
    # Qualifying (Nom hits the adversary but not the truth, Safe avoids it): windows 0, 1, 4, ranked 1, 0, 4;
    # then the rest by score. One window per episode: window 1 stands for episode 0, window 2 for episode 1.
    assert select_panels(per_window, "o2", 3, episode=w["episode"]).tolist() == [1, 4, 2]
    assert select_panels(per_window, "o2", 7).tolist() == [1, 0, 4, 2, 3, 6, 5]
    eligible = torch.tensor([True, False, True, True, True, True, True])  # e.g. window 1's history is partial
    assert select_panels(per_window, "o2", 3, episode=w["episode"], eligible=eligible).tolist() == [0, 4, 2]


def test_plot_matrix_and_contrast_case(tmp_path):
    grid = {p: {f: float(i + j) for j, f in enumerate(FORECASTS)} for i, p in enumerate(PLANS)}
    path = plot_matrix(grid, grid, tmp_path / "fig3.png", cost_ci=grid, collision_ci=grid)
    assert path.is_file() and path.stat().st_size > 10_000
    with pytest.raises(KeyError, match="missing entry"):
        plot_matrix({"demo": {}}, grid, tmp_path / "bad.png")
    a, b = torch.tensor([SUCCESS, COLLISION, COLLISION]), torch.tensor([SUCCESS, TIMEOUT, SUCCESS])
    assert pick_contrast_case(a, b) == 2 and pick_contrast_case(b, a) == 0


def test_a_figure_title_states_the_claims_as_the_report_does():
    """Fig. 4-6's titles read the one encoding of the claims: the same values and verdicts as ``results.md``."""
    result, _ = evaluate_open_loop(_windows(), **_oracles())
    values = claim_values(result.cost, result.collision_rate, result.ade)
    for kind, names in PANEL_CLAIMS.items():
        title = panel_title(kind, result)
        for name in names:
            if values[name] is None:
                assert f"{name} undefined" in title
                continue
            assert f"{name} {values[name]:.3f} ({claims_block([values])[name]['verdict']}:" in title
    assert "o2_cost_gt" in panel_title("o2", result) and "C(safe, adv)" not in panel_title("o2", result)


def test_paired_rates_compare_two_policies_case_by_case():
    """Known cases: McNemar's exact p on 10 against 2 discordant cases; identical outcomes differ by nothing;
    over seeds the difference is the mean of each seed's, and its bootstrap interval covers it and narrows with
    more cases."""
    a = torch.zeros(100, dtype=torch.bool)
    b = a.clone()
    a[:10], b[10:12], a[12:17], b[12:17] = True, True, True, True
    out = paired_rates(a.numpy(), b.numpy())
    assert (out["a_only"], out["b_only"], out["n"]) == (10, 2, 100) and out["difference"] == pytest.approx(0.08)
    assert out["p_value"] == pytest.approx(2 * (1 + 12 + 66) / 4096)
    assert out["ci95"][0] < 0.08 < out["ci95"][1]
    same = paired_rates(a.numpy(), a.numpy())
    assert same["difference"] == 0 and same["ci95"] == [0.0, 0.0] and same["p_value"] == 1.0
    g = torch.Generator().manual_seed(0)
    seeds_a = torch.rand(5, 400, generator=g) < 0.2
    seeds_b = torch.rand(5, 400, generator=g) < 0.1
    many = paired_rates(seeds_a.numpy(), seeds_b.numpy())
    per_seed = (seeds_a.double().mean(-1) - seeds_b.double().mean(-1)).mean().item()
    assert many["difference"] == pytest.approx(per_seed) and many["ci95"][0] < per_seed < many["ci95"][1]
    few = paired_rates(seeds_a[:1, :80].numpy(), seeds_b[:1, :80].numpy())
    assert few["ci95"][1] - few["ci95"][0] > 2 * (many["ci95"][1] - many["ci95"][0])
    with pytest.raises(ValueError, match="the same cases"):
        paired_rates(seeds_a.numpy(), seeds_b[:, :10].numpy())


def test_binomial_intervals_of_a_deterministic_policy():
    assert [round(x, 4) for x in binomial_ci(2, 500)] == [0.0005, 0.0144]  # the Clopper-Pearson figure
    low, high = binomial_ci(0, 500, method="wilson")
    assert low == 0 and 0 < high < 0.01
    assert binomial_ci(500, 500)[1] == 1.0
    with pytest.raises(ValueError, match="whole numbers"):
        binomial_ci(3, 2)


def test_policies_evaluated_together_give_each_policy_its_own_results():
    """Several planners in one env (one step for all, each policy on its own rows) give, policy by policy, exactly
    what each gives alone: metrics, per-case outcomes and the recorded steps of its episodes, on CrowdNav's cases
    (randomized radii) and a scripted stress scenario. The straight planner collides early and the trained-from-
    nothing ones run on, so policies stop being called while others still run."""
    torch.manual_seed(0)
    straight_f, straight_p = _straight_to_goal_modules()
    policies = {"straight": PlanningPolicy(straight_f, straight_p, time_step=0.25),
                "refined": PlanningPolicy(ConstantVelocityForecaster(horizon=8), straight_p, time_step=0.25,
                                          refiner=PlanRefiner(steps=5, step_size=0.05, weight=1.0)),
                "net": PlanningPolicy(Forecaster(history=8, horizon=8, hidden=16),
                                      Planner(history=8, horizon=8, hidden=16), time_step=0.25)}
    base = CrowdNavConfig(randomize_attributes=True)
    stress = scenario_config("goal_change", base)
    for config, cases in ((base, crowdnav_cases("circle_crossing", "test", 6, config=base)),
                          (stress, scenario_cases("goal_change", "test", 4, config=stress))):
        together = evaluate_policies(policies, cases, config=config, transform=PositionHistory(history=8), record=True)
        assert list(together) == list(policies)
        ended = []
        for name, policy in policies.items():
            metrics, outcomes, rollout = evaluate_cases(policy, cases, config=config,
                                                        transform=PositionHistory(history=8), record=True)
            joint_metrics, joint_outcomes, joint_rollout = together[name]
            assert json.dumps(joint_metrics.to_json()) == json.dumps(metrics.to_json()), name
            assert (joint_outcomes == outcomes).all(), name
            running = torch.arange(rollout.shape[1]) < outcomes["steps"].unsqueeze(1)  # [E, T]
            assert (joint_rollout[:, :rollout.shape[1]][running] == rollout[running]).all(), name
            ended.append(rollout.shape[1])
        assert len(set(ended)) > 1  # the policies' last episodes end at different steps
    with pytest.raises(ValueError, match="'linear' writes"):
        evaluate_policies({"straight": policies["straight"], "linear": LinearRobotPolicy()}, cases, config=stress,
                          transform=PositionHistory(history=8))
