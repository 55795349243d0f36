"""TriFingerPro cube tasks on the official ``trifinger-simulation`` physics, fast and bit-faithful.

Two goal-conditioned tasks of the paper (Methods, "Environment"):

* ``position``: "Move Cube on Trajectory" (RRC 2021). Goal g = cube position (x, y, z); G = 3.
* ``pro``: "Move Cube on Trajectory Pro". Goal g = (x, y, z, qx, qy, qz, qw); G = 7.

One agent step applies one torque action a in [-0.397, 0.397]^9 (Nm) for ``step_size`` = 50
simulator steps of 1 ms (20 Hz control over 1 kHz physics). The world is built with direct pybullet
calls in exactly the order of the official ``TriFingerPlatform`` (trifingerpro URDF, table,
containment, ColoredCubeV2), and every 1 ms substep runs the official ``SimFinger`` torque safety
check in the same floating-point order:

    tau = clip(a, +-0.396);  tau -= k_d * dq  (in place, float32);  tau = clip(tau, +-0.396)

so trajectories are bit-identical to ``TriFingerPlatform(camera_delay_steps=0)`` (test_all.py checks
this). The observation is built once per agent step, not at every substep.

Time-index semantics (RRC): reset() performs one zero-torque substep with index t = 0; after agent
step k the time index is t = 50 k. The robot part of an observation is the joint state *before* the
last substep (1 ms stale, as ``get_robot_observation(t)``) and the torque applied in that substep.
The cube pose is the exact simulator pose sampled by an emulated 10 fps camera at substeps
t = 0, 100, 200, ... (before that substep's physics step) and held in between, with no delay.

Rewards (all from the achieved goal AFTER the action, see DECISIONS.md):

    r_xy  = -[ ||ag_xy - g_xy|| > xy_threshold ]                                   (Eq. 3)
    r_z   = -a |g_z - ag_z| if g_z > ag_z  else  -(a/2) |g_z - ag_z|,  a = 20       (Eq. 4)
    r_ori = -[ angle(g_q^-1 ag_q) > ori_threshold ]                               (Eq. 5)
    r_dis = -||ag_xyz - g_xyz||                                                   (Eq. 6)

RRC evaluation cost per 1 kHz step (Eq. 1): c = (||e_xy|| / (2 * 0.195) + |e_z| / 0.1) / 2.
"""

import argparse
import bisect
import contextlib
import importlib.util
import itertools
import json
import math
import os
import pathlib
import sys
import time
import typing
from dataclasses import dataclass, fields

import gymnasium as gym
import numpy as np
import pybullet as p
import pybullet_data
from scipy.spatial.transform import Rotation

# --------------------------------------------------------------------------------------------------
# Constants of the official simulator and tasks (trifinger_simulation 2.0.0)
# --------------------------------------------------------------------------------------------------


def _package_dir(name):
    """Directory of an installed package, found without importing it (importing
    trifinger_simulation pulls in the deprecated ``gym`` and pinocchio)."""
    return pathlib.Path(importlib.util.find_spec(name).submodule_search_locations[0])


_RPF_DIR = _package_dir("robot_properties_fingers")
_TS_DIR = _package_dir("trifinger_simulation")
FINGER_URDF = str(_RPF_DIR / "urdf" / "pro" / "trifingerpro.urdf")
CONTAINMENT_STL = str(_RPF_DIR / "meshes" / "object_containment_sim.stl")
CUBE_URDF = str(_TS_DIR / "data" / "cube_v2" / "cube_v2.urdf")

JOINTS = [2, 4, 6, 9, 11, 13, 16, 18, 20]  # upper/middle/lower link of fingers 0, 120, 240
ACTION_MAX = 0.397  # trifingerpro_limits.max_torque_Nm (action space bound)
MAX_MOTOR_TORQUE = 0.396  # SimFinger.max_motor_torque (applied clip)
SAFETY_KD = np.array([0.08, 0.08, 0.04] * 3)  # SimFinger.safety_kd
Q_SIMFINGER = [0, 0.9, -1.7] * 3  # finger_types_data initial joint positions (SimFinger init)
Q_INIT = np.array([0.0, 0.9, -1.7] * 3, dtype=np.float32)  # trifingerpro_limits default (float32)
Q_LOW = np.array([-0.33, 0.0, -2.7] * 3, dtype=np.float32)
Q_HIGH = np.array([1.0, 1.57, 0.0] * 3, dtype=np.float32)
MAX_VELOCITY = 10.0
TABLE_RGBA = (53.0 / 255.0, 58.0 / 255.0, 50.0 / 255.0, 1.0)
CONTAINMENT_RGBA = tuple(((0x8F8D95 >> s) & 0xFF) / 0xFF for s in (16, 8, 0)) + (1.0,)

CUBE_WIDTH = 0.065  # move_cube._CUBE_WIDTH
CUBE_MASS = 0.094  # cube_v2.urdf
ARENA_RADIUS = 0.195  # move_cube._ARENA_RADIUS
CUBE_3D_RADIUS = CUBE_WIDTH * np.sqrt(3) / 2
GOAL_XY_RADIUS = ARENA_RADIUS - CUBE_3D_RADIUS  # 0.138708 m
MIN_HEIGHT = CUBE_WIDTH / 2  # 0.0325
MAX_HEIGHT = 0.1
CAMERA_INTERVAL = 100  # substeps between camera frames (10 fps at 1 kHz)

RRC_EPISODE_LENGTH = 120_000  # move_cube_on_trajectory.EPISODE_LENGTH
RRC_FIRST_GOAL_DURATION = 30_000
RRC_GOAL_DURATION = 10_000
RRC_INITIAL_CUBE_POSITION = (0.0, 0.0, CUBE_WIDTH / 2)

OBS_DIM = 41
OBS_Z_INDEX = 29  # cube z in the observation vector (FACTS 1.6)

# dtype of the applied torque. The official SimFinger damps a float32 action in place, so the
# applied torque is rounded to float32 at every substep; tests flip this to float64 to show that
# the bit-identity check is sensitive (it must then fail).
_TORQUE_DTYPE = np.float32


@dataclass
class EnvSettings:
    """Settings of the cube environment; defaults are the paper's."""

    task: str = "position"
    """'position' (goal xyz, G = 3) or 'pro' (goal xyz + quaternion xyzw, G = 7)."""
    reward: str = "paper"
    """'paper' (r_xy + r_z [+ r_ori]), 'xyz_z' (same, HER relabels z too), 'sparse', 'dis'."""
    episode_steps: int = 90
    """Agent steps per training episode (ignored in mode 'rrc': 2400)."""
    steps_per_goal: int = 30
    """Agent steps during which one training goal is active."""
    step_size: int = 50
    """1 kHz simulator steps per agent step (20 Hz control)."""
    xy_threshold: float = 0.02
    """r_xy threshold in m (paper 2 cm; the reference code used 0.016)."""
    ori_threshold: float = 0.384
    """r_ori and orientation-success threshold in rad (paper 22 deg; reference script 30 deg)."""
    z_scale: float = 20.0
    """a of Eq. 4: r_z = -a|dz| below the goal, -(a/2)|dz| above it."""
    success_threshold: float = 0.02
    """3-D distance in m for success and for the 'sparse' reward."""
    noisy_reset: bool = True
    """Training start: cube xy ~ clip(N(0, 0.1), +-0.1), yaw = 2 atan(N(0, 1)) (FACTS 1.4)."""
    reset_mode: str = "inplace"
    """'inplace' (reset body states, 0.1 ms) or 'exact' (resetSimulation + rebuild, ~75 ms)."""
    domain_randomization: bool = False
    """Domain randomization of FACTS 5 (dynamics per episode, noise per step, policy input only)."""
    pose_every_step: bool = False
    """Read the cube pose at every substep instead of the 10 fps sample-and-hold camera."""
    mode: str = "train"
    """'train' (episode_steps, goal every steps_per_goal) or 'rrc' (RRC 2021 evaluation episode)."""


# --------------------------------------------------------------------------------------------------
# Goal geometry (vectorised over any leading shape)
# --------------------------------------------------------------------------------------------------


def quat_angle(q_goal, q_actual):
    """Angle (rad, in [0, pi]) of the relative rotation q_goal^-1 * q_actual (quaternions xyzw).

    angle = 2 atan2(||v||, |w|) with (v, w) = conj(q_goal) (x) q_actual, both normalised; this is
    scipy's ``(R.from_quat(g).inv() * R.from_quat(a)).magnitude()`` and is sign-invariant.
    """
    g = np.asarray(q_goal, dtype=np.float64)
    a = np.asarray(q_actual, dtype=np.float64)
    g = g / np.sqrt(np.sum(g * g, axis=-1, keepdims=True))
    a = a / np.sqrt(np.sum(a * a, axis=-1, keepdims=True))
    gx, gy, gz, gw = -g[..., 0], -g[..., 1], -g[..., 2], g[..., 3]  # conjugate of the goal
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    w = gw * aw - gx * ax - gy * ay - gz * az
    vx = gw * ax + aw * gx + gy * az - gz * ay
    vy = gw * ay + aw * gy + gz * ax - gx * az
    vz = gw * az + aw * gz + gx * ay - gy * ax
    return 2.0 * np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), np.abs(w))


def rrc_position_cost(goal_pos, actual_pos):
    """RRC 2021 cost (Eq. 1): (||e_xy|| / (2 d_r) + |e_z| / d_h) / 2, d_r = 0.195, d_h = 0.1."""
    d = np.asarray(goal_pos, dtype=np.float64) - np.asarray(actual_pos, dtype=np.float64)
    xy = np.linalg.norm(d[..., :2], axis=-1)
    z = np.abs(d[..., 2])
    return (xy / (ARENA_RADIUS * 2) + z / MAX_HEIGHT) / 2


def sample_goal(task, rng):
    """One goal like the official ``move_cube.sample_goal``: difficulty 3 (position) or 4 (pro).

    xy uniform on the disk of radius 0.195 - 0.065 sqrt(3)/2 (radius R sqrt(U), angle U(0, 2 pi));
    z ~ U(0.0325, 0.1) (difficulty 3) or U(0.0563, 0.1) (difficulty 4, with a uniformly random
    orientation, scipy ``Rotation.random``). Returns xyz (3,) or xyz + quaternion (7,).
    """
    radius = GOAL_XY_RADIUS * np.sqrt(rng.random())
    theta = rng.uniform(0, 2 * np.pi)
    xy = [radius * np.cos(theta), radius * np.sin(theta)]
    if task == "position":
        return np.array(xy + [rng.uniform(MIN_HEIGHT, MAX_HEIGHT)])
    z = rng.uniform(CUBE_3D_RADIUS, MAX_HEIGHT)
    quat = Rotation.random(random_state=rng).as_quat()
    return np.concatenate([xy, [z], quat])


def sample_rrc_trajectory(task, rng, goal_duration=None):
    """RRC 2021 goal trajectory [(t, goal), ...] with t = 0, 30000, 40000, ..., 110000.

    Like ``move_cube_on_trajectory.sample_goal`` (10 goals); goals of difficulty 3 for 'position'
    (arrays (3,)) and difficulty-4 poses for 'pro' (arrays (7,)). `goal_duration` (simulator steps)
    replaces the schedule by t = 0, d, 2d, ... (the reference Pro test script used d = 5000).
    """
    _check_choice("task", task, ("position", "pro"))
    if goal_duration is not None and not 0 < int(goal_duration) <= RRC_EPISODE_LENGTH:
        raise ValueError(f"goal_duration must be in 1..{RRC_EPISODE_LENGTH} simulator steps, got {goal_duration}.")
    times = ([0] + list(range(RRC_FIRST_GOAL_DURATION, RRC_EPISODE_LENGTH, RRC_GOAL_DURATION))
             if goal_duration is None else list(range(0, RRC_EPISODE_LENGTH, int(goal_duration))))
    return [(t, sample_goal(task, rng)) for t in times]


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not supported; use one of {', '.join(map(repr, choices))}.")


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------


class CubeTrajectoryEnv(gym.Env):
    """Goal-conditioned TriFingerPro cube env (gymnasium API, Dict observation).

    observation (41,): joint q (9), dq (9), applied torque (9), cube position (3), quaternion (4),
    change of the cube position (3) and of the raw quaternion (4) since the last camera update
    (FACTS 1.6). achieved_goal: clean held cube pose (G,). desired_goal: the goal the next action
    is chosen for (G,).
    """

    metadata: typing.ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, settings=None, render_mode="rgb_array"):
        s = settings if settings is not None else EnvSettings()
        _check_choice("task", s.task, ("position", "pro"))
        _check_choice("reward", s.reward, ("paper", "xyz_z", "sparse", "dis"))
        _check_choice("reset_mode", s.reset_mode, ("inplace", "exact"))
        _check_choice("mode", s.mode, ("train", "rrc"))
        if s.step_size < 1 or s.episode_steps < 1 or s.steps_per_goal < 1:
            raise ValueError("step_size, episode_steps and steps_per_goal must be >= 1.")
        self.settings = s
        self.task = s.task
        self.render_mode = render_mode
        self.goal_dim = 3 if s.task == "position" else 7
        if s.mode == "rrc":
            self.max_steps = RRC_EPISODE_LENGTH // s.step_size
            self.goal_window = self.max_steps
        else:
            self.max_steps = s.episode_steps
            self.goal_window = s.steps_per_goal
        # HER: which goal components may be relabelled (paper: z is kept for the position task,
        # and for pro xy and the quaternion are relabelled)
        mask = np.ones(self.goal_dim, dtype=bool)
        if s.reward == "paper":
            mask[2] = False
        self.relabel_mask = mask
        self.reward_bounds = self._reward_bounds()

        self.action_space = gym.spaces.Box(-ACTION_MAX, ACTION_MAX, shape=(9,), dtype=np.float32)
        goal_box = gym.spaces.Box(-np.inf, np.inf, shape=(self.goal_dim,), dtype=np.float64)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float64),
                "achieved_goal": goal_box,
                "desired_goal": goal_box,
            }
        )
        self._cid = p.connect(p.DIRECT)
        self._built = False
        self._marker = None
        self._t = -1
        self._step_count = 0
        self._cube_scale = 1.0
        self.trajectory = None

    # ---------------------------------------------------------------------------- world building
    def _build(self, cube_pos, cube_orn):
        """(Re)build the world with the official calls in the official order (SIMULATOR.md 5)."""
        cid = self._cid
        if self._built:
            p.resetSimulation(physicsClientId=cid)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(0.001, physicsClientId=cid)
        p.loadURDF("plane_transparent.urdf", [0, 0, -0.01], physicsClientId=cid)
        fid = p.loadURDF(
            fileName=FINGER_URDF,
            basePosition=(0, 0, 0),
            baseOrientation=(0, 0, 0, 1),
            useFixedBase=1,
            flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION,
            physicsClientId=cid,
        )
        for link in JOINTS:
            # one call per link with exactly these arguments: pybullet applies the per-link values
            # of a call that sets maxJointVelocity to the base (quirk kept, SIMULATOR.md 2.4)
            p.changeDynamics(
                bodyUniqueId=fid, linkIndex=link, maxJointVelocity=10, restitution=0.8,
                jointDamping=0.0, lateralFriction=0.1, spinningFriction=0.1, rollingFriction=0.1,
                linearDamping=0.5, angularDamping=0.5, contactStiffness=0.1, contactDamping=0.05,
                physicsClientId=cid,
            )
        half = (0.38, 0.38, 0.005)
        col = p.createCollisionShape(shapeType=p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(shapeType=p.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA,
                                  physicsClientId=cid)
        table = p.createMultiBody(baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                  basePosition=(0, 0, -0.005), baseOrientation=(0, 0, 0, 1),
                                  baseMass=0, physicsClientId=cid)
        p.changeDynamics(bodyUniqueId=table, linkIndex=-1, lateralFriction=1, spinningFriction=0.001,
                         restitution=0, physicsClientId=cid)
        col = p.createCollisionShape(shapeType=p.GEOM_MESH, fileName=CONTAINMENT_STL,
                                     flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid)
        box = p.createMultiBody(baseCollisionShapeIndex=col, baseVisualShapeIndex=-1,
                                basePosition=[0, 0, 0], baseOrientation=[0, 0, 0, 1],
                                physicsClientId=cid)
        p.changeVisualShape(box, -1, rgbaColor=CONTAINMENT_RGBA, physicsClientId=cid)
        p.setJointMotorControlArray(bodyUniqueId=fid, jointIndices=JOINTS,
                                    controlMode=p.VELOCITY_CONTROL, targetVelocities=[0] * 9,
                                    forces=[0] * 9, physicsClientId=cid)
        for q_sim, j in zip(Q_SIMFINGER, JOINTS):  # SimFinger's own initial position
            p.resetJointState(fid, j, q_sim, 0, physicsClientId=cid)
        for q, j in zip(Q_INIT, JOINTS):  # TriFingerPlatform's initial_robot_position
            p.resetJointState(fid, j, q, 0, physicsClientId=cid)
        self._fid = fid
        self._cube = self._load_cube(cube_pos, cube_orn)
        self._built = True
        self._marker = None

    def _load_cube(self, pos, orn):
        kwargs = {"globalScaling": self._cube_scale} if self._cube_scale != 1.0 else {}
        return p.loadURDF(fileName=CUBE_URDF, basePosition=pos, baseOrientation=orn,
                          physicsClientId=self._cid, **kwargs)

    def _reset_inplace(self, cube_pos, cube_orn, reload_cube):
        cid, fid = self._cid, self._fid
        for q, j in zip(Q_INIT, JOINTS):
            p.resetJointState(fid, j, q, 0, physicsClientId=cid)
        if reload_cube:  # new cube width under domain randomization
            p.removeBody(self._cube, physicsClientId=cid)
            self._cube = self._load_cube(cube_pos, cube_orn)
        else:
            p.resetBasePositionAndOrientation(self._cube, cube_pos, cube_orn, physicsClientId=cid)
            p.resetBaseVelocity(self._cube, [0, 0, 0], [0, 0, 0], physicsClientId=cid)
        p.setTimeStep(0.001, physicsClientId=cid)

    def _randomize_dynamics(self, rng):
        """Per-episode dynamics of FACTS 5: U(0.9 p, 1.1 p) for the finger links, cube mass."""
        cid, fid = self._cid, self._fid
        masses = rng.uniform(0.9, 1.1, 3) * np.array([0.26, 0.25, 0.021])
        scale = rng.uniform(0.9, 1.1, 7)
        rest, jd, lf, sf, rf, ld, ad = scale * np.array([0.8, 0.0, 0.1, 0.1, 0.1, 0.5, 0.5])
        for i, link in enumerate(JOINTS):
            p.changeDynamics(fid, link, mass=masses[i % 3], restitution=rest, jointDamping=jd,
                             lateralFriction=lf, spinningFriction=sf, rollingFriction=rf,
                             linearDamping=ld, angularDamping=ad, physicsClientId=cid)
        p.changeDynamics(self._cube, -1, mass=rng.uniform(0.75, 1.25) * CUBE_MASS, physicsClientId=cid)

    # ----------------------------------------------------------------------------------- stepping
    def _capture(self, t):
        """Emulated camera frame at substep t: exact pose before the substep's physics step."""
        pos, orn = p.getBasePositionAndOrientation(self._cube, physicsClientId=self._cid)
        self._cam_t.append(t)
        self._cam_pose.append(pos + orn)

    def _advance(self, tau0, n):
        """n 1 kHz substeps with the desired torque tau0 (already clipped to +-0.396).

        Per substep, as ``SimFinger.append_desired_action``: read joint velocities, damp in place
        (tau -= k_d dq in the torque dtype), clip, set TORQUE_CONTROL, stepSimulation.
        """
        cid, fid = self._cid, self._fid
        get_states, set_motors, step = p.getJointStates, p.setJointMotorControlArray, p.stepSimulation
        torque_mode, joints, kd, lim = p.TORQUE_CONTROL, JOINTS, SAFETY_KD, MAX_MOTOR_TORQUE
        interval = 1 if self.settings.pose_every_step else CAMERA_INTERVAL
        subtract, minimum, maximum, array = np.subtract, np.minimum, np.maximum, np.array
        tau = np.empty_like(tau0)
        t = self._t
        for _ in range(n):
            t += 1
            if t % interval == 0:
                self._capture(t)
            js = get_states(fid, joints, physicsClientId=cid)
            vel = array([s[1] for s in js])
            # = tau0.copy(); tau -= kd * vel (computed in float64, stored in the torque dtype);
            # then clip(tau, -lim, lim) as min(max(.)), the same values as SimFinger's clip
            subtract(tau0, kd * vel, out=tau)
            maximum(tau, -lim, out=tau)
            minimum(tau, lim, out=tau)
            set_motors(fid, joints, torque_mode, forces=tau.tolist(), physicsClientId=cid)
            step(physicsClientId=cid)
        self._t = t
        self._q = array([s[0] for s in js])
        self._dq = vel
        self._tau = tau

    # ------------------------------------------------------------------------------- gym methods
    def reset(self, *, seed=None, options=None):
        """Start an episode: new goals, cube start, world reset, one zero-torque substep (t = 0).

        options: ``{"trajectory": [(t, goal), ...]}`` (goals for the episode; required first t = 0),
        ``{"cube_pose": (position (3,), quaternion (4,))}`` (start pose of the cube).
        """
        super().reset(seed=seed)
        s, rng = self.settings, self.np_random
        options = options or {}
        if s.domain_randomization:
            self._cube_scale = float(rng.uniform(0.95, 1.025))
        # goals: a trajectory [(t, goal)] in 1 kHz time indices
        if options.get("trajectory") is not None:
            self.trajectory = self._check_trajectory(options["trajectory"])
        elif s.mode == "rrc":
            self.trajectory = sample_rrc_trajectory(s.task, rng)
        else:
            n_goals = -(-s.episode_steps // s.steps_per_goal)
            dt = s.steps_per_goal * s.step_size
            self.trajectory = [(i * dt, sample_goal(s.task, rng)) for i in range(n_goals)]
        self._goal_times = [t for t, _ in self.trajectory]
        self._goals = np.stack([g for _, g in self.trajectory])
        # cube start
        if options.get("cube_pose") is not None:
            cube_pos, cube_orn = (tuple(float(v) for v in x) for x in options["cube_pose"])
        elif s.mode == "rrc" or not s.noisy_reset:
            cube_pos, cube_orn = RRC_INITIAL_CUBE_POSITION, (0.0, 0.0, 0.0, 1.0)
            if self._cube_scale != 1.0:
                cube_pos = (0.0, 0.0, CUBE_WIDTH * self._cube_scale / 2)
        else:
            x, y = np.clip(rng.normal(0, 0.1, 2), -0.1, 0.1)
            yaw = 2 * math.atan(rng.normal())
            cube_pos = (float(x), float(y), CUBE_WIDTH * self._cube_scale / 2)
            cube_orn = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        self.initial_cube_pose = (cube_pos, cube_orn)
        if s.reset_mode == "exact" or not self._built:
            self._build(cube_pos, cube_orn)
        else:
            self._reset_inplace(cube_pos, cube_orn, reload_cube=s.domain_randomization)
        if s.domain_randomization:
            self._randomize_dynamics(rng)
        # the reference's reset applies one zero-torque substep: time index 0
        self._t = -1
        self._cam_t, self._cam_pose = [], []
        self._advance(np.zeros(9, dtype=_TORQUE_DTYPE), 1)
        self._step_count = 0
        self._held = np.array(self._cam_pose[-1])
        self._cam_t, self._cam_pose = [self._cam_t[-1]], [self._cam_pose[-1]]
        self._obs_pose = self._noisy_pose(self._held) if s.domain_randomization else self._held
        self._prev_obs_pose = self._obs_pose
        self._vel = np.zeros(7)
        return self._observation(), {"time_index": self._t}

    def _check_trajectory(self, traj):
        try:
            out = [(int(t), np.asarray(g, dtype=np.float64).reshape(self.goal_dim)) for t, g in traj]
        except (TypeError, ValueError):
            raise ValueError(f"options['trajectory'] must be a list of (t, goal) with goals of length "
                             f"{self.goal_dim}; pass e.g. env.sample_rrc_trajectory(task, rng).") from None
        ts = [t for t, _ in out]
        if not out or ts[0] != 0 or any(b <= a for a, b in itertools.pairwise(ts)):
            raise ValueError("options['trajectory'] must start at t = 0 with strictly increasing times; "
                             "fix the time indices.")
        return out

    def _noisy_pose(self, pose):
        """Camera noise of FACTS 5: position + U(+-2 mm), orientation q (x) R_zyx(U(+-0.1 rad))."""
        rng = self.np_random
        pos = pose[:3] + rng.uniform(-0.002, 0.002, 3)
        orn = (Rotation.from_quat(pose[3:]) * Rotation.from_euler("ZYX", rng.uniform(-0.1, 0.1, 3))).as_quat()
        if np.dot(orn, pose[3:]) < 0:  # keep the sign of the clean quaternion (raw-difference features)
            orn = -orn
        return np.concatenate([pos, orn])

    def _active_goal(self, t):
        return self._goals[bisect.bisect_right(self._goal_times, t) - 1]

    def _observation(self):
        s = self.settings
        q, dq, tau = self._q, self._dq, np.asarray(self._tau, dtype=np.float64)
        pose = self._obs_pose
        if s.domain_randomization:
            rng = self.np_random
            q = np.clip(q + rng.uniform(-0.005, 0.005, 9), Q_LOW, Q_HIGH)
            dq = np.clip(dq + rng.uniform(-0.005, 0.005, 9), -MAX_VELOCITY, MAX_VELOCITY)
            tau = np.clip(tau + rng.uniform(-0.01, 0.01, 9), -ACTION_MAX, ACTION_MAX)
        obs = np.concatenate([q, dq, tau, pose, self._vel])
        ag = self._held[: self.goal_dim].copy()
        return {"observation": obs, "achieved_goal": ag, "desired_goal": self._active_goal(self._t).copy()}

    def step(self, action):
        """Apply one torque action for step_size substeps; returns (obs, r, terminated, truncated, info)."""
        if not self._built or self._t < 0:
            raise RuntimeError("Call reset() before step().")
        if self._step_count >= self.max_steps:
            raise RuntimeError("The episode is over (truncated); call reset() before step().")
        a = np.asarray(action)
        if a.shape != (9,):
            raise ValueError(f"action has shape {a.shape}; pass 9 joint torques, shape (9,).")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or inf; pass 9 finite joint torques.")
        a = a.astype(np.float32)
        if np.any(np.abs(a) > np.float32(ACTION_MAX)):
            raise ValueError(f"action is outside the action space [-{ACTION_MAX}, {ACTION_MAX}] Nm; "
                             "clip it (np.clip(a, -0.397, 0.397)).")
        s = self.settings
        goal = self._active_goal(self._t)  # the goal this action is chosen for
        t0 = self._t
        if s.domain_randomization:
            rng = self.np_random
            p.setTimeStep(rng.uniform(0.0009, 0.0012), physicsClientId=self._cid)
            a = np.clip(a + rng.uniform(-0.001, 0.001, 9), -ACTION_MAX, ACTION_MAX).astype(np.float32)
        tau0 = np.clip(a.astype(_TORQUE_DTYPE), -MAX_MOTOR_TORQUE, MAX_MOTOR_TORQUE)
        self._advance(tau0, s.step_size)
        self._step_count += 1
        info = self._substep_scores(t0)
        # held pose and observation features (FACTS 1.6 velocity rule)
        new_frame = self._cam_t[-1] > t0
        self._held = np.array(self._cam_pose[-1])
        self._cam_t, self._cam_pose = [self._cam_t[-1]], [self._cam_pose[-1]]
        if new_frame:
            self._obs_pose = self._noisy_pose(self._held) if s.domain_randomization else self._held
        diff = self._obs_pose - self._prev_obs_pose
        if np.any(diff != 0):
            self._vel = diff
        self._prev_obs_pose = self._obs_pose
        obs = self._observation()
        ag = obs["achieved_goal"]
        reward = float(self.compute_reward(ag, goal, None))
        pos_err = float(np.linalg.norm(ag[:3] - goal[:3]))
        ori_err = float(quat_angle(goal[3:], self._held[3:])) if self.goal_dim == 7 else float(
            quat_angle(np.array([0.0, 0.0, 0.0, 1.0]), self._held[3:]))
        xy_err = float(np.linalg.norm(ag[:2] - goal[:2]))
        pos_ok = pos_err <= s.success_threshold
        ori_ok = ori_err <= s.ori_threshold
        info.update(
            is_success=float(pos_ok and (ori_ok or self.goal_dim == 3)),
            pos_error=pos_err,
            xy_error=xy_err,
            xy_success=float(xy_err <= s.xy_threshold),  # what r_xy (Eq. 3) rewards
            ori_error=ori_err,
            pos_success=float(pos_ok),
            ori_success=float(ori_ok),
            time_index=self._t,
        )
        truncated = self._step_count >= self.max_steps
        return obs, reward, False, truncated, info

    def _substep_scores(self, t0):
        """Scores of substeps t0+1 .. t0+n, vectorised over segments of constant (held pose, goal).

        rrc_score = -sum_t c(goal(t), pose(t)) with c of Eq. 1 (move_cube_on_trajectory.evaluate_state,
        goal active at index t, camera pose held at t); pro also rrc2020_score (difficulty-4 cost
        (c + angle/pi)/2), pos_dev = sum_t ||e_xyz||, ori_dev = sum_t angle.
        """
        n = self.settings.step_size
        # segment starts: the first substep, new camera frames, goal switches (few per step)
        starts = sorted({t0 + 1, *(c for c in self._cam_t if c > t0 + 1),
                         *(g for g in self._goal_times if t0 + 1 < g <= t0 + n)})
        counts = np.diff(np.array(starts + [t0 + n + 1]))
        seg_pose = np.array([self._cam_pose[bisect.bisect_right(self._cam_t, t) - 1] for t in starts])
        seg_goal = self._goals[[bisect.bisect_right(self._goal_times, t) - 1 for t in starts]]
        cost = rrc_position_cost(seg_goal[:, :3], seg_pose[:, :3])
        info = {"rrc_score": -float(np.sum(cost * counts))}
        if self.goal_dim == 7:
            angle = quat_angle(seg_goal[:, 3:], seg_pose[:, 3:])
            dist = np.linalg.norm(seg_goal[:, :3] - seg_pose[:, :3], axis=-1)
            info["rrc2020_score"] = -float(np.sum((cost + angle / np.pi) / 2 * counts))
            info["pos_dev"] = float(np.sum(dist * counts))
            info["ori_dev"] = float(np.sum(angle * counts))
        return info

    # ----------------------------------------------------------------------------------- rewards
    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """Learning reward for achieved goal(s) after the action vs goal(s); any leading shape.

        paper: r_xy (Eq. 3) + r_z (Eq. 4) [+ r_ori (Eq. 5) for pro]; xyz_z: the same formula;
        sparse: -[||e_xyz|| > success_threshold] [+ r_ori]; dis: r_dis (Eq. 6) [+ r_ori].
        ``info`` is ignored. Returns a float for a single goal, else an array of the batch shape.
        """
        s = self.settings
        ag = np.asarray(achieved_goal, dtype=np.float64)
        g = np.asarray(desired_goal, dtype=np.float64)
        d = ag[..., :3] - g[..., :3]
        if s.reward in ("paper", "xyz_z"):
            r_xy = -(np.linalg.norm(d[..., :2], axis=-1) > s.xy_threshold).astype(np.float64)
            dz = g[..., 2] - ag[..., 2]
            r_z = np.where(dz > 0, -s.z_scale * np.abs(dz), -(s.z_scale / 2) * np.abs(dz))
            r = r_xy + r_z
        elif s.reward == "sparse":
            r = -(np.linalg.norm(d, axis=-1) > s.success_threshold).astype(np.float64)
        else:
            r = -np.linalg.norm(d, axis=-1)
        if self.goal_dim == 7:
            r = r - (quat_angle(g[..., 3:7], ag[..., 3:7]) > s.ori_threshold)
        return float(r) if np.ndim(r) == 0 else r

    def _reward_bounds(self):
        s = self.settings
        n_ori = 1.0 if self.goal_dim == 7 else 0.0
        if s.reward in ("paper", "xyz_z"):
            low = -1.0 - s.z_scale * (MAX_HEIGHT - MIN_HEIGHT)
        elif s.reward == "sparse":
            low = -1.0
        else:
            low = -float(np.hypot(2 * ARENA_RADIUS, MAX_HEIGHT))
        return (low - n_ori, 0.0)

    # ------------------------------------------------------------------------------------ render
    def render(self, width=320, height=240):
        """RGB frame (height, width, 3) uint8 from pybullet's CPU renderer, goal shown as a green
        translucent cube (a visual-only body: it has no collision shape, so physics is unchanged)."""
        if not self._built:
            raise RuntimeError("Call reset() before render().")
        cid = self._cid
        goal = self._active_goal(max(self._t, 0))
        orn = goal[3:7] if self.goal_dim == 7 else (0, 0, 0, 1)
        if self._marker is None:
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[CUBE_WIDTH / 2] * 3,
                                      rgbaColor=(0.1, 0.9, 0.1, 0.45), physicsClientId=cid)
            self._marker = p.createMultiBody(baseVisualShapeIndex=vis, basePosition=goal[:3],
                                             baseOrientation=orn, physicsClientId=cid)
        p.resetBasePositionAndOrientation(self._marker, goal[:3], orn, physicsClientId=cid)
        view = p.computeViewMatrixFromYawPitchRoll((0, 0, 0.05), 0.65, 45.0, -45.0, 0.0, 2,
                                                   physicsClientId=cid)
        proj = p.computeProjectionMatrixFOV(50.0, width / height, 0.01, 2.0, physicsClientId=cid)
        img = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                               physicsClientId=cid)[2]
        return np.asarray(img, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self):
        if getattr(self, "_cid", None) is not None and p.isConnected(self._cid):
            p.disconnect(self._cid)
        self._cid = None
        self._built = False

    def __del__(self):
        with contextlib.suppress(AttributeError, TypeError, p.error):  # interpreter shutdown
            self.close()

    # state access for tests and tools
    def robot_state(self):
        """(q, dq, applied torque) of the last observation (before DR noise)."""
        return self._q.copy(), self._dq.copy(), np.array(self._tau)

    def cube_state(self):
        """Current exact cube (position, quaternion) from the simulator."""
        pos, orn = p.getBasePositionAndOrientation(self._cube, physicsClientId=self._cid)
        return np.array(pos), np.array(orn)


def make(task="position", **settings):
    """Create the env: ``make(task="pro", reward="sparse", mode="rrc")``. Settings: EnvSettings."""
    names = {f.name for f in fields(EnvSettings)}
    bad = sorted(set(settings) - names)
    if bad:
        raise ValueError(f"unknown env setting(s) {', '.join(bad)}; valid ones: {', '.join(sorted(names))}.")
    return CubeTrajectoryEnv(EnvSettings(task=task, **settings))


# --------------------------------------------------------------------------------------------------
# Benchmark: ours vs the reference loop vs the physics floor (python env.py --benchmark)
# --------------------------------------------------------------------------------------------------


def _busy_jiffies():
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    return sum(v) - v[3] - v[4]  # everything but idle and iowait


def _timed(fn):
    """Run fn(); return (wall s, CPU s of this process, mean CPU cores used by OTHER processes)."""
    hz = os.sysconf("SC_CLK_TCK")
    j0, c0, t0 = _busy_jiffies(), time.process_time(), time.perf_counter()
    fn()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return wall, cpu, max(0.0, (_busy_jiffies() - j0) / hz - cpu) / wall


def _record(env_):
    q, dq, tau = env_.robot_state()
    return np.concatenate([q, dq, tau, env_._held[:7]])


def _run_ours(actions, reset_mode, states=None):
    """Our env from the official start (no noisy reset), resets included; per-step states."""
    e = make("position", noisy_reset=False, reset_mode=reset_mode, episode_steps=actions.shape[1])
    e.reset(seed=0)  # build the world once before timing

    def run():
        for ep in range(actions.shape[0]):
            e.reset(seed=ep)
            if states is not None:
                states.append(_record(e))
            for a in actions[ep]:
                e.step(a)
                if states is not None:
                    states.append(_record(e))

    out = _timed(run)
    e.close()
    return out


def _run_floor(actions):
    """Wall and CPU time spent inside stepSimulation only, on the trajectory of our in-place loop."""
    spent = np.zeros(2)
    real_step = p.stepSimulation
    clock, cpu_clock = time.perf_counter, time.process_time

    def timed_step(*args, **kwargs):
        t0, c0 = clock(), cpu_clock()
        real_step(*args, **kwargs)
        spent[0] += clock() - t0
        spent[1] += cpu_clock() - c0

    p.stepSimulation = timed_step
    try:
        _, _, other = _run_ours(actions, "inplace")
    finally:
        p.stepSimulation = real_step
    return spent[0], spent[1], other


def _run_reference(actions, states=None, steps_per_action=50):
    """The reference loop: a new official TriFingerPlatform per episode (camera_delay_steps=0),
    one zero-torque step, then per 1 kHz step append_desired_action + the observation built."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from trifinger_simulation import TriFingerPlatform
        from trifinger_simulation.tasks import move_cube

    def observe(pl, t):
        ro = pl.get_robot_observation(t)
        pose = pl.get_camera_observation(t).filtered_object_pose
        return np.concatenate([ro.position, ro.velocity, ro.torque, pose.position, pose.orientation])

    def run():
        platform = None
        for ep in range(actions.shape[0]):
            del platform
            platform = TriFingerPlatform(initial_object_pose=move_cube.Pose(position=RRC_INITIAL_CUBE_POSITION),
                                         camera_delay_steps=0)
            t = platform.append_desired_action(platform.Action(torque=np.zeros(9, dtype=np.float32)))
            obs = observe(platform, t)
            if states is not None:
                states.append(obs)
            for a in actions[ep]:
                for _ in range(steps_per_action):
                    t = platform.append_desired_action(platform.Action(torque=a))
                    obs = observe(platform, t)
                if states is not None:
                    states.append(obs)

    return _timed(run)


def benchmark(episodes=6, steps=50, repeats=1, seed=0):
    """Agent steps per second, resets included, of ours (in-place reset; also exact reset), of the
    reference loop, and the physics floor (agent steps per second of time spent inside
    stepSimulation), all on the same random-torque trajectories from the official start, run
    interleaved; medians over repeats. ``*_cpu`` values use this process's CPU time instead of wall
    time (less sensitive to other jobs on the machine). bit_identical: ours with exact resets equals
    the reference loop at every agent step (joint q, dq, applied torque, cube pose)."""
    actions = np.random.default_rng(seed).uniform(-ACTION_MAX, ACTION_MAX, (episodes, steps, 9)).astype(np.float32)
    n = episodes * steps
    wall = {"ours": [], "ours_exact": [], "reference": [], "floor": []}
    cpu = {k: [] for k in wall}
    others, identical = [], True
    for rep in range(repeats):
        ours_states, ref_states = [], []
        runs = {
            "ours": lambda: _run_ours(actions, "inplace"),
            "ours_exact": lambda st=ours_states: _run_ours(actions, "exact", st),
            "reference": lambda st=ref_states: _run_reference(actions, st),
            "floor": lambda: _run_floor(actions),
        }
        order = list(runs) if rep % 2 == 0 else list(runs)[::-1]
        for k in order:
            w, c, o = runs[k]()
            wall[k].append(n / w)
            cpu[k].append(n / c)
            others.append(o)
        identical &= len(ours_states) == len(ref_states) and bool(np.array_equal(ours_states, ref_states))
    w = {k: float(np.median(v)) for k, v in wall.items()}
    c = {k: float(np.median(v)) for k, v in cpu.items()}
    return {
        "ours_steps_per_s": round(w["ours"], 1),
        "reference_steps_per_s": round(w["reference"], 1),
        "floor_steps_per_s": round(w["floor"], 1),
        "speedup": round(w["ours"] / w["reference"], 3),
        "ours_over_floor": round(w["ours"] / w["floor"], 3),
        "bit_identical": bool(identical),
        "ours_exact_reset_steps_per_s": round(w["ours_exact"], 1),
        "speedup_exact_reset": round(w["ours_exact"] / w["reference"], 3),
        "ours_steps_per_cpu_s": round(c["ours"], 1),
        "reference_steps_per_cpu_s": round(c["reference"], 1),
        "floor_steps_per_cpu_s": round(c["floor"], 1),
        "speedup_cpu": round(c["ours"] / c["reference"], 3),
        "ours_over_floor_cpu": round(c["ours"] / c["floor"], 3),
        "episodes": episodes,
        "steps_per_episode": steps,
        "repeats": repeats,
        "other_load_cores_mean": round(float(np.mean(others)), 2),
        "other_load_cores_max": round(float(np.max(others)), 2),
    }


def main(argv=None):
    """CLI: ``python env.py --benchmark`` prints one JSON line; without flags, a short smoke run."""
    ap = argparse.ArgumentParser(description="TriFingerPro cube env (official simulator physics).")
    ap.add_argument("--benchmark", action="store_true", help="ours vs reference loop vs physics floor, one JSON line")
    ap.add_argument("--episodes", type=int, default=6, help="benchmark episodes")
    ap.add_argument("--steps", type=int, default=50, help="agent steps per benchmark episode")
    ap.add_argument("--repeats", type=int, default=1, help="benchmark repeats (medians are printed)")
    ap.add_argument("--seed", type=int, default=0, help="random seed")
    ap.add_argument("--task", default="position", choices=["position", "pro"], help="task of the smoke run")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.steps < 1 or args.repeats < 1:
        ap.error("--episodes, --steps and --repeats must be >= 1")
    if args.benchmark:
        print(json.dumps(benchmark(args.episodes, args.steps, args.repeats, args.seed)))
        return 0
    e = make(args.task)
    e.reset(seed=args.seed)
    total, t0 = 0.0, time.perf_counter()
    for _ in range(e.max_steps):
        _, r, _, _, info = e.step(e.action_space.sample())
        total += r
    print(json.dumps({"task": args.task, "steps": e.max_steps, "return": round(total, 3),
                      "final_pos_error": round(info["pos_error"], 4), "rrc_score": round(info["rrc_score"], 3),
                      "steps_per_s": round(e.max_steps / (time.perf_counter() - t0), 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
