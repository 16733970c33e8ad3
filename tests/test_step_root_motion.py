"""The step-mean root motion of the 'vel90_step' feature set: the planar path integrated from it is
the executed one, where the instantaneous 'vel90' root motion drifts (features.py's module doc)."""

import math

import numpy as np
import pytest

from dishctl.errors import ConfigError
from dishctl.latent.io import ModelMeta
from dishctl.latent.openloop import decoded_root_path, root_path
from dishctl.sim.config import EnvConfig
from dishctl.sim.env import HumanoidImitationEnv
from dishctl.sim.features import features_from_state, is_step_motion, root_motion, step_root_motion

STRIDE = 3  # control steps per model step at 30 Hz and 0.1 s


def test_step_root_motion_inverts_the_after_step_integration():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(size=(12, 3)) * [0.1, 0.1, 0.4], axis=0)  # yaw passes +-pi
    dt = 0.1
    rm = np.array([step_root_motion(poses[k], poses[k + 1], dt) for k in range(11)])
    path = root_path(rm[:, None], dt, poses[0][None], after_step=True)[:, 0]
    assert np.allclose(path[:, :2], poses[:, :2], atol=1e-12)
    assert np.allclose(np.cos(path[:, 2] - poses[:, 2]), 1.0)
    # the default (instantaneous) order rotates by the heading before the step: not exact here
    assert not np.allclose(root_path(rm[:, None], dt, poses[0][None])[:, 0, :2], poses[:, :2], atol=1e-3)
    assert is_step_motion("vel90_step") and not is_step_motion("vel90") and not is_step_motion("synthetic")
    assert ModelMeta("vel90_step", 90).step_motion and not ModelMeta("vel90", 90).step_motion
    with pytest.raises(ConfigError, match="pose history"):
        features_from_state(np.zeros(197), "vel90_step")


def _walk(features: str, seconds: float = 3.0):
    """Poses and features at every model step (every STRIDE control steps) of one episode under
    the zero action (the character stumbles and sinks; its root travels ~1 m)."""
    env = HumanoidImitationEnv(EnvConfig(features=features, early_termination=False))
    try:
        _, info = env.reset(seed=3, options={"task": 0, "phase": 0.3, "planar_pose": (1.0, -2.0, 2.5)})
        poses, feats = [info["planar_pose"].copy()], [info["features"].copy()]
        a = np.zeros(36)
        for k in range(int(round(seconds * 30))):
            _, _, term, trunc, info = env.step(a)
            assert not (term or trunc)
            if (k + 1) % STRIDE == 0:
                poses.append(info["planar_pose"].copy())
                feats.append(info["features"].copy())
        return np.array(poses), np.array(feats), env.dt * STRIDE
    finally:
        env.close()


def test_the_env_step_features_integrate_to_the_executed_path_and_the_instantaneous_ones_do_not():
    poses, x, dt = _walk("vel90_step")
    rm = root_motion(x, "vel90_step")[:, None].astype(np.float64)  # (M, 1, 3), frame k: step k-1 -> k
    path = decoded_root_path(rm, dt, True, poses[0][None])[:, 0]
    assert np.linalg.norm(poses[-1, :2] - poses[0, :2]) > 0.3
    assert np.abs(path[:, :2] - poses[:, :2]).max() < 1e-4  # float32 features
    assert np.allclose(np.cos(path[:, 2] - poses[:, 2]), 1.0, atol=1e-6)
    # the same episode's instantaneous features (the state's root velocity), integrated the same way
    poses_v, x_v, _ = _walk("vel90")
    assert np.allclose(poses_v, poses)  # the feature set does not change the simulation
    assert np.array_equal(np.delete(x_v, [0, 2, 4], 1), np.delete(x, [0, 2, 4], 1))
    rm_v = root_motion(x_v, "vel90")[:, None].astype(np.float64)
    path_v = decoded_root_path(rm_v, dt, False, poses[0][None])[:, 0]
    assert np.abs(path_v[:, :2] - poses[:, :2]).max() > 10 * np.abs(path[:, :2] - poses[:, :2]).max()


def test_collect_refuses_a_step_window_other_than_the_model_step(tmp_path):
    from dishctl.latent.collect import collect
    from dishctl.latent.config import CollectConfig

    cfg = CollectConfig(episodes=1, episode_seconds=1.0, feature_set="vel90_step", workers=1)
    with pytest.raises(ConfigError, match="root_motion_steps"):  # before any policy is loaded
        collect(tmp_path / "r.h5", cfg, None, EnvConfig(root_motion_steps=2))
    assert not (tmp_path / "r.h5").exists()


def test_step_mean_equals_the_mean_velocity_over_the_step():
    # a straight walk at 1 m/s turning at 0.5 rad/s: the chord over the step, in the end frame
    dt, w, v = 0.1, 0.5, 1.0
    p0 = np.array([0.0, 0.0, 0.0])
    yaw1 = w * dt
    chord = 2 * v / w * math.sin(w * dt / 2)
    p1 = np.array([chord * math.cos(yaw1 / 2), chord * math.sin(yaw1 / 2), yaw1])
    fwd, left, rate = step_root_motion(p0, p1, dt)
    assert rate == pytest.approx(w)
    assert math.hypot(fwd, left) * dt == pytest.approx(chord)
    assert left < 0  # the chord points half the turn to the right of the end heading
