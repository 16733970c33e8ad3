"""Feature sets x = f(s) of the 197-D state for the internal models, and the planar root pose.

Feature sets (indices into s, see `dishctl.sim.layout` for the state layout):
- 'vel90' (default, the paper's n_x = 90): the 15 links' linear (3) and angular (3) COM velocities in
  the heading frame, s[107:197]; invariant to where the character stands and faces.
- 'full197': the whole state.
- 'pose105_vel90': s[2:197] (the state without phase and root height).
- 'root6': the root link's linear and angular velocity, s[107:113].
- 'vel90_step': 'vel90' with its three root-motion columns (v_fwd, v_left, yaw_rate) replaced by their
  mean over the last model step, from the planar poses the env reports (`step_root_motion`): the
  planar path a planner integrates from them is then exact at the model's dt. Sampled at 10 Hz, the
  root's instantaneous yaw rate aliases the gait's harmonics (the 12th of the 0.81 Hz stride lands
  0.27 Hz from 10 Hz): Euler-integrating the *recorded* 'vel90' root motion at dt = 0.1 s is ~15 deg
  of heading and ~0.4 m of position off after 5 s, a floor no 'vel90' model's prediction can beat.
  Not a function of s alone: the env fills these columns (`EnvConfig.root_motion_steps` control
  steps = one model step), and `features_from_state` refuses this set.

Root motion (project convention): x[root_motion_index(name)] * root_motion_sign(name) =
(v_fwd [m/s], v_left [m/s], yaw_rate [rad/s]) of the root link. The heading frame has x forward,
y up and z to the character's right, so v_fwd = v_x, v_left = -v_z, yaw_rate = w_y (a rotation about
+y is counter-clockwise seen from above, i.e. a left turn).

Root-motion timing: for the instantaneous sets the root motion decoded from the state at model step
k is integrated over step k -> k+1 (`root_path`'s default); for the step sets (`STEP_MOTION_SETS`) the
root motion of frame k+1 is the mean over step k -> k+1 itself, expressed in the heading frame at its
end: yaw_{k+1} = yaw_k + dt yaw_rate, (X, Y)_{k+1} = (X, Y)_k + dt R(yaw_{k+1}) (v_fwd, v_left) —
the order the particle planner integrates in.

Planar pose: (X, Y, yaw) = (x, -z, heading) of the root — the env reports it for the root link's COM
(the point whose velocity the features carry), so d(X, Y)/dt = R(yaw) (v_fwd, v_left).
"""

from __future__ import annotations

import math

import numpy as np

from dishctl.errors import ConfigError
from dishctl.sim import layout

_VEL0 = layout.STATE_VEL.start  # 107

FEATURE_SETS: dict[str, np.ndarray] = {
    "vel90": np.arange(_VEL0, layout.STATE_SIZE),
    "full197": np.arange(layout.STATE_SIZE),
    "pose105_vel90": np.arange(2, layout.STATE_SIZE),
    "root6": np.arange(_VEL0, _VEL0 + 6),
}
FEATURE_SETS["vel90_step"] = FEATURE_SETS["vel90"].copy()
#: feature sets whose root-motion columns are the mean over the last model step (see the module doc)
STEP_MOTION_SETS = frozenset({"vel90_step"})
for _v in FEATURE_SETS.values():
    _v.setflags(write=False)

# State indices of (root link v_x, v_z, w_y) in the heading frame and their signs.
_ROOT_MOTION_STATE = np.array([_VEL0 + 0, _VEL0 + 2, _VEL0 + 4])
_ROOT_MOTION_SIGN = np.array([1.0, -1.0, 1.0])


def _indices(name: str) -> np.ndarray:
    try:
        return FEATURE_SETS[name]
    except KeyError:
        raise ConfigError(f"unknown feature set {name!r}; known: {sorted(FEATURE_SETS)}") from None


def n_features(name: str) -> int:
    return int(len(_indices(name)))


def features_from_state(s: np.ndarray, name: str = "vel90") -> np.ndarray:
    """x = s[..., idx] for feature set `name`; s (..., 197) -> (..., n_x), same dtype."""
    if name in STEP_MOTION_SETS:
        raise ConfigError(f"feature set {name!r} needs the pose history (the env's info['features']), not s alone")
    return np.asarray(s)[..., _indices(name)]


def is_step_motion(name: str) -> bool:
    """Whether `name`'s root-motion columns are means over the last model step (False for unknown names)."""
    return name in STEP_MOTION_SETS


def check_step_window(name: str, root_motion_steps: int, model_dt: float, control_hz: float, what: str) -> None:
    """For a step set, the env's step window must be one model step (ConfigError naming the fix)."""
    steps = int(round(float(model_dt) * control_hz))
    if is_step_motion(name) and steps != root_motion_steps:
        raise ConfigError(f"{what}: one model step ({float(model_dt):g} s) is {steps} control steps but "
                          f"env.root_motion_steps is {root_motion_steps}: pass --set env.root_motion_steps={steps}")


def step_root_motion(pose_prev: np.ndarray, pose_now: np.ndarray, dt: float) -> np.ndarray:
    """(v_fwd, v_left, yaw_rate) (3,): the mean planar root motion from `pose_prev` to `pose_now`
    ((X, Y, yaw) each), dt [s] apart, expressed in `pose_now`'s heading frame (the inverse of
    `dishctl.latent.train.root_path(..., after_step=True)`; the yaw change is wrapped to (-pi, pi])."""
    dx, dy = float(pose_now[0]) - float(pose_prev[0]), float(pose_now[1]) - float(pose_prev[1])
    yaw = float(pose_now[2])
    c, s = math.cos(yaw), math.sin(yaw)
    dyaw = math.remainder(float(pose_now[2]) - float(pose_prev[2]), 2.0 * math.pi)
    return np.array([c * dx + s * dy, -s * dx + c * dy, dyaw]) / float(dt)


def root_motion_index(name: str) -> np.ndarray:
    """(3,) indices into x of (v_fwd, v_left, yaw_rate) up to `root_motion_sign`."""
    idx = _indices(name)
    pos = {int(k): i for i, k in enumerate(idx)}
    try:
        return np.array([pos[int(k)] for k in _ROOT_MOTION_STATE])
    except KeyError:
        raise ConfigError(f"feature set {name!r} does not contain the root link velocity") from None


def root_motion_sign(name: str) -> np.ndarray:
    """(3,) signs so that x[root_motion_index] * sign = (v_fwd, v_left, yaw_rate)."""
    root_motion_index(name)  # validates the set
    return _ROOT_MOTION_SIGN.copy()


def root_motion(x: np.ndarray, name: str = "vel90") -> np.ndarray:
    """(..., n_x) -> (..., 3) (v_fwd, v_left, yaw_rate)."""
    return np.asarray(x)[..., root_motion_index(name)] * _ROOT_MOTION_SIGN


def planar_pose(root_pos: np.ndarray, root_orn: np.ndarray) -> np.ndarray:
    """(X, Y, yaw) = (x, -z, heading(orn)) from a world position (3,) and orientation xyzw (4,)."""
    x, y, z, w = (float(v) for v in root_orn)
    yaw = math.atan2(2.0 * (w * y - x * z), 1.0 - 2.0 * (y * y + z * z))  # = _quat.heading
    return np.array([float(root_pos[0]), -float(root_pos[2]), yaw])
