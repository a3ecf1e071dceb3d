"""Scripted humans: the rare, hazardous behaviours the stress scenarios give one human of a case.

CrowdNav's humans all run ORCA towards fixed goals and ignore the robot. A stress case
(:mod:`gtfp.envs.scenarios`) may script two departures from that, per env row:

* **inattention**: a human with ``attentive = False`` avoids nobody; it walks straight at its goal
  at its own ``v_pref`` (slowing only to stop on the goal). The other humans still see it and
  avoid it. (An ORCA human never exceeds 1 m/s: CrowdNav clips its preferred velocity ``g - p``
  to unit length, and ``v_pref`` is only RVO2's speed cap.)
* **a goal switch**: one human gets a new goal once, at the first step of the time window
  ``switch_window`` (s) at which it is within ``switch_range`` of the robot (centres), or at the
  window's end if none comes that close. The human is ``switch_human``, or, with ``-2``, whichever
  human is nearest to the robot at that step. The new goal makes it cut across the robot's path:
  the point ``switch_lead`` metres ahead of the robot towards the robot's goal, and on
  ``switch_beyond`` metres past it, out of the way. It rushes there inattentive, at the speed that brings it to that point when the
  robot (at its ``v_pref``) gets there, at most ``switch_v_pref``: a person who suddenly heads
  somewhere else and does not look. The others make way.

The humans still never *see* the robot (ORCA does not include it): the script only decides when a
human's goal changes. Case keys, each with the batch ``[E]`` of the cases:

===============================  ========  ==================================================
key                              shape     meaning
===============================  ========  ==================================================
``("script", "attentive")``      ``[E, H]``  bool; False: the human walks straight, avoiding nobody
``("script", "switch_human")``   ``[E]``   int64, the human that switches goal; -2: the nearest; -1: none
``("script", "switch_window")``  ``[E, 2]``  earliest and latest time of the switch (s)
``("script", "switch_range")``   ``[E]``   robot-human centre distance that triggers it (m)
``("script", "switch_lead")``    ``[E]``   how far ahead of the robot the new path crosses (m)
``("script", "switch_beyond")``  ``[E]``   how far past the crossing its new goal lies (m)
``("script", "switch_v_pref")``  ``[E]``   the human's top speed after the switch (m/s)
===============================  ========  ==================================================
"""
from __future__ import annotations

import dataclasses

import torch
import numpy as np
from tensordict import TensorDict, TensorDictBase
from torch import Tensor

from gtfp.envs.config import CrowdNavConfig
from gtfp.envs.orca import exact_sqrt
from gtfp.envs.transition import preferred_velocity

__all__ = ["SCRIPT_KEYS", "HumanScript", "switch_script"]

SCRIPT_KEYS = ("attentive", "switch_human", "switch_window", "switch_range", "switch_lead", "switch_beyond",
               "switch_v_pref")


def switch_script(attentive: Tensor, human: Tensor, window: np.ndarray, *, trigger_range: float, lead: np.ndarray,
                  beyond: float, top_speed: float) -> TensorDict:
    """The ``"script"`` of ``E`` cases (the keys above): ``attentive [E, H]``, ``human [E]``, ``window [E, 2]`` and
    ``lead [E]`` per case, the rest the same for every case."""
    e = attentive.shape[0]
    f64 = lambda x: torch.as_tensor(x, dtype=torch.float64)  # noqa: E731
    return TensorDict({
        "attentive": attentive, "switch_human": human, "switch_window": f64(window),
        "switch_range": f64(np.full(e, trigger_range)), "switch_lead": f64(lead),
        "switch_beyond": f64(np.full(e, beyond)), "switch_v_pref": f64(np.full(e, top_speed)),
    }, batch_size=[e])


@dataclasses.dataclass
class HumanScript:
    """The script of every env row, and whether each row's goal switch has fired.

    Attributes (``N`` envs, ``H`` humans): ``attentive [N, H]`` bool, ``human [N]`` int64,
    ``window [N, 2]``, ``range, lead, beyond, v_pref [N]`` float64, ``switched [N]`` bool, and ``switcher
    [N]`` int64, the human that switched (-1 before).
    """

    attentive: Tensor
    human: Tensor
    window: Tensor
    range: Tensor
    lead: Tensor
    beyond: Tensor
    v_pref: Tensor
    switched: Tensor
    switcher: Tensor

    @classmethod
    def unscripted(cls, num_envs: int, human_num: int, device) -> "HumanScript":
        """Every human attentive, no switch: CrowdNav's own humans."""
        f64 = dict(dtype=torch.float64, device=device)
        return cls(torch.ones(num_envs, human_num, dtype=torch.bool, device=device),
                   torch.full((num_envs,), -1, dtype=torch.int64, device=device), torch.zeros(num_envs, 2, **f64),
                   torch.zeros(num_envs, **f64), torch.zeros(num_envs, **f64), torch.zeros(num_envs, **f64),
                   torch.zeros(num_envs, **f64),
                   torch.zeros(num_envs, dtype=torch.bool, device=device),
                   torch.full((num_envs,), -1, dtype=torch.int64, device=device))

    def reset_rows(self, idx: Tensor, cases: TensorDictBase | None) -> None:
        """Rows ``idx`` start a new episode, with the script of ``cases`` rows ``idx`` (unscripted without one)."""
        n, h = self.attentive.shape
        script = cases.get("script", None) if cases is not None else None
        fresh = HumanScript.unscripted(idx.shape[0], h, self.attentive.device)
        if script is not None:
            shapes = {"attentive": (n, h), "switch_human": (n,), "switch_window": (n, 2), "switch_range": (n,),
                      "switch_lead": (n,), "switch_beyond": (n,), "switch_v_pref": (n,)}
            for key, shape in shapes.items():
                if key not in script.keys():
                    raise ValueError(f"CrowdNavEnv.reset: cases has a 'script' without ('script', {key!r})")
                if tuple(script.get(key).shape) != shape:
                    raise ValueError(f"CrowdNavEnv.reset: cases('script', {key!r}) must have shape {list(shape)}, "
                                     f"got {list(script.get(key).shape)}")
            human = script.get("switch_human").to(self.human.device)[idx]
            if bool(((human < -2) | (human >= h)).any()):
                raise ValueError(f"CrowdNavEnv.reset: cases('script', 'switch_human') must be -2, -1 or in [0, {h})")
            fresh = HumanScript(script.get("attentive").to(self.attentive.device)[idx].bool(), human,
                                *(script.get(k).to(self.window.device, torch.float64)[idx]
                                  for k in ("switch_window", "switch_range", "switch_lead", "switch_beyond",
                                            "switch_v_pref")),
                                torch.zeros(idx.shape[0], dtype=torch.bool, device=self.switched.device),
                                torch.full((idx.shape[0],), -1, dtype=torch.int64, device=self.human.device))
        for field in dataclasses.fields(self):
            getattr(self, field.name)[idx] = getattr(fresh, field.name)

    def apply(self, robot: dict[str, Tensor], humans: dict[str, Tensor], episode_step: Tensor,
              config: CrowdNavConfig) -> dict[str, Tensor]:
        """The humans of a new state (after a step or a reset) with the script applied: goal switches that
        fire now, then the inattentive humans' straight-line velocities in place of their ORCA ones."""
        time = episode_step.squeeze(-1).to(torch.float64) * config.time_step
        rows = torch.arange(self.human.shape[0], device=self.human.device)
        gap = humans["position"] - robot["position"].unsqueeze(-2)
        distance = exact_sqrt(gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1]).to(torch.float64)  # [N, H]
        who = torch.where(self.human == -2, distance.argmin(-1), self.human.clamp_min(0))
        near = distance[rows, who] < self.range
        fire = (self.human != -1) & ~self.switched & (time >= self.window[:, 0]) & (near | (time >= self.window[:, 1]))
        if bool(fire.any()):
            heading = preferred_velocity(robot["position"], robot["goal"])
            length = exact_sqrt(heading[:, 0] * heading[:, 0] + heading[:, 1] * heading[:, 1]).clamp_min(1e-9)
            crossing = robot["position"] + heading / length.unsqueeze(-1) * self.lead.to(heading.dtype).unsqueeze(-1)
            start = humans["position"][rows, who]
            to_cross = crossing - start
            length = exact_sqrt(to_cross[:, 0] * to_cross[:, 0] + to_cross[:, 1] * to_cross[:, 1]).to(torch.float64)
            together = length * robot["v_pref"].squeeze(-1).to(torch.float64) / self.lead.clamp_min(1e-9)
            goal, v_pref = humans["goal"].clone(), humans["v_pref"].clone()
            past = to_cross * (self.beyond / length.clamp_min(1e-9)).to(to_cross.dtype).unsqueeze(-1)
            goal[rows[fire], who[fire]] = (crossing + past)[fire]
            v_pref[rows[fire], who[fire]] = torch.minimum(together, self.v_pref)[fire].to(v_pref.dtype).unsqueeze(-1)
            humans = dict(humans, goal=goal, v_pref=v_pref)
            self.attentive[rows[fire], who[fire]] = False
            self.switched = self.switched | fire
            self.switcher = torch.where(fire, who, self.switcher)
        if bool((~self.attentive).any()):
            offset = humans["goal"] - humans["position"]
            distance = exact_sqrt(offset[..., 0] * offset[..., 0] + offset[..., 1] * offset[..., 1]).unsqueeze(-1)
            speed = torch.minimum(humans["v_pref"].to(offset.dtype), distance / config.time_step)
            straight = torch.where(distance > 0, offset * (speed / distance.clamp_min(1e-12)), 0.0)
            humans = dict(humans, next_velocity=torch.where(self.attentive.unsqueeze(-1), humans["next_velocity"],
                                                            straight))
        return humans
