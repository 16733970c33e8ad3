"""DISH iteration 2 inside PPO sampling: the planner of the iteration-1 model commands h in every
sampling worker (physics humanoid, DeepMimic's walk policy, a randomly initialised DISH model)."""

import numpy as np
import pytest
import torch

from dishctl.errors import ConfigError
from dishctl.latent.apiae import DishModel
from dishctl.latent.config import APIAEConfig
from dishctl.latent.io import ModelMeta
from dishctl.planning.commander import CommandPlannerSpec
from dishctl.planning.config import CommandPlannerConfig, PlannerConfig
from dishctl.planning.scene import ReferencePathCache, reference_path
from dishctl.rl.envs import EnvSpec, env_facts
from dishctl.rl.sampler import RolloutWorker, make_sampler
from dishctl.sim.features import n_features, root_motion_index, root_motion_sign

torch.set_num_threads(1)
CLIPS = ["walker/turn_left1.txt", "walker/0walk_forward.txt", "walker/turn_right1.txt"]
SPEC = EnvSpec("humanoid", {"clips": CLIPS, "episode_seconds": 20.0})
W = [-1.0, 0.0, 1.0]
U_BOUND = 1.5


@pytest.fixture(scope="module")
def planner_spec(tmp_path_factory):
    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    m = DishModel(APIAEConfig(), meta, seed=0)
    m.x_mean[m.rm_index[0]] = 0.9  # walking forward
    path = tmp_path_factory.mktemp("model") / "model.pt"
    m.save(path)
    cfg = CommandPlannerConfig(planner=PlannerConfig(n_particles=32, n_infer=8, horizon=20, u_bound=U_BOUND, n_paths_kept=0))
    return CommandPlannerSpec.from_file(path, cfg, source="test-model")


@pytest.fixture(scope="module")
def params():
    """The DeepMimic walk policy as the numpy actor a worker runs (it ignores h: the gait is stable
    whatever the planner commands, so episodes last long enough to see the replanning)."""
    from dishctl.rl.config import NetworkConfig, PPOConfig
    from dishctl.rl.ppo import PPOLearner
    from dishctl.rl.train import apply_init

    learner = PPOLearner(env_facts(SPEC), 1, 3, NetworkConfig(), PPOConfig(), 0)
    apply_init(learner, "deepmimic:humanoid3d_walk", 1)
    return learner.policy_params(0.02, 1.0)


def worker(spec, **kw):
    w = RolloutWorker(SPEC, 2, 0, 5, W, [0, 1, 2], commander=spec, **kw)
    return w


def test_reference_path_cache_equals_reference_path_across_cycles_and_switches():
    from dishctl.rl.envs import make_env

    env = make_env(SPEC)
    env.reset(seed=1, options={"task": 0, "planar_pose": (1.0, -2.0, 0.7), "phase": 0.3})
    cache = ReferencePathCache()
    walk = np.zeros(36)
    for k in range(1, 121):  # 4 s: three cycle starts re-place the reference (DeepMimic sync)
        if k % 30 == 0:
            np.testing.assert_allclose(cache(env, 5.1, 0.1), reference_path(env, 5.1, 0.1), atol=1e-9)
        if k == 61:
            env.switch_task(2)
        env.step(walk)
    assert cache.computed < 4 * 52  # consecutive plans reuse the overlapping 4 s
    env.close()


def test_the_walker_placed_reference_starts_on_the_character_pose():
    """`CommandPlannerConfig.reference = 'walker'` (the default): the path the planner follows at a
    replanning is the clip's from now, moved rigidly so it starts at the character's planar pose
    with its heading; 'env' is the env's placement (re-placed only at cycle starts)."""
    from dishctl.planning.commander import TaskPathCommander
    from dishctl.rl.envs import make_env

    assert CommandPlannerConfig().reference == "walker"
    env = make_env(SPEC)
    obs, info = env.reset(seed=1, options={"task": 0, "phase": 0.3})
    for _ in range(20):  # zero actions: the character drifts off the clip
        obs, _, _, _, info = env.step(np.zeros(36))
    pose = np.asarray(info["planar_pose"], dtype=float)
    cache = ReferencePathCache()
    env_path, on = cache(env, 2.0, 0.1), cache(env, 2.0, 0.1, on_pose=pose)
    assert np.linalg.norm(on[0] - pose[:2]) < 1e-9 < np.linalg.norm(env_path[0] - pose[:2]) - 1e-3
    # the same shape, turned by the character's heading minus the clip's
    d = pose[2] - env.reference.planar_pose(env.clip_time, None)[2]
    own = np.array([env.reference.planar_pose(env.clip_time + 0.1 * k, None)[:2] for k in range(21)])
    rel = own - own[0]
    c, sn = np.cos(d), np.sin(d)
    np.testing.assert_allclose(on, np.stack([c * rel[:, 0] - sn * rel[:, 1], sn * rel[:, 0] + c * rel[:, 1]], 1) + pose[:2], atol=1e-6)

    class Spy:
        def __init__(self, plan):
            self.plan_fn, self.rewards = plan, []

        def plan(self, x, p, reward, *a):
            self.rewards.append(reward)
            return self.plan_fn(x, p, reward, *a)

    # 'synced': on the character's position, with the heading the env gives the clip now
    env_yaw = env.reference.planar_pose(env.clip_time, env._placement)[2]
    synced = cache(env, 2.0, 0.1, on_pose=np.array([pose[0], pose[1], env_yaw]))
    np.testing.assert_allclose(synced, env_path - env_path[0] + pose[:2], atol=1e-6)
    for mode, expect in (("walker", on), ("env", env_path), ("synced", synced)):
        spec = planner_spec_with(mode)
        cmd = TaskPathCommander(spec, 1, env.dt)
        spy = Spy(cmd.planner.plan)
        cmd.planner = spy  # type: ignore[assignment]
        cmd.start(0, env, info)
        np.testing.assert_allclose(spy.rewards[0].ref[:21], expect, atol=1e-6)
    # 'mixed': each episode draws env or walker (share mixed_env_share), and follows what it drew
    spec = planner_spec_with("mixed", mixed_env_share=0.3)
    cmd = TaskPathCommander(spec, 1, env.dt, seed=4)
    spy = Spy(cmd.planner.plan)
    cmd.planner = spy  # type: ignore[assignment]
    modes = []
    for _ in range(40):
        cmd.start(0, env, info)
        modes.append(cmd.state[0].mode)
        np.testing.assert_allclose(spy.rewards[-1].ref[:21], on if modes[-1] == "walker" else env_path, atol=1e-6)
    assert set(modes) == {"env", "walker"} and 4 <= modes.count("env") <= 20
    env.close()


def planner_spec_with(reference: str, **kw) -> CommandPlannerSpec:
    import tempfile
    from pathlib import Path

    meta = ModelMeta("vel90", n_features("vel90"), root_motion_index("vel90").tolist(), root_motion_sign("vel90").tolist())
    path = Path(tempfile.mkdtemp()) / "model.pt"
    DishModel(APIAEConfig(), meta, seed=0).save(path)
    cfg = CommandPlannerConfig(reference=reference, **kw, planner=PlannerConfig(n_particles=8, n_infer=4, horizon=20, u_bound=U_BOUND, n_paths_kept=0))
    return CommandPlannerSpec.from_file(path, cfg)


def test_planner_commands_h_in_the_worker_at_resets_and_at_1hz(planner_spec, params):
    w = worker(planner_spec)
    w.reseed(0)
    seg = w.sample(params, 120)  # 4 s per env
    # expected plans: one at every reset, then one whenever 30 steps (1 s) passed in the episode
    expected = 0
    for e in range(2):
        ends = list(np.flatnonzero(seg.terminated[e] | seg.truncated[e]))
        start = 0
        for end in ends + [None]:
            n_steps_seen = (end - start) if end is not None else 120 - start  # steps followed by after_step
            expected += n_steps_seen // 30 + (end is not None)
            start = (end + 1) if end is not None else 120
    assert seg.n_plans == expected and seg.plan_time_s > 0
    h = seg.h[..., 0]
    assert np.all(np.abs(h) <= U_BOUND + 1e-6)
    # h is not w^T onehot(t) any more and changes only at replanning (held for 1 s in between)
    assert not np.allclose(h, np.asarray(W)[seg.task])
    for e in range(2):
        changes = np.flatnonzero(np.diff(h[e]) != 0) + 1
        if not seg.terminated[e].any():
            assert set(changes) <= {30, 60, 90}
    # what the policy saw is what the env was told
    assert np.allclose(w.envs[0].h, w.h[0])
    w.close()


def test_planned_commands_are_reproducible_from_the_seed(planner_spec, params):
    a = worker(planner_spec)
    a.reseed(0)
    a.sample(params, 40)
    a.reseed(3)  # a checkpoint boundary
    sa = a.sample(params, 60)
    b = worker(planner_spec)
    b.reseed(3)
    sb = b.sample(params, 60)
    np.testing.assert_array_equal(sa.h, sb.h)
    np.testing.assert_array_equal(sa.s, sb.s)
    a.close(), b.close()


def test_task_switch_inside_an_episode_replans_for_the_new_task(planner_spec, params):
    w = worker(planner_spec, switch_every_s=(0.5, 0.5))
    w.reseed(0)
    seg = w.sample(params, 60)  # switches at 15, 30, 45, 60 steps
    assert w.switches >= 2 * 3
    e = 0
    switch_steps = np.flatnonzero(np.diff(seg.task[e]) != 0) + 1
    assert len(switch_steps) >= 3
    h = seg.h[e, :, 0]
    assert all(h[k] != h[k - 1] for k in switch_steps if not seg.terminated[e, :k].any())
    w.close()


def test_local_processes_run_the_planner_and_train_needs_it(planner_spec, params, tmp_path):
    s = make_sampler("local", SPEC, 2, 1, 9, W, [0, 1, 2], commander=planner_spec)
    try:
        s.reseed(0)
        segs = s.sample(params, 45)
        assert all(seg.n_plans >= 1 for seg in segs) and all(np.abs(seg.h).max() <= U_BOUND for seg in segs)
    finally:
        s.close()
    from dishctl.rl.config import ImitateConfig
    from dishctl.rl.train import train

    with pytest.raises(ConfigError, match="planner"):
        train(ImitateConfig(iteration=2, total_samples=10), tmp_path / "x")
