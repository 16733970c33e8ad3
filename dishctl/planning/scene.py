"""Maps built into the pybullet scene, and the humanoid as a plant for the hierarchical controller.

World is y-up (pybullet DeepMimic port): planar (X, Y) is world (x, -z), height is +y, and a yaw
about +y is counter-clockwise seen from above, so a planar rotation by yaw is a rotation about +y
by yaw. Obstacles are static bodies (mass 0) in the env's client; `attach_map` registers them
with the env so contact is reported as info['collision'] and the humanoid physically collides.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np
import pybullet as pb

from dishctl.planning.bodies import static_cylinder
from dishctl.planning.maps import MapSpec

Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]

_GOAL = [0.1, 0.8, 0.2, 0.6]


def build_obstacles(client: int, spec: MapSpec) -> list[int]:
    """Create every obstacle of `spec` as static pybullet bodies; returns their body ids (a wall
    polyline gives one box per segment)."""
    return [i for ob in spec.obstacles for i in ob.build(client)]


def build_goal_marker(client: int, spec: MapSpec) -> int:
    """A visual-only disc at the goal (no collision shape)."""
    return static_cylinder(client, spec.goal.x, spec.goal.y, spec.goal.radius, 0.02, _GOAL, collide=False)


def attach_map(env, spec: MapSpec, goal_marker: bool = True) -> list[int]:
    """Build the map's obstacles in `env.client` and register them with the env's collision
    reporting (`env.add_obstacle_bodies`). Returns the obstacle body ids."""
    ids = build_obstacles(env.client, spec)
    env.add_obstacle_bodies(ids)
    if goal_marker:
        build_goal_marker(env.client, spec)
    return ids


class HumanoidPlant:
    """The physics humanoid under pi(a | s, h) as a controller plant (see controller.py).

    `control='h'`: step(u) sets the command h = u and runs a = policy(s, h), one env step.
    `control='a'`: step(u) applies the 36-D action u directly (the sas'/zaz' baselines).
    The env must already be reset; the plant reads pose and features from the env's info.
    """

    def __init__(self, env, policy: Policy | None, obs: np.ndarray, info: dict, control: str = "h"):
        if control == "h" and policy is None:
            raise ValueError("a command-following plant needs a low-level policy")
        self.env, self.policy, self.control = env, policy, control
        self.control_dt = float(env.dt)
        self.obs, self.info = obs, info

    def pose(self) -> np.ndarray:
        return np.asarray(self.info["planar_pose"], dtype=np.float64).copy()

    def features(self) -> np.ndarray:
        return np.asarray(self.info["features"], dtype=np.float32).copy()

    def step(self, u) -> dict:
        u = np.asarray(u, dtype=np.float32).reshape(-1)
        if self.control == "h":
            assert self.policy is not None  # __init__ requires a policy for control 'h'
            self.env.set_command(u)
            a = self.policy(self.obs, u)
        else:
            a = u
        self.obs, _, terminated, truncated, self.info = self.env.step(a)
        return {"fell": bool(self.info.get("fell")), "collision": bool(self.info.get("collision")), "terminated": bool(terminated)}


def reset_at(env, pose, seed: int, task: int = 1, h=None, phase: float | None = None):
    """Reset the env with the root at planar `pose` (X, Y, yaw) on task `task`'s clip (its
    reference moved there too). Returns (obs, info)."""
    opts = {"task": int(task), "planar_pose": tuple(float(v) for v in pose), "phase": phase}
    if h is not None:
        opts["h"] = np.asarray(h, dtype=np.float64).reshape(-1)
    return env.reset(seed=int(seed), options=opts)


def reference_path(env, duration: float, dt: float = 0.1) -> np.ndarray:
    """The current task reference's horizontal root path (M, 2) from the env's present time,
    sampled every dt for `duration` seconds, as the env placed it at the last reset (the
    trajectory-following target; the reset's planar_pose moves the reference rigidly)."""
    ref = env.reference
    t0 = float(env.clip_time)
    # NOTE: the env keeps the placement of its reference privately; None = the clip unmoved.
    placement = getattr(env, "_placement", None)
    n = int(round(duration / dt)) + 1
    return np.array([ref.planar_pose(t0 + k * dt, placement)[:2] for k in range(n)])


class ReferencePathCache:
    """`reference_path` for a receding-horizon planner that asks for it again and again.

    The path is the env's placement P (a horizontal rigid motion, re-set at every cycle start by
    DeepMimic's sync) applied to the clip's own unplaced root path r(t): p(t) = P r(t). r(t)
    depends only on (clip, t), so it is cached by time and consecutive plans of a 5 s horizon
    replanned every second compute only the newest second of it; P is applied to all points at once.
    Equal to `reference_path` (to float round-off; tested)."""

    def __init__(self, max_points: int = 4096):
        self.max_points = int(max_points)
        self._ref = None
        self._pts: dict[int, tuple[float, float]] = {}
        self.computed = 0  # reference frames evaluated (for tests and profiles)

    def __call__(self, env, duration: float, dt: float = 0.1, on_pose=None) -> np.ndarray:
        """The path from env.clip_time, as the env placed it, or (on_pose = planar (X, Y, yaw))
        placed so that it starts there with that heading (`kinematics.placement_for`)."""
        ref = env.reference
        if ref is not self._ref or len(self._pts) > self.max_points:
            self._ref, self._pts = ref, {}
        t0 = float(env.clip_time)
        n = int(round(duration / dt)) + 1
        out = np.empty((n, 2))
        for k in range(n):
            t = t0 + k * dt
            key = int(round(t * 1e6))  # microseconds: the same instant asked from two plans
            xy = self._pts.get(key)
            if xy is None:
                xy = self._pts[key] = tuple(ref.planar_pose(t, None)[:2])
                self.computed += 1
            out[k] = xy
        placement: Any = getattr(env, "_placement", None)  # see reference_path
        if on_pose is not None:
            from dishctl.sim.kinematics import placement_for

            placement = placement_for(ref, t0, *map(float, on_pose))
        if placement is None:
            return out
        # x -> R_y(yaw) x + offset in the world is (X, Y) -> R(yaw) (X, Y) + (ox, -oz) in the plane
        c, s = math.cos(placement.yaw), math.sin(placement.yaw)
        X, Y = out[:, 0].copy(), out[:, 1].copy()
        out[:, 0] = c * X - s * Y + float(placement.offset[0])
        out[:, 1] = s * X + c * Y - float(placement.offset[2])
        return out


def render_topdown(env, width: int = 640, height: int = 480, distance: float = 7.0, pitch: float = -65.0) -> np.ndarray:
    """An RGB frame (H, W, 3) from a camera above and behind the humanoid (headless tiny renderer)."""
    pos, _ = pb.getBasePositionAndOrientation(env.humanoid, physicsClientId=env.client)
    view = pb.computeViewMatrixFromYawPitchRoll(
        cameraTargetPosition=[pos[0], 0.5, pos[2]], distance=distance, yaw=0.0, pitch=pitch, roll=0.0, upAxisIndex=1,
        physicsClientId=env.client,
    )  # fmt: skip
    proj = pb.computeProjectionMatrixFOV(fov=60, aspect=width / height, nearVal=0.1, farVal=60, physicsClientId=env.client)
    img = pb.getCameraImage(width, height, view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=env.client)
    return np.asarray(img[2], dtype=np.uint8).reshape(height, width, 4)[:, :, :3]
