"""Receding-horizon hierarchical control (Sec. 4, App. "High-level Planning").

The high level plans a 5 s future with the internal model at `replan_hz` (1 Hz for trajectory
following, 4 Hz for navigation) and hands the first planned command to the low level, which runs
at the plant's control rate (30 Hz for the humanoid) in between. The loop only talks to a *plant*:

    plant.control_dt                 seconds per low-level step
    plant.pose() -> (3,)             planar root pose (X, Y, yaw)
    plant.features() -> (n_x,)       the model's raw features x of the current state
    plant.step(u) -> dict            one low-level step under command (or action) u;
                                     keys 'fell' and 'collision' (bool)

`HumanoidPlant` (in `dishctl.planning.scene`) wraps the physics humanoid and pi(a|s,h);
`dishctl.planning.analytic.UnicyclePlant` is the analytic stand-in used in tests.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import torch

from dishctl.latent.base import InternalModel
from dishctl.planning.config import ControllerConfig, PlannerConfig
from dishctl.planning.planner import ParticlePlanner, Plan, shift_controls
from dishctl.planning.rewards import TaskReward


class Plant(Protocol):
    control_dt: float

    def pose(self) -> np.ndarray: ...

    def features(self) -> np.ndarray: ...

    def step(self, u: np.ndarray) -> dict: ...


@dataclass
class PlanRecord:
    """One replanning: time t [s], the pose it started from, and the planned mean path."""

    t: float
    pose: np.ndarray  # (3,)
    path: np.ndarray  # (K+1, 3)
    samples: np.ndarray  # (S, K+1, 2)
    u: np.ndarray  # (K, n_u)
    expected_return: float
    ess_min: float


@dataclass
class EpisodeResult:
    """What an episode of hierarchical control produced.

    t: (T,) times of the executed poses; poses: (T, 3) executed (X, Y, yaw), row 0 = start.
    commands: (T-1, n_u) the command held at each low-level step; contacts (T-1,) obstacle contact
    after each step, and `collisions` the number of contact events (steps where contact begins).
    features: (M, n_x) the model features sampled every model step dt, with feature_u (M, n_u)
    the command applied at those steps (for reconstruction metrics).
    plans: every replanning. reference: (R, 2) reference path (trajectory following) or None.
    """

    t: np.ndarray
    poses: np.ndarray
    commands: np.ndarray
    features: np.ndarray
    feature_u: np.ndarray
    plans: list[PlanRecord]
    contacts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # (T-1,) obstacle contact per step
    fell: bool = False
    fall_time: float | None = None
    collisions: int = 0
    reached: bool = False
    time_to_goal: float | None = None
    plan_seconds: float = 0.0
    reference: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    def path_length(self) -> float:
        d = np.diff(self.poses[:, :2], axis=0)
        return float(np.linalg.norm(d, axis=1).sum())


class HierarchicalController:
    """Plan with `ParticlePlanner` every 1/replan_hz seconds, hold the command in between."""

    def __init__(
        self,
        model: InternalModel,
        planner_cfg: PlannerConfig | None = None,
        ctrl_cfg: ControllerConfig | None = None,
        generator: torch.Generator | None = None,
    ):
        self.model = model
        self.pcfg = planner_cfg or PlannerConfig()
        self.ccfg = ctrl_cfg or ControllerConfig()
        self.planner = ParticlePlanner(model, self.pcfg, generator)
        # Models whose inference conditions on the applied commands (DISH) get them.
        self._pass_h = "h_hist" in inspect.signature(model.initial_state).parameters

    def run(
        self,
        plant: Plant,
        reward: TaskReward,
        duration: float,
        goal: np.ndarray | None = None,
        goal_radius: float = 0.0,
        reference: np.ndarray | None = None,
        on_step: Callable[[float, Plant], None] | None = None,
        history: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> EpisodeResult:
        """Run one episode of `duration` seconds (or until the goal is reached / a fall /
        a collision, as configured). `reward.at(t)` anchors the reward at each replanning.

        `history` = (x (T0, n_x), u (T0, n_u)): model-step frames the plant went through before
        t = 0 (one model step apart, the last one step before the start) and the command applied
        from each to the next, so the first plans infer the state from a real history instead of
        the start frame alone; they are not part of the result."""
        ep = _Episode(self, plant, reference, history)
        for i in range(int(round(duration / ep.cdt))):
            t = i * ep.cdt
            if t + 1e-9 >= ep.next_plan:
                self._replan(ep, t, reward)
            if self._step(ep, i, goal, goal_radius, on_step):
                break
        return ep.result()

    def _replan(self, ep: "_Episode", t: float, reward: TaskReward) -> None:
        """Plan from the last `history_steps` model steps of features (and the commands applied
        over them), warm-started on the previous plan shifted by the time since it was made."""
        import time as _time

        nominal = None
        if ep.current is not None and self.pcfg.warm_start:
            nominal = shift_controls(ep.current.u, (t - ep.t_plan) / ep.mdt)
        feats, feat_u = ep.hist_x + ep.feats, ep.hist_u + ep.feat_u
        T = min(self.ccfg.history_steps, len(feats))
        x_hist = np.asarray(feats[-T:], dtype=np.float32)  # (T, n_x)
        h_hist = None
        if self._pass_h:
            # feat_u[j] was applied from feats[j] to feats[j+1]; the last row is unused
            hu = feat_u[len(feats) - T :] + [ep.u_apply]
            h_hist = np.asarray(hu, dtype=np.float32).reshape(T, ep.n_u)
        t0 = _time.perf_counter()
        ep.current = self.planner.plan(x_hist, ep.poses[-1], reward.at(t), nominal, ep.hold, h_hist)
        ep.plan_s += _time.perf_counter() - t0
        ep.t_plan = t
        ep.next_plan += ep.replan_period
        if self.ccfg.keep_plans:
            c = ep.current
            ep.plans.append(PlanRecord(t, ep.poses[-1].copy(), c.path, c.samples, c.u, c.expected_return, c.ess_min))

    def _step(self, ep: "_Episode", i: int, goal: np.ndarray | None, goal_radius: float,
              on_step: Callable[[float, Plant], None] | None) -> bool:
        """One control step with the current plan's command; whether the episode ends here."""
        current = ep.current
        assert current is not None
        if self.ccfg.apply_sequence:
            j = min(int((i * ep.cdt - ep.t_plan + 1e-9) / ep.mdt), current.u.shape[0] - 1)
            ep.u_apply = current.u[j]
        else:
            ep.u_apply = current.u[0]
        plant, res, t_next = ep.plant, ep.res, (i + 1) * ep.cdt
        info = plant.step(np.asarray(ep.u_apply, dtype=np.float32))
        ep.commands.append(np.asarray(ep.u_apply, dtype=np.float32).copy())
        ep.poses.append(plant.pose())
        ep.ts.append(t_next)
        if (i + 1) % ep.steps_per_model == 0:
            ep.feats.append(plant.features())
            ep.feat_u.append(np.asarray(ep.u_apply, dtype=np.float32).copy())
        if on_step is not None:
            on_step(t_next, plant)
        ep.contacts.append(bool(info.get("collision")))
        if ep.contacts[-1] and (len(ep.contacts) == 1 or not ep.contacts[-2]):
            res.collisions += 1  # contact events, not steps in contact
        if info.get("fell") and not res.fell:
            res.fell, res.fall_time = True, t_next
            if self.ccfg.stop_on_fall:
                return True
        if info.get("collision") and self.ccfg.stop_on_collision:
            return True
        if goal is not None and np.linalg.norm(ep.poses[-1][:2] - np.asarray(goal)) < goal_radius:
            res.reached, res.time_to_goal = True, t_next
            return True
        return False


class _Episode:
    """What one `HierarchicalController.run` accumulates: poses, commands, features (every model
    step) with the commands applied over them, contacts, plans, and the plan in force."""

    def __init__(self, ctrl: HierarchicalController, plant: Plant, reference: np.ndarray | None,
                 history: tuple[np.ndarray, np.ndarray] | None = None):
        self.plant = plant
        self.cdt, self.mdt = float(plant.control_dt), float(ctrl.model.dt)
        self.steps_per_model = max(1, int(round(self.mdt / self.cdt)))
        self.replan_period = 1.0 / ctrl.ccfg.replan_hz
        self.n_u = n_u = ctrl.model.n_u
        # The plan holds each sampled command as long as we will hold it (unless configured).
        self.hold = ctrl.pcfg.hold_steps or max(1, int(round(self.replan_period / self.mdt)))
        if ctrl.ccfg.apply_sequence:
            self.hold = ctrl.pcfg.hold_steps or 1
        self.poses = [plant.pose()]
        self.ts = [0.0]
        self.commands: list[np.ndarray] = []
        self.contacts: list[bool] = []
        self.feats = [plant.features()]
        self.feat_u: list[np.ndarray] = []
        self.plans: list[PlanRecord] = []
        self.res = EpisodeResult(np.zeros(0), np.zeros((0, 3)), np.zeros((0, n_u)), np.zeros((0, 0)),
                                 np.zeros((0, n_u)), self.plans, reference=reference)
        self.current: Plan | None = None
        self.t_plan = 0.0  # time of the last plan
        self.next_plan = 0.0
        self.u_apply = np.zeros(n_u, dtype=np.float32)
        self.plan_s = 0.0
        # frames before t = 0 (only read by the planner's inference) and the commands between them
        self.hist_x: list[np.ndarray] = []
        self.hist_u: list[np.ndarray] = []
        if history is not None:
            hx, hu = np.asarray(history[0], dtype=np.float32), np.asarray(history[1], dtype=np.float32).reshape(-1, n_u)
            if hx.shape[0] != hu.shape[0]:
                raise ValueError(f"history: {hx.shape[0]} frames but {hu.shape[0]} commands (one per frame: to the next)")
            self.hist_x, self.hist_u = list(hx), list(hu)
            if len(hu):
                self.u_apply = hu[-1].copy()

    def result(self) -> EpisodeResult:
        res, n_u = self.res, self.n_u
        res.t = np.asarray(self.ts)
        res.poses = np.asarray(self.poses)
        res.commands = np.asarray(self.commands, dtype=np.float32).reshape(-1, n_u)
        res.features = np.asarray(self.feats, dtype=np.float32)
        res.feature_u = np.asarray(self.feat_u, dtype=np.float32).reshape(-1, n_u)
        res.contacts = np.asarray(self.contacts, dtype=bool)
        res.plan_seconds = self.plan_s
        return res
