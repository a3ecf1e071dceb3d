"""Unmodified CrowdNav as a speed reference: its own ``CrowdSim`` and ``Explorer`` on pyrvo.

CrowdNav (https://github.com/vita-epfl/CrowdNav) is not on PyPI and imports ``rvo2``
(Python-RVO2, built by hand) and ``gym``. Given a checkout, this module puts the checkout on
``sys.path``, serves ``rvo2`` from pyrvo (the same RVO2 2.0 algorithm, bitwise equal results; the
adapter only renames methods) and, when ``gym`` is not installed, a two-name stand-in for it
(``gym.Env`` and ``gym.envs.registration.register``; ``CrowdSim`` only subclasses ``Env``). Then it
runs CrowdNav's own ``Explorer.run_k_episodes`` on the test phase with the ORCA robot, as
``crowd_nav/test.py --policy orca`` does, and counts ``env.step`` calls. Nothing of CrowdNav is
copied here; without a checkout the benchmark simply leaves this column out.

    python benchmarks/env_throughput.py --crowdnav /path/to/CrowdNav
"""
from __future__ import annotations

import configparser
import sys
import time
import types
from pathlib import Path

import pyrvo


class _PyRVOSimulator:
    """``rvo2.PyRVOSimulator`` (Python-RVO2's camelCase API) over ``pyrvo.RVOSimulator``."""

    def __init__(self, time_step, neighbor_dist, max_neighbors, time_horizon, time_horizon_obst, radius, max_speed,
                 velocity=(0.0, 0.0)):
        self._sim = pyrvo.RVOSimulator(time_step, neighbor_dist, max_neighbors, time_horizon, time_horizon_obst,
                                       radius, max_speed, pyrvo.Vector2(*velocity))

    def addAgent(self, position, *params):  # noqa: N802 - Python-RVO2's names
        return self._sim.add_agent(position, *params)

    def setAgentPosition(self, i, position):  # noqa: N802
        self._sim.set_agent_position(i, position)

    def setAgentVelocity(self, i, velocity):  # noqa: N802
        self._sim.set_agent_velocity(i, velocity)

    def setAgentPrefVelocity(self, i, velocity):  # noqa: N802
        self._sim.set_agent_pref_velocity(i, velocity)

    def getAgentVelocity(self, i):  # noqa: N802
        return self._sim.get_agent_velocity(i).to_tuple()

    def getAgentPosition(self, i):  # noqa: N802
        return self._sim.get_agent_position(i).to_tuple()

    def getNumAgents(self):  # noqa: N802
        return self._sim.get_num_agents()

    def doStep(self):  # noqa: N802
        self._sim.do_step()


def _install_shims() -> None:
    rvo2 = types.ModuleType("rvo2")
    rvo2.PyRVOSimulator = _PyRVOSimulator
    sys.modules["rvo2"] = rvo2
    try:
        import gym  # noqa: F401
    except ImportError:
        gym = types.ModuleType("gym")
        gym.Env = type("Env", (), {})
        envs, registration = types.ModuleType("gym.envs"), types.ModuleType("gym.envs.registration")
        registration.register = lambda **kwargs: None
        envs.registration, gym.envs = registration, envs
        sys.modules.update({"gym": gym, "gym.envs": envs, "gym.envs.registration": registration})


def load_crowdnav(checkout: str | Path):
    """``(CrowdSim, Robot, ORCA, Explorer, env_config)`` from a CrowdNav checkout; a clear error if it is not one."""
    root = Path(checkout).resolve()
    config_file = root / "crowd_nav" / "configs" / "env.config"
    if not (root / "crowd_sim" / "envs" / "crowd_sim.py").is_file() or not config_file.is_file():
        raise FileNotFoundError(f"{root} is not a CrowdNav checkout (no crowd_sim/envs/crowd_sim.py or "
                                f"crowd_nav/configs/env.config); clone https://github.com/vita-epfl/CrowdNav")
    _install_shims()
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    from crowd_nav.utils.explorer import Explorer
    from crowd_sim.envs.crowd_sim import CrowdSim
    from crowd_sim.envs.policy.orca import ORCA
    from crowd_sim.envs.utils.robot import Robot

    config = configparser.RawConfigParser()
    config.read(config_file)
    return CrowdSim, Robot, ORCA, Explorer, config


def crowdnav_rate(checkout: str | Path, episodes: int = 500) -> dict[str, float]:
    """CrowdNav's ``test.py --policy orca`` loop over its first ``episodes`` test cases: env-steps/s and outcome.

    The success / collision / nav-time it returns are CrowdNav's own (from ``Explorer``); on all
    500 cases they are the published ORCA row (0.43 / 0.57 / 10.86), which checks that the
    reference really is CrowdNav.
    """
    CrowdSim, Robot, ORCA, Explorer, config = load_crowdnav(checkout)
    env = CrowdSim()
    env.configure(config)
    robot = Robot(config, "robot")
    policy = ORCA()
    policy.safety_space = 0
    robot.set_policy(policy)
    env.set_robot(robot)
    steps, ends = 0, []
    step = env.step

    def counted_step(action, update=True):
        nonlocal steps
        steps += 1
        ob, reward, done, info = step(action, update)
        if done:
            ends.append((type(info).__name__, env.global_time))
        return ob, reward, done, info

    env.step = counted_step
    t0 = time.perf_counter()
    Explorer(env, robot, "cpu", gamma=0.9).run_k_episodes(episodes, "test")
    elapsed = time.perf_counter() - t0
    times = [t for name, t in ends if name == "ReachGoal"]
    outcome = {"success": len(times) / len(ends), "collision": sum(n == "Collision" for n, _ in ends) / len(ends),
               "nav_time": sum(times) / len(times) if times else float("nan")}
    return {"steps_per_s": steps / elapsed, "steps": steps, "seconds": elapsed, **outcome}
