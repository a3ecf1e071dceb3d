"""CHOMP cost and collision flags: hand values, masking, a loop reference, gradients, bad inputs; the
test-time refinement that descends the same penalty."""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gtfp.geometry import chomp_penalty_slope
from gtfp.modules.plan_refiner import PlanRefiner
from gtfp.objectives.chomp import chomp_cost, chomp_penalty, collisions

EPS = 0.2
R = 0.6


def _reference_cost(plan, forecasts, mask, radius_sum=R, epsilon=EPS):
    """Scalar loops straight from paper Eq. 7, masked; [B, T, 2], [B, H, T, 2], [B, H, T]."""
    out = []
    for b in range(plan.shape[0]):
        best = 0.0
        for h in range(forecasts.shape[1]):
            total = 0.0
            for t in range(plan.shape[1]):
                if not mask[b, h, t]:
                    continue
                d = math.dist(plan[b, t].tolist(), forecasts[b, h, t].tolist()) - radius_sum
                if d < 0:
                    total += -d + epsilon / 2
                elif d < epsilon:
                    total += (d - epsilon) ** 2 / (2 * epsilon)
            best = max(best, total)
        out.append(best)
    return torch.tensor(out, dtype=torch.float64)


def test_penalty_on_each_branch():
    d = torch.tensor([-0.3, -1e-9, 0.0, 0.05, 0.2, 0.5], dtype=torch.float64)
    expected = torch.tensor([0.3 + 0.1, 0.1 + 1e-9, 0.1, 0.15**2 / 0.4, 0.0, 0.0], dtype=torch.float64)
    torch.testing.assert_close(chomp_penalty(d, EPS), expected)


def test_cost_sums_over_time_and_maxes_over_humans():
    plan = torch.zeros(1, 3, 2, dtype=torch.float64)
    # human 0: clearances -0.1, 0.1, 1.0 -> 0.2 + 0.025 + 0 ; human 1: clearance 0.0 three times -> 0.3
    h0 = torch.tensor([[0.5, 0.0], [0.0, 0.7], [1.6, 0.0]], dtype=torch.float64)
    h1 = torch.tensor([[0.6, 0.0], [-0.6, 0.0], [0.0, -0.6]], dtype=torch.float64)
    forecasts = torch.stack([h0, h1]).unsqueeze(0)
    torch.testing.assert_close(chomp_cost(plan, forecasts), torch.tensor([0.3], dtype=torch.float64))
    mask = torch.tensor([[[True, True, True], [True, False, False]]])
    torch.testing.assert_close(chomp_cost(plan, forecasts, mask=mask), torch.tensor([0.225], dtype=torch.float64))


def test_masked_humans_and_empty_scenes_cost_nothing():
    plan = torch.zeros(2, 4, 2)
    forecasts = torch.full((2, 3, 4, 2), float("nan"))  # masked garbage must not leak
    mask = torch.zeros(2, 3, 4, dtype=torch.bool)
    forecasts[0, 1] = 0.0
    mask[0, 1, 2] = True
    cost = chomp_cost(plan, forecasts, mask=mask)
    torch.testing.assert_close(cost, torch.tensor([R + EPS / 2, 0.0]))
    assert collisions(plan, forecasts, mask=mask).tolist() == [True, False]
    assert chomp_cost(plan, torch.zeros(2, 0, 4, 2)).tolist() == [0.0, 0.0]
    assert collisions(plan, torch.zeros(2, 0, 4, 2)).tolist() == [False, False]


def test_batch_dims_and_shape_errors():
    plan, forecasts = torch.randn(2, 3, 5, 2), torch.randn(2, 3, 4, 5, 2)
    assert chomp_cost(plan, forecasts).shape == (2, 3)
    with pytest.raises(ValueError, match="T=5 steps"):
        chomp_cost(plan, torch.randn(2, 3, 4, 6, 2))
    with pytest.raises(ValueError, match="mask must be"):
        chomp_cost(plan, forecasts, mask=torch.ones(2, 3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="mask must be bool"):
        chomp_cost(plan, forecasts, mask=torch.ones(2, 3, 4, 5))
    # Forecasts without their human axis used to broadcast against the plan's batch (cost 5.6, not 0).
    far = torch.stack([torch.zeros(8), torch.linspace(0, 10, 8)], -1)
    plans = torch.stack([far, far + 10.0])  # [2, 8, 2], each plan 10 m from the other's humans
    assert chomp_cost(plans, plans.flip(0).unsqueeze(1)).tolist() == [0.0, 0.0]
    for cost in (chomp_cost, collisions):
        with pytest.raises(ValueError, match=r"forecasts must be \[\*B, H, T, 2\] with the plan's \*B = \[2\]"):
            cost(plans, plans.flip(0))
        with pytest.raises(ValueError, match="with the plan's"):
            cost(plans, torch.zeros(3, 1, 8, 2))  # batch dims must be equal, not broadcastable


def test_non_finite_inputs_raise_and_masked_garbage_costs_nothing():
    plan = torch.zeros(1, 3, 2, requires_grad=True)
    forecasts = torch.tensor([[[[0.5, 0.0], [float("nan"), 0.0], [0.7, float("inf")]]]], requires_grad=True)
    mask = torch.tensor([[[True, False, False]]])
    cost = chomp_cost(plan, forecasts, mask=mask)
    torch.testing.assert_close(cost, torch.tensor([R - 0.5 + EPS / 2]))
    cost.sum().backward()
    assert torch.isfinite(plan.grad).all() and torch.isfinite(forecasts.grad).all()
    assert (forecasts.grad[0, 0, 1:] == 0).all() and (forecasts.grad[0, 0, 0] != 0).any()
    with pytest.raises(ValueError, match="forecasts have non-finite values at steps the mask keeps"):
        chomp_cost(plan, forecasts)
    with pytest.raises(ValueError, match="plan has non-finite values"):
        chomp_cost(torch.full((1, 3, 2), float("nan")), forecasts.detach().nan_to_num(), mask=mask)
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match="radius_sum must be finite"):
            chomp_cost(plan, forecasts, mask=mask, radius_sum=bad)
        with pytest.raises(ValueError, match="epsilon must be finite"):
            chomp_cost(plan, forecasts, mask=mask, epsilon=bad)
        with pytest.raises(ValueError, match="epsilon must be finite"):
            chomp_penalty(torch.zeros(3), epsilon=bad)


coordinates = st.one_of(  # the whole float32 range: differences of extremes overflow to inf
    st.floats(allow_nan=False, allow_infinity=False, width=32),
    st.sampled_from([0.0, -0.0, 1e-45, 3.4e38, -3.4e38]),
)
special = st.sampled_from([float("nan"), float("inf"), float("-inf")])


@settings(max_examples=150, deadline=None)
@given(
    plan=st.lists(coordinates, min_size=6, max_size=6),
    humans=st.lists(coordinates, min_size=12, max_size=12),
    kept=st.lists(st.booleans(), min_size=6, max_size=6),
    radius_sum=st.floats(0, 100),
    epsilon=st.floats(1e-6, 10),
    poison=st.one_of(st.none(), st.tuples(st.sampled_from(["plan", "humans"]), st.integers(0, 11), special)),
)
def test_finite_inputs_give_finite_costs_and_non_finite_ones_raise(plan, humans, kept, radius_sum, epsilon, poison):
    plan = torch.tensor(plan, dtype=torch.float32).view(1, 3, 2)
    humans = torch.tensor(humans, dtype=torch.float32).view(1, 2, 3, 2)
    mask = torch.tensor(kept).view(1, 2, 3)
    if poison is not None:
        which, index, value = poison
        target = plan if which == "plan" else humans
        target.view(-1)[index % target.numel()] = value
        kept_step = which == "plan" or bool(mask.view(-1)[(index % humans.numel()) // 2])
        if kept_step:
            with pytest.raises(ValueError, match="non-finite"):
                chomp_cost(plan, humans, mask=mask, radius_sum=radius_sum, epsilon=epsilon)
            return
    cost = chomp_cost(plan, humans, mask=mask, radius_sum=radius_sum, epsilon=epsilon)
    assert torch.isfinite(cost).all() and (cost >= 0).all()
    unmasked = chomp_cost(plan, humans.nan_to_num(), radius_sum=radius_sum, epsilon=epsilon)
    assert torch.isfinite(unmasked).all()


@settings(max_examples=40, deadline=None)
@given(
    batch=st.integers(1, 3),
    humans=st.integers(0, 4),
    steps=st.integers(1, 5),
    seed=st.integers(0, 2**31 - 1),
)
def test_matches_loop_reference(batch, humans, steps, seed):
    g = torch.Generator().manual_seed(seed)
    plan = torch.rand(batch, steps, 2, generator=g, dtype=torch.float64) * 2
    forecasts = torch.rand(batch, humans, steps, 2, generator=g, dtype=torch.float64) * 2
    mask = torch.rand(batch, humans, steps, generator=g) > 0.3
    cost = chomp_cost(plan, forecasts, mask=mask)
    torch.testing.assert_close(cost, _reference_cost(plan, forecasts, mask))
    dist = (plan.unsqueeze(1) - forecasts).norm(dim=-1)
    expected_hits = ((dist < R) & mask).flatten(1).any(-1)
    assert torch.equal(collisions(plan, forecasts, mask=mask), expected_hits)
    # a collision costs at least eps/2 (the penalty at zero clearance)
    assert bool((cost[expected_hits] > EPS / 2).all())


def test_gradcheck_float64():
    g = torch.Generator().manual_seed(0)
    plan = (torch.rand(3, 4, 2, generator=g, dtype=torch.float64) * 1.5).requires_grad_()
    forecasts = (torch.rand(3, 2, 4, 2, generator=g, dtype=torch.float64) * 1.5).requires_grad_()
    mask = torch.rand(3, 2, 4, generator=g) > 0.2
    # the sampled clearances avoid both knots and ties, where the cost is only C^1 / not smooth
    d = (plan.detach().unsqueeze(1) - forecasts.detach()).norm(dim=-1) - R
    assert (d.abs() > 1e-3).all() and ((d - EPS).abs() > 1e-3).all()
    assert torch.autograd.gradcheck(lambda p, f: chomp_cost(p, f, mask=mask), (plan, forecasts))


def test_gradient_is_finite_at_coincident_points():
    plan = torch.zeros(1, 2, 2, requires_grad=True)
    forecasts = torch.zeros(1, 1, 2, 2, requires_grad=True)
    chomp_cost(plan, forecasts).sum().backward()
    assert torch.isfinite(plan.grad).all() and torch.isfinite(forecasts.grad).all()
    # slightly apart, the cost pushes the plan away from the human (descent direction)
    plan = torch.tensor([[[0.1, 0.0]]], requires_grad=True)
    chomp_cost(plan, torch.zeros(1, 1, 1, 2)).sum().backward()
    assert plan.grad[0, 0, 0] < 0


# ----------------------------------------------------------------------------- test-time refinement (PlanRefiner)


@settings(max_examples=60, deadline=None)
@given(batch=st.integers(1, 3), humans=st.integers(0, 3), steps=st.integers(1, 4), seed=st.integers(0, 2**16),
       weight=st.floats(0.0, 3.0), observed=st.booleans())
def test_refiner_gradient_is_the_autograd_gradient_of_its_objective(batch, humans, steps, seed, weight, observed):
    """The closed-form dJ/dplan against autograd of :meth:`PlanRefiner.objective`, masked, in float64,
    with the nominal contact distance or observed per-human radii."""
    g = torch.Generator().manual_seed(seed)
    learned = torch.rand(batch, steps, 2, generator=g, dtype=torch.float64) * 2
    plan = learned + torch.randn(batch, steps, 2, generator=g, dtype=torch.float64) * 0.3
    forecasts = torch.rand(batch, humans, steps, 2, generator=g, dtype=torch.float64) * 2
    mask = torch.rand(batch, humans, steps, generator=g) > 0.3
    radii = 0.5 + torch.rand(batch, humans, generator=g, dtype=torch.float64) * 0.3 if observed else None
    refiner = PlanRefiner(weight=weight, radius_sum=R, epsilon=EPS)
    plan.requires_grad_(True)
    expected, = torch.autograd.grad(refiner.objective(plan, learned, forecasts, mask, radii).sum(), plan)
    got = refiner.gradient(plan.detach(), learned, forecasts, mask, radii)
    torch.testing.assert_close(got, expected, rtol=1e-9, atol=1e-9)
    assert torch.equal(chomp_penalty_slope(torch.tensor([-0.3, 0.05, 0.25]), EPS), torch.tensor([-1.0, -0.75, 0.0]))


def test_refiner_pushes_plans_out_of_the_forecasts_and_leaves_clear_ones_alone():
    g = torch.Generator().manual_seed(1)
    plan = torch.cumsum(torch.full((64, 8, 2), 0.2), dim=1)  # [B, T, 2] straight diagonal plans
    forecasts = plan.unsqueeze(1) + torch.randn(64, 3, 1, 2, generator=g) * 0.9  # humans walking beside the plan
    refiner = PlanRefiner(steps=10, step_size=0.05, weight=1.0, radius_sum=R, epsilon=EPS)
    refined = refiner(plan, forecasts)
    hits = collisions(plan, forecasts, radius_sum=R)
    assert 20 < int(hits.sum()) < 64  # the sample has colliding and clear plans
    before, after = (refiner.objective(p, plan, forecasts) for p in (plan, refined))
    assert bool((after <= before + 1e-6).all()) and bool((after[hits] < before[hits]).all())
    clearance = lambda p: ((p.unsqueeze(1) - forecasts).norm(dim=-1) - R).amin((-1, -2))  # noqa: E731
    assert bool((clearance(refined)[hits] > clearance(plan)[hits]).all())
    assert (refined - plan).norm(dim=-1).max() <= 3 * 0.5 + 1e-6  # at most weight / 2 per human per step
    far = forecasts + 100.0
    assert torch.equal(refiner(plan, far), plan)  # nobody within the margin: bit-identical
    assert torch.equal(refiner(plan, forecasts, torch.zeros(64, 3, 8, dtype=torch.bool)), plan)  # all masked
    assert torch.equal(PlanRefiner(steps=0)(plan, forecasts), plan)
    with torch.inference_mode():
        assert torch.equal(refiner(plan, forecasts), refined)  # no autograd inside
    nominal = torch.full((64, 3), 0.3) + torch.full((64, 3), 0.3)  # CrowdNav's robot + human radius, float32
    assert torch.equal(refiner(plan, forecasts, radii=nominal), refined)  # bit-identical to the fixed contact
    large = torch.full((64, 3), 0.8)  # humans of 0.5 m: contact at 0.8 m, which the nominal refinement misses
    wide = refiner(plan, forecasts, radii=large)
    contacts = [int(collisions(p, forecasts, radius_sum=0.8).sum()) for p in (plan, refined, wide)]
    assert contacts[2] < contacts[1] <= contacts[0]
    assert bool((refiner.objective(wide, plan, forecasts, radii=large)
                 <= refiner.objective(plan, plan, forecasts, radii=large) + 1e-6).all())
    with pytest.raises(ValueError, match=r"radii must be \[\*B, H\]"):
        refiner(plan, forecasts, radii=large[:, :2])
    with pytest.raises(ValueError, match=r"forecasts must be \[\*B, H, T, 2\]"):
        refiner(plan, forecasts[:, :, :4])
    with pytest.raises(ValueError, match="step_size must be finite and > 0"):
        PlanRefiner(step_size=0.0)
