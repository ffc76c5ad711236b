"""Planner parameters (frozen, units in comments).  Defaults follow the paper (VI-A)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from common.reference import ReferenceConfig
from services.planner.optimizer import Mode, ReplanConfig


@dataclass(frozen=True)
class PlannerConfig:
    """What the planner core needs besides the scenario.

    ``knot_refinement``: the reference is built with about 2.5 m segments (paper VI-D) and
    the planner replans on that curve refined ``knot_refinement`` times (exact knot
    insertion).  With the start state fixed C4 (5 control points), a change takes about
    2-3 knot spacings to build up; at the reference's 0.6 s spacing that is longer than
    the 1 s guidance horizon (t_pred), at half of it guidance is followed (see
    BENCHMARKS.md, "Planner").  Flights (BENCHMARKS.md, "Flights") need a quarter: a
    pole on the reference is sensed 2.5 m (0.4-0.6 s) ahead and the click beside it lands
    about 0.7 s before it; at a x2 grid (0.36 s on short_course) the rigid start leaves
    too little of that to swerve within the 10 m/s^2 limit, at x4 (0.18 s) it suffices.
    ``replan.max_free`` is raised with it so the horizon keeps its length in seconds."""

    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    replan: ReplanConfig = field(default_factory=lambda: ReplanConfig(max_free=14))
    knot_refinement: int = 4          # working grid = reference grid / this
    mode: Mode = Mode.HTP             # default mode for automatic (obstacle-triggered) replans
    sensing_range: float = 2.5        # m of upcoming path checked for obstacles (paper VI-A)
    check_spacing: float = 0.05       # m between samples of that check (the EDF grid)
    min_latency_s: float = 0.02       # s, the new segment starts at least this far after "now"
    latency_safety: float = 2.0       # x the running mean optimization time is added to that
    guidance_ttl_s: float = 1.0       # s a guidance point stays in force for automatic replans (t_pred)
    auto_replan_interval_s: float = 0.1  # s between automatic replans of an unresolved obstacle

    def __post_init__(self):
        object.__setattr__(self, "mode", Mode(self.mode))
        if isinstance(self.knot_refinement, bool) or not isinstance(self.knot_refinement, int) \
                or self.knot_refinement < 1:
            raise ValueError(f"PlannerConfig.knot_refinement must be an integer >= 1, got {self.knot_refinement!r}")
        for name in ("sensing_range", "check_spacing", "latency_safety", "guidance_ttl_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PlannerConfig.{name} must be a positive number, got {v!r}")
        for name in ("min_latency_s", "auto_replan_interval_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PlannerConfig.{name} must be a number >= 0, got {v!r}")

    def for_scenario(self, scenario) -> "PlannerConfig":
        """This config with the scenario's vehicle limits (``[vehicle] max_speed / max_accel``)."""
        limits = {k: float(scenario.vehicle[k]) for k in ("max_speed", "max_accel") if k in scenario.vehicle}
        return replace(self, replan=replace(self.replan, **limits)) if limits else self
