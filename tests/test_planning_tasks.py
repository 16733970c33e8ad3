"""Must-show of the planner, independent of learning: with the analytic unicycle (known
dynamics, same model interface) the particle filter escapes the bug trap where a greedy
one-step planner fails, and follows the three reference arcs (left, straight, right).

The closed loop runs the receding-horizon controller against `UnicyclePlant`, the true
unicycle integrated at 30 Hz with yaw-rate noise (0.1 rad/s per step), so model and plant differ.
Fast versions use few particles; the `slow` versions use the paper's 1024.
"""

import numpy as np
import pytest
import torch

from dishctl.planning.analytic import UnicycleModel, UnicyclePlant, arc_reference
from dishctl.planning.config import ControllerConfig, NavigateConfig, PlannerConfig
from dishctl.planning.controller import HierarchicalController
from dishctl.planning.maps import load_map
from dishctl.planning.rewards import TrackingReward, navigation_reward

torch.set_num_threads(1)

#: RMS bound [m] of |ref - true| for the three arcs with 1024 particles at the paper's
#: temperature 1 (measured: 0.015-0.036 m over 3 seeds per arc).
FOLLOW_RMS_BOUND = 0.06


def navigate_unicycle(map_name, planner_cfg, seed):
    spec = load_map(map_name)
    model = UnicycleModel()
    plant = UnicyclePlant(model, spec.start.pose, spec.obstacle_set(), spec.body_radius, yaw_noise_std=0.1, seed=seed)
    ctl = HierarchicalController(model, planner_cfg, ControllerConfig(replan_hz=4.0, stop_on_collision=True), torch.Generator().manual_seed(seed))
    return ctl.run(plant, navigation_reward(spec), spec.time_limit, goal=spec.goal_xy, goal_radius=spec.goal.radius)


def nav_planner(n):
    # NavigateConfig's planner defaults (temperature 100), with the unicycle's command bound
    return NavigateConfig().planner.model_copy(update={"n_particles": n, "u_bound": 1.0})


def run_bugtrap(n_particles, seeds):
    pf = [navigate_unicycle("bugtrap", nav_planner(n_particles), s) for s in seeds]
    greedy = [navigate_unicycle("bugtrap", nav_planner(n_particles).greedy(), s) for s in seeds]
    return pf, greedy


def check_bugtrap(pf, greedy):
    spec = load_map("bugtrap")
    n_pf = sum(r.reached for r in pf)
    assert n_pf >= 9, [(r.reached, r.collisions, r.poses[-1].round(2)) for r in pf]
    assert not any(r.reached for r in greedy)
    for r in pf:
        if r.reached:
            # escaping means walking out through the opening, away from the goal, first
            assert r.poses[:, 0].min() < spec.obstacles[0].points[0][0]
            assert r.collisions == 0


def test_bugtrap_pf_escapes_greedy_does_not():
    check_bugtrap(*run_bugtrap(64, range(10)))


@pytest.mark.slow
def test_bugtrap_pf_escapes_greedy_does_not_1024_particles():
    check_bugtrap(*run_bugtrap(1024, range(10)))


@pytest.mark.slow
def test_cluttered_pf_reaches_the_goal():
    res = [navigate_unicycle("cluttered", nav_planner(256), s) for s in range(5)]
    assert sum(r.reached and r.collisions == 0 for r in res) >= 4


def follow(yaw_rate, seed, n_particles, duration=10.0):
    model = UnicycleModel()
    ref = arc_reference((0.0, 0.0, 0.0), model.speed, yaw_rate, duration + 6.0, 0.1)
    plant = UnicyclePlant(model, (0.0, 0.0, 0.0), yaw_noise_std=0.1, seed=seed)
    ctl = HierarchicalController(
        model, PlannerConfig(n_particles=n_particles, u_bound=1.0), ControllerConfig(replan_hz=1.0), torch.Generator().manual_seed(seed)
    )
    r = ctl.run(plant, TrackingReward(ref, 0.1), duration, reference=ref)
    tr = np.arange(len(ref)) * 0.1
    ref_t = np.stack([np.interp(r.t, tr, ref[:, j]) for j in range(2)], axis=1)
    return float(np.sqrt(np.mean(np.sum((ref_t - r.poses[:, :2]) ** 2, axis=1)))), r


@pytest.mark.parametrize("task, yaw_rate", [("left", 0.5), ("straight", 0.0), ("right", -0.5)])
def test_follows_reference_arcs(task, yaw_rate):
    rms, r = follow(yaw_rate, seed=0, n_particles=1024)
    assert rms < FOLLOW_RMS_BOUND, (task, rms)
    assert len(r.plans) == 10  # 1 Hz over 10 s
    # the command has the paper's sign: left arcs need h < 0, right arcs h > 0
    h = r.commands[:, 0].mean()
    assert (h < -0.3) if task == "left" else (h > 0.3) if task == "right" else abs(h) < 0.2


def test_following_fails_without_a_planner_signal():
    # control: holding h = 0 on the left arc is far off, so the RMS bound is meaningful
    model = UnicycleModel()
    ref = arc_reference((0.0, 0.0, 0.0), model.speed, 0.5, 10.0, 0.1)
    straight = arc_reference((0.0, 0.0, 0.0), model.speed, 0.0, 10.0, 0.1)
    assert np.sqrt(np.mean(np.sum((ref - straight) ** 2, axis=1))) > 10 * FOLLOW_RMS_BOUND
