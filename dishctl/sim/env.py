"""`HumanoidImitationEnv`: the DeepMimic humanoid imitating a task's clip in pybullet (gymnasium API).

One control step (1/control_hz s): the 36-D action a (raw DeepMimic PD targets, layout.py) becomes
stable-PD targets for the 12 actuated joints, driven by pybullet's C++ STABLE_PD_CONTROL (the
stablePD plugin, a port of DeepMimic's cImpPDController) with DeepMimic's gains and torque limits.
pybullet computes that torque from the state at the moment the command arrives and applies it for
one stepSimulation call only, so the command is re-sent every PD period: pd_hz = physics_hz by
default (as pybullet's port, every 1/240 s step); a lower pd_hz holds each torque over
physics_hz/pd_hz Bullet steps (numSubSteps) for speed. After the physics_hz/control_hz steps, the
197-D state s, the fall check (ground contact of a body in `fall_contact_bodies`), obstacle
collisions and the imitation reward against the task's own reference at the new time are computed
once. Ground: pybullet's `plane_implicit.urdf` turned y-up, friction 0.9, gravity -9.8 y,
10 solver iterations, as pybullet's DeepMimic port.

Faithfulness check (DeepMimic's own humanoid3d_walk policy, converted by dishctl.rl.deepmimic):
from the same start phases it walks ~17.4 m in 20 s with the port's mean reward ~0.60 and falls
from the same phases at the same moments as in pybullet's port stepped at 8 substeps.

Cost (profile of one control step, DeepMimic walk, 240 Hz): ~1/3 Bullet stepping, ~1/3 the C++
stable PD (as expensive as a physics step, and unavoidable per physics step for a faithful PD),
~1/3 this module's Python (one batched getLinkStates, joint states, contacts, numpy state and
reward). The reference needs no pybullet call (precomputed FK, kinematics.ReferenceMotion).

Reference placement (DeepMimic's cSceneImitate): the reference is placed on the character at reset
and, with `sync_root_pos` (DeepMimic's default), re-placed horizontally on it at the start of every
clip cycle (`SyncKinCharNewCycle`; `sync_every_cycles` > 1: every that many cycles, not DeepMimic's);
`sync_root_rot` also turns it to the character's heading. Without
the sync a character lagging a turning reference drifts away from it and the world-frame root and COM
terms go to ~0 for good. `root_rot_fail_deg` (DeepMimic `CheckRootRotFail`, 90 deg) ends the episode
as a fall when the root rotation differs from the reference's by more than that angle, so an
under-turning policy cannot stay alive. `switch_task(t)` changes the task inside an episode: the new
task's clip continues at the same phase, re-placed on the character (position, and the heading of the
old reference, or the character's with sync_root_rot).

reset(seed, options) options (all optional):
    'task': int task id t (default: uniform over tasks), 'h': command (n_h,) (default task_h[t]),
    'phase': start phase in [0, 1) of the clip (default: uniform if random_phase_init else 0),
    'planar_pose': (X, Y, yaw) where to put the root at reset; the reference is moved with it.
info: 'task', 'h', 'time' (s since reset), 'phase', 'features' (n_x,) float32 (for the '*_step' sets
with the root motion over the last `root_motion_steps` control steps), 'planar_pose' (3,)
(X, Y, yaw) of the root link, 'reward_terms' {root, pose, vel, ee, com}, 'fell' (ground contact or
root-rotation failure), 'root_rot_fail', 'root_rot_err' (rad), 'collision'.
"""

from __future__ import annotations

import collections
import functools
import itertools
import math
import os
import sys
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import pybullet as pb

from dishctl.errors import ConfigError
from dishctl.quiet import quiet_c_output
from dishctl.sim import layout
from dishctl.sim._quat import quat_from_axis_angle
from dishctl.sim.clips import CycleTransform
from dishctl.sim.config import EnvConfig
from dishctl.sim.features import FEATURE_SETS, is_step_motion, root_motion_index, root_motion_sign, step_root_motion
from dishctl.sim.kinematics import (
    ReferenceMotion,
    ee_relative,
    heading_of,
    link_masses,
    load_humanoid,
    placement_for,
    set_pose,
    state_from_links,
)
from dishctl.sim.reward import DEEPMIMIC_VEL_SCALES, PAPER_VEL_SCALES, deepmimic_reward, dish_reward

ENV_ID = "dish/HumanoidImitation-v0"
_JOINTS = layout.JOINT_INDICES.tolist()
_LINKS = list(range(layout.N_LINKS))
_chain = itertools.chain.from_iterable
_EE = layout.END_EFFECTORS
# For each joint: (is spherical, index among the spherical / revolute joints).
_TARGET_ORDER = [
    (True, int(np.flatnonzero(layout.SPHERICAL == k)[0])) if k in layout.SPHERICAL
    else (False, int(np.flatnonzero(layout.REVOLUTE == k)[0]))
    for k in range(12)
]  # fmt: skip


class HumanoidImitationEnv(gym.Env):
    """Multi-task DeepMimic imitation environment; see the module docstring for the protocol."""

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 30}

    def __init__(self, config: EnvConfig | dict | None = None, render_mode: str | None = None,
                 quiet: bool | None = None):
        if config is None:
            config = EnvConfig()
        elif isinstance(config, dict):
            config = EnvConfig(**config)
        if render_mode not in (None, "rgb_array", "human"):
            raise ConfigError(f"render_mode must be None, 'rgb_array' or 'human', got {render_mode!r}")
        if render_mode == "human" and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # pybullet's GUI client ends the whole process when it finds no X server
            raise ConfigError("render_mode 'human' needs a display (DISPLAY is not set); use 'rgb_array'")
        self.config = config
        self.render_mode = render_mode
        self.metadata = dict(self.metadata, render_fps=config.control_hz)
        self.dt = 1.0 / config.control_hz
        self.n_substeps = config.substeps
        self.n_pd_steps = config.pd_steps
        self.max_steps = int(round(config.episode_seconds * config.control_hz))
        self._feature_idx = FEATURE_SETS[config.features]
        fi = self._feature_idx  # every feature set is a contiguous range: a slice copy is cheaper
        contiguous = len(fi) > 0 and np.array_equal(fi, np.arange(fi[0], fi[0] + len(fi)))
        self._feature_slice = slice(int(fi[0]), int(fi[0]) + len(fi)) if contiguous else None
        # '*_step' feature sets: the root-motion columns are the mean over the last model step, from
        # the planar poses of the last root_motion_steps + 1 control steps (features.step_root_motion)
        self._step_rm = None
        if is_step_motion(config.features):
            self._step_rm = (root_motion_index(config.features), root_motion_sign(config.features))
        self._poses: collections.deque = collections.deque(maxlen=config.root_motion_steps + 1)

        # pybullet's connect and URDF loading print at C level (urdfdom warnings): quiet unless asked
        with quiet_c_output(enabled=quiet):
            self.client = pb.connect(pb.GUI if render_mode == "human" else pb.DIRECT)
            c = self.client
            pb.setGravity(0, -9.8, 0, physicsClientId=c)
            pb.setPhysicsEngineParameter(numSolverIterations=config.solver_iterations, physicsClientId=c)
            # Each stepSimulation call advances one PD period of physics_hz/pd_hz Bullet steps; applied
            # torques persist over the internal steps and are cleared after the call.
            pd_hz = config.pd_hz or config.physics_hz
            pb.setPhysicsEngineParameter(
                fixedTimeStep=1.0 / pd_hz, numSubSteps=config.physics_hz // pd_hz, physicsClientId=c
            )
            import pybullet_data

            pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
            z2y = pb.getQuaternionFromEuler([-math.pi * 0.5, 0, 0])
            self.plane = pb.loadURDF("plane_implicit.urdf", [0, 0, 0], z2y, useMaximalCoordinates=True, physicsClientId=c)
            pb.changeDynamics(self.plane, -1, lateralFriction=config.friction, physicsClientId=c)
            if render_mode == "human":
                pb.configureDebugVisualizer(pb.COV_ENABLE_Y_AXIS_UP, 1, physicsClientId=c)
            self.humanoid = load_humanoid(c, self_collision=config.self_collision, friction=config.friction)
            self.masses = link_masses(c, self.humanoid)  # (16,) base + links
            self._mass_links = self.masses[1:] / self.masses.sum()
            self._mass_base = self.masses[0] / self.masses.sum()

            self.references = [
                ReferenceMotion(p, grid_per_frame=config.reference_grid_per_frame, loop_heading=config.loop_heading)
                for p in config.clips
            ]
        self._fall_links = frozenset(config.fall_contact_bodies)
        self._obstacles: set[int] = set()

        # Constant arguments of the stable-PD call.
        self._pd_kp = layout.KP.tolist()
        self._pd_kd = layout.KD.tolist()
        self._pd_force = [[f] * (3 if d == 4 else 1) for f, d in zip(layout.MAX_FORCE, layout.JOINT_DOFS)]
        self._pd_vel = [[0.0] * (3 if d == 4 else 1) for d in layout.JOINT_DOFS]

        self.action_space = gym.spaces.Box(
            low=layout.ACTION_LOW.astype(np.float32), high=layout.ACTION_HIGH.astype(np.float32), dtype=np.float32
        )
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(layout.STATE_SIZE,), dtype=np.float32)
        # The env protocol the learner reads (dishctl.rl.envs.ImitationEnv): sizes, the DeepMimic
        # action normaliser a_norm = (a + action_offset) * action_scale, and the raw action bounds.
        self.observation_size = layout.STATE_SIZE
        self.action_size = layout.ACTION_SIZE
        self.action_offset = layout.ACTION_OFFSET.copy()
        self.action_scale = layout.ACTION_SCALE.copy()
        self.action_bounds = (layout.ACTION_LOW.copy(), layout.ACTION_HIGH.copy())

        self.task = 0
        self.h = np.asarray(config.task_h[0], dtype=np.float64)
        self._t0 = 0.0
        self._k = 0
        self._placement: CycleTransform | None = None
        self._cycle = 0
        self._last: dict[str, Any] = {}
        self._rot_fail_cos = (
            None if config.root_rot_fail_deg is None else math.cos(0.5 * math.radians(config.root_rot_fail_deg))
        )
        scales = DEEPMIMIC_VEL_SCALES if config.reward == "dish_dmvel" else PAPER_VEL_SCALES
        self._dish_reward = functools.partial(dish_reward, root_vel_scale=scales["root_vel"],
                                              com_vel_scale=scales["com_vel"])

    # ------------------------------------------------------------------ scene hooks
    def add_obstacle_bodies(self, body_ids) -> None:
        """Declare bodies (built by the caller in `self.client`) as obstacles: contact with them is
        reported as info['collision'] (and ends the episode if terminate_on_collision)."""
        self._obstacles.update(int(b) for b in body_ids)

    def clear_obstacle_bodies(self, remove: bool = True) -> None:
        """Forget the obstacles (and remove them from the scene if `remove`)."""
        if remove:
            for b in self._obstacles:
                pb.removeBody(b, physicsClientId=self.client)
        self._obstacles.clear()

    @property
    def obstacle_bodies(self) -> frozenset[int]:
        return frozenset(self._obstacles)

    # ------------------------------------------------------------------ gym API
    @property
    def reference(self) -> ReferenceMotion:
        return self.references[self.task]

    @property
    def time(self) -> float:
        """Seconds since reset."""
        return self._k * self.dt

    @property
    def clip_time(self) -> float:
        """Reference clip time (t0 + time)."""
        return self._t0 + self._k * self.dt

    def set_command(self, h) -> None:
        """Change the command h (n_h,) between steps."""
        h = np.asarray(h, dtype=np.float64).reshape(-1)
        if h.shape != (self.config.n_h,):
            raise ConfigError(f"command h must have shape ({self.config.n_h},), got {h.shape}")
        self.h = h

    def switch_task(self, task: int, h=None) -> None:
        """Change the task inside an episode (between steps): the new task's clip continues at the
        same phase, re-placed on the character at its current position (heading: the old
        reference's, or the character's with sync_root_rot); h defaults to task_h[task]."""
        task = int(task)
        if not 0 <= task < self.config.n_tasks:
            raise ConfigError(f"task {task} out of range 0..{self.config.n_tasks - 1}")
        old = self.reference
        t_old = self.clip_time
        _, old_orn = old.targets(t_old, self._placement)[:2]
        old_heading = heading_of(old_orn)
        new = self.references[task]
        # same phase, same cycle count in the new clip's time (the walker clips share one cycle)
        c = math.floor(t_old / old.cycle_time)
        t_new = (c + old.phase(t_old)) * new.cycle_time
        self.task = task
        self._t0 = t_new - self._k * self.dt
        self._cycle = self._cycle_of(t_new)
        self.set_command(h if h is not None else self.config.task_h[task])
        pos, orn = pb.getBasePositionAndOrientation(self.humanoid, physicsClientId=self.client)
        yaw = heading_of(orn) if self.config.sync_root_rot else old_heading
        self._placement = None
        self._place_reference_at(np.asarray(pos), yaw)

    def _cycle_of(self, t: float) -> int:
        return int(math.floor(t / self.reference.cycle_time + 1e-9))

    def _place_reference_at(self, root_pos: np.ndarray, yaw: float) -> None:
        """Re-place the reference (at the current clip time) so that its root is horizontally at
        root_pos with heading yaw."""
        ref, t = self.reference, self.clip_time
        r_pos, r_orn = ref.targets(t, self._placement)[:2]
        dyaw = yaw - heading_of(r_orn)
        self._place_outer(root_pos, r_pos, dyaw)

    def _place_outer(self, root_pos: np.ndarray, r_pos: np.ndarray, dyaw: float) -> None:
        """placement <- (x -> R_y(dyaw)(x - r_pos) + root_pos, horizontally) o placement."""
        from dishctl.sim._quat import quat_about_y, quat_rotate

        a = np.array([r_pos[0], 0.0, r_pos[2]])
        b = np.array([root_pos[0], 0.0, root_pos[2]])
        outer = CycleTransform(float(dyaw), b - quat_rotate(quat_about_y(float(dyaw)), a))
        self._placement = outer.compose(self._placement or CycleTransform.identity())

    def place_reference(self, planar_pose) -> None:
        """Re-place the reference so that at the current clip time its root is at planar pose
        (X, Y, yaw) (as reset's planar_pose does at the start time), e.g. the character's own
        info['planar_pose'] to start a task where the character is now."""
        self._placement = placement_for(self.reference, self.clip_time, *map(float, planar_pose))

    def _sync_reference(self, pos: bool, rot: bool) -> None:
        """DeepMimic's SyncKinCharNewCycle: the reference's root moved horizontally onto the
        character's (pos) and turned to its heading (rot), at the current clip time."""
        c_pos, c_orn = pb.getBasePositionAndOrientation(self.humanoid, physicsClientId=self.client)
        r_pos, r_orn = self.reference.targets(self.clip_time, self._placement)[:2]
        r_yaw = heading_of(r_orn)
        dyaw = heading_of(c_orn) - r_yaw if rot else 0.0
        target = np.asarray(c_pos) if pos else r_pos
        if pos and self.config.sync_axes == "lateral":
            # keep the along-track lag: move the reference only across its heading (DeepMimic's x axis)
            fwd = np.array([math.cos(r_yaw), 0.0, -math.sin(r_yaw)])
            d = target - r_pos
            target = r_pos + d - float(d @ fwd) * fwd
        self._place_outer(target, r_pos, dyaw)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        opts = dict(options or {})
        unknown = set(opts) - {"task", "h", "phase", "planar_pose"}
        if unknown:
            raise ConfigError(f"unknown reset options {sorted(unknown)}")
        task = opts.get("task")
        if task is None:
            task = int(self.np_random.integers(self.config.n_tasks))
        task = int(task)
        if not 0 <= task < self.config.n_tasks:
            raise ConfigError(f"task {task} out of range 0..{self.config.n_tasks - 1}")
        self.task = task
        self.set_command(opts["h"] if opts.get("h") is not None else self.config.task_h[task])
        phase = opts.get("phase")
        if phase is None:
            phase = float(self.np_random.random()) if self.config.random_phase_init else 0.0
        ref = self.reference
        self._t0 = float(phase) % 1.0 * ref.cycle_time
        self._k = 0
        pp = opts.get("planar_pose")
        self._placement = None if pp is None else placement_for(ref, self._t0, *map(float, pp))
        self._cycle = self._cycle_of(self._t0)
        fr = ref.frame(self._t0, self._placement)
        set_pose(self.client, self.humanoid, fr.root_pos, fr.root_orn, fr.joints, fr.root_vel, fr.root_ang_vel, fr.joint_vel)
        self._poses.clear()
        obs, info = self._observe(fell=False, collision=False)
        return obs, info

    def step(self, a):
        a = np.asarray(a, dtype=np.float64).reshape(layout.ACTION_SIZE)
        targets = self._pd_targets(a)  # built once per control step
        c, hum, mode = self.client, self.humanoid, pb.STABLE_PD_CONTROL
        vel, force, kp, kd = self._pd_vel, self._pd_force, self._pd_kp, self._pd_kd
        spd, step = pb.setJointMotorControlMultiDofArray, pb.stepSimulation
        for _ in range(self.n_pd_steps):
            # pybullet computes the stable-PD torque from the current state when this command
            # arrives (DeepMimic's cImpPDController, timestep 1/pd_hz) and applies it for one
            # stepSimulation call only, so it has to be sent every PD period. Positional arguments
            # (bodyUniqueId, jointIndices, controlMode, targetPositions, targetVelocities, forces,
            # positionGains, velocityGains) spare most of the keyword parsing.
            spd(hum, _JOINTS, mode, targets, vel, force, kp, kd, physicsClientId=c)
            step(c)
        self._k += 1
        if self.config.sync_root_pos or self.config.sync_root_rot:
            c_now = self._cycle_of(self.clip_time)
            if c_now - self._cycle >= self.config.sync_every_cycles:
                self._cycle = c_now
                self._sync_reference(self.config.sync_root_pos, self.config.sync_root_rot)
        fell, collision = self._contacts()
        obs, info = self._observe(fell, collision)
        fell = info["fell"]
        terminated = bool(
            (self.config.early_termination and fell) or (self.config.terminate_on_collision and collision)
        )
        truncated = (not terminated) and self._k >= self.max_steps
        return obs, self._last["reward"], terminated, truncated, info

    def replay_step(self, joint_offset: float = 0.0, root_offset=(0.0, 0.0, 0.0)):
        """Kinematic replay: advance one control step without physics and put the character exactly
        on the task's reference (optionally perturbed: every joint rotated by `joint_offset` rad about
        its local x axis / revolute joints offset by it, the root moved by `root_offset` m).
        Returns (obs, reward, False, truncated, info) like `step`; contacts are not evaluated."""
        self._k += 1
        fr = self.reference.frame(self.clip_time, self._placement)
        joints = fr.joints.copy()
        if joint_offset:
            from dishctl.sim._quat import quat_mul

            dq = quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), np.array(joint_offset))
            sph = layout.JOINT_OFFSETS[layout.SPHERICAL][:, None] + np.arange(4)[None, :]
            joints[sph] = quat_mul(joints[sph], dq)
            joints[layout.JOINT_OFFSETS[layout.REVOLUTE]] += joint_offset
        set_pose(
            self.client, self.humanoid, fr.root_pos + np.asarray(root_offset, dtype=float), fr.root_orn, joints,
            fr.root_vel, fr.root_ang_vel, fr.joint_vel,
        )  # fmt: skip
        obs, info = self._observe(fell=False, collision=False)
        return obs, self._last["reward"], False, self._k >= self.max_steps, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        pos, _ = pb.getBasePositionAndOrientation(self.humanoid, physicsClientId=self.client)
        w, h = self.config.render_width, self.config.render_height
        view = pb.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[pos[0], 0.8, pos[2]], distance=3.5, yaw=0, pitch=-15, roll=0, upAxisIndex=1,
            physicsClientId=self.client,
        )  # fmt: skip
        proj = pb.computeProjectionMatrixFOV(fov=60, aspect=w / h, nearVal=0.1, farVal=50, physicsClientId=self.client)
        img = pb.getCameraImage(w, h, view, proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=self.client)
        return np.asarray(img[2], dtype=np.uint8).reshape(h, w, 4)[:, :, :3]

    def close(self):
        if getattr(self, "client", None) is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    # ------------------------------------------------------------------ internals
    def _pd_targets(self, a: np.ndarray) -> list[list[float]]:
        """Per-joint target lists (quaternion xyzw or [angle]) in joint order for the PD command."""
        q, rev = layout.action_to_targets(a)  # (8, 4), (4,)
        ql, rl = q.tolist(), rev.tolist()
        return [ql[i] if sph else [rl[i]] for sph, i in _TARGET_ORDER]

    def _contacts(self) -> tuple[bool, bool]:
        """(fell, collision) from the contacts of the last physics step."""
        hum, plane, obst, fall_links = self.humanoid, self.plane, self._obstacles, self._fall_links
        fell = collision = False
        if obst:
            pts = pb.getContactPoints(bodyA=hum, physicsClientId=self.client)
        else:  # only ground contacts matter; skip the self-contacts
            pts = pb.getContactPoints(bodyA=hum, bodyB=plane, physicsClientId=self.client)
        for p in pts:
            if p[1] == hum:
                other, link = p[2], p[3]
            else:
                other, link = p[1], p[4]
            if other == hum:
                continue
            if other == plane:
                if link in fall_links:
                    fell = True
            elif other in obst:
                collision = True
        return fell, collision

    def _observe(self, fell: bool, collision: bool):
        """The state s, the reward against the task's reference and the info dict at the current
        time. Few pybullet calls (one batched getLinkStates) and few numpy temporaries: this runs
        once per control step and is most of the env's own (non-Bullet) cost."""
        c, hum = self.client, self.humanoid
        ls = pb.getLinkStates(hum, _LINKS, computeLinkVelocity=1, computeForwardKinematics=1, physicsClientId=c)
        # (15, 16): COM pos (3), COM orn (4), link-frame pos (3), lin vel (3), ang vel (3)
        L = np.fromiter(_chain(s[0] + s[1] + s[4] + s[6] + s[7] for s in ls), np.float64, 240).reshape(15, 16)
        base_pos, base_orn = pb.getBasePositionAndOrientation(hum, physicsClientId=c)
        base_vel, base_ang_vel = pb.getBaseVelocity(hum, physicsClientId=c)
        js = pb.getJointStatesMultiDof(hum, _JOINTS, physicsClientId=c)
        B = np.array(base_pos + base_orn + base_vel + base_ang_vel)  # (13,)
        root_pos, root_orn, root_vel, root_ang_vel = B[0:3], B[3:7], B[7:10], B[10:13]
        J = np.fromiter(itertools.chain(_chain(j[0] for j in js), _chain(j[1] for j in js)), np.float64, 64)
        joints, joint_vel = J[:36], J[36:]  # (36,), (28,)

        t = self.clip_time
        ref = self.reference
        phase = ref.phase(t)
        x, y, z, w = base_orn
        h = math.atan2(2.0 * (w * y - x * z), 1.0 - 2.0 * (y * y + z * z))  # heading_of(root_orn)
        s = state_from_links(phase, root_pos, root_orn, L, h)
        com_vel = self._mass_base * root_vel + self._mass_links @ L[:, 10:13]

        r_pos, r_orn, r_vel, r_ang_vel, r_com_vel, r_joints, r_joint_vel, r_ee_rel, r_ee_frame, r_ee_com = ref.targets(
            t, self._placement
        )
        if self.config.reward != "deepmimic":
            if self.config.ee_frame == "root_heading":
                ee, ref_ee = ee_relative(root_pos, root_orn, L[_EE, 7:10]), r_ee_rel
            else:
                ee, ref_ee = L[_EE, 7:10], r_ee_frame
            reward_fn: Callable[..., tuple[float, dict[str, float]]] = self._dish_reward
        else:
            ee, ref_ee, reward_fn = L[_EE, 0:3], r_ee_com, deepmimic_reward
        r, terms = reward_fn(
            root_pos, root_orn, root_vel, root_ang_vel, joints, joint_vel, ee, com_vel,
            r_pos, r_orn, r_vel, r_ang_vel, r_joints, r_joint_vel, ref_ee, r_com_vel,
        )  # fmt: skip
        # angle between the root rotations (DeepMimic QuatDiffTheta): |<q, q_ref>| = cos(theta / 2)
        dot = abs(float(np.dot(root_orn, r_orn)))
        rot_err = 2.0 * math.acos(min(dot, 1.0))
        rot_fail = self._rot_fail_cos is not None and dot < self._rot_fail_cos
        fell = fell or rot_fail
        obs = s.astype(np.float32)
        fs = self._feature_slice
        lx, _, lz = ls[layout.ROOT_LINK][0]  # root link COM: features.planar_pose(L[ROOT_LINK, 0:3], orn)
        pose = np.array([lx, -lz, h])
        self._poses.append((lx, -lz, h))  # immutable: info's array may be changed by its reader
        info = {
            "task": self.task,
            "h": self.h.copy(),
            "time": self.time,
            "phase": phase,
            "features": obs[self._feature_idx] if fs is None else obs[fs].copy(),
            "planar_pose": pose,
            "reward_terms": terms,
            "fell": fell,
            "root_rot_fail": rot_fail,
            "root_rot_err": rot_err,
            "collision": collision,
        }
        if self._step_rm is not None and len(self._poses) == self._poses.maxlen:
            # until a whole model step has passed since the reset, the instantaneous values stay
            idx, sign = self._step_rm
            info["features"][idx] = step_root_motion(self._poses[0], pose, self.dt * (self._poses.maxlen - 1)) * sign
        self._last = {"reward": float(r)}
        return obs, info


class HumanoidImitationNormalizedEnv(HumanoidImitationEnv):
    """`HumanoidImitationEnv` as gymnasium's and Stable-Baselines3's defaults expect it
    (`dish/HumanoidImitationNormalized-v0`): actions in [-1, 1]^36 and a finite observation box.

    Action: a_norm in DeepMimic's normalised units, clipped to [-1, 1]; the PD targets are
    a = a_norm / ACTION_SCALE - ACTION_OFFSET (DeepMimic's action normaliser, layout.py), so the unit
    box spans one normaliser std about DeepMimic's offset (for the spherical angles about the bounds
    ACTION_LOW / ACTION_HIGH: e.g. +-4.8 rad at the chest).
    Observation: the same 197-D state s, in a box whose bounds are known facts where there are
    some (phase in [0, 1], quaternion w in [0, 1] and x, y, z in [-1, 1], each link's COM within its
    kinematic chain length of the root, root height >= 0) and stated limits where physics has none
    (root height <= OBS_MAX_HEIGHT m, linear speeds OBS_MAX_LIN_VEL m/s, angular OBS_MAX_ANG_VEL
    rad/s per component, several times what random actions reach: 14 m/s, 105 rad/s); the returned s
    is clipped to the box (info['features'] keeps the unclipped values).
    """

    OBS_MAX_HEIGHT = 10.0
    OBS_MAX_LIN_VEL = 100.0
    OBS_MAX_ANG_VEL = 1000.0

    def __init__(self, config: EnvConfig | dict | None = None, render_mode: str | None = None,
                 quiet: bool | None = None):
        super().__init__(config, render_mode, quiet)
        n_a = layout.ACTION_SIZE
        self._raw_scale, self._raw_offset = layout.ACTION_SCALE.copy(), layout.ACTION_OFFSET.copy()
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_a,), dtype=np.float32)
        self.action_offset, self.action_scale = np.zeros(n_a), np.ones(n_a)
        self.action_bounds = (-np.ones(n_a), np.ones(n_a))
        low, high = self._state_bounds()
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = self.observation_space.low, self.observation_space.high

    def _state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) (197,) float32: see the class docstring."""
        c, hum = self.client, self.humanoid
        reach = {-1: 0.0}  # link -> bound on |COM - base| along its chain (joint offsets + COM offsets)
        for j in range(pb.getNumJoints(hum, physicsClientId=c)):
            info = pb.getJointInfo(hum, j, physicsClientId=c)
            inertial = pb.getDynamicsInfo(hum, j, physicsClientId=c)[3]
            reach[j] = reach[info[16]] + float(np.linalg.norm(info[14])) + float(np.linalg.norm(inertial))
        high = np.empty(layout.STATE_SIZE)
        low = np.empty(layout.STATE_SIZE)
        low[0], high[0] = 0.0, 1.0
        low[1], high[1] = 0.0, self.OBS_MAX_HEIGHT
        pose_hi = high[layout.STATE_POSE].reshape(layout.N_LINKS, 7)
        pose_hi[:, 0:3] = np.array([reach[j] for j in range(layout.N_LINKS)])[:, None] * 1.01 + 1e-3
        pose_hi[:, 3:7] = 1.0
        high[layout.STATE_POSE] = pose_hi.reshape(-1)
        pose_lo = -pose_hi
        pose_lo[:, 3] = 0.0  # w >= 0 (state_from_links picks the sign)
        low[layout.STATE_POSE] = pose_lo.reshape(-1)
        vel_hi = np.empty((layout.N_LINKS, 6))
        vel_hi[:, 0:3], vel_hi[:, 3:6] = self.OBS_MAX_LIN_VEL, self.OBS_MAX_ANG_VEL
        high[layout.STATE_VEL], low[layout.STATE_VEL] = vel_hi.reshape(-1), -vel_hi.reshape(-1)
        return low.astype(np.float32), high.astype(np.float32)

    def step(self, a):
        a_norm = np.clip(np.asarray(a, dtype=np.float64).reshape(layout.ACTION_SIZE), -1.0, 1.0)
        return super().step(a_norm / self._raw_scale - self._raw_offset)

    def _observe(self, fell: bool, collision: bool):
        obs, info = super()._observe(fell, collision)
        return np.clip(obs, self._obs_low, self._obs_high), info
