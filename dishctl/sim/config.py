"""Configuration of the humanoid imitation environment (defaults: the paper / pybullet's port)."""

from __future__ import annotations

from typing import Literal, Optional

from pydantic import Field, model_validator

from dishctl._base import StrictModel
from dishctl.sim import layout

DEFAULT_CLIPS = ["walker/turn_left1.txt", "walker/0walk_forward.txt", "walker/turn_right1.txt"]


class EnvConfig(StrictModel):
    """The DeepMimic humanoid imitating one clip per task, under stable-PD control at control_hz."""

    clips: list[str] = Field(
        default_factory=lambda: list(DEFAULT_CLIPS),
        min_length=1,
        description="Reference clip per task t (0: left, 1: straight, 2: right); path, or name under pybullet_data/data/motions.",
    )
    task_h: list[list[float]] = Field(
        default_factory=lambda: [[-1.0], [0.0], [1.0]],
        description="Command h used when reset() gets a task but no h: h = w^T onehot(t), w = [-1, 0, 1] (iteration 1).",
    )
    n_h: int = Field(1, ge=1, description="Dimension of the command h.")
    physics_hz: int = Field(240, gt=0, description="Physics rate [Hz] (240 as pybullet's DeepMimic port; the paper used 1200).")
    control_hz: int = Field(30, gt=0, description="Control (policy) rate [Hz]; physics_hz must be a multiple.")
    pd_hz: int | None = Field(
        None,
        gt=0,
        description="Stable-PD update rate [Hz]; None = physics_hz (pybullet's port: every physics step). A lower rate holds each torque over physics_hz/pd_hz steps (faster, less faithful).",
    )
    episode_seconds: float = Field(20.0, gt=0, le=3600, description="Episode length before truncation [s] (DeepMimic: 20; at most an hour).")
    features: str = Field("vel90", description="Feature set x = f(s) reported in info['features'] (dishctl.sim.features).")
    root_motion_steps: int = Field(
        3,
        ge=1,
        le=300,
        description="Control steps the step-mean root motion of the '*_step' feature sets spans (one model step: "
        "model_dt * control_hz, 3 at 0.1 s and 30 Hz); unused by the other feature sets.",
    )
    random_phase_init: bool = Field(True, description="Reference state initialisation at a uniformly random clip phase.")
    early_termination: bool = Field(True, description="End the episode when a body other than the feet touches the ground.")
    reward: Literal["dish", "dish_dmvel", "deepmimic"] = Field(
        "dish",
        description="'dish': the paper's 0.3/0.2/0.15/0.15/0.2 root/pose/vel/ee/com reward; 'dish_dmvel': the same with "
        "DeepMimic's velocity scales (root velocity 0.05 |dv|^2, COM exp(-10 |dv_com|^2): pace is charged); "
        "'deepmimic': pybullet's port formula (for side-by-side comparisons).",
    )
    ee_frame: Literal["root_heading", "world"] = Field(
        "root_heading",
        description="End-effector error frame for the 'dish' reward: relative to the root in the heading frame (DeepMimic) or world.",
    )
    loop_heading: bool = Field(True, description="Carry the heading change over clip cycles (turning clips keep turning); False: position only, as DeepMimic.")
    sync_root_pos: bool = Field(
        True,
        description="Re-place the reference horizontally on the character at the start of every clip cycle (DeepMimic --sync_char_root_pos, SyncKinCharNewCycle).",
    )
    sync_every_cycles: int = Field(
        1,
        ge=1,
        le=100,
        description="Sync the reference every this many clip cycles (1 = DeepMimic's every cycle). Not the paper's "
        "when > 1: the along-path lag a slow walker builds up within one 1.23 s cycle costs it ~0.3% of the paper's "
        "reward, so the sync forgives pace; over N cycles the lag grows N-fold and the root term pays for it.",
    )
    sync_axes: Literal["horizontal", "lateral"] = Field(
        "horizontal",
        description="What the per-cycle sync re-places: 'horizontal' = the reference's root onto the character's in "
        "both horizontal axes (DeepMimic); 'lateral' = only across the reference's heading, so the along-track lag "
        "of a slow walker is carried over cycles and the root term charges it (not DeepMimic's).",
    )
    sync_root_rot: bool = Field(
        False,
        description="Also turn the reference to the character's heading at every cycle start (DeepMimic --sync_char_root_rot); forgives under-turning, off in the paper profile.",
    )
    root_rot_fail_deg: Optional[float] = Field(
        None,
        gt=0,
        le=180,
        description="End the episode as a fall when the root rotation differs from the reference's by more than this [deg] (DeepMimic --enable_root_rot_fail: 90); None: off.",
    )
    reference_grid_per_frame: int = Field(40, ge=2, description="FK samples per key-frame segment of the precomputed reference.")
    self_collision: bool = Field(True, description="Self-collision between non-adjacent links (as pybullet's port).")
    solver_iterations: int = Field(10, gt=0, description="Bullet solver iterations (pybullet's port: 10).")
    friction: float = Field(0.9, ge=0, description="Lateral friction of the ground and every link.")
    fall_contact_bodies: list[int] = Field(
        default_factory=lambda: list(layout.FALL_CONTACT_BODIES),
        description="Links whose ground contact is a fall (DeepMimic: all but the ankles 5 and 11).",
    )
    terminate_on_collision: bool = Field(False, description="Also end the episode on contact with an obstacle body.")
    render_width: int = Field(480, gt=0, description="Width of rgb_array frames [px].")
    render_height: int = Field(360, gt=0, description="Height of rgb_array frames [px].")

    @model_validator(mode="after")
    def _check(self) -> "EnvConfig":
        from dishctl.sim.features import FEATURE_SETS

        if self.physics_hz % self.control_hz:
            raise ValueError(f"physics_hz ({self.physics_hz}) must be a multiple of control_hz ({self.control_hz})")
        pd = self.pd_hz or self.physics_hz
        if self.physics_hz % pd or pd % self.control_hz:
            raise ValueError(f"pd_hz ({pd}) must divide physics_hz ({self.physics_hz}) and be a multiple of control_hz ({self.control_hz})")
        if self.features not in FEATURE_SETS:
            raise ValueError(f"features: unknown feature set {self.features!r}; known: {sorted(FEATURE_SETS)}")
        if len(self.task_h) != len(self.clips):
            raise ValueError(f"task_h has {len(self.task_h)} rows but there are {len(self.clips)} clips (one per task)")
        if any(len(h) != self.n_h for h in self.task_h):
            raise ValueError(f"every task_h row must have n_h = {self.n_h} entries")
        if any(not 0 <= b < layout.N_LINKS for b in self.fall_contact_bodies):
            raise ValueError(f"fall_contact_bodies must be link indices in 0..{layout.N_LINKS - 1}")
        return self

    @property
    def substeps(self) -> int:
        """Physics steps per control step."""
        return self.physics_hz // self.control_hz

    @property
    def pd_steps(self) -> int:
        """Stable-PD updates per control step."""
        return (self.pd_hz or self.physics_hz) // self.control_hz

    @property
    def n_tasks(self) -> int:
        return len(self.clips)
