"""Simulator configuration: rates, camera models, noise, clock, referee limits."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

__all__ = ["SimConfig"]


@dataclass(frozen=True)
class SimConfig:
    """Everything about the simulator that is not the scenario or the vehicle."""

    physics_hz: float = 200.0          # Hz, vehicle + controller + referee step rate (>= 200)
    state_hz: float = 100.0            # Hz, state publication rate (node)
    depth_hz: float = 20.0             # Hz
    depth_width: int = 320             # px
    depth_height: int = 240            # px
    depth_hfov_deg: float = 90.0       # deg, horizontal field of view
    depth_range: float = 2.5           # m, sensing distance: returns beyond are cut
    depth_noise_std: float = 0.0       # m, Gaussian noise on each return's range (0 = ideal)
    fpv_hz: float = 15.0               # Hz
    fpv_width: int = 640               # px
    fpv_height: int = 480              # px
    fpv_hfov_deg: float = 120.0        # deg: a wide lens, as racing FPV cameras have (120-150 deg);
    #                                    at 90 deg the gate after a turn was cut by the image's edge
    #                                    and clicked off its centre (BENCHMARKS.md, "Flights")
    fpv_range: float = 100.0           # m, FPV draw distance (>= 60 so gates show from afar)
    fpv_format: str = "jpeg"           # "jpeg" or "png", encoding of published frames
    fpv_jpeg_quality: int = 85         # 1..95
    camera_offset: tuple = (0.0, 0.0, 0.0)   # m, both cameras' mount in the body frame (FLU)
    fpv_uptilt_deg: float = 0.0        # deg, the FPV camera pitched up on its mount (racing FPV cameras
    #                                    are, by 15-40 deg, so the view looks ahead while the drone
    #                                    leans forward at speed); the depth camera stays level
    yaw_lookahead_s: float = 0.0       # s, the controller yaws towards the reference this far ahead
    #                                    instead of along its velocity (ControllerGains.yaw_lookahead_s)
    wind: tuple = (0.0, 0.0, 0.0)      # m/s, steady wind (world frame); the controller does not know it
    gust_std: float = 0.0              # m/s, std of the gusts about the steady wind, per axis (0 = none)
    gust_tau: float = 2.0              # s, correlation time of the gusts (Ornstein-Uhlenbeck)
    rtf: float = 1.0                   # real-time factor of the node's clock (sim s per wall s)
    timeout_s: float | None = None     # s of sim time; None = 2 x mission total time + 10 s
    gate_miss_radius: float = 4.0      # m, a plane crossing this far outside the opening is no attempt
    bounds_margin: float = 0.5         # m, the vehicle may leave the world box by this much
    nthreads: int = 1                  # open3d ray-casting threads (1 = the one-core budget; 0 = all)

    def __post_init__(self):
        for name in ("physics_hz", "state_hz", "depth_hz", "fpv_hz", "depth_hfov_deg", "fpv_hfov_deg",
                     "depth_range", "fpv_range", "rtf", "gate_miss_radius"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"SimConfig.{name} must be a positive finite number, got {value!r}")
        if self.physics_hz < 200:
            raise ValueError(f"SimConfig.physics_hz must be >= 200 Hz, got {self.physics_hz}")
        for name in ("depth_width", "depth_height", "fpv_width", "fpv_height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"SimConfig.{name} must be a positive integer, got {value!r}")
        if not (0 < self.depth_hfov_deg < 180 and 0 < self.fpv_hfov_deg < 180):
            raise ValueError("SimConfig: fields of view must lie in (0, 180) degrees")
        if not (isinstance(self.depth_noise_std, (int, float)) and 0 <= self.depth_noise_std < math.inf):
            raise ValueError(f"SimConfig.depth_noise_std must be >= 0, got {self.depth_noise_std!r}")
        if self.fpv_format not in ("jpeg", "png"):
            raise ValueError(f"SimConfig.fpv_format must be 'jpeg' or 'png', got {self.fpv_format!r}")
        if not (isinstance(self.fpv_jpeg_quality, int) and 1 <= self.fpv_jpeg_quality <= 95):
            raise ValueError(f"SimConfig.fpv_jpeg_quality must be an integer in 1..95, got {self.fpv_jpeg_quality!r}")
        if not (isinstance(self.fpv_uptilt_deg, (int, float)) and not isinstance(self.fpv_uptilt_deg, bool)
                and -90 < self.fpv_uptilt_deg < 90):
            raise ValueError(f"SimConfig.fpv_uptilt_deg must be a number in (-90, 90) degrees, got {self.fpv_uptilt_deg!r}")
        if not (isinstance(self.yaw_lookahead_s, (int, float)) and not isinstance(self.yaw_lookahead_s, bool)
                and 0 <= self.yaw_lookahead_s < 10):
            raise ValueError(f"SimConfig.yaw_lookahead_s must be a number in [0, 10) s, got {self.yaw_lookahead_s!r}")
        if len(self.camera_offset) != 3 or not all(math.isfinite(float(x)) for x in self.camera_offset):
            raise ValueError(f"SimConfig.camera_offset must be 3 finite numbers, got {self.camera_offset!r}")
        if len(self.wind) != 3 or not all(math.isfinite(float(x)) for x in self.wind):
            raise ValueError(f"SimConfig.wind must be 3 finite numbers (m/s), got {self.wind!r}")
        if not (isinstance(self.gust_std, (int, float)) and 0 <= self.gust_std < math.inf) \
                or not (isinstance(self.gust_tau, (int, float)) and 0 < self.gust_tau < math.inf):
            raise ValueError(f"SimConfig: gust_std must be >= 0 and gust_tau > 0, got {self.gust_std!r}, {self.gust_tau!r}")
        if self.timeout_s is not None and not (math.isfinite(self.timeout_s) and self.timeout_s > 0):
            raise ValueError(f"SimConfig.timeout_s must be a positive number or None, got {self.timeout_s!r}")
        if self.bounds_margin < 0 or not isinstance(self.nthreads, int) or self.nthreads < 0:
            raise ValueError("SimConfig: bounds_margin must be >= 0 and nthreads a non-negative integer")

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]
