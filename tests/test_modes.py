"""K-mode forecasts: one mode is today's model bit for bit, the mixture likelihood and best-of-K errors on known
answers and random inputs, and a two-mode forecaster that learns a left-or-right crowd a unimodal one averages."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

from gtfp.modules.forecaster import Forecaster
from gtfp.modules.modes import modes_as_agents, most_likely
from gtfp.modules.trajectron import TrajectronForecaster, TrajectronPlanner
from gtfp.eval.open_loop import performance_gap
from gtfp.modules.plan_policy import PlanningPolicy
from gtfp.modules.planner import Planner
from gtfp.objectives import AdvForecasterLoss, MLEForecasterLoss, SafePlannerLoss
from gtfp.objectives.chomp import chomp_cost
from gtfp.objectives.errors import ade, fde, gaussian_nll, min_ade, min_fde, mixture_nll
from gtfp.objectives.risk import RISKS, chomp_risk, risk_measure

MODE_KEYS = {("humans", "forecast_modes"), ("humans", "forecast_modes_scale"), ("humans", "forecast_log_prob")}


def _windows(n=6, h=4, th=8, tf=8, seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"robot": {"history": torch.randn(n, th, 2, generator=g), "goal": torch.randn(n, 2, generator=g),
                                 "future": torch.randn(n, tf, 2, generator=g)},
                       "humans": {"history": torch.randn(n, h, th, 2, generator=g),
                                  "history_mask": torch.rand(n, h, th, generator=g) > 0.2,
                                  "future": torch.randn(n, h, tf, 2, generator=g),
                                  "future_mask": torch.rand(n, h, tf, generator=g) > 0.2}}, [n])


@pytest.mark.parametrize("make", [lambda: Forecaster(gaussian=True, robot_context=True), lambda: TrajectronForecaster(horizon=8)],
                         ids=["crowdnav", "trajectron"])
def test_one_mode_is_the_unimodal_forecaster(make):
    """``modes=1`` builds the same parameters from the same random stream and writes only the unimodal keys, so
    every checkpoint and result of the unimodal model stays what it was."""
    torch.manual_seed(3)
    default = make()
    torch.manual_seed(3)
    one = type(default)(default.config, modes=1)
    assert {k: v.shape for k, v in one.state_dict().items()} == {k: v.shape for k, v in default.state_dict().items()}
    assert all(torch.equal(a, b) for a, b in zip(one.state_dict().values(), default.state_dict().values()))
    td = _windows()
    out = one(td.clone())
    assert not MODE_KEYS & set(out.keys(include_nested=True))
    assert torch.equal(out["humans", "forecast"], default(td.clone())["humans", "forecast"])


@pytest.mark.parametrize("make", [lambda k: Forecaster(modes=k, robot_context=True),
                                  lambda k: TrajectronForecaster(horizon=8, modes=k)], ids=["crowdnav", "trajectron"])
def test_k_modes_write_the_key_contract_and_their_most_likely_one(make):
    td = _windows()
    out = make(3)(td.clone())
    modes, scales, log_probs = (out[k] for k in (("humans", "forecast_modes"), ("humans", "forecast_modes_scale"),
                                                 ("humans", "forecast_log_prob")))
    assert modes.shape == scales.shape == (6, 4, 3, 8, 2) and log_probs.shape == (6, 4, 3)
    torch.testing.assert_close(log_probs.logsumexp(-1), torch.zeros(6, 4))
    assert bool((scales > 0).all())
    best, best_scale = most_likely(log_probs, modes, scales)
    assert torch.equal(out["humans", "forecast"], best) and torch.equal(out["humans", "forecast_scale"], best_scale)
    present = td["humans", "history_mask"][..., -1]
    pick = log_probs.argmax(-1)
    assert torch.equal(best[present], modes[present, pick[present]])


@pytest.mark.parametrize("seed", range(5))
def test_the_mixture_likelihood_on_random_tracks(seed):
    """Per track: one mode is :func:`gaussian_nll`; the modes' order does not matter; a mode split in two equal
    halves changes nothing; masked steps are never read (NaN there); the pooled value weighs tracks by coordinates."""
    g = torch.Generator().manual_seed(seed)
    b, k, t = 7, 4, 6
    locs, scales = torch.randn(b, k, t, 2, generator=g), torch.rand(b, k, t, 2, generator=g) + 0.2
    log_probs = torch.log_softmax(torch.randn(b, k, generator=g), -1)
    target, mask = torch.randn(b, t, 2, generator=g), torch.rand(b, t, generator=g) > 0.3
    mask[0] = False  # a track with no valid step counts for nothing
    per_track = mixture_nll(locs[:, :1], scales[:, :1], torch.zeros(b, 1), target, mask, batch_dims=1)
    torch.testing.assert_close(per_track[1:], gaussian_nll(locs[:, 0], scales[:, 0], target, mask, batch_dims=1)[1:])
    assert per_track[0] == 0
    value = mixture_nll(locs, scales, log_probs, target.masked_fill(~mask.unsqueeze(-1), torch.nan), mask)
    perm = torch.randperm(k, generator=g)
    torch.testing.assert_close(mixture_nll(locs[:, perm], scales[:, perm], log_probs[:, perm], target, mask), value)
    split = (torch.cat([locs, locs[:, :1]], 1), torch.cat([scales, scales[:, :1]], 1),
             torch.cat([log_probs[:, :1] - math.log(2), log_probs[:, 1:], log_probs[:, :1] - math.log(2)], 1))
    torch.testing.assert_close(mixture_nll(*split, target, mask), value)
    coords = 2 * mask.sum(-1)
    pooled = (mixture_nll(locs, scales, log_probs, target, mask, batch_dims=1) * coords).sum() / coords.sum()
    torch.testing.assert_close(value, pooled)
    # The mixture is at least as likely as its likeliest mode weighted by its probability, at most as the best mode.
    each = torch.stack([mixture_nll(locs[:, j:j + 1], scales[:, j:j + 1], torch.zeros(b, 1), target, mask,
                                    batch_dims=1) for j in range(k)], -1) * coords[:, None]
    mixed = mixture_nll(locs, scales, log_probs, target, mask, batch_dims=1) * coords
    assert bool((mixed[1:] <= (each - log_probs)[1:].min(-1).values + 1e-5).all())
    assert bool((mixed[1:] >= each[1:].min(-1).values - 1e-5).all())


@pytest.mark.parametrize("seed", range(5))
def test_best_of_k_errors_on_random_tracks(seed):
    g = torch.Generator().manual_seed(seed)
    modes, target = torch.randn(5, 3, 4, 6, 2, generator=g), torch.randn(5, 3, 6, 2, generator=g)
    mask = torch.ones(5, 3, 6, dtype=torch.bool)
    per_mode = torch.stack([ade(modes[:, :, j], target, mask, batch_dims=2) for j in range(4)], -1)
    torch.testing.assert_close(min_ade(modes, target, mask, batch_dims=2), per_mode.min(-1).values)
    torch.testing.assert_close(min_ade(modes[:, :, :1], target), ade(modes[:, :, 0], target))
    torch.testing.assert_close(min_fde(modes[:, :, :1], target), fde(modes[:, :, 0], target))
    assert min_fde(modes, target) <= min(fde(modes[:, :, j], target) for j in range(4))
    with pytest.raises(ValueError, match="K, T, 2"):
        min_ade(modes[:, :, 0], target)


def _left_or_right(n: int, seed: int) -> TensorDict:
    """Windows of one human walking +x at 1 m a step, then turning to +y or -y with probability 1/2."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.arange(-7, 1, dtype=torch.float32)
    history = torch.stack([steps, torch.zeros(8)], -1).expand(n, 1, 8, 2)
    side = torch.where(torch.rand(n, generator=g) < 0.5, 1.0, -1.0)
    ahead = torch.arange(1, 9, dtype=torch.float32)
    future = torch.stack([torch.zeros(n, 8), side[:, None] * ahead], -1).unsqueeze(1)
    return TensorDict({"humans": {"history": history.clone(), "history_mask": torch.ones(n, 1, 8, dtype=torch.bool),
                                  "future": future, "future_mask": torch.ones(n, 1, 8, dtype=torch.bool)}}, [n])


def test_two_modes_learn_the_two_turns_that_one_mode_averages():
    torch.manual_seed(0)
    train, test = _left_or_right(256, 0), _left_or_right(256, 1)
    results = {}
    for k, kind in ((1, "nll"), (2, "mixture_nll")):
        forecaster = Forecaster(modes=k, gaussian=True, hidden=32)
        loss = MLEForecasterLoss(forecaster, loss=kind)
        optim = torch.optim.Adam(loss.parameters(), lr=3e-3)
        for _ in range(300):
            optim.zero_grad()
            loss(train)["loss_forecaster"].backward()
            optim.step()
        with torch.no_grad():
            results[k] = loss(test)
            if k == 2:
                probs = forecaster(test.clone())["humans", "forecast_log_prob"].exp()
    assert results[1]["ade"] > 1.5  # the unimodal forecast goes between the turns
    assert results[2]["min_ade"] < 0.5 < results[2]["ade"]  # each turn has its mode; the likeliest is one of them
    assert results[2]["loss_forecaster"] < results[1]["loss_forecaster"]
    torch.testing.assert_close(probs.mean((0, 1)), torch.full((2,), 0.5), atol=0.1, rtol=0)


def test_the_adversary_keeps_near_the_mixture_and_scores_its_most_likely_mode():
    td = _windows()
    forecaster = Forecaster(modes=3)
    loss = AdvForecasterLoss(forecaster, Planner(), mle_loss="mixture_nll")
    out = loss(td)
    out["loss_forecaster"].backward()
    assert forecaster.mode_head.weight.grad is not None and forecaster.mode_head.weight.grad.abs().sum() > 0
    mle = MLEForecasterLoss(forecaster, loss="mixture_nll")(td)
    torch.testing.assert_close(out["loss_forecaster"] + 0.1 * out["regret"], mle["loss_forecaster"])
    with pytest.raises(KeyError, match="forecast_modes"):
        MLEForecasterLoss(Forecaster(), loss="mixture_nll")(td)


@pytest.mark.parametrize("seed", range(8))
def test_the_risk_measures_order_and_meet_at_their_ends(seed):
    """mean <= CVaR_alpha <= max, CVaR falls as alpha grows, is the mean at alpha = 1 and the worst mode once alpha
    is within the worst mode's mass; with one mode all three are its value."""
    g = torch.Generator().manual_seed(seed)
    values = torch.rand(6, 5, generator=g) * 3
    log_probs = torch.log_softmax(torch.randn(6, 5, generator=g) * 2, -1)
    mean, worst = risk_measure(values, log_probs, "mean"), risk_measure(values, log_probs, "max")
    alphas = (0.05, 0.2, 0.5, 0.8, 1.0)
    cvars = torch.stack([risk_measure(values, log_probs, "cvar", a) for a in alphas])
    assert bool((mean <= cvars + 1e-6).all() and (cvars <= worst + 1e-6).all())
    assert bool((cvars[1:] <= cvars[:-1] + 1e-6).all())
    torch.testing.assert_close(cvars[-1], mean)
    top = values.argmax(-1, keepdim=True)
    mass = log_probs.exp().gather(-1, top).squeeze(-1)
    small = torch.stack([risk_measure(values[i], log_probs[i], "cvar", float(mass[i]) * 0.99) for i in range(6)])
    torch.testing.assert_close(small, worst)
    for risk in RISKS:
        torch.testing.assert_close(risk_measure(values[:, :1], torch.zeros(6, 1), risk, 0.3), values[:, 0])
    with pytest.raises(ValueError, match="alpha"):
        risk_measure(values, log_probs, "cvar", 0.0)


def test_the_risk_cost_of_one_mode_is_chomps_and_of_copies_the_same():
    td = _windows()
    plan, forecast = td["robot", "future"], td["humans", "future"] * 0.3
    mask = td["humans", "future_mask"]
    one = chomp_cost(plan, forecast, mask=mask)
    for risk in RISKS:
        torch.testing.assert_close(chomp_risk(plan, forecast.unsqueeze(-3), torch.zeros(6, 4, 1), mask=mask,
                                              risk=risk, alpha=0.3), one)
        copies = forecast.unsqueeze(-3).expand(6, 4, 3, 8, 2)
        torch.testing.assert_close(chomp_risk(plan, copies, torch.full((6, 4, 3), -math.log(3)), mask=mask,
                                              risk=risk, alpha=0.3), one)


class _OneForecast(TensorDictModuleBase):
    """A K-mode forecaster seen as one forecast per human: its modes' keys are dropped."""

    def __init__(self, inner):
        super().__init__()
        self.inner, self.in_keys = inner, inner.in_keys
        self.out_keys = [k for k in inner.out_keys if k not in MODE_KEYS]

    def forward(self, td):
        return self.inner(td).exclude(*MODE_KEYS)


def test_the_planners_cost_is_the_risk_over_the_modes_and_the_adversary_moves_their_probabilities():
    td = _windows()
    torch.manual_seed(0)
    forecaster, planner = Forecaster(modes=3), Planner()
    costs = {risk: SafePlannerLoss(planner, forecaster, risk=risk, alpha=0.3)(td)["cost_plan"] for risk in RISKS}
    assert costs["mean"] <= costs["cvar"] + 1e-6 and costs["cvar"] <= costs["max"] + 1e-6
    single = SafePlannerLoss(planner, _OneForecast(forecaster))(td)["cost_plan"]
    off = SafePlannerLoss(planner, forecaster, risk=None)
    torch.testing.assert_close(off(td)["cost_plan"], single)  # no risk: the most likely mode alone
    adversary = AdvForecasterLoss(forecaster, planner, mle_loss="mixture_nll", mle_coeff=0.0, risk="mean")
    adversary(td)["loss_forecaster"].backward()
    assert forecaster.mode_head.weight.grad.abs().sum() > 0  # the regret alone reaches the mode probabilities
    # The val selection scores plans on the true futures: a K-mode forecaster's modes play no part in it.
    weights = dict(cost_coeff=0.1, mle_coeff=1.0)
    assert performance_gap(td, forecaster, planner, **weights) == performance_gap(td, _OneForecast(forecaster),
                                                                                  planner, **weights)


@pytest.mark.parametrize("make", [lambda k: Planner(modes=k), lambda k: TrajectronPlanner(horizon=8, modes=k)],
                         ids=["crowdnav", "trajectron"])
def test_a_k_mode_planner_sees_every_mode_and_copies_of_one_are_that_one(make):
    """Each mode is one more agent of the planner's attention: K identical modes weigh as one, so the plan is the
    unimodal planner's (with the same weights); a moved mode moves the plan; the parameters do not depend on K."""
    td = _windows()
    td["humans", "forecast"] = td["humans", "future"] * 0.5
    td["humans", "history_mask"][..., -1] = True
    one, three = make(1), make(3)
    with torch.no_grad():  # Trajectron's decoder starts at zero residual, which reads no forecast
        for p in one.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    three.load_state_dict(one.state_dict())
    assert three.in_keys[-1] == ("humans", "forecast_modes") and one.in_keys[-1] == ("humans", "forecast")
    td["humans", "forecast_modes"] = td["humans", "forecast"].unsqueeze(-3).expand(6, 4, 3, 8, 2).clone()
    plan = one(td.clone())["robot", "plan"]
    torch.testing.assert_close(three(td.clone())["robot", "plan"], plan, rtol=1e-5, atol=1e-5)
    td["humans", "forecast_modes"][:, :, 1] += 1.0
    moved = three(td.clone())["robot", "plan"]
    assert not torch.allclose(moved, plan, atol=1e-4)
    agents = modes_as_agents(td["humans", "history"], td["humans", "history_mask"], td["humans", "forecast_modes"])
    torch.testing.assert_close(one.plan(td["robot", "history"], td["robot", "goal"], *agents), moved)


def test_the_refined_plan_clears_every_mode():
    """With K modes the refiner sees each as a human of its radius; with one mode, what it saw before."""
    seen = []

    def refiner(plan, forecast, radii, mask=None):
        seen.append((forecast, radii, mask))
        return plan

    td = _windows()
    td["robot", "radius"], td["humans", "radius"] = torch.full((6, 1), 0.3), torch.rand(6, 4, 1)
    td["episode_step"], td["robot", "v_pref"] = torch.full((6, 1), 10), torch.ones(6, 1)
    td["humans", "presence"] = td["humans", "history_mask"].clone()
    policy = PlanningPolicy(Forecaster(modes=3), Planner(modes=3), refiner=refiner, presence_key=("humans", "presence"))
    out = policy(td)
    forecast, radii, mask = seen[-1]
    assert forecast.shape == (6, 12, 8, 2) and torch.equal(forecast, out["humans", "forecast_modes"].flatten(1, 2))
    torch.testing.assert_close(radii, (0.3 + td["humans", "radius"].squeeze(-1)).repeat_interleave(3, -1))
    assert torch.equal(mask[..., 0], td["humans", "presence"][..., -1].repeat_interleave(3, -1))


def test_a_panel_draws_every_mode_as_opaque_as_it_is_likely():
    from matplotlib.collections import LineCollection
    from matplotlib.figure import Figure

    from gtfp.envs.render import plot_panel

    ax = Figure().add_subplot()
    history = torch.zeros(2, 3, 2)
    mask = torch.tensor([[True] * 3, [False, False, False]])  # the second human is absent now: not drawn
    modes = torch.stack([torch.zeros(4, 2), torch.ones(4, 2), -torch.ones(4, 2)]).expand(2, 3, 4, 2)
    log_probs = torch.tensor([0.7, 0.2, 0.1]).log().expand(2, 3)
    plot_panel(ax, torch.zeros(3, 2), None, history, forecasts={"mle": modes[:, 0]}, history_mask=mask,
               forecast_modes={"mle": (modes, log_probs)})
    drawn = [c for c in ax.collections if isinstance(c, LineCollection) and len(c.get_segments()) == 3]
    assert len(drawn) == 1
    alphas = [color[-1] for color in drawn[0].get_colors()]
    assert alphas == pytest.approx([0.1 + 0.8 * p for p in (0.7, 0.2, 0.1)])
    with pytest.raises(ValueError, match="forecast_modes"):
        plot_panel(Figure().add_subplot(), torch.zeros(3, 2), None, history,
                   forecast_modes={"mle": (modes, log_probs[:, :2])})


def test_the_cvar_baseline_keeps_the_alpha_whose_selected_epoch_scores_best_on_val(tmp_path):
    """Known answer: alpha 0.5 holds the lowest val value of any epoch, but not at the epoch its rule selected;
    alpha 0.1's selected epoch beats alpha 0.5's, so 0.1 is kept, and a tie goes to the first listed."""
    from gtfp.atomic import save_json_atomic
    from gtfp.pipeline.config import RiskBaselinesSection, SelectionSection
    from gtfp.pipeline.training import _cvar_choice, risk_planners
    from gtfp.model_ids import RISK_PLANNERS

    def history(alpha, values, selected):
        rows = [{"epoch": e, "val/planner/gt_loss": v, "best_epoch": selected} for e, v in enumerate(values)]
        save_json_atomic(rows, tmp_path / f"alpha_{alpha:g}" / "history.json")

    history(0.1, [0.9, 0.5, 0.3], 2)
    history(0.5, [0.9, 0.4, 0.1], 1)
    selection = SelectionSection(metric="gt_loss", nom="shared")
    assert _cvar_choice(tmp_path, [0.1, 0.5], selection) == (0.1, {"0.1": 0.3, "0.5": 0.4})
    history(0.5, [0.9, 0.3, 0.1], 1)
    assert _cvar_choice(tmp_path, [0.5, 0.1], selection)[0] == 0.5
    baselines = RiskBaselinesSection(risks=["max", "mean"], cvar_alphas=[0.2])
    assert risk_planners(1, baselines) == ()  # one mode: each would be the Cost-Planner
    assert risk_planners(3, baselines) == (RISK_PLANNERS[0], RISK_PLANNERS[2])
