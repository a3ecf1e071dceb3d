"""Env-steps/s of the batched CrowdNavEnv against a CrowdNav-style Python loop, in one run.

All run CrowdNav's test cases (circle crossing, robot invisible) with the ORCA robot (safety 0)
and end the 500 test episodes exactly as CrowdNav does. Python references, one scene at a time:

* the CrowdNav-style loop (the ratio the goal is stated against) is structured as CrowdNav's code:
  agents build ``FullState`` / ``ObservableState`` / ``JointState`` objects to act, each agent's
  ORCA policy keeps its own pyrvo simulator (its agent first, the others after it) and returns an
  ``ActionXY``, ``CrowdSim.step`` checks the human-human distances and records the states, the
  explorer keeps the actions and rewards. It is the reference notes' "CrowdNav-style loop, one sim
  per human" (about 3,100 env-steps/s on 2 cores; unmodified CrowdNav about 2,500);
* the lean pyrvo loop does the same pyrvo calls and arithmetic with all of that stripped out, a
  stricter floor for what Python stepping can reach;
* with ``--crowdnav DIR`` (a clone of https://github.com/vita-epfl/CrowdNav), unmodified CrowdNav
  itself: its ``CrowdSim`` and ``Explorer`` running ``test.py --policy orca``'s loop on pyrvo
  (:mod:`crowdnav_reference`); it also prints CrowdNav's own success / collision / time on the
  500 test cases, which must be the published ORCA row.

The batched env runs ``num_envs`` cases per tensor op (each env slot replays its own test case
when it ends); a row is an env step of one scene.

On a CPU shared with other jobs use ``--threads 1``: torch's 2-thread OpenMP/MKL kernels stall when
the second core is busy (a 15k-element sqrt then takes ~15 ms instead of ~10 us).

    python benchmarks/env_throughput.py                 # eager and compiled, 1 .. 16384 envs
    python benchmarks/env_throughput.py --threads 1 --modes eager --envs 1 64 4096
    python benchmarks/env_throughput.py --cuda          # adds CUDA rows when a GPU is present
    python benchmarks/env_throughput.py --crowdnav ~/CrowdNav   # adds the unmodified-CrowdNav column
    python benchmarks/env_throughput.py --modes compiled --envs 4096 --workers 2   # adds 2 x 2048 in 2 processes
    python benchmarks/env_throughput.py --modes compiled --envs 4096 --rollout --first-minute 4096
                                        # adds step_and_maybe_reset rows and compile_step="auto"'s first minute
"""
from __future__ import annotations

import argparse
import collections
import functools
import gc
import multiprocessing as mp
import os
import platform
import time

import numpy as np
import pyrvo
import torch

from gtfp.envs import CrowdNavConfig, CrowdNavEnv, crowdnav_cases
from gtfp.modules.robot_policies import ORCARobotPolicy

RVO = dict(neighbor_dist=10.0, max_neighbors=10, time_horizon=5.0)
ActionXY = collections.namedtuple("ActionXY", ["vx", "vy"])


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


class _LeanScene:
    """One scene in CrowdSim.step's order with the state objects and bookkeeping stripped out."""

    def __init__(self, config: CrowdNavConfig):
        self.cfg, self.robot_policy = config, _LoopORCA(config.time_step)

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


class _Obs:
    """CrowdNav's ``ObservableState``: what one agent shows the others."""

    def __init__(self, px, py, vx, vy, radius):
        self.px, self.py, self.vx, self.vy, self.radius = px, py, vx, vy, radius
        self.position, self.velocity = (px, py), (vx, vy)


class _Full:
    """CrowdNav's ``FullState``: an agent's own state, goal included."""

    def __init__(self, px, py, vx, vy, radius, gx, gy, v_pref, theta):
        self.px, self.py, self.vx, self.vy, self.radius = px, py, vx, vy, radius
        self.gx, self.gy, self.v_pref, self.theta = gx, gy, v_pref, theta
        self.position, self.goal_position, self.velocity = (px, py), (gx, gy), (vx, vy)


class _Joint:
    """CrowdNav's ``JointState``: the acting agent's full state and the others' observable ones."""

    def __init__(self, self_state: _Full, human_states: list[_Obs]):
        self.self_state, self.human_states = self_state, human_states


class _CrowdNavORCA:
    """CrowdNav's ``ORCA.predict``: one RVO2 simulator per agent, reused across steps."""

    def __init__(self, time_step: float, safety_space: float = 0.0):
        self.time_step, self.safety_space, self.sim, self.last_state = time_step, safety_space, None, None

    def predict(self, state: _Joint) -> tuple[float, float]:
        me, nd, mn, th = state.self_state, RVO["neighbor_dist"], RVO["max_neighbors"], RVO["time_horizon"]
        if self.sim is not None and self.sim.get_num_agents() != len(state.human_states) + 1:
            self.sim = None
        if self.sim is None:
            self.sim = pyrvo.RVOSimulator(self.time_step, nd, mn, th, th, 0.3, 1.0)
            self.sim.add_agent(me.position, nd, mn, th, th, me.radius + 0.01 + self.safety_space, me.v_pref,
                               me.velocity)
            for other in state.human_states:
                self.sim.add_agent(other.position, nd, mn, th, th, other.radius + 0.01 + self.safety_space, 1.0,
                                   other.velocity)
        else:
            self.sim.set_agent_position(0, me.position)
            self.sim.set_agent_velocity(0, me.velocity)
            for i, other in enumerate(state.human_states):
                self.sim.set_agent_position(i + 1, other.position)
                self.sim.set_agent_velocity(i + 1, other.velocity)
        velocity = np.array((me.gx - me.px, me.gy - me.py))
        speed = np.linalg.norm(velocity)
        self.sim.set_agent_pref_velocity(0, tuple(velocity / speed if speed > 1 else velocity))
        for i in range(len(state.human_states)):
            self.sim.set_agent_pref_velocity(i + 1, (0.0, 0.0))
        self.sim.do_step()
        self.last_state = state
        return ActionXY(*self.sim.get_agent_velocity(0).to_tuple())


class _CrowdNavAgent:
    """CrowdNav's ``Agent`` (holonomic): states built on demand, ``act`` through a ``JointState``."""

    def __init__(self, px, py, gx, gy, radius, v_pref, policy):
        self.px, self.py, self.gx, self.gy, self.vx, self.vy, self.theta = px, py, gx, gy, 0.0, 0.0, np.pi / 2
        self.radius, self.v_pref, self.policy = radius, v_pref, policy

    def get_observable_state(self) -> _Obs:
        return _Obs(self.px, self.py, self.vx, self.vy, self.radius)

    def get_full_state(self) -> _Full:
        return _Full(self.px, self.py, self.vx, self.vy, self.radius, self.gx, self.gy, self.v_pref, self.theta)

    def act(self, ob: list[_Obs]) -> tuple[float, float]:
        return self.policy.predict(_Joint(self.get_full_state(), ob))

    def compute_position(self, action, dt):
        return self.px + action[0] * dt, self.py + action[1] * dt

    def step(self, action, dt):
        self.px, self.py = self.compute_position(action, dt)
        self.vx, self.vy = action

    def reached_destination(self) -> bool:
        return np.linalg.norm(np.array((self.px, self.py)) - np.array((self.gx, self.gy))) < self.radius


class _CrowdNavScene:
    """``CrowdSim.step`` and the explorer's bookkeeping, structured as CrowdNav's code (invisible robot)."""

    def __init__(self, config: CrowdNavConfig):
        self.cfg = config
        self.robot_policy = _CrowdNavORCA(config.time_step)

    def reset(self, starts: np.ndarray, goals: np.ndarray):
        c = self.cfg
        self.robot = _CrowdNavAgent(*c.robot_start, *c.robot_goal, c.robot_radius, c.robot_v_pref, self.robot_policy)
        self.humans = [_CrowdNavAgent(p[0], p[1], g[0], g[1], c.human_radius, c.human_v_pref,
                                      _CrowdNavORCA(c.time_step)) for p, g in zip(starts.tolist(), goals.tolist())]
        self.global_time, self.states, self.rewards, self.actions = 0.0, [], [], []
        self.human_times = [0.0] * len(self.humans)
        self.ob = [h.get_observable_state() for h in self.humans]

    def step(self) -> int:
        """The explorer's ``action = robot.act(ob); env.step(action)``; the event it ends in."""
        c, dt, robot = self.cfg, self.cfg.time_step, self.robot
        action = robot.act(self.ob)
        human_actions = [h.act([o.get_observable_state() for o in self.humans if o is not h]) for h in self.humans]
        dmin, collision = float("inf"), False
        for h in self.humans:
            px, py = h.px - robot.px, h.py - robot.py
            ex, ey = px + (h.vx - action[0]) * dt, py + (h.vy - action[1]) * dt
            closest = _segment_origin_distance(px, py, ex, ey) - h.radius - robot.radius
            if closest < 0:
                collision = True
                break
            dmin = min(dmin, closest)
        for i in range(len(self.humans)):  # human-human overlaps: computed, only logged by CrowdNav
            for j in range(i + 1, len(self.humans)):
                a, b = self.humans[i], self.humans[j]
                _ = ((a.px - b.px) ** 2 + (a.py - b.py) ** 2) ** 0.5 - a.radius - b.radius
        end = np.array(robot.compute_position(action, dt))
        reached = np.linalg.norm(end - np.array((robot.gx, robot.gy))) < robot.radius
        if self.global_time >= c.time_limit - 1:
            event, reward = 3, 0.0
        elif collision:
            event, reward = 2, c.collision_penalty
        elif reached:
            event, reward = 1, c.success_reward
        elif dmin < c.discomfort_dist:
            event, reward = 0, (dmin - c.discomfort_dist) * c.discomfort_penalty_factor * dt
        else:
            event, reward = 0, 0.0
        self.states.append([robot.get_full_state(), [h.get_full_state() for h in self.humans]])
        robot.step(action, dt)
        for h, human_action in zip(self.humans, human_actions):
            h.step(human_action, dt)
        self.global_time += dt
        for i, h in enumerate(self.humans):
            if self.human_times[i] == 0 and h.reached_destination():
                self.human_times[i] = self.global_time
        self.ob = [h.get_observable_state() for h in self.humans]
        self.actions.append(action)
        self.rewards.append(reward)
        return event


def loop_rate(scene, cases, seconds: float) -> float:
    """Env-steps/s of a Python loop ``scene`` replaying the test cases, for about ``seconds``."""
    starts, goals = cases["humans", "position"].numpy(), cases["humans", "goal"].numpy()
    steps, k = 0, 0
    scene.reset(starts[0], goals[0])
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if scene.step():
            k = (k + 1) % len(starts)
            scene.reset(starts[k], goals[k])
        steps += 1
    return steps / (time.perf_counter() - t0)


def env_rate(cases, config: CrowdNavConfig, num_envs: int, device: str, seconds: float, warmup: int,
             first_slot: int = 0, barrier=None) -> float:
    """Env-steps/s of CrowdNavEnv with ``num_envs`` cases (env slot i replays case i mod 500,
    counting slots from ``first_slot``); the timing starts after ``barrier`` when one is given."""
    tiled = cases[(first_slot + torch.arange(num_envs)) % cases.shape[0]].to(device)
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
    if barrier is not None:
        barrier.wait()
    steps, t0 = 0, time.perf_counter()
    while steps < 3 or time.perf_counter() - t0 < seconds:
        td = step(td)
        steps += 1
    sync()
    return num_envs * steps / (time.perf_counter() - t0)


def rollout_rate(config: CrowdNavConfig, num_envs: int, seconds: float, warmup: int) -> float:
    """Env-steps/s of a compiled CrowdNavEnv stepped as TorchRL's collectors step it: the ORCA
    robot, then ``step_and_maybe_reset``, which resets the ended envs onto sampled training
    scenes (the test cases are the other rows' references; a collector cannot replay them)."""
    env = CrowdNavEnv(config, num_envs=num_envs, seed=0, compile_step=True)
    policy = ORCARobotPolicy(time_step=config.time_step)
    td = env.reset()
    for _ in range(warmup):
        _, td = env.step_and_maybe_reset(policy(td))
    steps, t0 = 0, time.perf_counter()
    while steps < 3 or time.perf_counter() - t0 < seconds:
        _, td = env.step_and_maybe_reset(policy(td))
        steps += 1
    return num_envs * steps / (time.perf_counter() - t0)


def first_minute(config: CrowdNavConfig, num_envs: int, threads: int, seconds: float = 60.0,
                 window: float = 10.0) -> list[tuple]:
    """What a user sees in the first minute of a ``compile_step="auto"`` env (the default), in a fresh
    process (this one's compiled graphs would be reused; inductor's disk cache is kept): from the
    constructor on, the ORCA robot through ``step_and_maybe_reset``, timed in ``window``-second slices.
    Returns ``(start s, end s, env-steps/s, compiled at the end)`` per slice, and prints the second
    the env switched to compiled steps."""
    torch.set_num_threads(threads)
    t0 = time.perf_counter()
    env = CrowdNavEnv(config, num_envs=num_envs, seed=0)
    policy = ORCARobotPolicy(time_step=config.time_step)
    td = env.reset()
    first_call = time.perf_counter()
    td = policy(td)  # the ORCA robot compiles on its first call: it is not an env, so not "auto"
    print(f"# first reset {first_call - t0:.1f} s, first robot-policy call {time.perf_counter() - first_call:.1f} s")
    _, td = env.step_and_maybe_reset(td)
    rows, start, steps, switched = [], t0, 1, None
    while time.perf_counter() - t0 < seconds:
        _, td = env.step_and_maybe_reset(policy(td))
        steps += 1
        now = time.perf_counter()
        if switched is None and env.compiled:
            switched = now - t0
        if now - start >= window:
            rows.append((start - t0, now - t0, num_envs * steps / (now - start), env.compiled))
            start, steps = now, 0
    print(f"# compile_step='auto', {num_envs} envs: compiled from {switched:.1f} s on" if switched is not None
          else f"# compile_step='auto', {num_envs} envs: still eager after {seconds:.0f} s")
    return rows


def _worker(rank: int, workers: int, num_envs: int, seconds: float, warmup: int, barrier, results) -> None:
    torch.set_num_threads(1)
    config = CrowdNavConfig()
    cases = crowdnav_cases("circle_crossing", "test", config=config)
    results[rank] = env_rate(cases, config, num_envs // workers, "cpu", seconds, warmup,
                             first_slot=rank * (num_envs // workers), barrier=barrier)


def split_rate(num_envs: int, workers: int, seconds: float, warmup: int) -> float:
    """Env-steps/s of ``num_envs`` cases split over ``workers`` processes (one CrowdNavEnv and one
    torch thread each, timed over the same window): how the cores are best used once per-call
    overhead, not arithmetic, bounds a step."""
    if num_envs % workers:
        raise ValueError(f"--workers {workers} does not divide {num_envs} envs")
    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        barrier, results = ctx.Barrier(workers), manager.dict()
        procs = [ctx.Process(target=_worker, args=(r, workers, num_envs, seconds, warmup, barrier, results))
                 for r in range(workers)]
        for proc in procs:
            proc.start()
        for proc in procs:
            proc.join()
        if any(proc.exitcode for proc in procs) or len(results) != workers:
            raise RuntimeError(f"a benchmark worker failed (exit codes {[proc.exitcode for proc in procs]})")
        results = dict(results)
    return sum(results.values())


def _make_env(num_envs: int, seed: int) -> CrowdNavEnv:
    return CrowdNavEnv(CrowdNavConfig(), num_envs=num_envs, seed=seed)


def collector_rate(num_envs: int, workers: int, seconds: float, steps_per_batch: int = 16) -> float:
    """Env-steps/s of a TorchRL ``MultiSyncCollector`` over ``workers`` CrowdNavEnvs of
    ``num_envs / workers`` sampled training cases (not the test cases: a collector resets through
    ``step_and_maybe_reset``), the ORCA robot in each worker, one torch thread each; its rollout
    bookkeeping included. The first batches (compilation) are not timed."""
    from torchrl.collectors import MultiSyncCollector

    per_worker = num_envs // workers
    frames = num_envs * steps_per_batch
    collector = MultiSyncCollector([functools.partial(_make_env, per_worker, seed) for seed in range(workers)],
                                   ORCARobotPolicy(), frames_per_batch=frames, total_frames=-1, num_sub_threads=1)
    try:
        counted, t0 = 0, None
        for i, batch in enumerate(collector):
            if i == 8:  # past compilation and the first episodes' ends
                counted, t0 = 0, time.perf_counter()
            elif t0 is not None:
                counted += batch.numel()
                if time.perf_counter() - t0 >= seconds:
                    break
        return counted / (time.perf_counter() - t0)
    finally:
        collector.shutdown()
        # torchrl 0.14's weight-sync scheme starts a queue thread in __del__, which deadlocks if
        # it only runs at interpreter exit: collect it now.
        del collector
        gc.collect()


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096, 16384])
    parser.add_argument("--modes", nargs="+", choices=["eager", "compiled"], default=["eager", "compiled"])
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per row")
    parser.add_argument("--loop-seconds", type=float, default=3.0, help="measuring time of the loop reference")
    parser.add_argument("--warmup", type=int, default=120,
                        help="untimed steps per row: compilation, including the first partial resets (episodes end from step 31)")
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--cuda", action="store_true", help="add CUDA rows if a GPU is present")
    parser.add_argument("--workers", type=int, default=0,
                        help="also run each compiled CPU row split over this many processes, one torch thread "
                             "each: raw, and as a TorchRL MultiSyncCollector on sampled cases")
    parser.add_argument("--rollout", action="store_true",
                        help="add a compiled row per size through step_and_maybe_reset on sampled scenes, as a "
                             "TorchRL collector steps the env")
    parser.add_argument("--first-minute", type=int, metavar="ENVS", default=None,
                        help="then step a compile_step='auto' env of ENVS envs for its first 60 s through "
                             "step_and_maybe_reset and print its rate per 10 s")
    parser.add_argument("--crowdnav", metavar="DIR", default=None,
                        help="a CrowdNav checkout: adds unmodified CrowdNav (its CrowdSim and Explorer on pyrvo) "
                             "as a third reference column")
    args = parser.parse_args(argv)
    if args.workers < 0:
        parser.error(f"--workers must be >= 0, got {args.workers}")
    if args.crowdnav is not None:
        from crowdnav_reference import load_crowdnav

        try:
            load_crowdnav(args.crowdnav)
        except FileNotFoundError as err:
            parser.error(f"--crowdnav: {err}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = CrowdNavConfig()
    cases = crowdnav_cases("circle_crossing", "test", config=config)
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    loop = loop_rate(_CrowdNavScene(config), cases, args.loop_seconds)
    lean = loop_rate(_LeanScene(config), cases, args.loop_seconds)
    refs = {"loop": loop, "lean": lean}
    if args.crowdnav is not None:
        from crowdnav_reference import crowdnav_rate

        unmodified = crowdnav_rate(args.crowdnav)
        refs["crowdnav"] = unmodified["steps_per_s"]
        print(f"# unmodified CrowdNav, 500 test cases: success {unmodified['success']:.2f}, collision "
              f"{unmodified['collision']:.2f}, nav time {unmodified['nav_time']:.2f} s, {unmodified['steps']} steps in "
              f"{unmodified['seconds']:.1f} s")

    def row(name: str, device: str, n: int, rate: float) -> None:
        ratios = "".join(f"{rate / ref:>11.1f}" for ref in refs.values())
        print(f"{name:<22}{device:<8}{n:>9}{rate:>14,.0f}{ratios}", flush=True)

    print(f"{'impl':<22}{'device':<8}{'num_envs':>9}{'env-steps/s':>14}" + "".join(f"{'x ' + k:>11}" for k in refs))
    row("crowdnav-style loop", "cpu", 1, loop)
    row("lean pyrvo loop", "cpu", 1, lean)
    if "crowdnav" in refs:
        row("unmodified CrowdNav", "cpu", 1, refs["crowdnav"])
    devices = ["cpu"] + (["cuda"] if args.cuda and torch.cuda.is_available() else [])
    if args.cuda and not torch.cuda.is_available():
        print("# --cuda: no GPU here, CUDA rows skipped")
    for device in devices:
        for mode in args.modes:
            os.environ["GTFP_COMPILE"] = "1" if mode == "compiled" else "0"
            for n in args.envs:
                row(f"CrowdNavEnv {mode}", device, n, env_rate(cases, config, n, device, args.seconds, args.warmup))
                if args.rollout and device == "cpu" and mode == "compiled":
                    row("  step_and_maybe_reset", device, n, rollout_rate(config, n, args.seconds, args.warmup))
                if args.workers > 1 and device == "cpu" and mode == "compiled" and n % args.workers == 0:
                    row(f"  {args.workers} procs x {n // args.workers}", device, n,
                        split_rate(n, args.workers, args.seconds, args.warmup))
                    row(f"  collector {args.workers} x {n // args.workers}", device, n,
                        collector_rate(n, args.workers, args.seconds))
    if args.first_minute is not None:
        os.environ.pop("GTFP_COMPILE", None)
        with mp.get_context("spawn").Pool(1) as pool:
            slices = pool.apply(first_minute, (config, args.first_minute, torch.get_num_threads()))
        for start, end, rate, compiled in slices:
            row(f"  auto {start:4.0f}-{end:3.0f} s" + (" (c)" if compiled else ""), "cpu", args.first_minute, rate)


if __name__ == "__main__":
    main()
