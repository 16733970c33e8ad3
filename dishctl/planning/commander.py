"""The planner as the command source of PPO sampling at DISH iteration l >= 2 (Algorithm 2,
App. "Training Low-level Policy").

At iteration l >= 2 the command h of pi(a|s,h) during training is no longer w^T onehot(t): for
each environment's episode of task t, a receding-horizon particle-filter planner on the internal
model of iteration l-1 computes h to follow the horizontal root path of task t's reference motion
for the next K_plan dt seconds (5 s = 50 x 0.1 s), with r_k = -|p_ref_k - p_k|^2, and the first
planned command is held until the next replanning (1 Hz by default). The reward PPO optimises
stays the imitation reward; only h changes.

`CommandPlannerSpec` is picklable data (the model file's bytes, the configs) that crosses into a
sampling worker (a process or a Ray actor, possibly on another machine); there
`TaskPathCommander(spec, n_envs)` owns one `ParticlePlanner` shared by the worker's envs and, per
env, the history of model features and commands the model's inference reads:

    h = commander.start(e, env, info)            at every reset (plans from the first frame)
    h = commander.after_step(e, env, info, h)    after every env step: a new h, or None (hold)
    h = commander.task_switched(e, env, info)    after env.switch_task: replans for the new task

The reference the planner follows at a replanning is the task clip's root path from the present
clip time on, placed on the character's present planar pose (`reference: walker`, the default):
the plan then asks for the clip's curvature from where the character is, and h stays near the
l = 1 command w^T t. `reference: env` follows the env's own placement (the imitation reward's
target, re-placed on the character's position at each cycle start, its heading never): up to a
cycle old, it starts off the character, and the plans saturate h and overshoot (left task:
plan-ref 0.54 m against 0.17 m, h at the clamp 35% of the time against 5%; on the straight task
both episodes failed; the removed benchmarks/commander_reference.py, 04cf27b). `synced` re-places it on the character's
position at the replanning but keeps the env's heading (in between: 0.27 m, 32%).

Cost (docs/results.md 4(i)): a replanning is the reference path (cached by time, so only
the newest second is computed), the model's inference of z_1 from the last `history_steps` frames
and the particle filter; at 1 Hz and 30 Hz control that is one plan per 30 env steps.
"""

from __future__ import annotations

import inspect
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from dishctl.planning.config import CommandPlannerConfig
from dishctl.planning.planner import ParticlePlanner, Plan, shift_controls
from dishctl.planning.rewards import TrackingReward


@dataclass
class CommandPlannerSpec:
    """What a sampling worker needs to build its planner: the internal model's file content
    (tensor-only, `dishctl.latent.io`), the config, and where the model came from (for logs)."""

    model_bytes: bytes
    config: dict[str, Any]
    source: str = ""

    @classmethod
    def from_file(cls, path, config: CommandPlannerConfig, source: str = "") -> "CommandPlannerSpec":
        from pathlib import Path

        return cls(Path(path).read_bytes(), config.model_dump(mode="json"), source or str(path))

    def load_model(self):
        """The internal model (eval mode, CPU): loaded from the bytes without running code."""
        import tempfile

        from dishctl.latent.io import load_model

        with tempfile.NamedTemporaryFile(suffix=".pt") as f:
            f.write(self.model_bytes)
            f.flush()
            return load_model(f.name).eval()


@dataclass
class _EnvState:
    k: int = 0  # control steps since the episode began
    feats: list = field(default_factory=list)  # model features, one per model step dt, oldest first
    feat_h: list = field(default_factory=list)  # feat_h[j]: command applied from feats[j] to feats[j+1]
    plan: Plan | None = None
    k_plan: int = 0  # control step of the last plan
    mode: str = "walker"  # where this episode's reference path starts (config.reference; drawn under 'mixed')


class TaskPathCommander:
    """Receding-horizon planning of h for each of a worker's `n_envs` environments (see module)."""

    def __init__(self, spec: CommandPlannerSpec, n_envs: int, control_dt: float, seed: int = 0):
        # torch threads are the worker's (one: the sampler pins OMP/MKL threads of its workers)
        self.cfg = CommandPlannerConfig.model_validate(spec.config)
        self.model = spec.load_model()
        if self.model.control != "h":
            raise ValueError(f"command planner: a {self.model.kind!r} model searches actions, not the command h")
        self.source = spec.source
        self.generator = torch.Generator().manual_seed(int(seed))
        self.planner = ParticlePlanner(self.model, self.cfg.planner, self.generator)
        self.control_dt = float(control_dt)
        mdt = float(self.model.dt)
        self.steps_per_model = max(1, int(round(mdt / self.control_dt)))
        self.steps_per_plan = max(1, int(round(1.0 / (self.cfg.replan_hz * self.control_dt))))
        self.hold = self.cfg.planner.hold_steps or max(1, int(round(1.0 / (self.cfg.replan_hz * mdt))))
        self.horizon_s = self.cfg.planner.horizon * mdt
        self._pass_h = "h_hist" in inspect.signature(self.model.initial_state).parameters
        self.state = [_EnvState() for _ in range(n_envs)]
        from dishctl.planning.scene import ReferencePathCache

        self.ref_paths = [ReferencePathCache() for _ in range(n_envs)]  # = scene.reference_path, cached
        self.plan_s = 0.0  # seconds spent planning (reference path, inference, filter) since reset_timer
        self.n_plans = 0
        # plan-ref error: sum over plans and steps k = 1..K of |p_plan_k - p_ref_k|^2, and the count
        self.plan_ref_sq, self.plan_ref_n = 0.0, 0
        self.totals = {"plans": 0, "plan_s": 0.0, "plan_cpu_s": 0.0, "reference_s": 0.0}  # never reset (profiles)

    def reseed(self, seed: int) -> None:
        """New planner randomness; the envs' episodes restart (start() is called for each)."""
        self.generator.manual_seed(int(seed))

    def reset_timer(self) -> None:
        self.plan_s, self.n_plans = 0.0, 0

    def plan_ref_rms(self) -> float:
        """RMS [m] of the planned mean path against the reference it was asked to follow, over
        every plan so far (the quality the particle count must keep)."""
        return float(np.sqrt(self.plan_ref_sq / self.plan_ref_n)) if self.plan_ref_n else float("nan")

    # ---------------------------------------------------------------- per-env events
    def start(self, e: int, env, info: dict) -> np.ndarray:
        """A new episode of env e: forget its history, plan from the first frame."""
        st = self.state[e] = _EnvState(mode=self._draw_mode())
        st.feats.append(np.asarray(info["features"], dtype=np.float32))
        return self._replan(e, env, info, warm=False)

    def task_switched(self, e: int, env, info: dict, h_now: np.ndarray) -> np.ndarray:
        """Env e switched task inside its episode: keep the history, plan for the new reference."""
        return self._replan(e, env, info, warm=False, h_now=h_now)

    def after_step(self, e: int, env, info: dict, h_applied: np.ndarray) -> np.ndarray | None:
        """Record the step; at a model step keep the features, at a replanning return the new h."""
        st = self.state[e]
        st.k += 1
        if st.k % self.steps_per_model == 0:
            st.feats.append(np.asarray(info["features"], dtype=np.float32))
            st.feat_h.append(np.asarray(h_applied, dtype=np.float32).reshape(-1).copy())
            n = self.cfg.history_steps
            if len(st.feats) > n:  # only the last history_steps frames are ever read
                del st.feats[:-n], st.feat_h[: len(st.feat_h) - (n - 1)]
        if st.k - st.k_plan >= self.steps_per_plan:
            return self._replan(e, env, info, warm=True, h_now=h_applied)
        return None

    def _draw_mode(self) -> str:
        """The episode's reference placement: config.reference, or under 'mixed' a draw of 'env'
        (probability mixed_env_share) or 'walker' from the planner's generator."""
        if self.cfg.reference != "mixed":
            return self.cfg.reference
        u = float(torch.rand((), generator=self.generator))
        return "env" if u < self.cfg.mixed_env_share else "walker"

    @staticmethod
    def _env_heading(env) -> float:
        """The heading of the clip's root now, as the env placed it (the imitation target's)."""
        return float(env.reference.planar_pose(env.clip_time, getattr(env, "_placement", None))[2])

    # ---------------------------------------------------------------- planning
    def _replan(self, e: int, env, info: dict, warm: bool, h_now: np.ndarray | None = None) -> np.ndarray:
        t0, c0 = time.perf_counter(), time.process_time()
        st = self.state[e]
        n_u = self.model.n_u
        mdt = float(self.model.dt)
        nominal = None
        if warm and st.plan is not None and self.cfg.planner.warm_start:
            nominal = shift_controls(st.plan.u, (st.k - st.k_plan) * self.control_dt / mdt)
        T = min(self.cfg.history_steps, len(st.feats))
        x_hist = np.stack(st.feats[-T:])  # (T, n_x)
        h_hist = None
        if self._pass_h:
            cur = np.zeros(n_u, np.float32) if h_now is None else np.asarray(h_now, np.float32).reshape(-1)
            h_hist = np.asarray(st.feat_h[len(st.feat_h) - (T - 1):] + [cur] if T > 1 else [cur],
                                dtype=np.float32).reshape(T, n_u)
        pose = np.asarray(info["planar_pose"], dtype=np.float64)
        # (K+2, 2) from now: on the character's pose, or as the env placed it (config.reference)
        mode = st.mode
        on_pose = None
        if mode == "walker":
            on_pose = pose
        elif mode == "synced":  # DeepMimic's cycle-start sync (position, not heading), done now
            on_pose = np.array([pose[0], pose[1], self._env_heading(env)])
        ref = self.ref_paths[e](env, self.horizon_s + mdt, mdt, on_pose=on_pose)
        t_ref = time.perf_counter() - t0
        reward = TrackingReward(ref, mdt, mdt)
        st.plan = self.planner.plan(x_hist, pose, reward, nominal, self.hold, h_hist)
        st.k_plan = st.k
        K = st.plan.path.shape[0] - 1
        d = st.plan.path[1:, :2] - ref[1 : K + 1]
        self.plan_ref_sq += float(np.sum(d * d))
        self.plan_ref_n += K
        dt_plan = time.perf_counter() - t0
        self.plan_s += dt_plan
        self.n_plans += 1
        self.totals["plans"] += 1
        self.totals["plan_s"] += dt_plan
        self.totals["plan_cpu_s"] += time.process_time() - c0
        self.totals["reference_s"] += t_ref
        return np.asarray(st.plan.u[0], dtype=np.float64).reshape(n_u)
