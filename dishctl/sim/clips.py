"""DeepMimic motion clips: loading, exact interpolation, looping.

A DeepMimic clip is a JSON file {"Loop": "wrap" | "none", "Frames": [[...44 numbers...], ...]} where
each frame of the humanoid3d character is
    [duration, root position (3), root quaternion (w, x, y, z),
     chest (wxyz), neck (wxyz), right hip (wxyz), right knee (angle), right ankle (wxyz),
     right shoulder (wxyz), right elbow (angle), left hip (wxyz), left knee (angle),
     left ankle (wxyz), left shoulder (wxyz), left elbow (angle)]
and `duration` is the time from this frame to the next. Quaternions are stored here in pybullet's
(x, y, z, w) order.

Conventions (as DeepMimic's cMotion / pybullet's port):
- between key frames, positions and revolute angles are interpolated linearly and quaternions by
  slerp; velocities are the finite differences of the bracketing frames (constant on a segment):
  root linear velocity in the world frame, root angular velocity in the world frame
  (log(q1 q0^-1) / dt), spherical-joint angular velocity in the child frame (log(q0^-1 q1) / dt), as
  pybullet's spherical joints report it;
- the cycle time is the sum of the durations of all frames but the last; a 'wrap' clip repeats,
  each cycle starting where the previous one ended. DeepMimic only carries the horizontal root
  *position* over (cycle offset); here the heading change per cycle is carried over too (config
  `loop_heading`), so a turning clip keeps turning (see `CycleTransform`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from dishctl.errors import DataError
from dishctl.sim import layout
from dishctl.sim._quat import heading, quat_about_y, quat_conj, quat_log, quat_mul, quat_rotate, quat_slerp

FRAME_SIZE = 44
_WXYZ_STARTS = (4, 8, 12, 16, 21, 25, 30, 35, 39)  # root + 8 spherical joints, in the raw frame
# Raw-frame column of each joint coordinate (36,) in pybullet order (xyzw for quaternions).
_joint_cols: list[int] = []
_col = 8
for _dof in layout.JOINT_DOFS:
    _joint_cols += [_col + 1, _col + 2, _col + 3, _col] if _dof == 4 else [_col]
    _col += _dof
_JOINT_COLS = np.array(_joint_cols)
# Pose coordinates of spherical joints (8, 4) and revolute joints (4,) in the 36-vector.
_SPH_COORDS = layout.JOINT_OFFSETS[layout.SPHERICAL][:, None] + np.arange(4)[None, :]
_REV_COORDS = layout.JOINT_OFFSETS[layout.REVOLUTE]
# Joint velocity vector (28,): 3 per spherical joint, 1 per revolute, in joint order.
JOINT_VEL_DOFS = np.where(layout.JOINT_DOFS == 4, 3, 1)
JOINT_VEL_OFFSETS = np.concatenate([[0], np.cumsum(JOINT_VEL_DOFS)[:-1]])
N_JOINT_VEL = int(JOINT_VEL_DOFS.sum())  # 28
_SPH_VEL = JOINT_VEL_OFFSETS[layout.SPHERICAL][:, None] + np.arange(3)[None, :]
_REV_VEL = JOINT_VEL_OFFSETS[layout.REVOLUTE]


def motions_dir() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "data" / "motions"


def resolve_clip_path(name: str | Path) -> Path:
    """Find a clip: an existing path, or a name relative to pybullet_data's `data/motions` (or to
    pybullet_data itself), with or without the `.txt` suffix ('walker/turn_left1.txt',
    'humanoid3d_walk')."""
    p = Path(name).expanduser()
    if p.is_file():
        return p.resolve()
    import pybullet_data

    roots = [motions_dir(), Path(pybullet_data.getDataPath()), Path(pybullet_data.getDataPath()) / "data"]
    for root in roots:
        for cand in (root / p, root / (str(p) + ".txt")):
            if cand.is_file():
                return cand.resolve()
    raise DataError(f"motion clip {str(name)!r} not found (looked for it as a path and under {roots[0]})")


@dataclass(frozen=True)
class Clip:
    """A loaded clip. Shapes: N frames; quaternions (x, y, z, w)."""

    path: str
    loop: bool
    durations: np.ndarray  # (N-1,) time from frame i to frame i+1 [s]
    times: np.ndarray  # (N,) key-frame times, times[0] = 0
    root_pos: np.ndarray  # (N, 3)
    root_orn: np.ndarray  # (N, 4)
    joints: np.ndarray  # (N, 36) joint coordinates (quaternions xyzw / angles)
    # Segment-constant velocities, (N-1, .):
    root_vel: np.ndarray = field(repr=False)  # (N-1, 3) world
    root_ang_vel: np.ndarray = field(repr=False)  # (N-1, 3) world
    joint_vel: np.ndarray = field(repr=False)  # (N-1, 28) child-frame angular velocities / rates

    @property
    def n_frames(self) -> int:
        return len(self.times)

    @property
    def cycle_time(self) -> float:
        return float(self.times[-1])

    def segment(self, t_local: float) -> tuple[int, float]:
        """Key-frame segment f and fraction in [0, 1] of a time within one cycle (clamped)."""
        f = int(np.searchsorted(self.times, t_local, side="right")) - 1
        f = min(max(f, 0), self.n_frames - 2)
        frac = (t_local - self.times[f]) / self.durations[f]
        return f, min(max(frac, 0.0), 1.0)

    def pose(self, f: int, frac: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact interpolated (root_pos (3,), root_orn (4,), joints (36,)) on segment f at fraction frac."""
        p = self.root_pos[f] + frac * (self.root_pos[f + 1] - self.root_pos[f])
        q = quat_slerp(self.root_orn[f], self.root_orn[f + 1], frac)
        j0, j1 = self.joints[f], self.joints[f + 1]
        joints = j0 + frac * (j1 - j0)  # right for the revolute coordinates
        joints[_SPH_COORDS] = quat_slerp(j0[_SPH_COORDS], j1[_SPH_COORDS], frac)
        return p, q, joints

    def heading_change(self) -> float:
        """Heading (yaw) change from the first to the last frame [rad], wrapped to (-pi, pi]."""
        d = float(heading(self.root_orn[-1]) - heading(self.root_orn[0]))
        return math.atan2(math.sin(d), math.cos(d))


def _frame_error(path: str, i: int, msg: str) -> DataError:
    return DataError(f"motion clip {path}: frame {i}: {msg}")


def parse_clip(data: object, path: str) -> Clip:
    """Validate a decoded clip JSON object and build the Clip (errors name the file and frame)."""
    if not isinstance(data, dict) or "Frames" not in data:
        raise DataError(f"motion clip {path}: expected a JSON object with a 'Frames' list")
    frames = data["Frames"]
    if not isinstance(frames, list) or len(frames) < 2:
        raise DataError(f"motion clip {path}: 'Frames' must be a list of at least 2 frames")
    loop = data.get("Loop", "wrap")
    if loop not in ("wrap", "none"):
        raise DataError(f"motion clip {path}: 'Loop' must be 'wrap' or 'none', got {loop!r}")
    rows = []
    for i, fr in enumerate(frames):
        if not isinstance(fr, list) or len(fr) != FRAME_SIZE:
            n = len(fr) if isinstance(fr, list) else type(fr).__name__
            raise _frame_error(path, i, f"expected a list of {FRAME_SIZE} numbers (humanoid3d), got {n}")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in fr):
            raise _frame_error(path, i, "contains a non-number")
        row = np.asarray(fr, dtype=float)
        if not np.all(np.isfinite(row)):
            raise _frame_error(path, i, "contains a non-finite value")
        if i < len(frames) - 1 and not row[0] > 0.0:
            raise _frame_error(path, i, f"duration must be > 0, got {row[0]}")
        for s in _WXYZ_STARTS:
            norm = np.linalg.norm(row[s : s + 4])
            if norm < 1e-6:
                raise _frame_error(path, i, f"zero quaternion at columns {s}..{s + 3}")
            row[s : s + 4] /= norm
        rows.append(row)
    F = np.stack(rows)  # (N, 44)
    durations = F[:-1, 0].copy()
    times = np.concatenate([[0.0], np.cumsum(durations)])
    root_pos = F[:, 1:4].copy()
    root_orn = F[:, [5, 6, 7, 4]].copy()
    joints = F[:, _JOINT_COLS].copy()
    dt = durations[:, None]
    root_vel = (root_pos[1:] - root_pos[:-1]) / dt
    root_ang_vel = quat_log(quat_mul(root_orn[1:], quat_conj(root_orn[:-1]))) / dt
    jq = joints[:, _SPH_COORDS]  # (N, 8, 4)
    joint_vel = np.zeros((len(F) - 1, N_JOINT_VEL))
    joint_vel[:, _SPH_VEL] = quat_log(quat_mul(quat_conj(jq[:-1]), jq[1:])) / dt[:, None]
    joint_vel[:, _REV_VEL] = (joints[1:, _REV_COORDS] - joints[:-1, _REV_COORDS]) / dt
    return Clip(
        path=path, loop=(loop == "wrap"), durations=durations, times=times, root_pos=root_pos,
        root_orn=root_orn, joints=joints, root_vel=root_vel, root_ang_vel=root_ang_vel,
        joint_vel=joint_vel,
    )  # fmt: skip


def load_clip(path: str | Path) -> Clip:
    """Load a DeepMimic clip file (see module docstring); raises DataError naming file and frame."""
    p = resolve_clip_path(path)
    return _load_clip_cached(str(p), p.stat().st_mtime_ns)


@lru_cache(maxsize=32)
def _load_clip_cached(path: str, _mtime: int) -> Clip:
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise DataError(f"motion clip {path}: cannot read ({e})") from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(f"motion clip {path}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from e
    return parse_clip(data, path)


@dataclass(frozen=True)
class CycleTransform:
    """Rigid horizontal motion x -> R_y(yaw) x + offset (offset has y = 0) mapping a clip's first
    cycle into cycle c (or a whole reference into an episode's placement)."""

    yaw: float
    offset: np.ndarray  # (3,)

    @property
    def q(self) -> np.ndarray:
        return quat_about_y(self.yaw)

    def compose(self, inner: "CycleTransform") -> "CycleTransform":
        """self o inner."""
        off = quat_rotate(self.q, inner.offset) + self.offset
        return CycleTransform(self.yaw + inner.yaw, off)

    @staticmethod
    def identity() -> "CycleTransform":
        return CycleTransform(0.0, np.zeros(3))


def cycle_step(clip: Clip, loop_heading: bool) -> CycleTransform:
    """The transform taking cycle c to cycle c+1: the start of the next cycle is the end of this one,
    horizontally (DeepMimic's cycle offset, height not carried) and, with loop_heading, in heading."""
    a = clip.root_pos[0] * np.array([1.0, 0.0, 1.0])
    b = clip.root_pos[-1] * np.array([1.0, 0.0, 1.0])
    yaw = clip.heading_change() if (loop_heading and clip.loop) else 0.0
    # x -> R (x - a) + b
    return CycleTransform(yaw, b - quat_rotate(quat_about_y(yaw), a))
