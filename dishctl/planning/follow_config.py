"""Config of `dishctl follow` (`dishctl.planning.follow`), apart from it so that loading a run's
config imports no torch."""

from __future__ import annotations

from typing import Annotated

from pydantic import Field

from dishctl._base import StrictModel
from dishctl.planning.walker import WalkerLimits
from dishctl.registry import DISH, MODELS


class FollowConfig(StrictModel):
    """`dishctl follow`: a user's path, followed as in Table Comp1. The planner, the controller, the
    lead-in and the reconstruction window are `evaluate`'s, so the numbers compare with Comp1's."""

    path: str = Field("s_curve", description="Path file (YAML or CSV), or a bare name resolved against configs/paths/.")
    model: Annotated[str, MODELS.validator()] = Field(DISH, description="Internal model to plan with.")
    map: str | None = Field(None, description="Map the path lies in (its frame; its obstacles are built); a bare name resolves against configs/maps/. None: open ground, the path placed on the walker.")
    speed: float | None = Field(None, gt=0, le=10, description="Speed [m/s] of the reference along the path (over the file's own); None: the file's speed, or the walker's measured pace. Ignored for a path with times.")
    episodes: int = Field(3, gt=0, description="Episodes (seeds seed .. seed + episodes - 1, each its own start phase).")
    episode_s: float | None = Field(None, gt=0, description="Episode length [s]; None: the reference's duration (the whole path).")
    speed_probe_s: float = Field(2.5, gt=0, le=30, description="Seconds the walker walks at the straight task's command to measure its pace (about two gait cycles of 1.23 s).")
    seed: int = Field(0, description="Base seed.")
    walker: WalkerLimits = Field(default_factory=WalkerLimits, description="The walker's turning radii and footprint the path is checked against.")
    plots: bool = Field(True, description="Write the top-down plot follow.png.")
    num_threads: int = Field(1, ge=1, description="torch threads of the stage.")
