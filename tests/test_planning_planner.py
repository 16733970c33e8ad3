"""The particle-filter planner (Algorithm 1) on models of known dynamics."""

import numpy as np
import pytest
import torch

from dishctl.latent.base import InternalModel
from dishctl.planning.analytic import UnicycleModel, integrate_pose
from dishctl.planning.config import PlannerConfig
from dishctl.planning.geometry import ObstacleSet
from dishctl.planning.planner import ParticlePlanner, shift_controls, systematic_resample
from dishctl.planning.rewards import CollisionPenalty, GoalDistanceReward, TrackingReward

torch.set_num_threads(1)

X0 = np.array([[0.9, 0.0, 0.0]], dtype=np.float32)  # unicycle features: walking straight


def planner(model=None, seed=0, **kw):
    kw.setdefault("u_bound", 1.0)
    return ParticlePlanner(model or UnicycleModel(), PlannerConfig(**kw), torch.Generator().manual_seed(seed))


def test_systematic_resample_counts_are_floor_or_ceil_of_n_w():
    logw = torch.log(torch.tensor([0.5, 0.25, 0.125, 0.125, 0.0]))
    idx = systematic_resample(logw, torch.Generator().manual_seed(1))
    counts = torch.bincount(idx, minlength=5)
    n_w = 5 * torch.tensor([0.5, 0.25, 0.125, 0.125, 0.0])
    assert counts.sum() == 5 and counts[4] == 0
    assert torch.all(counts >= torch.floor(n_w)) and torch.all(counts <= torch.ceil(n_w))


def test_shift_controls_interpolates_and_holds_the_last_value():
    u = np.arange(5, dtype=float)[:, None]
    assert np.allclose(shift_controls(u, 1.0)[:, 0], [1, 2, 3, 4, 4])
    assert np.allclose(shift_controls(u, 2.5)[:, 0], [2.5, 3.5, 4, 4, 4])


@pytest.mark.parametrize("goal_y, sign", [(3.0, -1.0), (-3.0, 1.0)])
def test_plan_turns_toward_the_goal(goal_y, sign):
    # h = -1 turns left (paper convention): a goal on the left needs a negative command
    plan = planner(n_particles=256, horizon=30).plan(X0, np.zeros(3), GoalDistanceReward([0.0, goal_y]))
    assert plan.u.shape == (30, 1) and plan.path.shape == (31, 3)
    assert sign * plan.u_first[0] > 0.3
    assert abs(plan.path[-1, 1] - goal_y) < abs(goal_y)  # the planned path ends closer


def test_planned_mean_follows_a_reachable_reference_closely():
    ref = np.stack([0.9 * np.arange(60) * 0.1, np.zeros(60)], axis=1)
    plan = planner(n_particles=1024, horizon=50, temperature=0.05).plan(X0, np.zeros(3), TrackingReward(ref, 0.1))
    err = np.linalg.norm(plan.path[:, :2] - ref[:51], axis=1)
    assert err.max() < 0.15


def test_resampling_moves_whole_histories():
    # a sharp reward forces many resampling steps; every kept particle path must still be a
    # continuous unicycle path (steps of exactly speed * dt), i.e. histories were not mixed
    pl = planner(n_particles=256, horizon=40, temperature=0.1, n_paths_kept=64)
    plan = pl.plan(X0, np.zeros(3), GoalDistanceReward([0.0, 3.0]))
    assert plan.n_resample > 5
    steps = np.linalg.norm(np.diff(plan.samples, axis=1), axis=2)
    assert np.allclose(steps, 0.9 * 0.1, atol=1e-4)


def test_mean_path_is_the_integral_of_the_mean_first_command_for_a_held_deterministic_plan():
    # with hold_steps = horizon every particle holds one command; replaying the weighted-mean
    # command through the model reproduces a path close to the weighted-mean path
    pl = planner(n_particles=512, horizon=10, hold_steps=10, temperature=0.01)
    plan = pl.plan(X0, np.zeros(3), GoalDistanceReward([1.0, 1.5]))
    assert np.allclose(plan.u, plan.u[0])  # held
    m = UnicycleModel()
    pose = np.zeros(3)
    for _ in range(10):
        mot = m.step(torch.zeros(1, 3), torch.tensor([[float(plan.u[0, 0])]])).numpy()[0]
        pose = integrate_pose(pose, mot, 0.1)
    assert np.linalg.norm(pose[:2] - plan.path[-1, :2]) < 0.05


def test_all_particles_crashing_gives_finite_weights_and_a_plan():
    # the start is inside a huge obstacle: every particle is penalised -1e5 every step
    geo = ObstacleSet(torch.tensor([[0.0, 0.0, 50.0]]), torch.zeros(0, 5), torch.zeros(0, 5), ["c"])
    r = CollisionPenalty(geo, 0.3) + GoalDistanceReward([0.0, 3.0])
    plan = planner(n_particles=128, horizon=20).plan(X0, np.zeros(3), r)
    assert np.all(np.isfinite(plan.u)) and np.all(np.isfinite(plan.path))
    assert plan.expected_return < -1e5


def test_iterations_improve_the_expected_return():
    ref = np.stack([0.9 * np.arange(60) * 0.1, 0.5 * np.sin(np.arange(60) * 0.1)], axis=1)
    rew = TrackingReward(ref, 0.1)
    one = [planner(n_particles=128, horizon=50, iterations=1, seed=s).plan(X0, np.zeros(3), rew).expected_return for s in range(4)]
    three = [planner(n_particles=128, horizon=50, iterations=3, seed=s).plan(X0, np.zeros(3), rew).expected_return for s in range(4)]
    assert np.mean(three) > np.mean(one)


def test_greedy_config_is_a_one_step_horizon():
    g = PlannerConfig().greedy()
    assert g.horizon == 1 and not g.warm_start and g.temperature < 0.01
    plan = ParticlePlanner(UnicycleModel(), g.model_copy(update={"u_bound": 1.0}), torch.Generator().manual_seed(0)).plan(
        X0, np.zeros(3), GoalDistanceReward([0.0, 3.0])
    )
    assert plan.u.shape == (1, 1) and plan.u_first[0] < -0.5


class ActionModel(InternalModel):
    """A model that searches a 36-D action: forward speed and yaw rate are means of halves."""

    kind, control, n_u, n_state, n_noise, n_x = "toy_a", "a", 36, 3, 0, 3

    def initial_state(self, x_hist, n, generator=None):
        return torch.as_tensor(x_hist, dtype=torch.float32)[-1].expand(n, 3).clone()

    def step(self, state, u, noise=None):
        return torch.stack([0.5 + 0.1 * u[:, :18].mean(1), torch.zeros(len(u)), u[:, 18:].mean(1)], dim=1)

    def root_motion(self, state):
        return state

    def decode(self, state):
        return state


def test_action_searching_model_gets_a_36d_plan():
    pl = ParticlePlanner(ActionModel(), PlannerConfig(n_particles=256, horizon=20, noise_scale=2.0), torch.Generator().manual_seed(0))
    plan = pl.plan(X0, np.zeros(3), GoalDistanceReward([0.0, 2.0]))
    assert plan.u.shape == (20, 36)
    # positive yaw rate turns left, toward the goal
    assert plan.u[:5, 18:].mean() > 0


def test_mode_selection_keeps_the_best_particles_side_of_an_obstacle():
    # a post straight ahead between the start and the goal: particles pass it on both sides;
    # 'mode' averages only the best history's neighbours, so its mean path clears the post
    geo = ObstacleSet(torch.tensor([[2.0, 0.0, 0.5]]), torch.zeros(0, 5), torch.zeros(0, 5), ["c"])
    r = CollisionPenalty(geo, 0.3) + GoalDistanceReward([4.0, 0.0])
    kw = dict(n_particles=512, horizon=40, temperature=10.0, resample=False)
    clear, mean_clear = [], []
    for seed in range(3):
        mode = planner(seed=seed, select="mode", mode_radius=0.3, **kw).plan(X0, np.zeros(3), r)
        clear.append(float(geo.distance(torch.as_tensor(mode.path[:, :2])).min()))
        # a radius that takes every particle is the weighted mean of Alg. 1, draw for draw
        wide = planner(seed=seed, select="mode", mode_radius=1e6, **kw).plan(X0, np.zeros(3), r)
        mean = planner(seed=seed, **kw).plan(X0, np.zeros(3), r)
        np.testing.assert_allclose(wide.u, mean.u, atol=1e-6)
        mean_clear.append(float(geo.distance(torch.as_tensor(mean.path[:, :2])).min()))
    assert min(clear) > 0.3 - 0.05
    assert min(mean_clear) < 0.3 - 0.05  # the plain mean does run into the post's margin here
