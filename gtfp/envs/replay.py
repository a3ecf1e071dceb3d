"""A robot among recorded pedestrians, closed loop: the humans replay their tracks, the robot is free.

Each env row plays one replay episode (e.g. :func:`~gtfp.data.replay_tracks.replay_episodes`): the
robot starts where a recorded pedestrian started and must reach where it ended within a step
budget, while every other pedestrian walks exactly as recorded whatever the robot does (an
invisible robot, as CrowdNav's default ``robot_visible=False``). The env knows nothing of files:
it takes the episodes as cases.

Rules, as :class:`~gtfp.envs.crowd_nav.CrowdNavEnv` where they apply:

* robot: holonomic, action a velocity clipped by norm to ``v_pref`` (unless
  ``ReplayConfig.clip_action=False``), radius :data:`ROBOT_RADIUS`, ``v_pref`` 1 m/s, at rest
  after a reset; humans: radius :data:`HUMAN_RADIUS` (0.1 m each, not CrowdNav's 0.3 m: below);
  one step is the recordings' 0.4 s.
* collision: the robot-human centre distance minus both radii below 0 at any time during the step
  (:func:`~gtfp.envs.outcome.step_outcome`'s segment test), with each human moving along its
  *recorded* displacement over the step, not CrowdNav's last velocity. A human present at only one
  end of the step (appearing or leaving) counts as standing at its present position; a human absent
  at both ends never collides.
* success: the robot's end position within its radius of the goal (tested at the step's end only);
  timeout: ``"budget"`` steps taken without success or collision. Precedence Collision > Success >
  Timeout, all decided by the step itself (a success on the last budget step counts).
* reward: CrowdNav's (success, collision, discomfort within ``discomfort_dist``); 0 on a timeout.
* an ended episode stays ended, its state kept and its reward 0, until its row is reset.

Radii: the recorded pedestrians walk closer than CrowdNav's radii allow (groups keep under 0.6 m
centre to centre), so the defaults are measured on the data: the recorded pedestrian itself, replayed
as the robot (unclipped), "collides" in this share of each scene's test episodes (every track the
speed and stationary rules keep: eth 7, hotel 59, univ 708, zara1 132, zara2 170), with the share
that starts in contact in brackets:

=================  =====  ===========  =============  =============  ===========
robot + human (m)  eth    hotel        univ           zara1          zara2
=================  =====  ===========  =============  =============  ===========
0.3 + 0.3          43 %   46 % (20 %)  93 % (25 %)    51.5 % (10 %)  81 % (14 %)
0.2 + 0.2          0 %    12 %         57.5 % (8 %)   14 %           35 % (2 %)
0.15 + 0.15        0 %    5 %          33 % (4 %)     5 %            7 %
0.1 + 0.1          0 %    3.4 %        11 % (0.3 %)   0 %            3.5 %
=================  =====  ===========  =============  =============  ===========

A test the data fails half the time measures the recording's groups, not the robot, so the defaults
are 0.1 + 0.1 m (centres 0.2 m apart: bodies overlapping, not people walking side by side), where
the recorded pedestrian's own rate is 0-11 %: a robot that collides more often than that comes
closer to people than people do. :func:`~gtfp.data.replay_tracks.replay_episodes` excludes the
episodes that start in contact at these radii (2 of univ's 708), whose first step would collide
whatever the robot does. The goal test uses the robot radius too: a robot succeeds within 0.1 m.

Observations: ``("robot", "position" | "velocity" | "goal")`` ``[N, 2]``,
``("robot", "radius" | "v_pref")`` ``[N, 1]``; ``("humans", "position" | "velocity" |
"next_velocity")`` ``[N, H, 2]``, ``("humans", "radius")`` ``[N, H, 1]``, ``("humans", "mask")``
``[N, H]`` bool (present now); ``"episode_step"``, ``"event"`` ``[N, 1]`` int64 (0 running,
1 success, 2 collision, 3 timeout), ``"dmin"`` ``[N, 1]`` (smallest clearance to a present human
over the last step, the current one after a reset; ``inf`` with nobody present), ``"reward"``,
``"done" | "terminated" | "truncated"`` ``[N, 1]`` (a timeout truncates). An absent human is
observed at :data:`ABSENT_POSITION` with zero velocities. ``"velocity"`` is the backward difference
of the recording (0 after a reset, as everyone starts at rest in CrowdNav, and where the human was
not present one step before); ``"next_velocity"`` the human's recorded displacement over the coming
step / dt (privileged, as CrowdNav's next ORCA velocity that SARL's look-ahead reads).
:class:`~gtfp.envs.transforms.PositionHistory` and
:class:`~gtfp.modules.plan_policy.PlanningPolicy` work unchanged (with ``time_step=0.4``); note
that the policy's history mask comes from ``episode_step`` and so does not see ``("humans",
"mask")``: the history of a human who appears starts at :data:`ABSENT_POSITION`.
"""
from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from gtfp.envs.crowd_nav import _ACTION_NAME, MAGNITUDE_LIMIT, _done, _read_action, _rows, _set_robot_specs
from gtfp.envs.outcome import RUNNING, TIMEOUT, step_outcome
from gtfp.envs.transition import _clip_speed

__all__ = ["ABSENT_POSITION", "HUMAN_RADIUS", "ROBOT_RADIUS", "SCENE_LIMIT", "ReplayConfig", "ReplayEnv"]

ABSENT_POSITION = 1e4
"""Both coordinates (m) at which an absent human is observed: 9 km beyond any recorded position
(:data:`SCENE_LIMIT`), so a planner that ignores ``("humans", "mask")`` sees nobody near, and small
enough for float32 distances and features to stay finite."""

SCENE_LIMIT = 1e3
"""The largest coordinate (m) of a case's positions: ETH-UCY spans under 30 m, and
:mod:`gtfp.data.eth_ucy` moves every file to within 512 m of its origin."""

ROBOT_RADIUS = 0.1
"""The robot's default radius (m): the measurement of the module docstring."""
HUMAN_RADIUS = 0.1
"""The recorded pedestrians' default radius (m)."""


@dataclasses.dataclass
class ReplayConfig:
    """The replay env's settings: CrowdNav's robot and rewards, radii measured on the data, the recordings' time step."""

    time_step: float = 0.4
    """Seconds per step: the ETH-UCY frame spacing (10 frames at 25 fps); the cases must be sampled at it."""
    robot_radius: float = ROBOT_RADIUS
    human_radius: float = HUMAN_RADIUS
    robot_v_pref: float = 1.0
    success_reward: float = 1.0
    collision_penalty: float = -0.25
    discomfort_dist: float = 0.2
    discomfort_penalty_factor: float = 0.5
    clip_action: bool = True
    """Scale actions longer than ``robot_v_pref`` down to it. Off, a robot can walk a recorded
    pedestrian's path at its recorded speed (the "recorded pedestrian" baseline)."""

    def __post_init__(self):
        for name in ("time_step", "robot_radius", "human_radius", "robot_v_pref"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"ReplayConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"ReplayConfig.{name} must be a finite number, got {value!r}")
        for name in ("discomfort_dist", "discomfort_penalty_factor"):
            if getattr(self, name) < 0:
                raise ValueError(f"ReplayConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        if not isinstance(self.clip_action, bool):
            raise ValueError(f"ReplayConfig.clip_action must be a bool, got {self.clip_action!r}")


class ReplayEnv(EnvBase):
    """``num_envs`` replay episodes stepped together; TorchRL ``EnvBase`` with ``batch_size=[num_envs]``.

    Cases (``td [num_envs]``; ``T`` time steps, ``H' <= num_humans`` human slots):
    ``("robot", "start" | "goal")`` ``[N, 2]``, ``("humans", "path")`` ``[N, T, H', 2]`` (step ``k``
    of the episode is ``path[:, k]``; any finite value where absent), ``("humans", "path_mask")``
    ``[N, T, H']`` bool and ``"budget"`` ``[N]`` integer in ``[1, T - 1]``; other keys are ignored.
    A slot's run of consecutive present steps must be one human (its velocity is the difference
    within the run). Positions lie within :data:`SCENE_LIMIT`; slots past ``H'`` are absent.

    ``reset()`` restarts each row's current episode; ``reset(cases=td)`` first replaces the episodes
    of the rows being reset by those rows of ``td`` (with a partial ``"_reset"``, only those), so a
    long list of episodes runs in batches of ``num_envs``.

    Args:
        cases: the first episodes, which set ``num_envs``.
        config: a :class:`ReplayConfig` (defaults when None).
        num_humans: human slots ``H`` of the observations (the cases' ``H'`` when None).
        device: where every tensor lives.
        dtype: float dtype of the state and keys.

    Example:
        >>> T, H = 6, 1
        >>> walk = torch.stack([torch.linspace(-2.0, 2.0, T), torch.full((T,), 3.0)], -1)  # y = 3, far off
        >>> cases = TensorDict({"robot": {"start": torch.zeros(1, 2), "goal": torch.tensor([[0.0, 1.5]])},
        ...                     "humans": {"path": walk.view(1, T, H, 2), "path_mask": torch.ones(1, T, H, dtype=torch.bool)},
        ...                     "budget": torch.tensor([5])}, batch_size=[1])
        >>> env = ReplayEnv(cases)
        >>> td = env.reset()
        >>> td["robot", "action"] = torch.tensor([[0.0, 1.0]])
        >>> out = env.step(td)["next"]
        >>> out["humans", "position"][0, 0].tolist(), out["humans", "velocity"][0, 0].round(decimals=4).tolist()
        ([-1.2000000476837158, 3.0], [2.0, 0.0])
        >>> out["robot", "position"][0].tolist(), out["event"].item(), out["dmin"].item() > 0
        ([0.0, 0.4000000059604645], 0, True)
    """

    def __init__(self, cases: TensorDictBase, config: ReplayConfig | None = None, *, num_humans: int | None = None,
                 device="cpu", dtype: torch.dtype = torch.float32):
        config = ReplayConfig() if config is None else config
        if not isinstance(config, ReplayConfig):
            raise ValueError(f"ReplayEnv: config must be a ReplayConfig, got {type(config).__name__}")
        if not isinstance(cases, TensorDictBase) or cases.batch_dims != 1 or cases.batch_size[0] < 1:
            got = list(cases.batch_size) if isinstance(cases, TensorDictBase) else type(cases).__name__
            raise ValueError(f"ReplayEnv: cases must be a TensorDict with batch [num_envs >= 1], got {got}")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"ReplayEnv: dtype must be torch.float32 or torch.float64, got {dtype}")
        paths = cases.get(("humans", "path"), None)
        if num_humans is None:
            num_humans = paths.shape[-2] if isinstance(paths, Tensor) and paths.dim() == 4 else 0
        if isinstance(num_humans, bool) or not isinstance(num_humans, int) or num_humans < 0:
            raise ValueError(f"ReplayEnv: num_humans must be an int >= 0, got {num_humans!r}")
        super().__init__(device=device, batch_size=cases.batch_size)
        self.config, self.num_envs, self.num_humans, self.dtype = config, cases.batch_size[0], num_humans, dtype
        self._make_specs()
        self._cases = self._case_rows(cases)
        self._state: tuple | None = None  # (robot, episode_step, event, dmin): never written in place

    def _make_specs(self) -> None:
        n, h, dt, dev = self.num_envs, self.num_humans, self.dtype, self.device
        vec = lambda *s: Unbounded(shape=(n, *s), dtype=dt, device=dev)  # noqa: E731
        self.full_observation_spec = Composite(
            robot=Composite(position=vec(2), velocity=vec(2), goal=vec(2), radius=vec(1), v_pref=vec(1),
                            shape=(n,), device=dev),
            humans=Composite(position=vec(h, 2), velocity=vec(h, 2), next_velocity=vec(h, 2), radius=vec(h, 1),
                             mask=Categorical(2, shape=(n, h), dtype=torch.bool, device=dev), shape=(n, h), device=dev),
            episode_step=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            event=Categorical(4, shape=(n, 1), dtype=torch.int64, device=dev),
            dmin=vec(1),
            shape=(n,), device=dev,
        )
        _set_robot_specs(self, self.config.robot_v_pref, self.config.clip_action)

    def _set_seed(self, seed: int | None) -> None:
        """Nothing to seed: the humans replay their recordings and the robot is the policy's."""

    # -- cases

    def _case_rows(self, cases: TensorDictBase) -> dict[str, Tensor]:
        """The validated case tensors of ``cases [num_envs]``, humans padded to ``num_humans`` slots."""
        n, h = self.num_envs, self.num_humans
        if not isinstance(cases, TensorDictBase) or tuple(cases.batch_size) != (n,):
            got = list(cases.batch_size) if isinstance(cases, TensorDictBase) else type(cases).__name__
            raise ValueError(f"ReplayEnv: cases must be a TensorDict with batch [{n}] (one row per env), got {got}")
        keys = set(cases.keys(include_nested=True))
        for key in (("robot", "start"), ("robot", "goal"), ("humans", "path"), ("humans", "path_mask"), "budget"):
            if key not in keys:
                raise ValueError(f"ReplayEnv: cases lacks {key!r}")
        path, mask, budget = cases.get(("humans", "path")), cases.get(("humans", "path_mask")), cases.get("budget")
        if path.dim() != 4 or path.shape[0] != n or path.shape[1] < 2 or path.shape[-1] != 2 or path.shape[2] > h:
            raise ValueError(f"ReplayEnv: cases('humans', 'path') must have shape [{n}, T >= 2, H <= {h}, 2], "
                             f"got {list(path.shape)}")
        t = path.shape[1]
        if mask.dtype != torch.bool or mask.shape != path.shape[:-1]:
            raise ValueError(f"ReplayEnv: cases('humans', 'path_mask') must be bool of shape {list(path.shape[:-1])}, "
                             f"got {mask.dtype} {list(mask.shape)}")
        if budget.is_floating_point() or budget.dtype == torch.bool or tuple(budget.shape) != (n,):
            raise ValueError(f"ReplayEnv: cases('budget') must be integer steps of shape [{n}], "
                             f"got {budget.dtype} {list(budget.shape)}")
        bad = (budget < 1) | (budget > t - 1)
        if bool(bad.any()):
            raise ValueError(f"ReplayEnv: cases('budget') must be in [1, T - 1] = [1, {t - 1}] (the path holds "
                             f"T = {t} steps), got {budget[bad][0].item()} in env(s) {_rows(bad)}")
        case = {"path": path, "start": cases.get(("robot", "start")), "goal": cases.get(("robot", "goal"))}
        for name, value in case.items():
            if name != "path" and tuple(value.shape) != (n, 2):
                raise ValueError(f"ReplayEnv: cases('robot', {name!r}) must have shape [{n}, 2], got {list(value.shape)}")
            inside = (value.abs() <= SCENE_LIMIT).flatten(1).all(-1)  # NaN fails
            if not bool(inside.all()):
                group = "humans" if name == "path" else "robot"
                raise ValueError(f"ReplayEnv: cases({group!r}, {name!r}) must be finite within {SCENE_LIMIT:g} m of "
                                 f"the origin, but is not in env(s) {_rows(~inside)}")
        pad = h - path.shape[2]
        case = {k: v.to(device=self.device, dtype=self.dtype) for k, v in case.items()}
        case["path"] = torch.cat([case["path"], case["path"].new_zeros(n, t, pad, 2)], dim=2)
        case["mask"] = torch.cat([mask.to(self.device), mask.new_zeros(n, t, pad, device=self.device)], dim=2)
        case["budget"] = budget.to(device=self.device, dtype=torch.int64).unsqueeze(-1)
        return case

    def _humans(self, step: Tensor) -> dict[str, Tensor]:
        """The human observations at episode steps ``step [N, 1]``."""
        dt = self.config.time_step
        k = step.squeeze(-1)
        now, seen = self._frame(k)
        before, seen_before = self._frame((k - 1).clamp_min(0))
        after, seen_after = self._frame(k + 1)
        moving = (seen & seen_before & (k > 0).unsqueeze(-1)).unsqueeze(-1)
        present = seen.unsqueeze(-1)
        zero = torch.zeros_like(now)
        return {
            "position": torch.where(present, now, torch.full_like(now, ABSENT_POSITION)),
            "velocity": torch.where(moving, (now - before) / dt, zero),
            "next_velocity": torch.where(present & seen_after.unsqueeze(-1), (after - now) / dt, zero),
            "radius": torch.full((*seen.shape, 1), self.config.human_radius, dtype=self.dtype, device=self.device),
            "mask": seen,
        }

    def _frame(self, k: Tensor) -> tuple[Tensor, Tensor]:
        """Every row's human positions ``[N, H, 2]`` and presence ``[N, H]`` at its step ``k [N]``.

        A step past the cases' last is read as the last (only the steps of an ended episode get there)."""
        rows = torch.arange(self.num_envs, device=self.device)
        k = k.clamp_max(self._cases["path"].shape[1] - 1)
        return self._cases["path"][rows, k], self._cases["mask"][rows, k]

    def _output(self, robot: dict, step: Tensor, event: Tensor, dmin: Tensor, **entries: Tensor) -> TensorDict:
        """The observation TensorDict of a state, with further root ``entries`` (reward, done, ...)."""
        n, dev = self.num_envs, self.device
        return TensorDict(
            {"robot": TensorDict(robot, batch_size=[n], device=dev),
             "humans": TensorDict(self._humans(step), batch_size=[n, self.num_humans], device=dev),
             "episode_step": step, "event": event, "dmin": dmin, **entries},
            batch_size=[n], device=dev,
        )

    # -- reset

    def _reset(self, tensordict: TensorDictBase | None = None, *, cases: TensorDictBase | None = None,
               **kwargs) -> TensorDict:
        n, cfg = self.num_envs, self.config
        mask = tensordict.get("_reset", None) if tensordict is not None else None
        rows = torch.ones(n, dtype=torch.bool, device=self.device) if mask is None or self._state is None \
            else mask.reshape(n).to(self.device)
        if cases is not None:
            self._cases = _merge_cases(self._cases, self._case_rows(cases), rows)
        start = self._cases["start"]
        robot = {"position": start, "velocity": torch.zeros_like(start), "goal": self._cases["goal"],
                 "radius": torch.full((n, 1), cfg.robot_radius, dtype=self.dtype, device=self.device),
                 "v_pref": torch.full((n, 1), cfg.robot_v_pref, dtype=self.dtype, device=self.device)}
        zeros = torch.zeros(n, 1, dtype=torch.int64, device=self.device)
        human, seen = self._frame(zeros.squeeze(-1))
        gap = torch.linalg.vector_norm(human - start.unsqueeze(-2), dim=-1) - cfg.human_radius - cfg.robot_radius
        # an extra inf column: H may be 0
        gap = torch.cat([gap.masked_fill(~seen, math.inf), gap.new_full((n, 1), math.inf)], dim=-1)
        fresh = (robot, zeros, zeros.clone(), gap.amin(-1, keepdim=True))
        if self._state is not None:
            keep = ~rows.unsqueeze(-1)
            old_robot, *old = self._state
            robot = {k: torch.where(keep, old_robot[k], v) for k, v in robot.items()}
            fresh = (robot, *(torch.where(keep, o, f) for o, f in zip(old, fresh[1:])))
        self._state = fresh
        return self._output(*fresh, **_done(fresh[2]))

    # -- step

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        if self._state is None:
            raise RuntimeError("ReplayEnv: call reset() before step()")
        cfg, dt = self.config, self.config.time_step
        robot, step, event, dmin = self._state
        action = self._action(tensordict, robot)
        k = step.squeeze(-1)
        before, seen_before = self._frame(k)
        after, seen_after = self._frame(k + 1)
        start = torch.where(seen_before.unsqueeze(-1), before, after)  # a human seen at one end stands there
        end = torch.where(seen_after.unsqueeze(-1), after, before)
        radius = torch.full(seen_before.shape, cfg.human_radius, dtype=self.dtype, device=self.device)
        reward, new_event, new_dmin = step_outcome(
            robot["position"], action, robot["radius"].squeeze(-1), robot["goal"], start, (end - start) / dt, radius,
            torch.zeros_like(k), time_step=dt, time_limit=math.inf, success_reward=cfg.success_reward,
            collision_penalty=cfg.collision_penalty, discomfort_dist=cfg.discomfort_dist,
            discomfort_penalty_factor=cfg.discomfort_penalty_factor, human_mask=seen_before | seen_after)
        new_event, reward, new_dmin = new_event.unsqueeze(-1), reward.unsqueeze(-1), new_dmin.unsqueeze(-1)
        timeout = (new_event == RUNNING) & (step + 1 >= self._cases["budget"])
        new_event = torch.where(timeout, torch.full_like(new_event, TIMEOUT), new_event)
        ended = event != RUNNING
        moved = {"position": robot["position"] + action * dt, "velocity": action}
        robot = dict(robot, **{name: torch.where(ended, robot[name], v) for name, v in moved.items()})
        reward = torch.where(ended | timeout, torch.zeros_like(reward), reward)
        self._state = (robot, torch.where(ended, step, step + 1), torch.where(ended, event, new_event),
                       torch.where(ended, dmin, new_dmin))
        return self._output(*self._state, reward=reward, **_done(self._state[2]))

    def _action(self, tensordict: TensorDictBase, robot: dict[str, Tensor]) -> Tensor:
        """The step's robot action ``[N, 2]`` in the state dtype, clipped by norm to ``v_pref`` if configured."""
        action = _read_action(self, tensordict)
        finite = action.isfinite().all(-1)
        if not bool(finite.all()):
            raise ValueError(f"ReplayEnv.step: {_ACTION_NAME} is not finite in env(s) {_rows(~finite)}")
        if self.config.clip_action:
            return _clip_speed(action, robot["v_pref"])
        reach = ((robot["position"] + action * self.config.time_step).abs() <= MAGNITUDE_LIMIT).all(-1)
        if not bool(reach.all()):
            raise ValueError(f"ReplayEnv.step: {_ACTION_NAME} leads the robot beyond {MAGNITUDE_LIMIT:.3g} in env(s) "
                             f"{_rows(~reach)} (clip_action=False applies it as given)")
        return action


def _merge_cases(old: dict[str, Tensor], new: dict[str, Tensor], rows: Tensor) -> dict[str, Tensor]:
    """``old`` cases with ``rows [N]`` taken from ``new``, both padded in time to the longer (absent past their end)."""
    t = max(old["path"].shape[1], new["path"].shape[1])

    def padded(value: Tensor) -> Tensor:
        return torch.cat([value, value.new_zeros(value.shape[0], t - value.shape[1], *value.shape[2:])], dim=1)

    merged = {}
    for key, value in new.items():
        was = old[key] if key in ("start", "goal", "budget") else padded(old[key])
        value = value if key in ("start", "goal", "budget") else padded(value)
        merged[key] = torch.where(rows.view(-1, *[1] * (value.dim() - 1)), value, was)
    return merged
