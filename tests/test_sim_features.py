"""Feature sets, root motion indices/signs, layout round trips."""

import math

import numpy as np
import pytest

from dishctl.errors import ConfigError
from dishctl.sim import layout
from dishctl.sim.features import (
    FEATURE_SETS,
    features_from_state,
    n_features,
    planar_pose,
    root_motion,
    root_motion_index,
    root_motion_sign,
)
from dishctl.sim.kinematics import build_state


def test_feature_sets():
    assert n_features("vel90") == 90 and n_features("full197") == 197
    s = np.arange(197.0)
    assert np.array_equal(features_from_state(s, "vel90"), np.arange(107.0, 197.0))
    assert features_from_state(np.stack([s, s]), "full197").shape == (2, 197)
    for name in FEATURE_SETS:
        idx, sign = root_motion_index(name), root_motion_sign(name)
        assert np.array_equal(FEATURE_SETS[name][idx], [107, 109, 111]) and np.array_equal(sign, [1, -1, 1])
    with pytest.raises(ConfigError):
        n_features("nope")


def test_root_motion_of_a_known_motion():
    """A character facing yaw = 30 deg, walking forward at 1 m/s, sidestepping left at 0.2 m/s and
    turning left at 0.5 rad/s reads back exactly that from its state."""
    yaw = math.radians(30)
    orn = np.array([0.0, math.sin(yaw / 2), 0.0, math.cos(yaw / 2)])
    fwd = np.array([math.cos(yaw), 0.0, -math.sin(yaw)])  # world x-z of heading (cos, sin) in (X, Y)
    left = np.array([-math.sin(yaw), 0.0, -math.cos(yaw)])
    v = 1.0 * fwd + 0.2 * left
    link_pos = np.zeros((15, 3))
    link_orn = np.tile(orn, (15, 1))
    link_vel = np.tile(v, (15, 1))
    link_w = np.tile([0.0, 0.5, 0.0], (15, 1))
    s = build_state(0.0, np.array([2.0, 0.9, 3.0]), orn, link_pos, link_orn, link_vel, link_w)
    assert np.allclose(root_motion(features_from_state(s, "vel90"), "vel90"), [1.0, 0.2, 0.5])
    X, Y, yaw_read = planar_pose(np.array([2.0, 0.9, 3.0]), orn)
    assert (X, Y) == (2.0, -3.0) and yaw_read == pytest.approx(yaw)
    # heading-frame link quaternions are the identity when every link has the root's orientation
    assert np.allclose(s[2:107].reshape(15, 7)[:, 3:7], [1, 0, 0, 0])


def test_action_layout_round_trip():
    assert layout.ACTION_OFFSET.shape == layout.ACTION_SCALE.shape == layout.ACTION_LOW.shape == (36,)
    assert np.all(layout.ACTION_LOW < layout.ACTION_HIGH)
    rng = np.random.default_rng(0)
    joints = np.zeros(36)
    for off, d in zip(layout.JOINT_OFFSETS, layout.JOINT_DOFS):
        if d == 4:
            q = rng.normal(size=4)
            joints[off : off + 4] = np.sign(q[3]) * q / np.linalg.norm(q)
        else:
            joints[off] = rng.uniform(-2, 0)
    a = layout.action_from_pose(joints)
    q, rev = layout.action_to_targets(a)
    sph = layout.JOINT_OFFSETS[layout.SPHERICAL][:, None] + np.arange(4)
    assert np.allclose(np.abs(np.sum(q * joints[sph], axis=1)), 1.0)
    assert np.allclose(rev, joints[layout.JOINT_OFFSETS[layout.REVOLUTE]])
