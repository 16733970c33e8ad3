"""Config models of the planning subpackage: the particle-filter planner (Algorithm 1), the
receding-horizon controller, and the `evaluate` / `navigate` stages.

Defaults are the paper's (Sec. 3.3, Sec. 4, App. "High-level Planning"): 1024 particles, a 5 s
plan of K_plan = 50 steps of dt = 0.1 s, replanned at 1 Hz for trajectory following and 4 Hz for
navigation, first command applied.
"""

from __future__ import annotations

from typing import Annotated, Literal, Union

from pydantic import Field

from dishctl._base import EXECUTION, StrictModel
from dishctl.pool import core_count
from dishctl.registry import DISH, MODELS, PARTICLE, PLANNERS, TASKS

ModelName = Annotated[str, MODELS.validator()]


class PlannerConfig(StrictModel):
    """Particle-filter planner in the internal model's state space (Algorithm 1)."""

    n_particles: int = Field(1024, gt=0, description="N_particle: number of particles (paper: 1024).")
    n_infer: int | None = Field(None, gt=0, description="Particles drawn from the model's inference q(z | x_hist), then resampled uniformly up to n_particles (None = n_particles; the DISH inference costs R passes over the window per particle).")
    infer_passes: int | None = Field(None, gt=0, description="Passes of the DISH inference of z_1 (the APIAE filter's R, R-1 adaptations; None = the model's own R). Models without an iterative inference ignore it.")
    horizon: int = Field(50, gt=0, description="K_plan: planning horizon in model steps of dt (50 x 0.1 s = 5 s); 1 = greedy.")
    iterations: int = Field(1, gt=0, description="Passes of the filter, each around the previous weighted-mean plan (>1 = adaptive path integral).")
    resample: bool = Field(True, description="Resample particles when the effective sample size drops (False = cross-entropy-like weighting only).")
    ess_threshold: float = Field(0.5, gt=0, le=1, description="Resample when ESS < ess_threshold * n_particles.")
    hold_steps: int | None = Field(None, gt=0, description="Model steps each sampled exploration noise is held in the plan; None = as long as the controller holds a command (round(1 / (replan_hz dt))), 1 outside a controller. Alg. 1 draws a fresh w every step; then the weighted first noise of one 0.1 s step barely correlates with the return while the controller holds it for 1 s (unicycle arcs at 1 Hz, 1024 particles: 0.03-1.4 m RMS with per-step noise, 0.01-0.04 m held).")
    noise_scale: float = Field(1.0, gt=0, description="Std of the exploration noise w added to the nominal control (the N(h, I) prior of Eq. proposal); for action-searching models (control 'a') in units of the model's action std a_std.")
    temperature: float = Field(1.0, gt=0, description="lambda: particle weights are multiplied by exp(r_k / lambda) (paper: 1).")
    model_noise: bool = Field(False, description="Also feed the model's own standard-normal process noise dw to step (the exploration noise already enters through h).")
    warm_start: bool = Field(True, description="Centre the next plan's exploration on the previous plan shifted by the elapsed time (otherwise on zero).")
    u_bound: float | None = Field(None, gt=0, description="Clamp a searched command h to [-u_bound, u_bound] (None = no clamp); action-searching models are not clamped.")
    select: Literal["mean", "mode"] = Field(
        "mean", description="How the plan u* is read from the final particles. 'mean': their weighted mean (Alg. 1). 'mode': the "
        "weighted mean over the particles whose planned root path stays within mode_radius (RMS over the horizon) of the "
        "highest-return particle's, so particles that pass an obstacle on opposite sides are not averaged into a path "
        "through it.")
    mode_radius: float = Field(0.5, gt=0, description="Under select 'mode': RMS distance [m] of a particle's planned root path from the best particle's within which it joins the mean.")
    n_paths_kept: int = Field(16, ge=0, description="How many sampled particle paths to keep per plan for plots.")
    device: str = Field("cpu", description="Torch device of the planning computation.")

    def greedy(self) -> "PlannerConfig":
        """The no-planning baseline: a horizon of one step and a near-zero temperature, so the
        command is the particle with the best one-step reward (argmax of r_1), no warm start."""
        return self.model_copy(update=dict(horizon=1, iterations=1, temperature=1e-3, warm_start=False, resample=False))


class ControllerConfig(StrictModel):
    """Receding-horizon hierarchical control: plan at a low rate, run pi(a|s,h) at 30 Hz in between."""

    replan_hz: float = Field(1.0, gt=0, description="Replanning rate in Hz (paper: 1 for trajectory following, 4 for navigation).")
    history_steps: int = Field(10, gt=0, description="Model steps of past features handed to the model's inference of the current state (K = 10).")
    apply_sequence: bool = Field(False, description="Between replans apply the plan's successive controls at each model step instead of holding the first (used for action-searching models sas'/zaz').")
    stop_on_fall: bool = Field(True, description="End the episode when the humanoid falls.")
    stop_on_collision: bool = Field(False, description="End the episode at the first obstacle contact.")
    keep_plans: bool = Field(True, description="Record every plan's mean path (and a few particle paths) in the episode result.")


class EvaluateConfig(StrictModel):
    """`dishctl evaluate`: trajectory following (Table Comp1 / Comp2) on the physics humanoid."""

    models: list[ModelName] = Field(
        default_factory=MODELS.names,
        description="Internal models to evaluate; those without an artifact for the iteration are skipped and reported.",
    )
    iterations: list[int] | None = Field(
        None, description="DISH iterations whose (policy, internal models) are rows of the tables, each model driving its own iteration's policy "
        "(DISH = 1, DISH+ = 2); None = every iteration 1..l that has the artifacts.",
    )
    tasks: list[Annotated[str, TASKS.validator()]] = Field(
        default_factory=TASKS.names, description="Trajectory-following tasks (reference clips)."
    )
    episodes: int = Field(3, gt=0, description="Episodes per (model, task); the tables report mean and spread.")
    episode_s: float = Field(10.0, gt=0, description="Episode length in seconds.")
    lead_in_s: float = Field(
        1.0, ge=0, description="Seconds the humanoid walks under the task's own command (the l = 1 high level, "
        "h = w^T t) before the episode starts, so the first plan infers the state from a full history (1 s = the "
        "controller's history_steps) rather than the reset frame alone; the reference is then placed on the walker's "
        "root and heading at the start. Its frames are not scored. Every model gets the same lead-in. "
        "0 = plan from the reset frame (before 2026-12-17).")
    seed: int = Field(0, description="Base seed; episode e of task t uses seed + 1000 * t + e.")
    recon_window: int = Field(10, gt=0, description="Model steps of open-loop reconstruction per window for the reconstruction RMS.")
    planner: PlannerConfig = Field(
        default_factory=lambda: PlannerConfig(u_bound=1.5),
        description="Planner settings (h bounded to the +-1.5 range the rollouts were collected with).",
    )
    controller: ControllerConfig = Field(default_factory=lambda: ControllerConfig(replan_hz=1.0), description="Controller settings (1 Hz replanning).")
    plots: bool = Field(True, description="Write plots of reference, planned and executed paths.")
    num_threads: int = Field(1, ge=1, description="torch threads of the stage (the planner's kernels are small: on a shared CPU a second thread mostly contends).")
    workers: int = Field(
        default_factory=core_count, ge=1, json_schema_extra=EXECUTION,
        description="Worker processes running the episodes (`dishctl.pool`), each building its own env, policies and models "
        "once, at num_threads torch threads (1: one core each); results in episode order, the same as with 1 (which runs in the stage's own process). "
        "Default: the cores this process may use (`dishctl.pool.core_count`).")


class EuclideanGoal(StrictModel):
    """The paper's goal term -|p_goal - p_k|^2."""

    kind: Literal["euclidean"] = "euclidean"


class GeodesicGoal(StrictModel):
    """Not the paper's: -d_geo(p_k)^2, the length of the shortest route round the obstacles that keeps
    body_radius + clearance_margin + route_margin from them (a cost-to-go that knows the map, so a pocket
    with the goal beyond it is no local optimum; `dishctl.planning.rewards.GeodesicGoalReward`). With it
    even the greedy planner has a route out of the bug trap."""

    kind: Literal["geodesic"] = "geodesic"
    route_margin: float = Field(0.3, ge=0.0, le=5.0, description="Extra clearance [m] a route keeps beyond the crash "
                                "radius, so a gap narrower than 2 x (body_radius + clearance_margin + route_margin) is "
                                "no route (0.3: the shipped navigations' value).")


#: The registered goal distances of the navigation reward, by the name a profile (or `--goal`) selects.
GOAL_DISTANCES: dict[str, type[StrictModel]] = {"euclidean": EuclideanGoal, "geodesic": GeodesicGoal}
GoalDistance = Annotated[Union[EuclideanGoal, GeodesicGoal], Field(discriminator="kind")]


class NavigateConfig(StrictModel):
    """`dishctl navigate`: reach a goal through a map's obstacles with the navigation reward."""

    map: str = Field("bugtrap", description="Map YAML path, or a bare name resolved against configs/maps/.")
    model: ModelName = Field(DISH, description="Internal model to plan with.")
    planner_kind: Annotated[str, PLANNERS.validator()] = Field(PARTICLE, description="'particle' = Algorithm 1 with the full horizon; 'greedy' = horizon of one step (no-planning baseline).")
    episodes: int = Field(1, gt=0, description="Episodes (seeds seed .. seed+episodes-1).")
    seed: int = Field(0, description="Base seed.")
    crash_penalty: float = Field(1e5, ge=0, le=1e30, description="Reward penalty for a planned position inside an inflated obstacle (paper: 1e5).")
    reach_bonus: float = Field(1e4, ge=0, le=1e30, description="Reward bonus for a planned position inside the goal radius (paper: 1e4).")
    bounds_are_walls: bool = Field(True, description="Treat leaving the map bounds as a crash in the planning reward.")
    crash_depth_weight: float = Field(0.0, ge=0.0, description="A planned position inside an inflated obstacle pays crash_penalty * (1 + crash_depth_weight * depth / r), r the inflation radius (body_radius + clearance_margin) (0 = the paper's flat penalty). With the flat penalty, once the humanoid is inside the inflation every particle crashes alike and the plan is noise.")
    clearance_margin: float = Field(0.0, ge=0.0, description="Extra distance [m] beyond the map's body_radius at which a planned root position counts as a crash (room for the internal model's prediction error); the contact metrics still use the physical obstacles.")
    goal_distance: GoalDistance = Field(
        default_factory=lambda: EuclideanGoal(), description="The reward's distance to the goal, a registered kind "
        "selected by name (`GOAL_DISTANCES`): 'euclidean' (the paper's) or 'geodesic' (a map-aware cost-to-go, not the "
        "paper's).")
    lead_in_s: float = Field(
        0.0, ge=0.0, le=5.0, description="Running start [s]: the humanoid is reset this long behind the map's start (by the straight clip's "
        "own displacement over that time, along the start heading) and walks it under pi(a|s,h) at the straight task's command, so the "
        "episode begins near the start pose in mid-gait and the first plans infer the state from a real history (as `evaluate.lead_in_s`); "
        "the lead-in is not scored. Where the map leaves less room behind the start (the bug trap's closed end), the running start is "
        "shortened to the free length (the whole walk keeps body_radius from every obstacle and the arena's edge) and its time with it. "
        "0 = start from the reset frame at the start pose.")
    planner: PlannerConfig = Field(
        default_factory=lambda: PlannerConfig(temperature=100.0, u_bound=1.5),
        description="Planner settings (h bounded to the +-1.5 range the rollouts were collected with). Temperature 100: with exp(r_k) (lambda = 1) the -|p_goal - p|^2 term "
        "(tens of m^2) collapses the weights within a few steps and resampling turns greedy "
        "(the analytic unicycle on the bug trap: 1/3 escapes at lambda = 1, 10/10 at 10, 30 and 100). On the humanoid the collapsed weights "
        "make each plan's first command one particle's exploration noise: h swings between the +-1.5 bounds from one 4 Hz plan to the next, "
        "the walker strays into the inflated obstacles and falls (iteration-2 policy and model, docs/results.md 4(g), 10 seeds: "
        "bug trap 0-3/10 at lambda = 1, 9/10 at 30, 10/10 at 100, 19/20 more seeds at 100; clutter 0/10, 5/10, 4/10, 6/20).",
    )
    controller: ControllerConfig = Field(
        default_factory=lambda: ControllerConfig(replan_hz=4.0, stop_on_collision=False),
        description="Controller settings (4 Hz replanning).",
    )
    video: bool = Field(False, description="Render an mp4 with pybullet's headless camera.")
    num_threads: int = Field(1, ge=1, description="torch threads of the stage (the planner's kernels are small: on a shared CPU a second thread mostly contends).")
    video_fps: int = Field(30, gt=0, description="Video frame rate.")
    workers: int = Field(
        default_factory=core_count, ge=1, json_schema_extra=EXECUTION,
        description="Worker processes running the episodes (`dishctl.pool`), each building its own env, policy and model "
        "once, at num_threads torch threads (1: one core each); results in episode order, the same as with 1 (which runs in the stage's own process). "
        "With `video` the episodes run in the stage's process (the frames stay where they are drawn). Default: the cores this "
        "process may use (`dishctl.pool.core_count`).")


class CommandPlannerConfig(StrictModel):
    """The planner that commands h inside PPO sampling at iteration l >= 2 (App. "Training
    Low-level Policy"): it follows each task's reference root path for K_plan dt = 5 s with
    r_k = -|p_ref_k - p_k|^2 on the internal model of iteration l-1, replanned at `replan_hz`."""

    model: Annotated[str, MODELS.validator(control="h")] = Field(DISH, description="Which iteration-(l-1) internal model plans h (a command-searching one).")
    planner: PlannerConfig = Field(
        default_factory=lambda: PlannerConfig(n_particles=128, n_infer=32, u_bound=1.5, n_paths_kept=0),
        description="Planner settings inside sampling. 128 particles (not the paper's 1024): on the same 41 planning problems from "
        "iteration-2 sampling (reference policy and DISH model of artifacts/reference/iter-1, 3 seeds each) the plan-ref RMS was "
        "3.508 / 3.513 / 3.524 m at 1024 / 256 / 128 particles (s.e. 0.09 m) for 36 / 23 / 21 CPU-ms a plan "
        "(docs/results.md 4(i)); n_infer 32 (the training L) resampled to n_particles; h bounded to the +-1.5 the "
        "rollouts were collected with.",
    )
    replan_hz: float = Field(1.0, gt=0, description="Replanning rate in Hz inside sampling (paper: 1 for trajectory following); the first planned command is held in between.")
    history_steps: int = Field(10, gt=0, description="Model steps of past features handed to the model's inference of the current state (K = 10).")
    reference: Literal["walker", "synced", "env", "mixed"] = Field(
        "walker", description="Where the followed reference path starts at each replanning. 'walker': the task clip's path "
        "from the present clip time, placed on the character's present planar pose (position and heading), so the plan asks "
        "for the clip's curvature from where the character is. 'synced': on the character's position with the heading the "
        "env gives the clip (DeepMimic's cycle-start sync, position only, done at the replanning). 'env': the env's own "
        "placement, re-placed on the character only at cycle starts (before 2026-12-17). On the iteration-1 reference "
        "policy and model (2 x 20 s per task, git show 04cf27b:benchmarks/commander_reference.py), left / straight / right: plan-ref "
        "0.17 / 0.46 / 0.10 m, h at the +-1.5 clamp 5 / 2 / 2% of the time with 'walker' (but the heading drifts from the "
        "clip's where the model's and the policy's turn rates differ: +52 / -9 / -38 deg/s against +45 / -2 / -43); "
        "0.27 / 0.58 / 0.54 m, 32 / 18 / 30% with 'synced'; 0.54 / 1.06 / 0.52 m, 35 / 38 / 40% and 2 of 2 straight "
        "episodes failing with 'env', whose h sits at the clamp for seconds and then jumps back past 0. 'mixed': each episode draws 'env' with probability `mixed_env_share`, else 'walker' (the walker's left "
        "turn and heading-free following, with the env's clamped, abruptly switching commands in part of the data).")
    mixed_env_share: float = Field(0.5, ge=0.0, le=1.0, description="Under reference 'mixed': the share of episodes (drawn at each episode's start from the planner's generator) that follow the env's placement; the rest follow 'walker'.")
