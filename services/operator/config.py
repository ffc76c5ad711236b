"""Operator parameters: guidance depth, the synthetic pilot's human model, the operator core.

Frozen dataclasses with units beside every field.  The defaults follow the paper: a click
ray is cut at ``speed * t_pred`` with ``t_pred = 1.0 s`` (section V-B, "fresh users"), and
the synthetic pilot models a fresh user (reaction 0.3-0.6 s, 1-3 clicks per second).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field


def _check_range(name: str, lo: float, hi: float, *, positive: bool = True) -> None:
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi or (positive and lo <= 0):
        raise ValueError(f"{name} must be a finite range lo <= hi{' with lo > 0' if positive else ''}, "
                         f"got ({lo!r}, {hi!r})")


@dataclass(frozen=True)
class GuidanceConfig:
    """How a click becomes a 3-D guidance point (paper, section V-B)."""

    t_pred: float = 1.0          # s, prediction time: depth = speed * t_pred
    min_depth: float = 2.5       # m, depth floor (a hovering drone still gets a usable point)
    max_depth: float = 20.0      # m, depth cap (keeps the point inside the local horizon)
    from_current_position: bool = True  # cut the frame's ray speed x t_pred from where the camera is
    #                              when the click lands (see guidance.py), not from the old frame's pose
    world_inset: float = 0.3     # m, a guidance point stays this far inside the world box (when the
    #                              operator knows it): a click on the floor ahead is cut above it
    edge_ray: float = 0.0        # of the image's size, 0 = off: a click this near its border is sent
    #                              without its ray's origin (ReplanRequest.guidance_origin): what it aims
    #                              at lies beyond the edge (a gate cut by it; the click cannot go there),
    #                              so the ray is not the line of sight to it, and the planner uses the
    #                              point alone (no ray-following tail, no reading of which gate it aims at)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.t_pred) and self.t_pred > 0):
            raise ValueError(f"t_pred must be > 0 s, got {self.t_pred!r}")
        if not (math.isfinite(self.min_depth) and self.min_depth >= 0):
            raise ValueError(f"min_depth must be >= 0 m, got {self.min_depth!r}")
        if not (math.isfinite(self.max_depth) and self.max_depth >= self.min_depth):
            raise ValueError(f"max_depth must be >= min_depth ({self.min_depth} m), got {self.max_depth!r}")
        if not (math.isfinite(self.world_inset) and self.world_inset >= 0):
            raise ValueError(f"world_inset must be >= 0 m, got {self.world_inset!r}")
        if not (isinstance(self.edge_ray, (int, float)) and 0 <= self.edge_ray < 0.5):
            raise ValueError(f"edge_ray must be a fraction in [0, 0.5), got {self.edge_ray!r}")


@dataclass(frozen=True)
class PilotConfig:
    """The synthetic pilot's model of a fresh user watching the FPV frame.

    Every random quantity is drawn from the pilot's seeded generator.  Pixel sizes are in
    pixels of the frame the pilot looks at.
    """

    reaction_delay_s: tuple[float, float] = (0.3, 0.6)   # s, uniform: frame seen -> click issued
    click_rate_hz: tuple[float, float] = (1.0, 3.0)      # Hz, uniform per decision: 1/interval
    pixel_noise_px: float = 3.0      # px, std of the Gaussian aim error (each axis)
    min_gate_pixels: int = 12        # px count: fewer gate pixels = the gate is not seen
    min_opening_pixels: int = 6      # px count: fewer visible opening pixels = no clear target
    clearance_frac: float = 0.3      # of the opening's apparent size: wanted gap to its bars
    near_obstacle_frac: float = 0.04     # of a 90 deg view's width (2 fx): an obstacle this thick looks near
    obstacle_in_way_frac: float = 0.08   # of a 90 deg view's width (2 fx): this thick and ahead, it blocks a hidden gate
    obstacle_gap_widths: float = 1.0     # gap kept from a near obstacle, in its apparent thicknesses
    center_band_frac: float = 0.25   # of a 90 deg view's width (2 fx): half-width of the "way ahead" band
    # A fresh user clicks clearly beside an obstacle: the guidance point (the click ray cut at
    # speed x t_pred, GuidanceConfig) should clear the obstacle's surface by this much.
    obstacle_clearance_m: float = 1.0   # m, wanted clearance of the guidance point from an obstacle
    expected_t_pred_s: float = 1.0      # s, how far ahead the person expects the point (GuidanceConfig.t_pred)
    expected_min_depth_m: float = 2.5   # m, and its floor (GuidanceConfig.min_depth)
    # The obstacle's distance is judged from its apparent width and a typical size (a pole):
    # D ~ fx x width / thickness_px; the click then also clears it by obstacle_clearance_m at D.
    typical_obstacle_width_m: float = 0.6  # m
    obstacle_passing_s: float = 0.8     # s: an obstacle judged nearer than speed x this is being passed --
    #                                     too late for a click to help; the person no longer clicks beside it.
    #                                     0.5 s was less than the reaction delay plus a little: a click
    #                                     beside a pole 0.6 s ahead landed when the drone was at it and led
    #                                     it 2.9 m wide of the gate behind (short_course_changed, gate 2)
    look_ahead_gate_frac: float = 0.6   # of a 90 deg view's width (2 fx): a gate this wide is about to be passed;
    #                                     attention moves on to the next one (0 = wait for the referee)
    gate_passing_s: float = 0.5         # s: a gate judged nearer than speed x this (distance from its
    #                                     apparent size, fx x typical_gate_size_m / span_px) is being passed,
    #                                     like a near obstacle: attention moves on (0 = off)
    typical_gate_size_m: float = 2.0    # m, outer size of a gate (1.6 m opening + 0.2 m frame each side)
    beside_gate_gap_frac: float = 0.5   # an opening seen beside an obstacle in front of it is clicked
    #                                     into where the click keeps this fraction of both gaps (to the
    #                                     bars: clearance_frac; to the obstacle: obstacle_gap_widths
    #                                     thicknesses -- 0.5 x a 0.6 m pole: 0.3 m at the pole); 0 = off
    drop_stale_clicks: bool = True   # a click still pending for a gate just passed is withdrawn
    #                                  (the person sees the gate is behind; they do not click through it)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.typical_obstacle_width_m) and self.typical_obstacle_width_m > 0):
            raise ValueError(f"typical_obstacle_width_m must be > 0 m, got {self.typical_obstacle_width_m!r}")
        if not (math.isfinite(self.expected_t_pred_s) and self.expected_t_pred_s > 0):
            raise ValueError(f"expected_t_pred_s must be > 0 s, got {self.expected_t_pred_s!r}")
        _check_range("reaction_delay_s", *self.reaction_delay_s, positive=False)
        if self.reaction_delay_s[0] < 0:
            raise ValueError(f"reaction_delay_s must be >= 0, got {self.reaction_delay_s!r}")
        _check_range("click_rate_hz", *self.click_rate_hz)
        if not (math.isfinite(self.pixel_noise_px) and self.pixel_noise_px >= 0):
            raise ValueError(f"pixel_noise_px must be >= 0, got {self.pixel_noise_px!r}")
        if self.min_gate_pixels < 1 or self.min_opening_pixels < 1:
            raise ValueError("min_gate_pixels and min_opening_pixels must be >= 1")
        for name in ("clearance_frac", "near_obstacle_frac", "obstacle_in_way_frac", "obstacle_gap_widths",
                     "center_band_frac", "obstacle_clearance_m", "expected_min_depth_m", "obstacle_passing_s",
                     "look_ahead_gate_frac", "gate_passing_s", "typical_gate_size_m", "beside_gate_gap_frac"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True)
class OperatorConfig:
    """The operator core: which frames it remembers and what it asks the planner for."""

    mode: str = "htp"            # replan mode sent to the planner: "htp" or "non_hg"
    frame_ring: int = 64         # frames remembered (at 15 Hz: about 4 s), so a late click finds its frame
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)

    def __post_init__(self) -> None:
        if self.mode not in ("htp", "non_hg"):
            raise ValueError(f"mode must be 'htp' or 'non_hg', got {self.mode!r}")
        if self.frame_ring < 1:
            raise ValueError(f"frame_ring must be >= 1, got {self.frame_ring!r}")


def operator_configs(mode: str, settings=(), pilot_settings=()):
    """(OperatorConfig for ``mode`` with the "FIELD=VALUE" ``settings``, PilotConfig with
    ``pilot_settings``); ValueError naming the config and the setting on a bad one."""
    from common.settings import apply_settings

    try:
        config = apply_settings(OperatorConfig(mode=mode), settings or ())
    except ValueError as exc:
        raise ValueError(f"OperatorConfig: {exc}") from None
    try:
        pilot_config = apply_settings(PilotConfig(), pilot_settings or ())
    except ValueError as exc:
        raise ValueError(f"PilotConfig: {exc}") from None
    return config, pilot_config
