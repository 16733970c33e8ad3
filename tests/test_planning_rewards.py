"""Obstacle signed distances and the composable planning rewards (App. Task Configurations)."""

import math

import numpy as np
import pytest
import torch

from dishctl.planning.geometry import Bounds2D, ObstacleSet
from dishctl.planning.maps import load_map
from dishctl.planning.rewards import (
    CollisionPenalty,
    GeodesicGoalReward,
    GoalDistanceReward,
    GoalReachedBonus,
    SumReward,
    TrackingReward,
    navigation_reward,
)

torch.set_num_threads(1)


def one(kind, row):
    z3, z5 = torch.zeros(0, 3), torch.zeros(0, 5)
    t = torch.tensor([row], dtype=torch.float32)
    return ObstacleSet(t if kind == "c" else z3, t if kind == "b" else z5, t if kind == "s" else z5, [kind])


def test_circle_box_segment_signed_distances():
    c = one("c", [1.0, 0.0, 0.5])
    assert torch.allclose(c.distance(torch.tensor([[3.0, 0.0], [1.0, 0.0]])), torch.tensor([1.5, -0.5]))
    # a 2 x 1 box rotated by 90 deg: its long side is along Y
    b = one("b", [0.0, 0.0, 1.0, 0.5, math.pi / 2])
    d = b.distance(torch.tensor([[1.5, 0.0], [0.0, 1.5], [0.0, 0.0], [1.5, 2.0]]))
    assert torch.allclose(d, torch.tensor([1.0, 0.5, -0.5, math.hypot(1.0, 1.0)]), atol=1e-5)
    s = one("s", [0.0, 0.0, 2.0, 0.0, 0.05])
    d = s.distance(torch.tensor([[1.0, 1.0], [3.0, 0.0], [-1.0, -1.0]]))
    assert torch.allclose(d, torch.tensor([0.95, 0.95, math.sqrt(2) - 0.05]), atol=1e-5)


def test_min_over_many_obstacles_matches_per_obstacle():
    spec = load_map("cluttered")
    geo = spec.obstacle_set()
    p = torch.rand(500, 2) * torch.tensor([14.0, 10.0]) + torch.tensor([-2.0, -5.0])
    d_all = geo.distances(p)
    assert d_all.shape == (500, geo.n)
    assert torch.equal(geo.distance(p), d_all.min(dim=1).values)


def test_tracking_reward_is_minus_squared_distance_to_the_time_indexed_reference():
    ref = np.stack([np.arange(11) * 0.1, np.zeros(11)], axis=1)  # 1 m/s along X, 0.1 s samples
    r = TrackingReward(ref, ref_dt=0.1, model_dt=0.1).at(0.3)
    p = torch.tensor([[0.5, 0.0], [0.5, 0.2]])
    # step k = 2 of a plan anchored at t0 = 0.3 s targets the reference at 0.5 s = (0.5, 0)
    assert torch.allclose(r(2, p, torch.zeros(2)), torch.tensor([0.0, -0.04]), atol=1e-6)
    # beyond the end the last point is held; fractional times interpolate
    assert torch.allclose(TrackingReward(ref, 0.1)(30, torch.tensor([[1.0, 0.0]]), torch.zeros(1)), torch.zeros(1))
    assert torch.allclose(TrackingReward(ref, 0.1).point(0.25), torch.tensor([0.25, 0.0]))


def test_collision_penalty_inflates_obstacles_by_body_radius_and_bounds():
    geo = one("c", [0.0, 0.0, 1.0])
    pen = CollisionPenalty(geo, body_radius=0.3, penalty=1e5, bounds=Bounds2D(-5, 5, -5, 5))
    p = torch.tensor([[1.2, 0.0], [1.4, 0.0], [4.8, 0.0], [0.0, -4.5]])
    assert torch.equal(pen(1, p, torch.zeros(4)), torch.tensor([-1e5, 0.0, -1e5, 0.0]))


def test_graded_collision_penalty_grows_with_depth_and_is_flat_outside():
    geo = one("c", [0.0, 0.0, 1.0])
    flat = CollisionPenalty(geo, body_radius=0.4, penalty=1e5, bounds=Bounds2D(-5, 5, -5, 5))
    graded = CollisionPenalty(geo, body_radius=0.4, penalty=1e5, bounds=Bounds2D(-5, 5, -5, 5), depth_weight=1.0)
    # 0.3 and 0.1 m from the obstacle (0.1 / 0.3 m deep), clear, and 0.2 m past the edge's margin
    p = torch.tensor([[1.3, 0.0], [1.1, 0.0], [2.0, 0.0], [0.0, 4.8]])
    assert torch.equal(flat(1, p, torch.zeros(4)), torch.tensor([-1e5, -1e5, 0.0, -1e5]))
    g = graded(1, p, torch.zeros(4))
    assert torch.allclose(g, torch.tensor([-1e5 * 1.25, -1e5 * 1.75, 0.0, -1e5 * 1.5]), rtol=1e-5)


def test_navigation_reward_is_the_sum_of_its_parts():
    spec = load_map("bugtrap")
    nav = navigation_reward(spec)
    assert isinstance(nav, SumReward) and len(nav.parts) == 3
    goal = spec.goal_xy
    p = torch.tensor([[goal[0], goal[1]], [goal[0] - 3.0, goal[1]], [0.8, 0.0], [0.0, 0.0]])
    r = nav(1, p, torch.zeros(4))
    # at the goal: +1e4; 3 m away: -9; (0.8, 0) is 0.15 m from the closed end of the U: crash
    assert r[0] == pytest.approx(1e4)
    assert r[1] == pytest.approx(-9.0)
    assert r[2] == pytest.approx(-((goal[0] - 0.8) ** 2) - 1e5, rel=1e-6)
    assert r[3] == pytest.approx(-(goal[0] ** 2))
    # a clearance margin widens the crash zone beyond the body radius: (0.3, 0) is 0.65 m from the closed end
    q = torch.tensor([[0.3, 0.0]])
    assert navigation_reward(spec, clearance_margin=0.15)(1, q, torch.zeros(1)) == pytest.approx(-((goal[0] - 0.3) ** 2))
    assert navigation_reward(spec, clearance_margin=0.25)(1, q, torch.zeros(1)) == pytest.approx(-((goal[0] - 0.3) ** 2) - 1e5)
    both = GoalDistanceReward(goal) + GoalReachedBonus(goal, spec.goal.radius)
    assert torch.allclose(both(1, p, torch.zeros(4)), GoalDistanceReward(goal)(1, p, None) + GoalReachedBonus(goal, 0.5)(1, p, None))


def test_geodesic_goal_distance_is_the_straight_line_on_an_empty_map():
    bounds = Bounds2D(-5.0, 5.0, -5.0, 5.0)
    g = GeodesicGoalReward(ObstacleSet.empty(), (3.0, 0.0), 0.1, bounds, inflate=0.3, edge_is_wall=False)
    p = torch.tensor([[-3.0, 0.0], [3.0, -3.0], [0.0, 2.0]])
    euclid = torch.linalg.vector_norm(p - torch.tensor([3.0, 0.0]), dim=1)
    # 8-neighbour grid paths are at most 1 / cos(22.5 deg) - 1 = 8 % longer than the straight line
    # (exact along the axes and diagonals), and the goal disc is reached at its radius
    d = g.distance(p)
    assert torch.all(d <= euclid * 1.083 + 0.01) and torch.all(d >= euclid - 0.11)
    assert abs(float(d[0]) - 5.9) < 0.06  # along the axis: 6 m to the centre less the 0.1 m disc
    r = g(0, p, torch.zeros(3))
    assert torch.allclose(r, -d**2)
    # on and beyond the grid's far edges the value is held at the edge's
    edge = g.distance(torch.tensor([[5.0, 5.0], [7.0, 9.0], [-6.0, -5.0], [-5.0, -5.0]]))
    assert torch.isfinite(edge).all() and torch.allclose(edge[0], edge[1]) and torch.allclose(edge[2], edge[3])


def test_geodesic_goal_distance_routes_round_a_wall_and_not_through_a_narrow_gap():
    bounds = Bounds2D(-4.0, 4.0, -4.0, 4.0)
    # a wall along x = 0 from y = -2 to y = 2 between the start (-2, 0) and the goal (2, 0)
    wall = ObstacleSet(torch.zeros(0, 3), torch.tensor([[0.0, 0.0, 0.1, 2.0, 0.0]]), torch.zeros(0, 5), ["wall"])
    g = GeodesicGoalReward(wall, (2.0, 0.0), 0.1, bounds, inflate=0.3, edge_is_wall=True)
    d = float(g.distance(torch.tensor([[-2.0, 0.0]]))[0])
    # round an end of the wall at clearance 0.3: at least 2 x hypot(2, 2.3) - 0.1 = 5.99 m, far above the 4 m straight line
    assert 5.9 < d < 6.6
    assert g.routed[g.routed.shape[0] // 2, g.routed.shape[1] // 2] == False  # noqa: E712  (the wall's centre)
    # two walls leaving a 0.4 m gap at y = 0: routable at inflate 0.15 (gap > 2 x 0.15), not at 0.3
    walls = ObstacleSet(torch.zeros(0, 3), torch.tensor([[0.0, 2.2, 0.1, 2.0, 0.0], [0.0, -2.2, 0.1, 2.0, 0.0]]),
                        torch.zeros(0, 5), ["n", "s"])
    wide = Bounds2D(-4.0, 4.0, -4.2, 4.2)
    start = torch.tensor([[-2.0, 0.0]])
    open_gap = GeodesicGoalReward(walls, (2.0, 0.0), 0.1, wide, inflate=0.15)
    shut = GeodesicGoalReward(walls, (2.0, 0.0), 0.1, wide, inflate=0.3)
    i, j = round((-2.0 - wide.x_min) / 0.05), round((0.0 - wide.y_min) / 0.05)
    assert open_gap.routed[i, j] and float(open_gap.distance(start)[0]) < 4.1
    assert not shut.routed[i, j]  # the start's side is cut off: no route through a 0.4 m gap at 0.3 m clearance
    # off every route the distance is the nearest routed cell's plus the straight line to it: finite, never below the straight line
    assert 3.85 < float(shut.distance(start)[0]) < 1e3


def test_navigation_reward_geodesic_option_and_its_bad_input():
    spec = load_map("bugtrap")
    p = torch.tensor([[float(spec.start.x), float(spec.start.y)]])
    euclid = navigation_reward(spec)
    geo = navigation_reward(spec, goal_distance="geodesic")
    # inside the trap the route to the goal is longer than the straight line
    assert float(geo(0, p, torch.zeros(1))[0]) < float(euclid(0, p, torch.zeros(1))[0])
    with pytest.raises(ValueError, match="goal_distance"):
        navigation_reward(spec, goal_distance="manhattan")
