"""SARL decisions per second: one batched forward over every (env, action) vs CrowdNav's per-action loop, and
against this machine's own float32 matmul rate.

A decision is one env choosing one action (scoring all 81). The reference is a faithful
transcription of CrowdNav's ``MultiHumanRL.predict`` on the same network: per env, per action, the
next states built in Python, one ``rotate`` over the humans and one network call with ``.item()``.
Its cost per decision does not depend on the number of envs, so it is timed on a few envs and
reported per decision. ``GFLOP/s`` counts the value network's multiply-adds per decision
(:func:`decision_flops`, 49 MFLOP with 5 humans) and ``x GEMM`` divides it by ``torch.mm`` of two
512 x 512 float32 matrices (they fit the cache) measured in the same run with the same threads, right before
each row. Every time is the best of ``--rounds`` rounds, the GEMM's and the decisions' alike, since a shared
host's rate moves by half within minutes.
The last columns run the batched value network in bfloat16 autocast (``SARLPolicy(low_precision=True)``,
what the training recipe explores with).

    python benchmarks/sarl_decisions.py [--envs 1 256 4096] [--threads 2]
"""
from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import Tensor

from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.outcome import step_outcome
from gtfp.modules.sarl import SARLPolicy, SARLValueNet


def crowdnav_rotate(state: Tensor) -> Tensor:
    """CrowdNav's ``CADRL.rotate`` for a holonomic robot: ``[B, 14]`` raw rows -> ``[B, 13]``.

    Columns in: ``px, py, vx, vy, radius, gx, gy, v_pref, theta, px1, py1, vx1, vy1, radius1``.
    """
    b = state.shape[0]
    col = lambda i: state[:, i].reshape(b, -1)  # noqa: E731
    dx, dy = col(5) - col(0), col(6) - col(1)
    rot = torch.atan2(state[:, 6] - state[:, 1], state[:, 5] - state[:, 0]).reshape(b, -1)
    cos, sin = torch.cos(rot), torch.sin(rot)
    dg = torch.norm(torch.cat([dx, dy], dim=1), 2, dim=1, keepdim=True)
    vx, vy = col(2) * cos + col(3) * sin, col(3) * cos - col(2) * sin
    vx1, vy1 = col(11) * cos + col(12) * sin, col(12) * cos - col(11) * sin
    px1 = (col(9) - col(0)) * cos + (col(10) - col(1)) * sin
    py1 = (col(10) - col(1)) * cos - (col(9) - col(0)) * sin
    da = torch.norm(torch.cat([col(0) - col(9), col(1) - col(10)], dim=1), 2, dim=1, keepdim=True)
    theta = torch.zeros_like(dg)
    return torch.cat([dg, col(7), theta, col(4), vx, vy, px1, py1, vx1, vy1, col(13), da, col(4) + col(13)], dim=1)


def crowdnav_action_space(v_pref: float) -> list[tuple[float, float]]:
    """CrowdNav's ``build_action_space`` (holonomic, exponential speeds), as Python floats."""
    speeds = [(np.exp((i + 1) / 5) - 1) / (np.e - 1) * v_pref for i in range(5)]
    rotations = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    actions = [(0.0, 0.0)]
    for rotation in rotations:
        for speed in speeds:
            actions.append((speed * np.cos(rotation), speed * np.sin(rotation)))
    return actions


def crowdnav_action_values(policy: SARLPolicy, td: TensorDictBase, i: int) -> Tensor:
    """Env ``i``'s 81 look-ahead values, one action and one network call at a time (``[81]``)."""
    cfg, dt = policy.config, policy.config.time_step
    robot = {k: td["robot", k][i] for k in ("position", "velocity", "goal", "radius", "v_pref")}
    humans = {k: td["humans", k][i] for k in ("position", "velocity", "radius", "next_velocity")}
    px, py = robot["position"].tolist()
    gx, gy = robot["goal"].tolist()
    radius, v_pref = robot["radius"].item(), robot["v_pref"].item()
    nxt_vel = humans["next_velocity"] if policy.privileged else humans["velocity"]
    obs = [(p[0] + v[0] * dt, p[1] + v[1] * dt, v[0], v[1], r[0])
           for p, v, r in zip(humans["position"].tolist(), nxt_vel.tolist(), humans["radius"].tolist())]
    gamma_bar = pow(policy.gamma, dt * v_pref)
    values = []
    for ax, ay in crowdnav_action_space(v_pref):
        action = torch.tensor([ax, ay], dtype=robot["position"].dtype)
        reward, _, _ = step_outcome(
            robot["position"], action, robot["radius"].squeeze(-1), robot["goal"], humans["position"],
            humans["velocity"], humans["radius"].squeeze(-1), td["episode_step"][i].squeeze(-1),
            time_step=dt, time_limit=cfg.time_limit, success_reward=cfg.success_reward,
            collision_penalty=cfg.collision_penalty, discomfort_dist=cfg.discomfort_dist,
            discomfort_penalty_factor=cfg.discomfort_penalty_factor)
        next_self = [px + ax * dt, py + ay * dt, ax, ay, radius, gx, gy, v_pref, math.pi / 2]
        batch = torch.cat([torch.Tensor([next_self + list(h)]) for h in obs], dim=0)
        value = reward.item() + gamma_bar * policy.value_net(crowdnav_rotate(batch).unsqueeze(0)).item()
        values.append(value)
    return torch.tensor(values)


def decision_flops(net: SARLValueNet, humans: int, actions: int = 81) -> int:
    """FLOPs (2 per multiply-add) of one decision: every layer of the value network at the rows it runs on, per
    human of every action (``mlp1``, ``mlp2``, the attention) or per action (``mlp3`` and the attention's mean half)."""
    per_row = lambda seq: sum(m.in_features * m.out_features for m in seq if isinstance(m, torch.nn.Linear))  # noqa: E731
    first = net.attention[0]
    half = first.in_features // 2
    per_human = per_row(net.mlp1) + per_row(net.mlp2) + per_row(net.attention[1:]) + half * first.out_features
    per_action = per_row(net.mlp3) + half * first.out_features
    return 2 * actions * (humans * per_human + per_action)


def gemm_flops_per_s(size: int = 512, repeats: int = 20, rounds: int = 3) -> float:
    """This machine's float32 ``torch.mm`` rate on two ``size x size`` matrices, at the current thread count."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    return 2 * size**3 / best_seconds(lambda: torch.mm(a, b), repeats, rounds)


def scenes(num_envs: int, steps: int = 6) -> TensorDictBase:
    """Mid-episode states (humans moving) of ``num_envs`` train cases."""
    env = CrowdNavEnv(num_envs=num_envs, seed=0, compile_step=False)
    td = env.reset()
    for _ in range(steps):
        td["robot", "action"] = torch.tensor([0.0, 0.5]).expand(num_envs, 2)
        td = env.step(td)["next"]
    return td


def best_seconds(fn, repeats: int, rounds: int = 1) -> float:
    """Seconds per call of ``fn``: the best of ``rounds`` rounds of ``repeats`` calls, after one warm-up call."""
    fn()
    best = float("inf")
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(repeats):
            fn()
        best = min(best, (time.perf_counter() - start) / repeats)
    return best


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 256, 4096])
    parser.add_argument("--threads", type=int, default=torch.get_num_threads())
    parser.add_argument("--loop-envs", type=int, default=4, help="envs the per-action loop is timed on")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of each timing; the best is reported")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = SARLPolicy(SARLValueNet())
    print(f"torch {torch.__version__}, {args.threads} threads, {platform.processor() or platform.machine()}")
    td = scenes(args.loop_envs)
    with torch.no_grad():
        loop_s = best_seconds(lambda: [crowdnav_action_values(policy, td, i) for i in range(args.loop_envs)], 1)
    loop_rate = args.loop_envs / loop_s
    print(f"CrowdNav-style loop: {loop_rate:8.1f} decisions/s ({1e3 / loop_rate:.1f} ms per decision)")
    low = SARLPolicy(policy.value_net, low_precision=True)
    flops = decision_flops(policy.value_net, humans=td["humans", "position"].shape[-2])
    print(f"value network: {flops / 1e6:.1f} MFLOP per decision")
    print(f"{'envs':>6} {'batched decisions/s':>20} {'ms per call':>12} {'x loop':>8} {'GFLOP/s':>8} "
          f"{'GEMM GFLOP/s':>13} {'x GEMM':>7} {'bf16 decisions/s':>17} {'x loop':>8}")
    for n in args.envs:
        td = scenes(n)
        repeats = max(1, min(20, 2048 // n))
        gemm = gemm_flops_per_s(rounds=args.rounds)
        sec = best_seconds(lambda: policy(td.clone(False)), repeats, args.rounds)
        low_sec = best_seconds(lambda: low(td.clone(False)), repeats, args.rounds)
        rate = n / sec * flops
        print(f"{n:>6} {n / sec:>20.1f} {1e3 * sec:>12.2f} {n / sec / loop_rate:>8.1f} {rate / 1e9:>8.1f} "
              f"{gemm / 1e9:>13.1f} {rate / gemm:>7.2f} {n / low_sec:>17.1f} {n / low_sec / loop_rate:>8.1f}")


if __name__ == "__main__":
    main()
