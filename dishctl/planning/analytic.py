"""An analytic internal model of known dynamics: a unicycle whose turn rate is set by the command h.

It implements the same `InternalModel` interface as the learned models, so the planner, rewards
and controller can be proven on it independently of learning (tests, planner benchmarks).

Like the DISH latent state, the model state knows nothing of where the body stands: it is the
root motion itself, state = (v_fwd [m/s], v_left [m/s], yaw_rate [rad/s]); the planner integrates
the pose. One step of dt:

    yaw_rate' = turn_gain * clip(h, -h_max, h_max) + yaw_noise_std * dw,   v_fwd' = speed,  v_left' = 0

The default `turn_gain` is negative so that h = -1 turns LEFT (positive yaw rate), the paper's
command convention (left -> h = -1); speed and maximal turn rate are those of the walker clips
(about 0.9 m/s, 0.8 rad/s for turn_left1 / turn_right1).

`UnicyclePlant` is the matching "true system" for closed-loop tests: it integrates the same
equations at the control rate (30 Hz), with optional yaw-rate noise, and reports contacts with a
map's inflated obstacles.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dishctl.errors import ArtifactError
from dishctl.latent.base import InternalModel
from dishctl.planning.geometry import ObstacleSet


class UnicycleModel(InternalModel):
    kind = "unicycle"
    control = "h"
    n_u = 1
    n_state = 3
    n_noise = 1
    n_x = 3

    def __init__(self, speed: float = 0.9, turn_gain: float = -0.8, h_max: float = 1.0, yaw_noise_std: float = 0.0, dt: float = 0.1):
        super().__init__()
        self.speed, self.turn_gain, self.h_max, self.yaw_noise_std, self.dt = float(speed), float(turn_gain), float(h_max), float(yaw_noise_std), float(dt)

    def config(self) -> dict:
        return dict(speed=self.speed, turn_gain=self.turn_gain, h_max=self.h_max, yaw_noise_std=self.yaw_noise_std, dt=self.dt)

    def yaw_rate(self, h: torch.Tensor) -> torch.Tensor:
        """(N, 1) command -> (N,) commanded yaw rate [rad/s]."""
        return self.turn_gain * h[:, 0].clamp(-self.h_max, self.h_max)

    def initial_state(self, x_hist, n, generator=None, h_hist=None):
        x = torch.as_tensor(x_hist, dtype=torch.float32)
        x = x.reshape(-1, self.n_x)[-1]  # the features are the state: the last one is exact
        return x.expand(n, self.n_x).clone()  # (n, 3)

    def step(self, state, u, noise=None):
        r = self.yaw_rate(u)  # (N,)
        if noise is not None and self.yaw_noise_std > 0:
            r = r + self.yaw_noise_std * noise[:, 0]
        out = torch.empty_like(state)
        out[:, 0] = self.speed
        out[:, 1] = 0.0
        out[:, 2] = r
        return out

    def root_motion(self, state):
        return state

    def decode(self, state):
        return state

    def save(self, path):
        torch.save({"kind": self.kind, "config": self.config()}, str(path))

    @classmethod
    def load(cls, path):
        d = torch.load(str(path), weights_only=True)
        if not isinstance(d, dict) or d.get("kind") != cls.kind:
            raise ArtifactError(f"{path}: not a {cls.kind} model (kind={d.get('kind') if isinstance(d, dict) else type(d).__name__})")
        return cls(**d["config"])


def integrate_pose(pose: np.ndarray, motion: np.ndarray, dt: float) -> np.ndarray:
    """One step of the project's planar integration: yaw += yaw_rate dt, then
    (X, Y) += R(yaw) (v_fwd, v_left) dt. pose (3,), motion (3,)."""
    x, y, yaw = pose
    yaw = yaw + motion[2] * dt
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + (c * motion[0] - s * motion[1]) * dt, y + (s * motion[0] + c * motion[1]) * dt, yaw])


class UnicyclePlant:
    """The true unicycle, stepped at `control_dt` with command h held by the caller.

    Implements the controller's plant protocol: `control_dt`, `pose()`, `features()`,
    `step(u) -> {'fell', 'collision'}`. Yaw-rate noise (std `yaw_noise_std` rad/s, white at the
    control rate) makes the closed loop differ from the planner's deterministic model.
    """

    def __init__(
        self,
        model: UnicycleModel,
        start_pose,
        obstacles: ObstacleSet | None = None,
        body_radius: float = 0.0,
        control_dt: float = 1.0 / 30.0,
        yaw_noise_std: float = 0.0,
        seed: int = 0,
    ):
        self.model, self.control_dt = model, float(control_dt)
        self._pose = np.asarray(start_pose, dtype=np.float64).copy()
        self._motion = np.array([model.speed, 0.0, 0.0])
        self.obstacles, self.body_radius = obstacles, float(body_radius)
        self.yaw_noise_std = float(yaw_noise_std)
        self.rng = np.random.default_rng(seed)

    def pose(self) -> np.ndarray:
        return self._pose.copy()

    def features(self) -> np.ndarray:
        return self._motion.astype(np.float32).copy()

    def clearance(self) -> float:
        if self.obstacles is None or self.obstacles.n == 0:
            return float("inf")
        return float(self.obstacles.distance(torch.tensor(self._pose[None, :2], dtype=torch.float32))[0])

    def step(self, u) -> dict:
        h = float(np.asarray(u).reshape(-1)[0])
        r = self.model.turn_gain * min(max(h, -self.model.h_max), self.model.h_max)
        if self.yaw_noise_std > 0:
            r += self.yaw_noise_std * self.rng.standard_normal()
        self._motion = np.array([self.model.speed, 0.0, r])
        self._pose = integrate_pose(self._pose, self._motion, self.control_dt)
        return {"fell": False, "collision": self.clearance() < self.body_radius}


def arc_reference(start_pose, speed: float, yaw_rate: float, duration: float, dt: float = 0.1) -> np.ndarray:
    """Root path (T, 2) of a constant-speed, constant-turn-rate walk from `start_pose`, sampled
    every dt from t = 0 (a synthetic left / straight / right reference)."""
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    x0, y0, yaw0 = start_pose
    if abs(yaw_rate) < 1e-9:
        return np.stack([x0 + speed * t * math.cos(yaw0), y0 + speed * t * math.sin(yaw0)], axis=1)
    R = speed / yaw_rate
    yaw = yaw0 + yaw_rate * t
    return np.stack([x0 + R * (np.sin(yaw) - math.sin(yaw0)), y0 - R * (np.cos(yaw) - math.cos(yaw0))], axis=1)
