"""CrowdNav's environment settings (its ``env.config``) as one typed, validated dataclass.

Plain fields with defaults, so a recipe config can embed :class:`CrowdNavConfig` as an
OmegaConf structured-config section; ``__post_init__`` rejects bad values by field name.
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

__all__ = ["SCENARIOS", "CrowdNavConfig"]

SCENARIOS = ("circle_crossing", "square_crossing")
"""CrowdNav's case generators (``CrowdSim.generate_random_human_position``'s ``rule``)."""


@dataclasses.dataclass
class CrowdNavConfig:
    """CrowdNav's ``env.config`` (ICRA defaults). Robot kinematics are holonomic."""

    time_step: float = 0.25
    time_limit: float = 25.0
    human_num: int = 5
    human_radius: float = 0.3
    robot_radius: float = 0.3
    human_v_pref: float = 1.0
    robot_v_pref: float = 1.0
    scenario: str = "circle_crossing"
    circle_radius: float = 4.0
    square_width: float = 10.0
    robot_start: tuple[float, float] = (0.0, -4.0)
    robot_goal: tuple[float, float] = (0.0, 4.0)
    robot_visible: bool = False
    success_reward: float = 1.0
    collision_penalty: float = -0.25
    discomfort_dist: float = 0.2
    discomfort_penalty_factor: float = 0.5
    neighbor_dist: float = 10.0
    max_neighbors: int = 10
    time_horizon: float = 5.0
    randomize_attributes: bool = False
    clip_action: bool = True
    """Scale robot actions longer than ``robot_v_pref`` down to it. CrowdNav applies actions as
    given, and RVO2's output can exceed ``maxSpeed`` (1.0053 m/s in test case 406), so turn this
    off to reproduce CrowdNav's ORCA robot step for step."""

    def __post_init__(self):
        positive = ("time_step", "time_limit", "human_radius", "robot_radius", "human_v_pref",
                    "robot_v_pref", "circle_radius", "square_width", "neighbor_dist", "time_horizon")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"CrowdNavConfig.{name} must be a finite number > 0, got {value!r}")
        for name in ("success_reward", "collision_penalty", "discomfort_dist", "discomfort_penalty_factor"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"CrowdNavConfig.{name} must be a finite number, got {value!r}")
        for name in ("discomfort_dist", "discomfort_penalty_factor"):
            if getattr(self, name) < 0:
                raise ValueError(f"CrowdNavConfig.{name} must be >= 0, got {getattr(self, name)!r}")
        for name, low in (("human_num", 1), ("max_neighbors", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"CrowdNavConfig.{name} must be an int >= {low}, got {value!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"CrowdNavConfig.scenario must be one of {SCENARIOS}, got {self.scenario!r}")
        for name in ("robot_start", "robot_goal"):
            value = getattr(self, name)
            try:
                point = tuple(float(x) for x in value)
            except (TypeError, ValueError):
                point = ()
            if len(point) != 2 or not all(math.isfinite(x) for x in point):
                raise ValueError(f"CrowdNavConfig.{name} must be two finite numbers, got {value!r}")
            setattr(self, name, point)
        for name in ("robot_visible", "randomize_attributes", "clip_action"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"CrowdNavConfig.{name} must be a bool, got {getattr(self, name)!r}")
        if self.time_limit - 1 <= 0:
            raise ValueError(f"CrowdNavConfig.time_limit must exceed 1 s (timeout at time_limit - 1), got {self.time_limit!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "CrowdNavConfig":
        """Build from a mapping, rejecting unknown keys by name."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"CrowdNavConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**values)
