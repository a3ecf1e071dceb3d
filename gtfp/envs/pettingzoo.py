"""A PettingZoo ``ParallelEnv`` view of one CrowdNav case, for multi-agent tooling that speaks PettingZoo.

Agents are ``"robot"`` and ``"human_0" .. "human_{H-1}"``. Only the robot acts: CrowdNav's humans
are driven by ORCA inside :class:`~gtfp.envs.crowd_nav.CrowdNavEnv`, so their action space is the
empty ``Box(shape=(0,))`` (an action, if given, must be empty) and their reward is 0. This is what
``pettingzoo.test.parallel_api_test`` samples and steps, rather than a 2-D action that would
silently be ignored.

Observations follow CrowdNav's joint state: every agent sees its own full state and the others'
observable states,

* ``"self"`` ``[8]``: ``px, py, vx, vy, gx, gy, radius, v_pref``;
* ``"others"`` ``[H, 5]``: ``px, py, vx, vy, radius`` of the other agents in ``possible_agents``
  order without itself (a human sees the robot first even when ``robot_visible`` is False; the
  simulated humans then ignore it, the observation does not hide it).

All agents share the case's outcome: one step terminates (success, collision) or truncates
(timeout) everyone, ``agents`` is then emptied, and every agent's info is
``{"event": int, "dmin": float, "episode_step": int}`` (event 0 running, 1 success, 2 collision,
3 timeout; numbers, not names, so TorchRL's ``PettingZooWrapper`` can turn infos into tensors).

Example:
    >>> env = CrowdNavParallelEnv(seed=0)
    >>> obs, infos = env.reset(seed=0)
    >>> env.agents
    ['robot', 'human_0', 'human_1', 'human_2', 'human_3', 'human_4']
    >>> obs["robot"]["self"].tolist()
    [0.0, -4.0, 0.0, 0.0, 0.0, 4.0, 0.30000001192092896, 1.0]
    >>> obs, rewards, terms, truncs, infos = env.step({"robot": [0.0, 1.0]})
    >>> obs["robot"]["self"][:2].tolist(), infos["human_0"]["episode_step"]
    ([0.0, -3.75], 1)
"""
from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from matplotlib.figure import Figure
from pettingzoo.utils.env import ParallelEnv
from tensordict import TensorDict, TensorDictBase

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.crowd_nav import CrowdNavEnv
from gtfp.envs.render import draw_frame, figure_rgb, scene_limits

__all__ = ["CrowdNavParallelEnv", "joint_observations"]

ROBOT = "robot"
SELF_FIELDS = ("px", "py", "vx", "vy", "gx", "gy", "radius", "v_pref")
OTHER_FIELDS = ("px", "py", "vx", "vy", "radius")
_FRAME_KEYS = (("robot", "position"), ("robot", "radius"), ("robot", "goal"), ("humans", "position"),
               ("humans", "radius"), ("humans", "goal"), "episode_step", "event")


def joint_observations(state: TensorDictBase) -> tuple[np.ndarray, np.ndarray]:
    """Every agent's own full state and the others' observable states, robot first.

    ``state`` is a CrowdNav state with batch ``[]``. Returns ``self [A, 8]`` and ``others [A, A-1, 5]``
    float32 with ``A = H + 1``.
    """
    robot, humans = state["robot"], state["humans"]
    fields = ("position", "velocity", "goal", "radius", "v_pref")
    agents = {k: torch.cat([robot[k].unsqueeze(0), humans[k]]) for k in fields}
    full = torch.cat([agents[k] for k in fields], -1)
    observable = torch.cat([agents[k] for k in ("position", "velocity", "radius")], -1)
    n = full.shape[0]
    others = torch.arange(n).expand(n, n)[~torch.eye(n, dtype=torch.bool)].view(n, n - 1)  # [A, A-1]
    return full.float().numpy(), observable[others].float().numpy()


class CrowdNavParallelEnv(ParallelEnv):
    """One :class:`CrowdNavEnv` case (``num_envs=1``) as a PettingZoo ``ParallelEnv``.

    Args:
        config: the :class:`CrowdNavConfig` (defaults when None).
        seed: seeds the case sampling; ``reset(seed=s)`` reseeds (same ``s``, same cases).
        render_mode: None or ``"rgb_array"`` (``render()`` returns ``[height, width, 3]`` uint8).
        compile_step: ``True``, ``False`` or ``"auto"``, passed to :class:`CrowdNavEnv` (``"auto"``
            compiles once the view has stepped long enough for a compile to pay).

    ``reset(options={"cases": td})`` starts from a given case (``td`` with batch ``[1]``, e.g. a
    row of :func:`~gtfp.envs.cases.crowdnav_cases`); other option keys are ignored, as the
    PettingZoo API test passes arbitrary ones.
    """

    metadata = {"name": "crowd_nav_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, config: CrowdNavConfig | None = None, *, seed: int | None = None,
                 render_mode: str | None = None, compile_step: bool | str = "auto"):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"CrowdNavParallelEnv: render_mode must be None or one of "
                             f"{self.metadata['render_modes']}, got {render_mode!r}")
        self.env = CrowdNavEnv(config, num_envs=1, seed=seed, compile_step=compile_step)
        self.config = self.env.config
        self.render_mode = render_mode
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.config.time_step}
        h = self.config.human_num
        self.possible_agents = [ROBOT] + [f"human_{i}" for i in range(h)]
        self.agents: list[str] = []
        obs = spaces.Dict({
            "self": spaces.Box(-np.inf, np.inf, shape=(len(SELF_FIELDS),), dtype=np.float32),
            "others": spaces.Box(-np.inf, np.inf, shape=(h, len(OTHER_FIELDS)), dtype=np.float32),
        })
        v = self.config.robot_v_pref if self.config.clip_action else np.inf  # as the env's action spec
        self.observation_spaces = {a: obs for a in self.possible_agents}
        self.action_spaces = {ROBOT: spaces.Box(-v, v, shape=(2,), dtype=np.float32)}
        self.action_spaces.update({a: spaces.Box(0.0, 0.0, shape=(0,), dtype=np.float32) for a in self.possible_agents[1:]})
        self.state_space = spaces.Box(-np.inf, np.inf, shape=(h + 1, len(SELF_FIELDS)), dtype=np.float32)
        self._state: TensorDictBase | None = None
        self._frames: list[TensorDictBase] = []

    def observation_space(self, agent: str) -> spaces.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Space:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.env.set_seed(seed)
        cases = (options or {}).get("cases")
        self._state = self.env.reset(cases=cases)[0] if cases is not None else self.env.reset()[0]
        self.agents = list(self.possible_agents)
        self._frames = [self._state.select(*_FRAME_KEYS)] if self.render_mode else []
        return self._observations(), self._infos()

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("CrowdNavParallelEnv.step: no live agents (episode over or not reset); call reset()")
        unknown = sorted(set(actions) - set(self.agents))
        if unknown:
            raise ValueError(f"CrowdNavParallelEnv.step: actions for agents not alive: {unknown}")
        if ROBOT not in actions:
            raise ValueError("CrowdNavParallelEnv.step: missing the 'robot' action")
        action = np.asarray(actions[ROBOT], dtype=np.float32)
        if action.shape != (2,) or not np.isfinite(action).all():
            raise ValueError(f"CrowdNavParallelEnv.step: the 'robot' action must be 2 finite numbers, "
                             f"got {actions[ROBOT]!r}")
        acting = sorted(a for a, act in actions.items() if a != ROBOT and np.size(act))
        if acting:
            raise ValueError(f"CrowdNavParallelEnv.step: humans are driven by ORCA and take empty actions; "
                             f"got actions for {acting}")
        td = TensorDict({(ROBOT, "action"): torch.as_tensor(action).to(self.env.dtype).unsqueeze(0)}, batch_size=[1])
        nxt = self.env.step(td)["next"][0]
        self._state = nxt
        if self.render_mode:
            self._frames.append(nxt.select(*_FRAME_KEYS))
        live = self.agents
        reward = nxt["reward"].item()
        terminated, truncated = bool(nxt["terminated"].item()), bool(nxt["truncated"].item())
        obs, infos = self._observations(), self._infos()
        rewards = {a: (reward if a == ROBOT else 0.0) for a in live}
        terms = dict.fromkeys(live, terminated)
        truncs = dict.fromkeys(live, truncated)
        if terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def state(self) -> np.ndarray:
        """Every agent's full state ``[H + 1, 8]`` (robot first), for centralised critics."""
        if self._state is None:
            raise RuntimeError("CrowdNavParallelEnv.state: call reset() first")
        return joint_observations(self._state)[0]

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("CrowdNavParallelEnv.render: no render_mode was set; nothing to draw")
            return None
        if not self._frames:
            raise RuntimeError("CrowdNavParallelEnv.render: call reset() first")
        frames = torch.stack(self._frames)
        fig = Figure(figsize=(5.0, 5.0), dpi=80)
        ax = fig.add_subplot()
        # fixed for the episode: the starts and goals of its first frame, padded for detours
        limits = scene_limits(frames[:1], margin=1.0)
        draw_frame(ax, frames, len(frames) - 1, time_step=self.config.time_step, limits=limits)
        return figure_rgb(fig)

    def close(self) -> None:
        self._frames = []

    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        own, others = joint_observations(self._state)
        index = {a: i for i, a in enumerate(self.possible_agents)}
        return {a: {"self": own[index[a]], "others": others[index[a]]} for a in self.agents}

    def _infos(self) -> dict[str, dict[str, Any]]:
        info = {"event": int(self._state["event"].item()), "dmin": self._state["dmin"].item(),
                "episode_step": int(self._state["episode_step"].item())}
        return {a: dict(info) for a in self.agents}
