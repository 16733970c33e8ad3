"""The humanoid imitation environment: state, replay reward, falls, RSI, features, obstacles."""

import math

import gymnasium as gym
import numpy as np
import pybullet as pb
import pytest

import dishctl.sim  # noqa: F401  (registers the gym id)
from dishctl.errors import ConfigError
from dishctl.sim import layout
from dishctl.sim.config import EnvConfig
from dishctl.sim.env import HumanoidImitationEnv
from dishctl.sim.features import root_motion

INFO_KEYS = {"task", "h", "time", "phase", "features", "planar_pose", "reward_terms", "fell", "collision"}


@pytest.fixture(scope="module")
def env():
    e = HumanoidImitationEnv(EnvConfig())
    yield e
    e.close()


def test_reset_gives_finite_197_state_and_info(env):
    obs, info = env.reset(seed=3, options={"task": 2})
    assert obs.shape == (197,) and obs.dtype == np.float32 and np.all(np.isfinite(obs))
    assert env.observation_space.contains(obs) and env.action_space.shape == (36,)
    assert set(info) >= INFO_KEYS
    assert info["task"] == 2 and np.allclose(info["h"], [1.0])  # h = w^T onehot(t), w = [-1, 0, 1]
    assert info["features"].shape == (90,) and info["planar_pose"].shape == (3,)
    assert 0.0 <= obs[0] < 1.0 and 0.7 < obs[1] < 1.0  # phase, root height
    q = obs[2:107].reshape(15, 7)[:, 3:7]
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-5) and np.all(q[:, 0] >= 0)
    # root link position relative to the base, in the heading frame: straight up 0.07 m when upright
    assert abs(obs[2 + 1] - 0.07) < 0.01


def test_gym_make_and_step_types():
    e = gym.make("dish/HumanoidImitation-v0", config=EnvConfig(clips=["walker/0walk_forward.txt"], task_h=[[0.0]]))
    obs, info = e.reset(seed=0)
    obs, r, term, trunc, info = e.step(np.zeros(36, dtype=np.float32))
    assert obs.shape == (197,) and isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    assert set(info["reward_terms"]) == {"root", "pose", "vel", "ee", "com"}
    e.close()


@pytest.mark.parametrize("task", [0, 1, 2])
def test_kinematic_replay_reward_is_one_every_frame(env, task):
    env.reset(options={"task": task, "phase": 0.8})  # crosses a cycle boundary after ~0.25 s
    for _ in range(45):
        _, r, _, _, info = env.replay_step()
        assert r == pytest.approx(1.0, abs=1e-6)
        assert min(info["reward_terms"].values()) == pytest.approx(1.0, abs=1e-6)


def test_reward_drops_smoothly_under_perturbation(env):
    rs = []
    for off in np.linspace(0.0, 0.3, 16):
        env.reset(options={"task": 1, "phase": 0.3})
        rs.append(env.replay_step(joint_offset=float(off))[1])
    rs = np.array(rs)
    assert rs[0] == pytest.approx(1.0) and rs[-1] < 0.8
    assert np.all(np.diff(rs) < 0)  # monotone
    assert np.max(np.abs(np.diff(rs))) < 0.08  # no jumps
    env.reset(options={"task": 1, "phase": 0.3})
    r_root = env.replay_step(root_offset=(0.3, 0.0, 0.0))[3 + 1]["reward_terms"]["root"]
    assert r_root == pytest.approx(math.exp(-0.5 * 0.09), rel=1e-6)


def test_deepmimic_reward_variant_is_one_on_replay():
    e = HumanoidImitationEnv(EnvConfig(clips=["humanoid3d_walk"], task_h=[[0.0]], reward="deepmimic"))
    e.reset(options={"task": 0, "phase": 0.1})
    assert all(e.replay_step()[1] == pytest.approx(1.0, abs=1e-6) for _ in range(10))
    e.close()


def test_random_actions_fall_and_terminate(env):
    rng = np.random.default_rng(0)
    env.reset(seed=0, options={"task": 1})
    for k in range(120):  # noqa: B007  (k after the loop: when it fell)
        a = rng.uniform(layout.ACTION_LOW, layout.ACTION_HIGH)
        obs, r, term, trunc, info = env.step(a)
        if term:
            break
    assert term and info["fell"] and not trunc
    assert k < 90  # under 3 s
    assert obs[1] < 0.7  # the root came down


def test_reference_targets_stay_up_briefly_then_truncate():
    e = HumanoidImitationEnv(EnvConfig(clips=["walker/0walk_forward.txt"], task_h=[[0.0]], episode_seconds=0.2, early_termination=False))
    e.reset(options={"task": 0, "phase": 0.0})
    for _ in range(6):
        fr = e.reference.frame(e.clip_time + e.dt)
        obs, r, term, trunc, info = e.step(layout.action_from_pose(fr.joints))
        assert r > 0.5 and not term
    assert trunc and info["time"] == pytest.approx(0.2)
    e.close()


def test_random_phase_init_and_options(env):
    phases = {round(env.reset(seed=s, options={"task": 0})[1]["phase"], 6) for s in range(5)}
    assert len(phases) == 5
    assert env.reset(options={"task": 0, "phase": 0.25})[1]["phase"] == pytest.approx(0.25)
    obs, info = env.reset(options={"task": 1, "planar_pose": (1.0, -2.0, 0.5), "h": [0.3]})
    assert np.allclose(info["planar_pose"], [1.0, -2.0, 0.5], atol=1e-6) and np.allclose(info["h"], [0.3])
    assert min(info["reward_terms"].values()) == pytest.approx(1.0, abs=1e-6)  # the reference moved along
    env.set_command([-0.7])
    assert np.allclose(env.step(np.zeros(36))[4]["h"], [-0.7])
    with pytest.raises(ConfigError):
        env.reset(options={"task": 7})
    with pytest.raises(ConfigError):
        env.set_command([1.0, 2.0])


def test_same_seed_same_trajectory():
    def run():
        e = HumanoidImitationEnv(EnvConfig(clips=["walker/turn_left1.txt"], task_h=[[-1.0]]))
        obs, _ = e.reset(seed=11)
        for _ in range(5):
            obs, *_ = e.step(np.full(36, 0.1))
        e.close()
        return obs

    assert np.array_equal(run(), run())


def test_features_root_motion_matches_planar_pose_differences(env):
    """x[root_motion_index] * sign = (v_fwd, v_left, yaw_rate) agrees with d/dt of planar_pose."""
    for task in (0, 2):
        _, info = env.reset(options={"task": task, "phase": 0.1})
        P, M = [info["planar_pose"]], [root_motion(info["features"], "vel90")]
        for _ in range(60):
            info = env.replay_step()[4]
            P.append(info["planar_pose"])
            M.append(root_motion(info["features"], "vel90"))
        P, M = np.array(P), np.array(M)
        dt = env.dt
        yaw_mid = P[:-1, 2] + 0.5 * np.diff(np.unwrap(P[:, 2]))
        dX, dY = np.diff(P[:, 0]) / dt, np.diff(P[:, 1]) / dt
        v_fwd = np.cos(yaw_mid) * dX + np.sin(yaw_mid) * dY
        v_left = -np.sin(yaw_mid) * dX + np.cos(yaw_mid) * dY
        m = 0.5 * (M[1:] + M[:-1])
        assert np.mean(np.abs(v_fwd - m[:, 0])) < 0.05 and np.mean(np.abs(v_left - m[:, 1])) < 0.05
        yaw_rate = np.diff(np.unwrap(P[:, 2])) / dt
        assert np.mean(np.abs(yaw_rate - m[:, 2])) < 0.15
        # and the integrated heading change over 2 s has the turn's sign (left +, right -)
        assert np.sign(np.sum(m[:, 2]) * dt) == (1 if task == 0 else -1)


def test_obstacle_collision_is_reported(env):
    obs, info = env.reset(options={"task": 1, "phase": 0.0})
    X, Y, yaw = info["planar_pose"]
    c = env.client
    shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[0.3, 0.5, 0.3], physicsClientId=c)
    box = pb.createMultiBody(0, shape, basePosition=[X, 0.5, -Y], physicsClientId=c)  # around the pelvis
    try:
        assert not env.step(np.zeros(36))[4]["collision"]  # not declared: not an obstacle
        env.add_obstacle_bodies([box])
        env.reset(options={"task": 1, "phase": 0.0})
        assert env.step(np.zeros(36))[4]["collision"]
    finally:
        env.clear_obstacle_bodies()
    assert not env.obstacle_bodies


def test_rgb_array_render():
    e = HumanoidImitationEnv(
        EnvConfig(clips=["walker/0walk_forward.txt"], task_h=[[0.0]], render_width=64, render_height=48),
        render_mode="rgb_array",
    )
    e.reset(seed=0)
    img = e.render()
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 0
    e.close()


def test_config_validation_and_variants():
    with pytest.raises(ValueError, match="multiple of control_hz"):
        EnvConfig(physics_hz=250)
    with pytest.raises(ValueError, match="pd_hz"):
        EnvConfig(pd_hz=90)
    with pytest.raises(ValueError, match="unknown feature set"):
        EnvConfig(features="nope")
    e = HumanoidImitationEnv(
        EnvConfig(clips=["walker/0walk_forward.txt"], task_h=[[0.0]], pd_hz=120, ee_frame="world", features="full197")
    )
    obs, info = e.reset(seed=0)
    assert info["features"].shape == (197,) and e.n_pd_steps == 4
    assert e.replay_step()[1] == pytest.approx(1.0, abs=1e-6)
    obs, r, *_ = e.step(np.zeros(36))
    assert np.all(np.isfinite(obs)) and 0.0 <= r <= 1.0
    e.close()
