"""Humanoid kinematics: loading the character, the 197-D state, and reference kinematics of clips.

`ReferenceMotion` evaluates a clip's reference at any time t >= 0 (looping with cycle transforms):
root pose and velocity, joint coordinates and velocities, every link's COM position, orientation,
linear and angular velocity, link-frame (joint) positions, end effectors, centre of mass and its
velocity. The forward kinematics is done once per clip and process: the exact (slerp) pose is
evaluated on a dense grid (`grid_per_frame` samples per key-frame segment, both ends included, so
key frames are grid points and segment-constant velocities stay exact) and pushed through pybullet's
FK in a private DIRECT client; at run time a query is a linear blend of two grid rows
(quaternions renormalised) plus a rigid cycle transform — no pybullet call, a few microseconds.
With 40 samples per 1/30 s segment the blend error of link positions is below 1e-5 m.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pybullet as pb

from dishctl.sim import layout
from dishctl.sim._quat import heading, quat_about_y, quat_mul, quat_normalize, quat_rotate
from dishctl.sim.clips import (
    JOINT_VEL_DOFS,
    JOINT_VEL_OFFSETS,
    Clip,
    CycleTransform,
    cycle_step,
    load_clip,
)

N_L = layout.N_LINKS
LINKS = list(range(N_L))
_XZ = np.array([1.0, 0.0, 1.0])


# ----------------------------------------------------------------------------- the character
def load_humanoid(client: int, self_collision: bool = True, friction: float = 0.9) -> int:
    """Load the DeepMimic humanoid as pybullet's port does (y-up, scale 0.25, link order kept,
    self-collision except between parent/child), with damping off, friction 0.9 and the default
    joint motors disabled (force 0) so that only the stable-PD torques act."""
    import pybullet_data

    pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    flags = pb.URDF_MAINTAIN_LINK_ORDER
    if self_collision:
        flags |= pb.URDF_USE_SELF_COLLISION | pb.URDF_USE_SELF_COLLISION_EXCLUDE_ALL_PARENTS
    body = pb.loadURDF(
        layout.URDF, [0, 0.889540259, 0], globalScaling=layout.GLOBAL_SCALING, useFixedBase=False,
        flags=flags, physicsClientId=client,
    )  # fmt: skip
    for j in range(-1, N_L):
        pb.changeDynamics(body, j, lateralFriction=friction, physicsClientId=client)
    pb.changeDynamics(body, -1, linearDamping=0, angularDamping=0, physicsClientId=client)
    for j, _dof in zip(layout.JOINT_INDICES, layout.JOINT_DOFS):
        j = int(j)
        pb.setJointMotorControl2(
            body, j, pb.POSITION_CONTROL, targetPosition=0, positionGain=0, targetVelocity=0, force=0,
            physicsClientId=client,
        )  # fmt: skip
        pb.setJointMotorControlMultiDof(
            body, j, pb.POSITION_CONTROL, targetPosition=[0, 0, 0, 1], targetVelocity=[0, 0, 0],
            positionGain=0, velocityGain=1, force=[0, 0, 0], physicsClientId=client,
        )  # fmt: skip
    return body


def link_masses(client: int, body: int) -> np.ndarray:
    """(16,) masses of the base (index 0) and links 0..14."""
    return np.array([pb.getDynamicsInfo(body, j, physicsClientId=client)[0] for j in range(-1, N_L)])


def joint_lists(joints: np.ndarray, joint_vel: np.ndarray | None = None):
    """Per-joint lists for resetJointStatesMultiDof from (36,) coordinates and (28,) velocities."""
    pos = [joints[o : o + d].tolist() for o, d in zip(layout.JOINT_OFFSETS, layout.JOINT_DOFS)]
    if joint_vel is None:
        return pos, None
    vel = [joint_vel[o : o + d].tolist() for o, d in zip(JOINT_VEL_OFFSETS, JOINT_VEL_DOFS)]
    return pos, vel


def set_pose(client, body, root_pos, root_orn, joints, root_vel, root_ang_vel, joint_vel) -> None:
    """Teleport the character to a pose with velocities (root in world frame, joints as in clips.py)."""
    pb.resetBasePositionAndOrientation(body, list(root_pos), list(root_orn), physicsClientId=client)
    pb.resetBaseVelocity(body, list(root_vel), list(root_ang_vel), physicsClientId=client)
    pos, vel = joint_lists(np.asarray(joints), np.asarray(joint_vel))
    pb.resetJointStatesMultiDof(body, layout.JOINT_INDICES.tolist(), pos, vel, physicsClientId=client)


def read_links(client: int, body: int) -> np.ndarray:
    """(15, 16) per link: COM position (3), COM orientation xyzw (4), link-frame position (3),
    COM linear velocity (3), angular velocity (3), world frame — one batched pybullet call."""
    ls = pb.getLinkStates(body, LINKS, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=client)
    return np.array([s[0] + s[1] + s[4] + s[6] + s[7] for s in ls])


# ----------------------------------------------------------------------------- the state
def _rot_y(v: np.ndarray, c: float, s: float) -> np.ndarray:
    """Rotate vectors (..., 3) about +y by the angle with cos c and sin s (one matrix product)."""
    return v @ np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


def heading_of(q) -> float:
    """DeepMimic heading of one root quaternion xyzw (see _quat.heading), scalar maths."""
    x, y, z, w = q
    return math.atan2(2.0 * (w * y - x * z), 1.0 - 2.0 * (y * y + z * z))


def _qmul_y(a_y: float, a_w: float, q: np.ndarray) -> np.ndarray:
    """(0, a_y, 0, a_w) * q for quaternions q (..., 4): a rotation about +y applied to q."""
    return q @ np.array([[a_w, 0.0, -a_y, 0.0], [0.0, a_w, 0.0, -a_y], [a_y, 0.0, a_w, 0.0], [0.0, a_y, 0.0, a_w]])


def build_state(phase, root_pos, root_orn, link_pos, link_orn, link_vel, link_ang_vel) -> np.ndarray:
    """DeepMimic's 197-D state (cCtController / pybullet port getState), float64.

    Heading frame: rotation about +y by -heading(root_orn); positions relative to the base position
    (so s[1], the root height, is the base height); link quaternions as (w, x, y, z) with w >= 0.
    Shapes: root_pos (3,), root_orn (4,), link_* (15, 3) / (15, 4).
    """
    h = heading_of(root_orn)
    c, s = math.cos(h), math.sin(h)  # rotation by -h: cos(-h) = c, sin(-h) = -s
    out = np.empty(layout.STATE_SIZE)
    out[0] = phase
    out[1] = root_pos[1]
    Ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # rotation by -h, acting on rows
    R = np.concatenate([link_pos - root_pos, link_vel, link_ang_vel]) @ Ry  # (45, 3)
    pose = out[layout.STATE_POSE].reshape(N_L, 7)  # views into out
    pose[:, 0:3] = R[:N_L]
    out[layout.STATE_VEL].reshape(N_L, 2, 3)[:] = R[N_L:].reshape(2, N_L, 3).transpose(1, 0, 2)
    sh, ch = math.sin(0.5 * h), math.cos(0.5 * h)
    # (0, -sh, 0, ch) * q, reordered to (w, x, y, z)
    q = link_orn @ np.array([[0.0, ch, 0.0, sh], [sh, 0.0, ch, 0.0], [0.0, -sh, 0.0, ch], [ch, 0.0, -sh, 0.0]])
    q[q[:, 0] < 0.0] *= -1.0
    pose[:, 3:7] = q
    return out


def state_from_links(phase: float, root_pos: np.ndarray, root_orn, L: np.ndarray, h: float) -> np.ndarray:
    """build_state for the env's fast path: the same arithmetic (bit for bit: same matrix products on
    arrays of the same shapes and layouts), with the link data taken from the (15, 16) array of
    `read_links` (COM pos 0:3, orn 3:7, link-frame pos 7:10, lin vel 10:13, ang vel 13:16) and the
    heading h = heading_of(root_orn) given by the caller (it is needed for the reward too)."""
    c, s = math.cos(h), math.sin(h)
    out = np.empty(layout.STATE_SIZE)
    out[0] = phase
    out[1] = root_pos[1]
    X = np.empty((3 * N_L, 3))  # (45, 3) = concatenate([link_pos - root_pos, link_vel, link_ang_vel])
    X[:N_L] = L[:, 0:3] - root_pos
    X[N_L : 2 * N_L] = L[:, 10:13]
    X[2 * N_L :] = L[:, 13:16]
    R = X @ np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # (45, 3)
    pose = out[layout.STATE_POSE].reshape(N_L, 7)
    pose[:, 0:3] = R[:N_L]
    out[layout.STATE_VEL].reshape(N_L, 2, 3)[:] = R[N_L:].reshape(2, N_L, 3).transpose(1, 0, 2)
    sh, ch = math.sin(0.5 * h), math.cos(0.5 * h)
    q = L[:, 3:7] @ np.array([[0.0, ch, 0.0, sh], [sh, 0.0, ch, 0.0], [0.0, -sh, 0.0, ch], [ch, 0.0, -sh, 0.0]])
    q[q[:, 0] < 0.0] *= -1.0
    pose[:, 3:7] = q
    return out


def ee_relative(root_pos: np.ndarray, root_orn: np.ndarray, ee_pos: np.ndarray) -> np.ndarray:
    """End-effector positions (4, 3) relative to the root horizontally, in the heading frame, with
    their absolute height (DeepMimic's end-effector reward on flat ground)."""
    h = heading_of(root_orn)
    d = ee_pos - root_pos * _XZ
    return _rot_y(d, math.cos(h), -math.sin(h))


# ----------------------------------------------------------------------------- reference motion
# Row layout of the reference grid.
_P = 32  # positions: base (1), link COM (15), link frame (15), COM (1)
_V = 33  # vectors: root vel, root ang vel, link lin vel (15), link ang vel (15), COM vel
_Q = 16  # quaternions: root, links (15)
_P0, _V0 = 0, 3 * _P
_Q0 = _V0 + 3 * _V
_J0 = _Q0 + 4 * _Q
_NJ = 36 + 28 + 12  # joint coords, joint velocities, ee relative (4, 3)
ROW = _J0 + _NJ
_SPH_COORDS = layout.JOINT_OFFSETS[layout.SPHERICAL][:, None] + np.arange(4)[None, :]
# Row indices used by the reward fast path.
_EE_P_ROWS = np.concatenate(
    [np.arange(3)]
    + [_P0 + 3 * (1 + e) + np.arange(3) for e in layout.END_EFFECTORS]
    + [_P0 + 3 * (16 + e) + np.arange(3) for e in layout.END_EFFECTORS]
)
_ROOT_V_ROWS = np.concatenate([_V0 + np.arange(6), _V0 + 96 + np.arange(3)])
_PV_ROWS = np.concatenate([_EE_P_ROWS, _ROOT_V_ROWS])  # (36,): 9 points then 3 vectors


@dataclass
class RefFrame:
    """Reference kinematics at one time (world frame after cycle/episode transforms)."""

    phase: float
    root_pos: np.ndarray  # (3,) base position
    root_orn: np.ndarray  # (4,)
    root_vel: np.ndarray  # (3,)
    root_ang_vel: np.ndarray  # (3,)
    joints: np.ndarray  # (36,)
    joint_vel: np.ndarray  # (28,)
    link_pos: np.ndarray  # (15, 3) COM
    link_orn: np.ndarray  # (15, 4)
    link_frame_pos: np.ndarray  # (15, 3) joint positions
    link_vel: np.ndarray  # (15, 3)
    link_ang_vel: np.ndarray  # (15, 3)
    com_pos: np.ndarray  # (3,)
    com_vel: np.ndarray  # (3,)
    ee_rel: np.ndarray  # (4, 3) see ee_relative

    @property
    def ee_pos(self) -> np.ndarray:
        return self.link_frame_pos[layout.END_EFFECTORS]

    def state(self) -> np.ndarray:
        return build_state(
            self.phase, self.root_pos, self.root_orn, self.link_pos, self.link_orn, self.link_vel, self.link_ang_vel
        )


@lru_cache(maxsize=16)
def _reference_grid(path: str, grid_per_frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense grid (N-1, m+1, ROW) of the clip's first cycle via pybullet FK, and the link masses."""
    clip = load_clip(path)
    m = grid_per_frame
    client = pb.connect(pb.DIRECT)
    try:
        body = load_humanoid(client, self_collision=False)
        masses = link_masses(client, body)
        G = np.zeros((clip.n_frames - 1, m + 1, ROW))
        for f in range(clip.n_frames - 1):
            rv, rw, jv = clip.root_vel[f], clip.root_ang_vel[f], clip.joint_vel[f]
            for j in range(m + 1):
                p, q, joints = clip.pose(f, j / m)
                set_pose(client, body, p, q, joints, rv, rw, jv)
                L = read_links(client, body)  # (15, 16)
                # The base (mass 1e-4) moves with the root; include it for an exact COM.
                com = (masses[0] * p + masses[1:] @ L[:, 0:3]) / masses.sum()
                com_v = (masses[0] * rv + masses[1:] @ L[:, 10:13]) / masses.sum()
                row = G[f, j]
                row[_P0 : _P0 + 3 * _P] = np.concatenate([p, L[:, 0:3].ravel(), L[:, 7:10].ravel(), com])
                row[_V0 : _V0 + 3 * _V] = np.concatenate([rv, rw, L[:, 10:13].ravel(), L[:, 13:16].ravel(), com_v])
                row[_Q0 : _Q0 + 4 * _Q] = np.concatenate([q, L[:, 3:7].ravel()])
                ee = ee_relative(p, q, L[layout.END_EFFECTORS, 7:10])
                row[_J0:] = np.concatenate([joints, jv, ee.ravel()])
            # Keep quaternion signs continuous along the segment so blending two rows is valid.
            Q = G[f, :, _Q0 : _Q0 + 4 * _Q].reshape(m + 1, _Q, 4)
            for j in range(1, m + 1):
                flip = np.sum(Q[j] * Q[j - 1], axis=-1) < 0.0
                Q[j, flip] *= -1.0
            G[f, :, _Q0 : _Q0 + 4 * _Q] = Q.reshape(m + 1, 4 * _Q)
    finally:
        pb.disconnect(client)
    G.setflags(write=False)
    return G, masses


class ReferenceMotion:
    """A clip's reference kinematics at any time t >= 0 (t = 0 is the clip's first frame).

    Looping: cycle c = floor(t / T_cycle) is the first cycle moved by `CycleTransform` c times
    (see clips.cycle_step); a non-looping clip holds its last frame. `placement` moves the whole
    reference rigidly (used to start an episode at a chosen planar pose).
    """

    def __init__(self, clip: Clip | str, grid_per_frame: int = 40, loop_heading: bool = True):
        self.clip = load_clip(clip) if isinstance(clip, str) else clip
        self.grid_per_frame = int(grid_per_frame)
        self.G, self.masses = _reference_grid(self.clip.path, self.grid_per_frame)
        self.step = cycle_step(self.clip, loop_heading)
        self._powers = [CycleTransform.identity()]
        self.cycle_time = self.clip.cycle_time
        self._times = self.clip.times.tolist()
        self._durations = self.clip.durations.tolist()
        self._last_seg = self.clip.n_frames - 2

    def cycle_transform(self, c: int) -> CycleTransform:
        if c < 0:
            raise ValueError("reference times must be >= 0")
        while len(self._powers) <= c:
            self._powers.append(self.step.compose(self._powers[-1]))
        return self._powers[c]

    def phase(self, t: float) -> float:
        ph = math.fmod(t / self.cycle_time, 1.0)
        return ph + 1.0 if ph < 0 else ph

    def _row(self, t: float) -> tuple[np.ndarray, int]:
        T = self.cycle_time
        c = int(math.floor(t / T))
        tl = t - c * T
        if not self.clip.loop and c >= 1:
            c, tl = 0, T
        f = min(max(bisect.bisect_right(self._times, tl) - 1, 0), self._last_seg)
        frac = min(max((tl - self._times[f]) / self._durations[f], 0.0), 1.0)
        u = frac * self.grid_per_frame
        j = min(int(u), self.grid_per_frame - 1)
        w = u - j
        G = self.G[f]
        return G[j] + w * (G[j + 1] - G[j]), c

    def _transform(self, c: int, placement: CycleTransform | None) -> CycleTransform:
        tr = self.cycle_transform(c)
        return tr if placement is None else placement.compose(tr)

    def targets(self, t: float, placement: CycleTransform | None = None) -> tuple:
        """Fast path for the reward at time t: (root_pos, root_orn, root_vel, root_ang_vel, com_vel,
        joints (36,), joint_vel (28,), ee_rel (4, 3), ee_frame_world (4, 3), ee_com_world (4, 3))."""
        row, c = self._row(t)
        tr = self._transform(c, placement)
        cy, sy = math.cos(tr.yaw), math.sin(tr.yaw)
        # One product for the 9 points (base, ee COM (4), ee frame (4)) and the 3 vectors (root vel,
        # root ang vel, COM vel); the points then get the offset.
        PV = row[_PV_ROWS].reshape(12, 3) @ np.array([[cy, 0.0, -sy], [0.0, 1.0, 0.0], [sy, 0.0, cy]])
        P = PV[:9]
        P += tr.offset
        q = row[_Q0 : _Q0 + 4]
        q = _qmul_y(math.sin(0.5 * tr.yaw), math.cos(0.5 * tr.yaw), q / math.sqrt(q @ q))
        J = row[_J0:]
        joints = J[:36].copy()
        sq = joints[_SPH_COORDS]
        joints[_SPH_COORDS] = sq / np.sqrt(np.einsum("ij,ij->i", sq, sq))[:, None]
        return P[0], q, PV[9], PV[10], PV[11], joints, J[36:64], J[64:76].reshape(4, 3), P[5:9], P[1:5]

    def frame(self, t: float, placement: CycleTransform | None = None) -> RefFrame:
        """Full reference kinematics at time t."""
        row, c = self._row(t)
        tr = self._transform(c, placement)
        cy, sy = math.cos(tr.yaw), math.sin(tr.yaw)
        P = _rot_y(row[_P0 : _P0 + 3 * _P].reshape(_P, 3), cy, sy) + tr.offset
        V = _rot_y(row[_V0 : _V0 + 3 * _V].reshape(_V, 3), cy, sy)
        Q = quat_mul(tr.q, quat_normalize(row[_Q0 : _Q0 + 4 * _Q].reshape(_Q, 4)))
        J = row[_J0:]
        joints = J[:36].copy()
        joints[_SPH_COORDS] = quat_normalize(joints[_SPH_COORDS])
        return RefFrame(
            phase=self.phase(t), root_pos=P[0], root_orn=Q[0], root_vel=V[0], root_ang_vel=V[1],
            joints=joints, joint_vel=J[36:64].copy(), link_pos=P[1:16], link_orn=Q[1:16],
            link_frame_pos=P[16:31], link_vel=V[2:17], link_ang_vel=V[17:32], com_pos=P[31],
            com_vel=V[32], ee_rel=J[64:76].reshape(4, 3).copy(),
        )  # fmt: skip

    def planar_pose(self, t: float, placement: CycleTransform | None = None) -> np.ndarray:
        """(X, Y, yaw) of the reference root at time t (see features.planar_pose)."""
        from dishctl.sim.features import planar_pose

        fr = self.frame(t, placement)
        return planar_pose(fr.link_pos[layout.ROOT_LINK], fr.root_orn)

    def yaw_per_cycle(self) -> float:
        """Heading change of the reference over its first cycle (first to last key frame) [rad]."""
        d = float(heading(self.frame(self.cycle_time * (1 - 1e-12)).root_orn) - heading(self.frame(0.0).root_orn))
        return math.atan2(math.sin(d), math.cos(d))


def placement_for(ref: ReferenceMotion, t: float, X: float, Y: float, yaw: float) -> CycleTransform:
    """The rigid transform that moves the reference so that at time t its root is at planar (X, Y)
    with heading yaw."""
    fr = ref.frame(t)
    dyaw = yaw - float(heading(fr.root_orn))
    q = quat_about_y(dyaw)
    p = quat_rotate(q, fr.link_pos[layout.ROOT_LINK] * np.array([1.0, 0.0, 1.0]))
    target = np.array([X, 0.0, -Y])
    return CycleTransform(dyaw, target - p)
