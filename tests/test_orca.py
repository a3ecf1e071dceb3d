"""The batched ORCA against RVO2 itself (pyrvo 0.4.3 = RVO2 2.0.3, float32).

Every scene is one RVO2 ``doStep`` from a float32 state; all agents' new velocities are
compared, so the RVO2 "self" index does not matter. Scene families cover the branches of
``computeNewVelocity``: cut-off circle and legs, already-colliding agents, infeasible LP2
(``linearProgram3``), more agents than ``max_neighbors``, neighbours beyond ``neighbor_dist``,
exact distance ties, coincident agents and agents at rest.
"""
from __future__ import annotations

import numpy as np
import pyrvo
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import gtfp.envs.orca as orca
from gtfp.envs.orca import input_limit, orca_velocities

TOL = 1e-4


def _rvo2(pos, vel, pref, radius, max_speed, *, time_step=0.25, neighbor_dist=10.0,
          max_neighbors=10, time_horizon=5.0):
    """RVO2's new velocities ``[n, 2]`` for one float32 scene."""
    sim = pyrvo.RVOSimulator(time_step, neighbor_dist, max_neighbors, time_horizon, time_horizon, 0.3, 1.0)
    for i in range(len(pos)):
        sim.add_agent(tuple(map(float, pos[i])), neighbor_dist, max_neighbors, time_horizon, time_horizon,
                      float(radius[i]), float(max_speed[i]), tuple(map(float, vel[i])))
        sim.set_agent_pref_velocity(i, tuple(map(float, pref[i])))
    sim.do_step()
    return np.array([sim.get_agent_velocity(i).to_tuple() for i in range(len(pos))], np.float32)


def _family(rng, name, count):
    """``count`` float32 scenes ``(pos, vel, pref, radius, max_speed)`` ``[count, n, ...]`` and params."""
    n, params = 6, {}
    if name == "dense":
        pos = rng.uniform(-2.5, 2.5, (count, n, 2))
    elif name == "overlapping":
        pos = rng.uniform(-0.6, 0.6, (count, n, 2))
    elif name == "at_rest":
        pos = rng.uniform(-2.0, 2.0, (count, n, 2))
    elif name == "crowded":  # more agents than max_neighbors
        n = 14
        pos = rng.uniform(-3.0, 3.0, (count, n, 2))
    elif name == "far":  # many neighbours beyond neighbor_dist
        pos = rng.uniform(-6.0, 6.0, (count, n, 2))
        params = {"neighbor_dist": 4.0}
    elif name == "ties":  # exactly equidistant neighbours, fewer slots than candidates
        ring = np.array([[0, 0], [1, 0], [0, 1], [-1, 0], [0, -1], [1, 1]], np.float32)
        pos = ring[None] * rng.uniform(0.3, 1.5, (count, 1, 1))
        params = {"max_neighbors": 2}
    elif name == "coincident":  # agents on a coarse grid: shared positions, zero relative velocity
        pos = rng.integers(-1, 2, (count, n, 2)) * 0.4
    else:
        raise ValueError(name)
    vel = rng.uniform(-1.2, 1.2, (count, n, 2))
    if name in ("at_rest", "coincident"):
        vel = np.zeros_like(vel)
    pref = rng.uniform(-1.5, 1.5, (count, n, 2))
    radius = rng.uniform(0.1, 0.5, (count, n))
    max_speed = rng.uniform(0.2, 2.0, (count, n))
    scene = [a.astype(np.float32) for a in (pos, vel, pref, radius, max_speed)]
    return scene, params


FAMILIES = ["dense", "overlapping", "at_rest", "crowded", "far", "ties", "coincident"]


def test_matches_rvo2_on_random_scenes(monkeypatch):
    lp3_rows = {}
    lp3 = orca._lp3

    def counting_lp3(*args):
        lp3_rows[current] = lp3_rows.get(current, 0) + args[0].shape[1]
        return lp3(*args)

    monkeypatch.setattr(orca, "_lp3", counting_lp3)
    rng = np.random.default_rng(20230501)
    worst, exact, total = 0.0, 0, 0
    for current in FAMILIES:
        scene, params = _family(rng, current, 500)
        got = orca_velocities(*map(torch.from_numpy, scene), **params).numpy()
        n = got.shape[1]
        for first in (1, n // 2):  # the leading agents alone: the same bits as in the full step
            part = orca_velocities(*map(torch.from_numpy, scene), **params, first=first).numpy()
            assert part.shape[1] == first and np.array_equal(part, got[:, :first]), (current, first)
        ref = np.stack([_rvo2(*(a[s] for a in scene), **params) for s in range(len(scene[0]))])
        err = np.abs(got - ref).max(axis=(1, 2))
        assert np.isfinite(got).all()
        assert err.max() <= TOL, f"{current}: scene {err.argmax()} differs by {err.max()}"
        worst, exact, total = max(worst, float(err.max())), exact + int((err == 0).sum()), total + len(err)
    print(f"max |ORCA - RVO2| over {total} scenes: {worst:.3g}; bit-equal scenes: {exact}")
    # The families reach RVO2's infeasible branch (linearProgram3), the colliding one most.
    assert lp3_rows.get("overlapping", 0) > 500 and lp3_rows.get("dense", 0) > 10


def test_crowdnav_test_case_0():
    """CrowdNav test case 0, first step with the robot invisible (crowdnav.md §2.5)."""
    start = torch.tensor([[-2.662556, -2.837985], [-3.602511, 0.158978], [3.767053, 0.745156],
                          [1.887199, -3.111199], [-3.434023, 2.751288]], dtype=torch.float64)
    expected = torch.tensor([[0.418247, 0.395376], [0.678502, 0.011577], [-0.673043, -0.080211],
                             [-0.331984, 0.570130], [0.644746, -0.240101]], dtype=torch.float64)
    to_goal = -start - start
    dist = to_goal.norm(dim=-1, keepdim=True)
    pref = torch.where(dist > 1, to_goal / dist, to_goal)
    f32 = torch.float32
    got = orca_velocities(start.to(f32), torch.zeros(5, 2, dtype=f32), pref.to(f32),
                          torch.full((5,), 0.3 + 0.01, dtype=torch.float64).to(f32), torch.ones(5, dtype=f32))
    assert (got.double() - expected).abs().max() < 1e-5


def test_batch_dims_and_active_mask_equal_removing_agents():
    rng = np.random.default_rng(7)
    (pos, vel, pref, radius, max_speed), _ = _family(rng, "dense", 2 * 3)
    active = rng.random((2 * 3, 6)) < 0.6
    active[0] = False  # a scene with nobody in it
    tensors = [torch.from_numpy(a).reshape(2, 3, *a.shape[1:]) for a in (pos, vel, pref, radius, max_speed)]
    got = orca_velocities(*tensors, active=torch.from_numpy(active).reshape(2, 3, 6)).reshape(6, 6, 2)
    for s in range(6):
        keep = active[s]
        assert (got[s, ~keep] == 0).all()
        if keep.any():
            alone = orca_velocities(*(torch.from_numpy(a[s, keep]) for a in (pos, vel, pref, radius, max_speed)))
            assert torch.equal(got[s, keep], alone)
            assert np.abs(alone.numpy() - _rvo2(*(a[s, keep] for a in (pos, vel, pref, radius, max_speed)))).max() <= TOL
    # radius / max_speed broadcast from one value per agent
    one = orca_velocities(*tensors[:3], torch.tensor(0.3), torch.tensor(1.0))
    full = orca_velocities(*tensors[:3], torch.full((2, 3, 6), 0.3), torch.ones(2, 3, 6))
    assert torch.equal(one, full)


def test_float64_agrees_with_float32():
    rng = np.random.default_rng(11)
    (pos, vel, pref, radius, max_speed), _ = _family(rng, "dense", 400)
    scene = [torch.from_numpy(a) for a in (pos, vel, pref, radius, max_speed)]
    v32 = orca_velocities(*scene)
    v64 = orca_velocities(*(t.double() for t in scene))
    assert v64.dtype == torch.float64
    assert (v64 - v32.double()).abs().max() < 1e-3


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 9),
    grid=st.booleans(),
    data=st.data(),
    max_neighbors=st.integers(0, 10),
    neighbor_dist=st.sampled_from([0.0, 0.5, 3.0, 10.0]),
    time_horizon=st.sampled_from([0.25, 1.0, 5.0]),
)
def test_finite_within_max_speed_and_rvo2_on_arbitrary_inputs(n, grid, data, max_neighbors, neighbor_dist, time_horizon):
    """Degenerate inputs too: coincident agents, zero velocities and radii, zero max speed.

    RVO2 itself can leave the speed circle: LP1's discriminant loses float32 precision on the
    far-away points of nearly parallel lines (mostly LP3's projected lines), so the bound is
    max_speed or RVO2's own speed, whichever is larger. Where RVO2 returns NaN (coincident agents
    whose relative velocity is a float32 denormal), only the max_speed bound is checked.
    """
    def arr(shape, lo, hi, values=None):
        elements = st.sampled_from(values) if values else st.floats(lo, hi, width=32)
        return data.draw(hnp.arrays(np.float32, shape, elements=elements))

    pos = arr((n, 2), 0, 0, [-0.5, 0.0, 0.5]) if grid else arr((n, 2), -4, 4)
    vel = arr((n, 2), -2, 2, [-1.0, 0.0, 1.0] if grid else None)
    pref = arr((n, 2), -3, 3, [-1.0, 0.0, 2.0] if grid else None)
    radius = arr((n,), 0, 1)
    max_speed = arr((n,), 0, 2)
    params = dict(neighbor_dist=neighbor_dist, max_neighbors=max_neighbors, time_horizon=time_horizon)
    got = orca_velocities(*map(torch.from_numpy, (pos, vel, pref, radius, max_speed)), **params).numpy()
    ref = _rvo2(pos, vel, pref, radius, max_speed, **params)
    assert np.isfinite(got).all()
    rvo2_finite = np.isfinite(ref).all(axis=-1)
    cap = max_speed * (1 + 1e-5) + 1e-6
    bound = np.where(rvo2_finite, np.maximum(cap, np.linalg.norm(np.nan_to_num(ref), axis=-1) + TOL), cap)
    assert (np.linalg.norm(got, axis=-1) <= bound).all()
    assert np.abs(got - ref)[rvo2_finite].max(initial=0.0) <= TOL


@pytest.mark.parametrize("bad, match", [
    (dict(position=torch.zeros(3, 3)), "position"),
    (dict(velocity=torch.zeros(2, 3, 2)), "velocity"),
    (dict(preferred_velocity=torch.zeros(3, 2, dtype=torch.float64)), "preferred_velocity"),
    (dict(radius=torch.zeros(4)), "radius"),
    (dict(max_speed=torch.zeros(3, dtype=torch.int64)), "max_speed"),
    (dict(active=torch.ones(3)), "active"),
    (dict(max_neighbors=-1), "max_neighbors"),
    (dict(time_step=0.0), "time_step"),
    (dict(first=0), "first"),
    (dict(first=4), "first"),
])
def test_bad_input_names_the_field(bad, match):
    args = dict(position=torch.zeros(3, 2), velocity=torch.zeros(3, 2), preferred_velocity=torch.zeros(3, 2),
                radius=torch.ones(3), max_speed=torch.ones(3))
    args.update(bad)
    with pytest.raises(ValueError, match=match):
        orca_velocities(**args)


@pytest.mark.parametrize("name, index, value, message", [
    ("position", (1, 2, 0), float("nan"), r"position must be finite, within ±4.29e\+09 \(torch.float32\), but is not at \(\*batch, agent\) \[\(1, 2\)\]"),
    ("velocity", (0, 1, 1), float("inf"), r"velocity .* \[\(0, 1\)\]"),
    ("preferred_velocity", (1, 0, 0), 1e10, r"preferred_velocity .* \[\(1, 0\)\]"),
    ("radius", (0, 2), float("nan"), r"radius must be in \[0, 4.29e\+09\] .* \[\(0, 2\)\]"),
    ("radius", (1, 1), -0.3, r"radius .* \[\(1, 1\)\]"),
    ("max_speed", (0, 0), -1.0, r"max_speed .* \[\(0, 0\)\]"),
])
def test_bad_values_name_the_argument_and_the_agents(name, index, value, message):
    """RVO2 would hide these: a NaN neighbour drops out of view, a NaN radius switches avoidance off."""
    args = dict(position=torch.randn(2, 3, 2), velocity=torch.zeros(2, 3, 2), preferred_velocity=torch.zeros(2, 3, 2),
                radius=torch.full((2, 3), 0.3), max_speed=torch.ones(2, 3))
    args[name][index] = value
    with pytest.raises(ValueError, match=message):
        orca_velocities(**args)


def test_inactive_agents_may_hold_anything():
    """Padding rows are not checked and do not leak into the active agents' velocities."""
    rng = np.random.default_rng(3)
    (pos, vel, pref, radius, max_speed), _ = _family(rng, "dense", 64)
    scene = [torch.from_numpy(a) for a in (pos, vel, pref, radius, max_speed)]
    active = torch.from_numpy(rng.random((64, 6)) < 0.7)
    clean = orca_velocities(*scene, active=active)
    padded = [t.clone() for t in scene]
    for t in padded:
        t[~active] = float("nan")
    assert torch.equal(orca_velocities(*padded, active=active), clean)


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 6), data=st.data(), dtype=st.sampled_from([np.float32, np.float64]))
def test_non_finite_inputs_raise_and_extreme_finite_ones_give_finite_velocities(n, data, dtype):
    """Any float: NaN, inf, beyond ``input_limit``, negative radius or max_speed raise; everything
    else, up to the limit, gives finite velocities."""
    limit = input_limit(torch.float32 if dtype == np.float32 else torch.float64)
    width = 32 if dtype == np.float32 else 64
    extreme = st.floats(-limit, limit, width=width) | st.sampled_from([limit, -limit, 0.0, 2.0**-100])
    anything = st.floats(allow_nan=True, allow_infinity=True, width=width) | extreme | extreme | extreme

    def arr(shape, elements=anything):
        return torch.from_numpy(data.draw(hnp.arrays(dtype, shape, elements=elements)))

    near = st.floats(-2, 2, width=width)  # some agents close enough to be neighbours
    pos = arr((n, 2), anything | near | near)
    vel, pref, radius, max_speed = arr((n, 2)), arr((n, 2)), arr((n,)), arr((n,))
    in_range = lambda t: bool((t.abs() <= limit).all())  # noqa: E731  (NaN fails)
    ok = all(in_range(t) for t in (pos, vel, pref, radius, max_speed)) and (radius >= 0).all() and (max_speed >= 0).all()
    if not ok:
        with pytest.raises(ValueError, match="orca_velocities: "):
            orca_velocities(pos, vel, pref, radius, max_speed)
    else:
        assert orca_velocities(pos, vel, pref, radius, max_speed).isfinite().all()
