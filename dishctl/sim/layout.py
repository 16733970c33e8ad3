"""DeepMimic's humanoid layout: joints, state and action vectors, PD gains, torque limits.

Facts from DeepMimic's `humanoid3d` character and controller files as pybullet's port encodes them
(`pybullet_envs/deep_mimic/env/humanoid_stable_pd.py`, `pybullet_deep_mimic_env.py`) and
`data/args/train_humanoid3d_walk_args.txt`.

Body / link indices are pybullet link indices of `humanoid/humanoid.urdf` loaded with
URDF_MAINTAIN_LINK_ORDER: the multibody base (-1) is a massless dummy; link 0 is the root (pelvis)
joined to the base by a fixed joint; links 8 and 14 are the wrists (fixed joints).

Action a (36,): for each of the 12 actuated joints in DeepMimic order, a spherical joint takes
(angle, axis_x, axis_y, axis_z) — an axis-angle PD target in the parent frame — and a revolute joint
(knee, elbow) takes one angle. DeepMimic's actor works in normalised units
a_norm = (a + ACTION_OFFSET) * ACTION_SCALE, i.e. a = a_norm / ACTION_SCALE - ACTION_OFFSET
(DeepMimic's Normalizer with mean = -offset, std = 1/scale). ACTION_LOW / ACTION_HIGH are DeepMimic's
action bounds (cCtCtrlUtil::BuildBoundsPDSpherical / ...Revolute) in raw units; the actor's
bound loss keeps its mean inside them.

State s (197,) (cf. `dishctl.sim.kinematics.build_state`):
  s[0]            phase in [0, 1) of the reference clip
  s[1]            root (base) height
  s[2:107]        15 links x (COM position (3) relative to the root, quaternion (w, x, y, z), w >= 0),
                  in the heading frame (rotation about +y that takes the root's forward x axis to +x)
  s[107:197]      15 links x (COM linear velocity (3), angular velocity (3)) in the heading frame
DeepMimic normalises s with a learned mean/std except the phase, which has a fixed offset/scale.
"""

from __future__ import annotations

import numpy as np

N_LINKS = 15
STATE_SIZE = 197
ACTION_SIZE = 36
POSE_SIZE = 43  # root position (3) + root quaternion (4) + joint coordinates (36)

LINK_NAMES = (
    "root", "chest", "neck",
    "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow", "right_wrist",
    "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow", "left_wrist",
)  # fmt: skip
ROOT_LINK = 0

# The 12 actuated joints in DeepMimic order (= order of the action and of the pose vector).
JOINT_NAMES = (
    "chest", "neck", "right_hip", "right_knee", "right_ankle", "right_shoulder", "right_elbow",
    "left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow",
)  # fmt: skip
JOINT_INDICES = np.array([1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13])
# 4: spherical (quaternion in the pose, axis-angle in the action), 1: revolute.
JOINT_DOFS = np.array([4, 4, 4, 1, 4, 4, 1, 4, 1, 4, 4, 1])
SPHERICAL = np.flatnonzero(JOINT_DOFS == 4)  # indices into JOINT_NAMES
REVOLUTE = np.flatnonzero(JOINT_DOFS == 1)
# Start of each joint's block in the 36-D action / joint-coordinate vector.
JOINT_OFFSETS = np.concatenate([[0], np.cumsum(JOINT_DOFS)[:-1]])
# Index arrays to pull (angle, axis) of every spherical joint and the angle of every revolute one.
ACTION_SPH_ANGLE = JOINT_OFFSETS[SPHERICAL]
ACTION_SPH_AXIS = JOINT_OFFSETS[SPHERICAL][:, None] + np.arange(1, 4)[None, :]
ACTION_REV_ANGLE = JOINT_OFFSETS[REVOLUTE]

# Stable-PD gains and torque limits per actuated joint (humanoid3d_ctrl.txt; kd = kp / 10).
KP = np.array([1000.0, 100.0, 500.0, 500.0, 400.0, 400.0, 300.0, 500.0, 500.0, 400.0, 400.0, 300.0])
KD = np.array([100.0, 10.0, 50.0, 50.0, 40.0, 40.0, 30.0, 50.0, 50.0, 40.0, 40.0, 30.0])
MAX_FORCE = np.array([200.0, 50.0, 200.0, 150.0, 90.0, 100.0, 60.0, 200.0, 150.0, 90.0, 100.0, 60.0])

# Hands and feet (DeepMimic's end effectors).
END_EFFECTORS = np.array([5, 8, 11, 14])
# Links whose contact with the ground is a fall (every link but the feet).
FALL_CONTACT_BODIES = (0, 1, 2, 3, 4, 6, 7, 8, 9, 10, 12, 13, 14)
# DeepMimic's per-joint weights (cSceneImitate, indexed by link), used by the 'deepmimic' reward.
DEEPMIMIC_JOINT_WEIGHTS = np.array(
    [0.20833, 0.10416, 0.0625, 0.10416, 0.0625, 0.041666666666666671, 0.0625, 0.0416, 0.0,
     0.10416, 0.0625, 0.0416, 0.0625, 0.0416, 0.0]
)  # fmt: skip

ACTION_OFFSET = np.array(
    [0.0, 0.0, 0.0, -0.2, 0.0, 0.0, 0.0, -0.2, 0.0, 0.0, 0.0, -0.2, 1.57, 0.0, 0.0, 0.0, -0.2, 0.0,
     0.0, 0.0, -0.2, -1.57, 0.0, 0.0, 0.0, -0.2, 1.57, 0.0, 0.0, 0.0, -0.2, 0.0, 0.0, 0.0, -0.2, -1.57]
)  # fmt: skip
ACTION_SCALE = np.array(
    [0.20833333333333, 1.0, 1.0, 1.0, 0.25, 1.0, 1.0, 1.0, 0.12077294685990, 1.0, 1.0, 1.0,
     0.159235668789, 0.159235668789, 1.0, 1.0, 1.0, 0.079617834394, 1.0, 1.0, 1.0, 0.159235668789,
     0.120772946859, 1.0, 1.0, 1.0, 0.159235668789, 0.159235668789, 1.0, 1.0, 1.0, 0.107758620689,
     1.0, 1.0, 1.0, 0.159235668789]
)  # fmt: skip
ACTION_LOW = np.array(
    [-4.8, -1.0, -1.0, -1.0, -4.0, -1.0, -1.0, -1.0, -7.78, -1.0, -1.0, -1.0, -7.85, -6.28, -1.0,
     -1.0, -1.0, -12.56, -1.0, -1.0, -1.0, -4.71, -7.78, -1.0, -1.0, -1.0, -7.85, -6.28, -1.0, -1.0,
     -1.0, -8.46, -1.0, -1.0, -1.0, -4.71]
)  # fmt: skip
ACTION_HIGH = np.array(
    [4.8, 1.0, 1.0, 1.0, 4.0, 1.0, 1.0, 1.0, 8.78, 1.0, 1.0, 1.0, 4.71, 6.28, 1.0, 1.0, 1.0,
     12.56, 1.0, 1.0, 1.0, 7.85, 8.78, 1.0, 1.0, 1.0, 4.71, 6.28, 1.0, 1.0, 1.0, 10.1, 1.0, 1.0,
     1.0, 7.85]
)  # fmt: skip

# DeepMimic's fixed state normalisation: only the phase has a fixed offset/scale (group -1 = none);
# everything else is normalised by running statistics (group 0).
STATE_OFFSET = np.zeros(STATE_SIZE)
STATE_OFFSET[0] = -0.5
STATE_SCALE = np.ones(STATE_SIZE)
STATE_SCALE[0] = 2.0
STATE_NORM_GROUPS = np.zeros(STATE_SIZE, dtype=np.int64)
STATE_NORM_GROUPS[0] = -1

# Slices of the state vector.
STATE_PHASE = 0
STATE_ROOT_HEIGHT = 1
STATE_POSE = slice(2, 2 + 7 * N_LINKS)  # (15, 7): pos (3), quat (w, x, y, z)
STATE_VEL = slice(2 + 7 * N_LINKS, STATE_SIZE)  # (15, 6): linear (3), angular (3)

# Offset of the root link's COM from the base frame in the root frame (URDF inertial origin x 0.25).
ROOT_COM_OFFSET = np.array([0.0, 0.28 * 0.25, 0.0])
GLOBAL_SCALING = 0.25
URDF = "humanoid/humanoid.urdf"


def action_to_targets(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PD targets from a raw action a (36,): spherical quaternions (8, 4) xyzw and revolute angles (4,).

    DeepMimic normalises each axis (a zero axis gives the identity target).
    """
    axis = a[ACTION_SPH_AXIS]  # (8, 3)
    half = 0.5 * a[ACTION_SPH_ANGLE]  # (8,)
    n = np.sqrt(np.einsum("ij,ij->i", axis, axis))
    ok = n > 1e-12
    if ok.all():  # the usual case, without the masking temporaries (same values)
        k = np.sin(half) / n
    else:
        k = np.where(ok, np.sin(half) / np.where(ok, n, 1.0), 0.0)
    q = np.empty((len(SPHERICAL), 4))
    np.multiply(axis, k[:, None], out=q[:, :3])
    q[:, 3] = np.cos(half)
    return q, a[ACTION_REV_ANGLE]


def action_from_pose(joint_coords: np.ndarray) -> np.ndarray:
    """The raw action (36,) whose PD targets are the joint coordinates (36,) of a pose (quaternions xyzw)."""
    from dishctl.sim._quat import quat_log

    a = np.zeros(ACTION_SIZE)
    for _k, (off, dof) in enumerate(zip(JOINT_OFFSETS, JOINT_DOFS)):
        if dof == 4:
            r = quat_log(joint_coords[off : off + 4])
            angle = float(np.linalg.norm(r))
            a[off] = angle
            a[off + 1 : off + 4] = r / angle if angle > 1e-12 else np.array([1.0, 0.0, 0.0])
        else:
            a[off] = joint_coords[off]
    return a
