"""What the planner may ask of the walker: its pace, its turning radii and its footprint.

One config model both the path checks (`dishctl.planning.paths`) and the map generator
(`dishctl.planning.mapgen`) read, so "tighter than the walker can turn" and "narrower than its body"
mean the same thing in both. Defaults are the reference walker's measurements (iteration 1,
artifacts/reference/README.md): yaw rates +54 / -2 / -41 deg/s at h = -1 / 0 / +1 at 0.80 m/s, so
turning radii v / omega of 0.85 m (left, h = -1) and 1.12 m (right, h = +1); its body reaches
0.45 m from the root (configs/maps/bugtrap.yaml, `python -m tools.body_footprint`).
"""

from __future__ import annotations

import math

from pydantic import Field

from dishctl._base import StrictModel


class WalkerLimits(StrictModel):
    """The walker's envelope at |h| = 1 (the commands of its training clips)."""

    speed: float = Field(0.80, gt=0, description="Walking speed [m/s] (h only steers: the pace is the walker's own).")
    yaw_rate_left_deg: float = Field(54.0, gt=0, description="Yaw rate [deg/s] of the left turn at h = -1 (CCW).")
    yaw_rate_right_deg: float = Field(41.0, gt=0, description="Yaw rate [deg/s] of the right turn at h = +1 (CW), as a magnitude.")
    hard_turn_factor: float = Field(
        0.7, gt=0, le=1, description="A turn tighter than this times the |h| = 1 radius cannot be followed (an error); between it "
        "and the |h| = 1 radius it needs |h| > 1, beyond the clips, and is only hard (a warning). 0.7: the left turn at "
        "h = -1.5 (the planner's bound) measured 0.60 m against 0.85 m at h = -1 (configs/maps/bugtrap.yaml).")
    body_radius: float = Field(0.45, gt=0, description="How far the body reaches from the root [m]: obstacles are inflated by it.")

    @property
    def radius_left(self) -> float:
        """Turning radius [m] of the left turn at h = -1: v / omega."""
        return self.speed / math.radians(self.yaw_rate_left_deg)

    @property
    def radius_right(self) -> float:
        """Turning radius [m] of the right turn at h = +1."""
        return self.speed / math.radians(self.yaw_rate_right_deg)

    def radius(self, left: bool, hard: bool = False) -> float:
        """The |h| = 1 turning radius of one side, or (hard) the tightest turn it can make at all."""
        r = self.radius_left if left else self.radius_right
        return r * self.hard_turn_factor if hard else r
