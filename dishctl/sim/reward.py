"""Imitation rewards, computed once per control step against the task's own reference clip.

'dish' (the paper's appendix, Sec. "Training Low-level Policy"):
    r = 0.3 r_root + 0.2 r_pose + 0.15 r_vel + 0.15 r_ee + 0.2 r_com
    r_root = exp(-0.5 |dp_r|^2 - 0.5 |dv_r|^2 - 0.5 |dq_r|^2 - 0.05 |dw_r|^2)
    r_pose = exp(-2 sum_j |dq_j|^2)        r_vel = exp(-0.1 sum_j |dw_j|^2)
    r_ee   = exp(-40 sum_e |dp_e|^2)       r_com = exp(-|dv_com|^2)
  with root (pelvis = base) world position, velocity, orientation (|dq| = rotation angle between
  the two orientations) and angular velocity; j over the 12 actuated joints (local rotation angle
  of q_sim^-1 q_ref, revolute angle difference; local angular velocities); e over hands and feet
  (by default relative to the root in each character's heading frame, as DeepMimic's
  cSceneImitate; config ee_frame='world' uses world positions); COM velocity in the world.
'deepmimic': pybullet's port (humanoid_stable_pd.getReward, useComReward=False): DeepMimic's
  joint-weighted pose/velocity errors, mean end-effector error, composite root error, weights
  0.5/0.05/0.15/0.2 normalised; offered so a policy can be compared with the port like for like.
"""

from __future__ import annotations

import math

import numpy as np

from dishctl.sim import layout

W_DISH = {"root": 0.3, "pose": 0.2, "vel": 0.15, "ee": 0.15, "com": 0.2}

_REV_COORDS = layout.JOINT_OFFSETS[layout.REVOLUTE]
_DM_W = layout.DEEPMIMIC_JOINT_WEIGHTS[layout.JOINT_INDICES]  # (12,)
# Start of each joint's block in the 28-D joint velocity vector (for np.add.reduceat).
_VEL_OFFSETS = np.concatenate([[0], np.cumsum(np.where(layout.JOINT_DOFS == 4, 3, 1))[:-1]])
_SPH = layout.SPHERICAL


def _sq(d: np.ndarray) -> float:
    """Squared norm of a 1-D array."""
    return float(d @ d)


def _rot_angle(q0: np.ndarray, q1: np.ndarray) -> float:
    """Angle [0, pi] of the rotation between unit quaternions: 2 atan2(|v|, |w|) of q1 q0^-1, where
    |w| = |q0 . q1| and |v| = sqrt(1 - w^2)."""
    d = min(abs(float(q0 @ q1)), 1.0)
    return 2.0 * math.atan2(math.sqrt(1.0 - d * d), d)


def joint_errors(joints_sim, joints_ref, jvel_sim, jvel_ref) -> tuple[np.ndarray, np.ndarray]:
    """Per-joint squared rotation errors (12,) and squared velocity errors (12,)."""
    # Per-joint sums of the coordinate products: for a spherical joint, q_sim . q_ref.
    pose = np.add.reduceat(joints_sim * joints_ref, layout.JOINT_OFFSETS)  # (12,)
    d = np.minimum(np.abs(pose[_SPH]), 1.0)
    pose[_SPH] = (2.0 * np.arctan2(np.sqrt(1.0 - d * d), d)) ** 2
    pose[layout.REVOLUTE] = (joints_sim[_REV_COORDS] - joints_ref[_REV_COORDS]) ** 2
    dv = jvel_sim - jvel_ref
    vel = np.add.reduceat(dv * dv, _VEL_OFFSETS)
    return pose, vel


#: The velocity scales of DeepMimic's reward (SceneImitate.cpp, CalcRewardImitate): the root term's
#: velocity error enters as 5 x 0.01 |dv|^2, the COM term is exp(-10 |dv_com|^2).
DEEPMIMIC_VEL_SCALES = {"root_vel": 0.05, "com_vel": 10.0}
PAPER_VEL_SCALES = {"root_vel": 0.5, "com_vel": 1.0}


def dish_reward(
    root_pos, root_orn, root_vel, root_ang_vel, joints, joint_vel, ee, com_vel,
    ref_root_pos, ref_root_orn, ref_root_vel, ref_root_ang_vel, ref_joints, ref_joint_vel, ref_ee, ref_com_vel,
    root_vel_scale: float = 0.5, com_vel_scale: float = 1.0,
) -> tuple[float, dict[str, float]]:  # fmt: skip
    """The paper's imitation reward; returns (r, {'root','pose','vel','ee','com'} terms in [0, 1]).
    root_vel_scale / com_vel_scale: the velocity errors' scales (the paper's 0.5 and 1; DeepMimic's
    0.05 and 10 under EnvConfig.reward 'dish_dmvel')."""
    # Only the sums over joints are needed here: sum_j |dq_j|^2 and sum_j |dw_j|^2.
    d = np.minimum(np.abs(np.add.reduceat(joints * ref_joints, layout.JOINT_OFFSETS)[_SPH]), 1.0)
    ang = 2.0 * np.arctan2(np.sqrt(1.0 - d * d), d)  # (8,) spherical joint rotation errors
    dr = joints[_REV_COORDS] - ref_joints[_REV_COORDS]  # (4,) revolute angle errors
    dv = joint_vel - ref_joint_vel
    d_ee = (ee - ref_ee).ravel()
    d_root = (
        0.5 * _sq(root_pos - ref_root_pos)
        + root_vel_scale * _sq(root_vel - ref_root_vel)
        + 0.5 * _rot_angle(root_orn, ref_root_orn) ** 2
        + 0.05 * _sq(root_ang_vel - ref_root_ang_vel)
    )
    terms = {
        "root": math.exp(-d_root),
        "pose": math.exp(-2.0 * (float(ang @ ang) + float(dr @ dr))),
        "vel": math.exp(-0.1 * float(dv @ dv)),
        "ee": math.exp(-40.0 * float(d_ee @ d_ee)),
        "com": math.exp(-com_vel_scale * _sq(com_vel - ref_com_vel)),
    }
    return sum(W_DISH[k] * v for k, v in terms.items()), terms


def deepmimic_reward(
    root_pos, root_orn, root_vel, root_ang_vel, joints, joint_vel, ee, com_vel,
    ref_root_pos, ref_root_orn, ref_root_vel, ref_root_ang_vel, ref_joints, ref_joint_vel, ref_ee, ref_com_vel,
) -> tuple[float, dict[str, float]]:  # fmt: skip
    """pybullet's DeepMimic port reward (ee: world link COM positions, (4, 3))."""
    pose_e, vel_e = joint_errors(joints, ref_joints, joint_vel, ref_joint_vel)
    w_root = layout.DEEPMIMIC_JOINT_WEIGHTS[0]
    rot2 = _rot_angle(root_orn, ref_root_orn) ** 2
    angv2 = float(np.sum((root_ang_vel - ref_root_ang_vel) ** 2))
    pose_err = w_root * rot2 + float(_DM_W @ pose_e)
    vel_err = w_root * angv2 + float(_DM_W @ vel_e)
    ee_err = float(np.mean(np.sum((ee - ref_ee) ** 2, axis=-1)))
    root_err = (
        float(np.sum((root_pos - ref_root_pos) ** 2)) + 0.1 * rot2
        + 0.01 * float(np.sum((root_vel - ref_root_vel) ** 2)) + 0.001 * angv2
    )  # fmt: skip
    terms = {
        "root": math.exp(-5.0 * root_err),
        "pose": math.exp(-2.0 * pose_err),
        "vel": math.exp(-0.1 * vel_err),
        "ee": math.exp(-40.0 * ee_err),
        "com": math.exp(-10.0 * 0.1 * float(np.sum((com_vel - ref_com_vel) ** 2))),
    }
    w = {"pose": 0.5, "vel": 0.05, "ee": 0.15, "root": 0.2}
    total = sum(w.values())
    return sum(w[k] * terms[k] for k in w) / total, terms
