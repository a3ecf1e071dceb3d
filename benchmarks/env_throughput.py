"""Env-steps/s of the batched CrowdNavEnv against a CrowdNav-style Python loop, in one run.

Both run CrowdNav's test scenes (circle crossing, robot invisible) with the ORCA robot (safety 0).
The loop is how CrowdNav steps: one Python scene object at a time, one pyrvo simulator per human
(plus one for the robot) each holding its agent first and the others after it, numpy/Python glue
for the preferred velocities, collision check and goal (it is leaner than CrowdNav itself, which
also builds state objects: the unmodified code runs about 2,500 env-steps/s on 2 cores); it ends the
500 test episodes exactly as CrowdNav does. The batched env runs ``num_envs`` scenes per tensor op
(each env slot replays its own test case when it ends); a row is an env step of one scene.

On a CPU shared with other jobs use ``--threads 1``: torch's 2-thread OpenMP/MKL kernels stall when
the second core is busy (a 15k-element sqrt then takes ~15 ms instead of ~10 us).

    python benchmarks/env_throughput.py                 # eager and compiled, 1 .. 16384 envs
    python benchmarks/env_throughput.py --threads 1 --modes eager --envs 1 64 4096
    python benchmarks/env_throughput.py --cuda          # adds CUDA rows when a GPU is present
"""
from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np
import pyrvo
import torch

from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.modules.robot_policies import ORCARobotPolicy

RVO = dict(neighbor_dist=10.0, max_neighbors=10, time_horizon=5.0)


class _LoopORCA:
    """One agent's RVO2 simulator, created on first use and then updated in place (as CrowdNav)."""

    def __init__(self, time_step: float, safety_space: float = 0.0):
        self.time_step, self.safety_space, self.sim = time_step, safety_space, None

    def act(self, me: "_LoopAgent", others: list["_LoopAgent"]) -> tuple[float, float]:
        nd, mn, th = RVO["neighbor_dist"], RVO["max_neighbors"], RVO["time_horizon"]
        if self.sim is not None and self.sim.get_num_agents() != len(others) + 1:
            self.sim = None
        if self.sim is None:
            self.sim = pyrvo.RVOSimulator(self.time_step, nd, mn, th, th, 0.3, 1.0)
            self.sim.add_agent((me.px, me.py), nd, mn, th, th, me.radius + 0.01 + self.safety_space, me.v_pref, (me.vx, me.vy))
            for o in others:
                self.sim.add_agent((o.px, o.py), nd, mn, th, th, o.radius + 0.01 + self.safety_space, 1.0, (o.vx, o.vy))
        else:
            for i, a in enumerate([me] + others):
                self.sim.set_agent_position(i, (a.px, a.py))
                self.sim.set_agent_velocity(i, (a.vx, a.vy))
        velocity = np.array((me.gx - me.px, me.gy - me.py))
        speed = np.linalg.norm(velocity)
        self.sim.set_agent_pref_velocity(0, tuple(velocity / speed if speed > 1 else velocity))
        for i in range(len(others)):
            self.sim.set_agent_pref_velocity(i + 1, (0.0, 0.0))
        self.sim.do_step()
        return self.sim.get_agent_velocity(0).to_tuple()


def _segment_origin_distance(x1, y1, x2, y2) -> float:
    """Distance from the origin to the segment (x1, y1)-(x2, y2), numpy norms as in CrowdNav's glue."""
    px, py = x2 - x1, y2 - y1
    if px == 0 and py == 0:
        return np.linalg.norm((x1, y1))
    u = min(max(-(x1 * px + y1 * py) / (px * px + py * py), 0.0), 1.0)
    return np.linalg.norm((x1 + u * px, y1 + u * py))


class _LoopAgent:
    def __init__(self, px, py, gx, gy, radius, v_pref, policy):
        self.px, self.py, self.gx, self.gy = px, py, gx, gy
        self.vx = self.vy = 0.0
        self.radius, self.v_pref, self.policy = radius, v_pref, policy

    def move(self, vx, vy, dt):
        self.px, self.py, self.vx, self.vy = self.px + vx * dt, self.py + vy * dt, vx, vy


class _LoopScene:
    """One CrowdNav scene stepped in Python (invisible robot, holonomic), CrowdSim.step's order."""

    def __init__(self, config: CrowdNavConfig, robot_policy: _LoopORCA):
        self.cfg, self.robot_policy = config, robot_policy

    def reset(self, starts: np.ndarray, goals: np.ndarray):
        c = self.cfg
        self.robot = _LoopAgent(*c.robot_start, *c.robot_goal, c.robot_radius, c.robot_v_pref, self.robot_policy)
        self.humans = [_LoopAgent(p[0], p[1], g[0], g[1], c.human_radius, c.human_v_pref, _LoopORCA(c.time_step))
                       for p, g in zip(starts.tolist(), goals.tolist())]
        self.time = 0.0

    def step(self) -> int:
        """One step; the CrowdNav event it ends in (0 running, 1 goal, 2 collision, 3 timeout)."""
        c, dt, robot = self.cfg, self.cfg.time_step, self.robot
        ax, ay = robot.policy.act(robot, self.humans)
        human_actions = [h.policy.act(h, [o for o in self.humans if o is not h]) for h in self.humans]
        dmin, collision = float("inf"), False
        for h in self.humans:
            px, py = h.px - robot.px, h.py - robot.py
            ex, ey = px + (h.vx - ax) * dt, py + (h.vy - ay) * dt
            closest = _segment_origin_distance(px, py, ex, ey) - h.radius - robot.radius
            if closest < 0:
                collision = True
                break
            dmin = min(dmin, closest)
        end = np.array((robot.px + ax * dt, robot.py + ay * dt))
        reached = np.linalg.norm(end - np.array((robot.gx, robot.gy))) < robot.radius
        event = 3 if self.time >= c.time_limit - 1 else 2 if collision else 1 if reached else 0
        robot.move(ax, ay, dt)
        for h, (vx, vy) in zip(self.humans, human_actions):
            h.move(vx, vy, dt)
        self.time += dt
        return event


def loop_rate(cases, config: CrowdNavConfig, seconds: float) -> float:
    """Env-steps/s of the CrowdNav-style loop over the test cases, for about ``seconds``."""
    starts, goals = cases["humans", "position"].numpy(), cases["humans", "goal"].numpy()
    scene = _LoopScene(config, _LoopORCA(config.time_step))
    steps, k = 0, 0
    scene.reset(starts[0], goals[0])
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if scene.step():
            k = (k + 1) % len(starts)
            scene.reset(starts[k], goals[k])
        steps += 1
    return steps / (time.perf_counter() - t0)


def env_rate(cases, config: CrowdNavConfig, num_envs: int, device: str, seconds: float, warmup: int) -> float:
    """Env-steps/s of CrowdNavEnv with ``num_envs`` scenes (env slot i replays case i mod 500)."""
    tiled = cases[torch.arange(num_envs) % cases.shape[0]].to(device)
    env = CrowdNavEnv(config, num_envs=num_envs, device=device, seed=0)
    policy = ORCARobotPolicy(time_step=config.time_step)
    td = env.reset(cases=tiled)

    def step(td):
        td = env.step(policy(td))["next"]
        done = td["done"]
        if done.any():
            td["_reset"] = done
            td = env.reset(td, cases=tiled)
        return td

    for _ in range(warmup):
        td = step(td)
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    sync()
    steps, t0 = 0, time.perf_counter()
    while steps < 3 or time.perf_counter() - t0 < seconds:
        td = step(td)
        steps += 1
    sync()
    return num_envs * steps / (time.perf_counter() - t0)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    parser.add_argument("--modes", nargs="+", choices=["eager", "compiled"], default=["eager", "compiled"])
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per row")
    parser.add_argument("--loop-seconds", type=float, default=3.0, help="measuring time of the loop reference")
    parser.add_argument("--warmup", type=int, default=20, help="untimed steps per row (compilation happens here)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--cuda", action="store_true", help="add CUDA rows if a GPU is present")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = CrowdNavConfig()
    cases = crowdnav_cases("circle_crossing", "test", config=config)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    loop = loop_rate(cases, config, args.loop_seconds)
    print(f"{'impl':<22}{'device':<8}{'num_envs':>9}{'env-steps/s':>14}{'x loop':>9}")
    print(f"{'crowdnav-style loop':<22}{'cpu':<8}{1:>9}{loop:>14,.0f}{1.0:>9.1f}", flush=True)
    devices = ["cpu"] + (["cuda"] if args.cuda and torch.cuda.is_available() else [])
    if args.cuda and not torch.cuda.is_available():
        print("# --cuda: no GPU here, CUDA rows skipped")
    for device in devices:
        for mode in args.modes:
            os.environ["GTFP_COMPILE"] = "1" if mode == "compiled" else "0"
            for n in args.envs:
                rate = env_rate(cases, config, n, device, args.seconds, args.warmup)
                print(f"{'CrowdNavEnv ' + mode:<22}{device:<8}{n:>9}{rate:>14,.0f}{rate / loop:>9.1f}", flush=True)


if __name__ == "__main__":
    main()
