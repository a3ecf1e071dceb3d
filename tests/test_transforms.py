"""PositionHistory and SARL's robot-centric joint state."""
from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs, step_mdp

from gtfp.envs import CrowdNavEnv
from gtfp.envs.transforms import JointStateTransform, PositionHistory, robot_centric_features

S2 = math.sqrt(2.0)


def _features(robot_pos, robot_vel, goal, human_pos, human_vel, radius=0.3, v_pref=1.0, human_radius=0.3):
    t = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    return robot_centric_features(t(robot_pos), t(robot_vel), t(goal), t([radius]), t([v_pref]),
                                  t([human_pos]), t([human_vel]), t([[human_radius]]))[0]


def test_features_goal_straight_up():
    # goal along +y: the frame is rotated by pi/2, so world +x becomes -y and world +y becomes +x
    f = _features([1.0, 1.0], [0.5, 0.0], [1.0, 5.0], [2.0, 1.0], [0.0, 1.0], radius=0.25, v_pref=1.2,
                  human_radius=0.4)
    expected = [4.0, 1.2, 0.0, 0.25, 0.0, -0.5, 0.0, -1.0, 1.0, 0.0, 0.4, 1.0, 0.65]
    torch.testing.assert_close(f, torch.tensor(expected, dtype=torch.float64), atol=1e-12, rtol=0)


def test_features_goal_diagonal():
    f = _features([0.0, 0.0], [1.0, 1.0], [3.0, 3.0], [0.0, 2.0], [-1.0, 0.0])
    expected = [3 * S2, 1.0, 0.0, 0.3, S2, 0.0, S2, S2, -S2 / 2, S2 / 2, 0.3, 2.0, 0.6]
    torch.testing.assert_close(f, torch.tensor(expected, dtype=torch.float64), atol=1e-12, rtol=0)


def test_features_at_goal_uses_world_axes():
    # atan2(0, 0) = 0: at the goal the frame is the world frame translated to the robot
    f = _features([0.0, 4.0], [0.0, -0.3], [0.0, 4.0], [1.0, 3.0], [0.2, 0.1])
    expected = [0.0, 1.0, 0.0, 0.3, 0.0, -0.3, 1.0, -1.0, 0.2, 0.1, 0.3, S2, 0.6]
    torch.testing.assert_close(f, torch.tensor(expected, dtype=torch.float64), atol=1e-12, rtol=0)


coord = st.floats(-6, 6, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.lists(coord, min_size=14, max_size=14), st.floats(-math.pi, math.pi), coord, coord)
def test_features_invariant_to_rigid_motion(v, angle, sx, sy):
    """Rotating and translating the whole scene leaves every feature unchanged."""
    pos, vel, goal = torch.tensor(v[0:2]), torch.tensor(v[2:4]), torch.tensor(v[4:6])
    hp, hv = torch.tensor(v[6:10]).view(2, 2), torch.tensor(v[10:14]).view(2, 2)
    if (goal - pos).norm() < 1e-3:
        goal = pos + torch.tensor([1.0, 0.5])
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
    shift = torch.tensor([sx, sy], dtype=torch.float64)
    r, vp, hr = torch.tensor([0.3]), torch.tensor([1.0]), torch.full((2, 1), 0.35)
    args = [x.double() for x in (pos, vel, goal, r, vp, hp, hv, hr)]
    moved = [args[0] @ rot.T + shift, args[1] @ rot.T, args[2] @ rot.T + shift, args[3], args[4],
             args[5] @ rot.T + shift, args[6] @ rot.T, args[7]]
    torch.testing.assert_close(robot_centric_features(*moved), robot_centric_features(*args), atol=1e-9, rtol=1e-9)


def test_features_broadcast_candidates():
    """Candidate robot states ``[N, A, 2]`` against humans ``[N, 1, H, 2]`` equal one call per candidate."""
    g = torch.Generator().manual_seed(0)
    n, a, h = 2, 4, 3
    pos, vel, goal = (torch.randn(n, a, 2, generator=g) for _ in range(3))
    hp, hv = torch.randn(n, 1, h, 2, generator=g), torch.randn(n, 1, h, 2, generator=g)
    r, vp, hr = torch.full((n, 1, 1), 0.3), torch.ones(n, 1, 1), torch.full((n, 1, h, 1), 0.3)
    out = robot_centric_features(pos, vel, goal, r, vp, hp, hv, hr)
    assert out.shape == (n, a, h, 13)
    for i in range(n):
        for j in range(a):
            one = robot_centric_features(pos[i, j], vel[i, j], goal[i, j], r[i, 0], vp[i, 0], hp[i, 0], hv[i, 0], hr[i, 0])
            torch.testing.assert_close(out[i, j], one)


def test_joint_state_transform_in_env():
    env = TransformedEnv(CrowdNavEnv(num_envs=3, seed=1, compile_step=False), JointStateTransform())
    check_env_specs(env)
    td = env.reset()
    td["robot", "action"] = torch.tensor([[0.0, 1.0], [0.5, 0.5], [-0.3, 0.0]])
    nxt = env.step(td)["next"]
    keys = [("robot", k) for k in ("position", "velocity", "goal", "radius", "v_pref")] + [
        ("humans", k) for k in ("position", "velocity", "radius")]
    torch.testing.assert_close(nxt["humans", "joint_state"], robot_centric_features(*[nxt[k] for k in keys]))
    goal_dist = (nxt["robot", "goal"] - nxt["robot", "position"]).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(nxt["humans", "joint_state"][..., 0], goal_dist.expand(3, 5))


def test_position_history_window_and_partial_reset():
    env = TransformedEnv(CrowdNavEnv(num_envs=3, seed=2, compile_step=False), PositionHistory(history=8))
    check_env_specs(env)
    td = env.reset()
    assert td["robot", "history"].shape == (3, 8, 2) and td["humans", "history"].shape == (3, 5, 8, 2)
    assert (td["humans", "history"] == td["humans", "position"].unsqueeze(-2)).all()
    positions = [td["robot", "position"].clone()]
    for t in range(10):
        td["robot", "action"] = torch.tensor([[0.0, 1.0], [1.0, 0.0], [0.0, -0.5]])
        out = env.step(td)
        nxt = out["next"]
        positions.append(nxt["robot", "position"].clone())
        assert (nxt["robot", "history"][:, -1] == nxt["robot", "position"]).all()
        assert (nxt["robot", "history"][:, -2] == out["robot", "history"][:, -1]).all()
        assert (nxt["humans", "history"][:, :, -1] == nxt["humans", "position"]).all()
        td = step_mdp(out)
    # after 10 steps the window holds the last 8 positions, oldest first
    torch.testing.assert_close(td["robot", "history"], torch.stack(positions[-8:], dim=1))
    before = td["robot", "history"].clone(), td["humans", "history"].clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    td = env.reset(td)
    assert (td["robot", "history"][[0, 2]] == before[0][[0, 2]]).all()
    assert (td["humans", "history"][[0, 2]] == before[1][[0, 2]]).all()
    assert (td["robot", "history"][1] == torch.tensor([0.0, -4.0])).all()
    assert (td["humans", "history"][1] == td["humans", "position"][1].unsqueeze(-2)).all()
