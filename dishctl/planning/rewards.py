"""Planning rewards r_k as small composable objects, batched over particles (App. "Task
Configurations").

A reward is evaluated at plan step k = 1..K_plan on the particles' horizontal root positions
p (N, 2) and headings yaw (N,), and returns (N,). Rewards add with `+`. Rewards that depend on
the time of day (a reference path) are re-anchored at every replanning with `at(t0)`.

- `TrackingReward`: r_k = -|p_ref(t0 + k dt) - p_k|^2 (trajectory following).
- `GoalDistanceReward`: r_k = -|p_goal - p_k|^2.
- `GeodesicGoalReward`: r_k = -d_geo(p_k)^2, the length of the shortest route round the obstacles
  (an option, not the paper's).
- `CollisionPenalty`: r_k = -1e5 * is_crashed(p_k), obstacles inflated by a body radius.
- `GoalReachedBonus`: r_k = +1e4 * is_reached(p_k).
- `navigation_reward(map)`: the sum of the last three (the paper's navigation reward).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from dishctl.planning.geometry import Bounds2D, ObstacleSet


class TaskReward:
    """Base class. Subclasses implement `__call__(k, p, yaw) -> (N,)`."""

    def __call__(self, k: int, p: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def at(self, t0: float) -> "TaskReward":
        """The reward of a plan whose step 0 is at time t0 [s] (time-invariant rewards: self)."""
        return self

    def __add__(self, other: "TaskReward") -> "TaskReward":
        return SumReward([self, other])


class SumReward(TaskReward):
    """r_k = sum of the parts' r_k."""

    def __init__(self, parts: list[TaskReward]):
        self.parts: list[TaskReward] = []
        for q in parts:
            self.parts.extend(q.parts if isinstance(q, SumReward) else [q])

    def __call__(self, k, p, yaw):
        out = self.parts[0](k, p, yaw)
        for q in self.parts[1:]:
            out = out + q(k, p, yaw)
        return out

    def at(self, t0):
        return SumReward([q.at(t0) for q in self.parts])


class TrackingReward(TaskReward):
    """r_k = -weight * |p_ref(t0 + k dt) - p_k|^2 (App. Eq. trajectory following).

    ref: (T, 2) reference root path sampled every `ref_dt` seconds from t = 0; beyond its end the
    last point is held. Times between samples are interpolated linearly.
    """

    def __init__(self, ref: np.ndarray | torch.Tensor, ref_dt: float, model_dt: float = 0.1, t0: float = 0.0, weight: float = 1.0):
        ref = ref.detach().cpu().numpy() if isinstance(ref, torch.Tensor) else np.asarray(ref)
        self.ref = np.asarray(ref, dtype=np.float64)
        if self.ref.ndim != 2 or self.ref.shape[1] != 2 or self.ref.shape[0] < 1:
            raise ValueError(f"TrackingReward: ref must be (T, 2), got {tuple(self.ref.shape)}")
        self.ref_dt, self.model_dt, self.t0, self.weight = float(ref_dt), float(model_dt), float(t0), float(weight)
        # The targets of steps k = 0, 1, ... of a plan anchored at t0, tabulated once (one index per
        # step in the planner's loop); past the table's end the last point holds.
        t_end = (self.ref.shape[0] - 1) * self.ref_dt
        n = max(1, int(math.ceil(max(t_end - self.t0, 0.0) / self.model_dt)) + 2)
        self._table = torch.as_tensor(self.points(self.t0 + np.arange(n) * self.model_dt), dtype=torch.float32)

    def points(self, t: np.ndarray) -> np.ndarray:
        """(M, 2) reference positions at times t (M,) [s], linearly interpolated, ends held."""
        tr = np.arange(self.ref.shape[0]) * self.ref_dt
        t = np.asarray(t, dtype=np.float64)
        return np.stack([np.interp(t, tr, self.ref[:, 0]), np.interp(t, tr, self.ref[:, 1])], axis=-1)

    def point(self, t: float) -> torch.Tensor:
        """(2,) reference position at time t [s]."""
        return torch.as_tensor(self.points(np.array([t]))[0], dtype=torch.float32)

    def __call__(self, k, p, yaw):
        if self._table.device != p.device:
            self._table = self._table.to(p.device)
        q = self._table[min(int(k), self._table.shape[0] - 1)]
        return -self.weight * ((p - q) ** 2).sum(-1)

    def at(self, t0):
        return TrackingReward(self.ref, self.ref_dt, self.model_dt, t0, self.weight)


class GoalDistanceReward(TaskReward):
    """r_k = -weight * |p_goal - p_k|^2."""

    def __init__(self, goal, weight: float = 1.0):
        self.goal = torch.as_tensor(np.asarray(goal, dtype=np.float32))
        self.weight = float(weight)

    def __call__(self, k, p, yaw):
        if self.goal.device != p.device:
            self.goal = self.goal.to(p.device)
        return -self.weight * ((p - self.goal) ** 2).sum(-1)


class GeodesicGoalReward(TaskReward):
    """r_k = -weight * d_geo(p_k)^2: the squared length of the shortest path to the goal that keeps
    `inflate` [m] from every obstacle (and, with `bounds`, from the arena edge), instead of the
    straight-line distance. Not the paper's reward (an option of `dishctl navigate`): a cost-to-go
    that knows the map, so a pocket the goal lies beyond is no longer a local optimum, and a gap
    narrower than 2 x inflate is no route.

    d_geo is computed once, by Dijkstra's algorithm on a grid of `resolution` [m] (8-neighbour
    moves) from the cells inside the goal disc, and read at the particles by bilinear
    interpolation. A cell off every route (inside the inflation, or cut off) gets the distance of
    the nearest routed cell plus the straight line to it, so the reward stays finite and still
    points out of the obstacle."""

    def __init__(self, obstacles: ObstacleSet, goal, goal_radius: float, bounds: Bounds2D, inflate: float,
                 resolution: float = 0.05, weight: float = 1.0, edge_is_wall: bool = True):
        from scipy import ndimage
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        if resolution <= 0:
            raise ValueError(f"GeodesicGoalReward: resolution must be > 0, got {resolution}")
        self.weight, self.res = float(weight), float(resolution)
        self.x0, self.y0 = float(bounds.x_min), float(bounds.y_min)
        nx = int(math.ceil((bounds.x_max - bounds.x_min) / self.res)) + 1
        ny = int(math.ceil((bounds.y_max - bounds.y_min) / self.res)) + 1
        gx, gy = np.meshgrid(self.x0 + self.res * np.arange(nx), self.y0 + self.res * np.arange(ny), indexing="ij")
        pts = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], axis=1), dtype=torch.float32)
        free = np.ones(nx * ny, dtype=bool)
        if obstacles.n:
            free &= obstacles.distance(pts).numpy() >= inflate
        if edge_is_wall:
            free &= bounds.inside_distance(pts).numpy() >= inflate
        goal = np.asarray(goal, dtype=np.float64).reshape(2)
        at_goal = ((pts.numpy() - goal) ** 2).sum(1) <= max(float(goal_radius), self.res) ** 2
        free |= at_goal
        grid = free.reshape(nx, ny)
        idx = np.arange(nx * ny).reshape(nx, ny)
        rows, cols, w = [], [], []
        for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
            # every cell `src` and its neighbour `dst` at (+dx, +dy), as two aligned views of the grid
            src = (slice(max(0, -dx), nx - max(0, dx)), slice(max(0, -dy), ny - max(0, dy)))
            dst = (slice(max(0, dx), nx - max(0, -dx)), slice(max(0, dy), ny - max(0, -dy)))
            both = grid[src] & grid[dst]
            rows.append(idx[src][both])
            cols.append(idx[dst][both])
            w.append(np.full(int(both.sum()), self.res * math.hypot(dx, dy)))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        graph = coo_matrix((ww, (r, c)), shape=(nx * ny, nx * ny)).tocsr()
        d = dijkstra(graph, directed=False, indices=np.flatnonzero(at_goal), min_only=True).reshape(nx, ny)
        routed = np.isfinite(d)
        if not routed.any():
            raise ValueError("GeodesicGoalReward: the goal disc has no free cell")
        edt, (ix, iy) = ndimage.distance_transform_edt(~routed, return_indices=True)
        d = np.where(routed, d, d[ix, iy] + edt * self.res)
        self.table = torch.as_tensor(d, dtype=torch.float32)  # (nx, ny) metres
        self.routed = routed

    def distance(self, p: torch.Tensor) -> torch.Tensor:
        """d_geo at p (N, 2) [m], bilinear between grid points, held at the grid's edge."""
        if self.table.device != p.device:
            self.table = self.table.to(p.device)
        nx, ny = self.table.shape
        fx = ((p[:, 0] - self.x0) / self.res).clamp(0, nx - 1)
        fy = ((p[:, 1] - self.y0) / self.res).clamp(0, ny - 1)
        # the cell's lower corner, at most the second-last grid point (at the far edge: ax or ay = 1)
        i, j = fx.floor().long().clamp(max=nx - 2), fy.floor().long().clamp(max=ny - 2)
        ax, ay = fx - i, fy - j
        t = self.table
        return ((1 - ax) * (1 - ay) * t[i, j] + ax * (1 - ay) * t[i + 1, j]
                + (1 - ax) * ay * t[i, j + 1] + ax * ay * t[i + 1, j + 1])

    def __call__(self, k, p, yaw):
        return -self.weight * self.distance(p) ** 2


class CollisionPenalty(TaskReward):
    """r_k = -penalty * is_crashed(p_k): inside an obstacle inflated by `body_radius`, or (with
    `bounds`) closer than `body_radius` to the arena edge. With `depth_weight` > 0 a crashed
    position pays penalty * (1 + depth_weight * depth / body_radius) instead, depth being how far it
    lies inside the inflated obstacle (or past the edge's margin): when every particle starts
    inside, the ones that leave soonest and go least deep still differ."""

    def __init__(self, obstacles: ObstacleSet, body_radius: float, penalty: float = 1e5, bounds: Bounds2D | None = None,
                 depth_weight: float = 0.0):
        self.obstacles, self.body_radius, self.penalty, self.bounds = obstacles, float(body_radius), float(penalty), bounds
        self.depth_weight = float(depth_weight)
        if bounds is not None:
            self._lo = torch.tensor([bounds.x_min, bounds.y_min]) + self.body_radius
            self._hi = torch.tensor([bounds.x_max, bounds.y_max]) - self.body_radius

    def crashed(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 2) -> (N,) bool."""
        if self.obstacles.n:
            if self.obstacles.circles.device != p.device:
                self.obstacles = self.obstacles.to(p.device)
            hit = self.obstacles.distance(p) < self.body_radius
        else:
            hit = torch.zeros(p.shape[0], dtype=torch.bool, device=p.device)
        if self.bounds is not None:
            if self._lo.device != p.device:
                self._lo, self._hi = self._lo.to(p.device), self._hi.to(p.device)
            hit = hit | ((p < self._lo) | (p > self._hi)).any(dim=1)
        return hit

    def depth(self, p: torch.Tensor) -> torch.Tensor:
        """(N, 2) -> (N,) how far inside the crash zone [m] (0 outside it)."""
        d = torch.zeros(p.shape[0], dtype=p.dtype, device=p.device)
        if self.obstacles.n:
            if self.obstacles.circles.device != p.device:
                self.obstacles = self.obstacles.to(p.device)
            d = (self.body_radius - self.obstacles.distance(p)).clamp(min=0.0)
        if self.bounds is not None:
            if self._lo.device != p.device:
                self._lo, self._hi = self._lo.to(p.device), self._hi.to(p.device)
            out = torch.maximum(self._lo - p, p - self._hi).amax(dim=1).clamp(min=0.0)
            d = torch.maximum(d, out)
        return d

    def __call__(self, k, p, yaw):
        if self.depth_weight > 0.0:  # depth > 0 is exactly crashed(p): one distance pass
            d = self.depth(p)
            return -self.penalty * (d > 0).to(p.dtype) * (1.0 + self.depth_weight / self.body_radius * d)
        return -self.penalty * self.crashed(p).to(p.dtype)


class GoalReachedBonus(TaskReward):
    """r_k = +bonus * (|p_goal - p_k| < radius)."""

    def __init__(self, goal, radius: float, bonus: float = 1e4):
        self.goal = torch.as_tensor(np.asarray(goal, dtype=np.float32))
        self.radius, self.bonus = float(radius), float(bonus)

    def __call__(self, k, p, yaw):
        if self.goal.device != p.device:
            self.goal = self.goal.to(p.device)
        d2 = ((p - self.goal) ** 2).sum(-1)
        return self.bonus * (d2 < self.radius**2).to(p.dtype)


def navigation_reward(spec, crash_penalty: float = 1e5, reach_bonus: float = 1e4, bounds_are_walls: bool = True,
                      clearance_margin: float = 0.0, crash_depth_weight: float = 0.0, goal_distance: str = "euclidean",
                      route_margin: float = 0.0) -> TaskReward:
    """r_k = -|p_goal - p_k|^2 - 1e5 is_crashed + 1e4 is_reached (App. Eq. navigation) for a
    `dishctl.planning.maps.MapSpec`; a planned position crashes within body_radius +
    clearance_margin of an obstacle (the margin: room for the model's prediction error). With
    goal_distance 'geodesic' the first term is -d_geo(p_k)^2 (`GeodesicGoalReward`) along routes that
    keep body_radius + clearance_margin + route_margin from the obstacles."""
    goal = spec.goal_xy
    r = float(spec.body_radius) + float(clearance_margin)
    if goal_distance == "geodesic":
        to_goal: TaskReward = GeodesicGoalReward(spec.obstacle_set(), goal, spec.goal.radius, spec.bounds2d(),
                                                 r + float(route_margin), edge_is_wall=bounds_are_walls)
    elif goal_distance == "euclidean":
        to_goal = GoalDistanceReward(goal)
    else:
        raise ValueError(f"goal_distance must be 'euclidean' or 'geodesic', got {goal_distance!r}")
    return (
        to_goal
        + CollisionPenalty(spec.obstacle_set(), r, crash_penalty, spec.bounds2d() if bounds_are_walls else None,
                           crash_depth_weight)
        + GoalReachedBonus(goal, spec.goal.radius, reach_bonus)
    )
