"""TriFingerPro cube tasks of the paper on the official ``trifinger-simulation`` physics.

Read top to bottom: the task (this docstring, the constants, EnvSettings), the goal / reward / cost
math, the gymnasium env (its API first, world building and stepping after), the geometry of the
"fast" training physics, and the benchmark / physics-comparison command line at the bottom.

Tasks (paper, Methods "Environment"); ``env.make(task, **settings)`` builds one, and so does
``gymnasium.make(env.GYM_IDS[task], **settings)`` (ids registered on import):

* ``position``: "Move Cube on Trajectory" (RRC 2021). Goal g = cube position (x, y, z); G = 3.
* ``pro``: "Move Cube on Trajectory Pro". Goal g = (x, y, z, qx, qy, qz, qw); G = 7.

One agent step applies one torque action a in [-0.397, 0.397]^9 (Nm) for ``step_size`` = 50
simulator steps of 1 ms (20 Hz control over 1 kHz physics). A training episode has 90 agent steps
with a new goal every 30; an RRC evaluation episode (``mode="rrc"``) has 2,400 agent steps
(120,000 simulator steps) with goals starting at t = 0, 30000, 40000, ..., 110000.

Rewards, from the achieved goal ag AFTER the action and the goal g the action was chosen for:

    r_xy  = -[ ||ag_xy - g_xy|| > xy_threshold ]                                   (Eq. 3)
    r_z   = -a |g_z - ag_z| if g_z > ag_z  else  -(a/2) |g_z - ag_z|,  a = 20       (Eq. 4)
    r_ori = -[ angle(g_q^-1 ag_q) > ori_threshold ]                               (Eq. 5)
    r_dis = -||ag_xyz - g_xyz||                                                   (Eq. 6)

reward="paper" (and "xyz_z", the same formula with z relabelled by HER too) is r_xy + r_z;
"sparse" is -[||ag_xyz - g_xyz|| > 2 cm]; "dis" is r_dis; the pro task adds r_ori to each.

RRC evaluation cost per 1 kHz step, as ``move_cube_on_trajectory.evaluate_state`` (Eq. 1):

    c = (||e_xy|| / (2 * 0.195) + |e_z| / 0.1) / 2,   info["rrc_score"] = -sum of c over the step

and for pro also the RRC 2020 pose cost (c + angle / pi) / 2 of ``move_cube.evaluate_state(..., 4)``
(Eq. 2 as the official code computes it), info["rrc2020_score"].

Time-index semantics (RRC): reset() performs one zero-torque substep with index t = 0; after agent
step k the time index is t = 50 k. The robot part of an observation is the joint state *before* the
last substep (1 ms stale, as ``get_robot_observation(t)``) and the torque applied in that substep.
The cube pose is the exact simulator pose sampled by an emulated 10 fps camera at substeps
t = 0, 100, 200, ... (before that substep's physics step) and held in between, with no delay.

Physics (``EnvSettings.physics`` and ``.robot``):

* ``physics="official"`` (default): the world is built with direct pybullet calls in exactly the order
  of the official ``TriFingerPlatform`` (trifingerpro URDF, table, containment, ColoredCubeV2), and
  every 1 ms substep runs the official ``SimFinger`` torque safety check in the same float32 order:

      tau = clip(a, +-0.396);  tau -= k_d * dq  (in place, float32);  tau = clip(tau, +-0.396)

  so trajectories are bit-identical to ``TriFingerPlatform(camera_delay_steps=0)`` (test_all.py
  checks this). The observation is built once per agent step, not at every substep.
* ``physics="fast"`` (for training) changes collision geometry only: each finger link collides with a
  reduced convex hull of its official mesh (24-32 vertices instead of 212-577, at most 1.5 mm smaller
  for the lower links and tips, under 3 mm for the others) and the concave containment trimesh
  becomes a ring of convex pieces; masses, inertias, friction, joint limits, self-collision and the
  official ``changeDynamics`` calls are unchanged.
* ``robot="rrc2021"`` gives the fingertips the 2021 robot_properties_fingers inertial (0.031 kg at
  the tip origin; 2.0.2 has 0.0092 kg).

Where this env differs from the authors' code, see the README's "Deviations from the reference
code" table.
"""

import argparse
import bisect
import contextlib
import ctypes
import functools
import hashlib
import importlib.util
import itertools
import json
import math
import os
import pathlib
import re
import sys
import tempfile
import time
import typing
from dataclasses import dataclass, fields

import gymnasium as gym
import numpy as np
from scipy.optimize import nnls
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation


@contextlib.contextmanager
def quiet_output():
    """Send what third-party imports print to /dev/null at the file-descriptor level: pybullet's
    "pybullet build time" line (C printf) and the deprecated gym's "unmaintained" notice."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved, devnull = (os.dup(1), os.dup(2)), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        ctypes.CDLL(None).fflush(None)  # C stdio buffers (pybullet's printf) also go to /dev/null
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


with quiet_output():
    import pybullet as p  # noqa: E402 (imported quietly, see quiet_output)
    import pybullet_data  # noqa: E402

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
CUBE_URDF = str(_TS_DIR / "data" / "cube_v2" / "cube_v2.urdf")  # its cube_v2.obj and texture colour the faces

TASKS = ("position", "pro")
REWARDS = ("paper", "xyz_z", "sparse", "dis")
PHYSICS_CHOICES = ("official", "fast")
ROBOT_CHOICES = ("current", "rrc2021")

# robot (trifingerpro URDF, SimFinger, trifingerpro_limits)
JOINTS = [2, 4, 6, 9, 11, 13, 16, 18, 20]  # upper/middle/lower link of fingers 0, 120, 240
FINGER_LINKS = {"upper": 2, "middle": 4, "lower": 6, "tip": 7}  # link indices of finger 0
TIP_LINKS = [7, 14, 21]
ACTION_MAX = 0.397  # trifingerpro_limits.max_torque_Nm (action space bound)
MAX_MOTOR_TORQUE = 0.396  # SimFinger.max_motor_torque (applied clip)
SAFETY_KD = np.array([0.08, 0.08, 0.04] * 3)  # SimFinger.safety_kd
Q_SIMFINGER = [0, 0.9, -1.7] * 3  # finger_types_data initial joint positions (SimFinger init)
Q_INIT = np.array([0.0, 0.9, -1.7] * 3, dtype=np.float32)  # trifingerpro_limits default (float32)
Q_LOW = np.array([-0.33, 0.0, -2.7] * 3, dtype=np.float32)
Q_HIGH = np.array([1.0, 1.57, 0.0] * 3, dtype=np.float32)
MAX_VELOCITY = 10.0
# SimFinger's changeDynamics values of every finger link (with maxJointVelocity=10,
# contactStiffness=0.1, contactDamping=0.05); domain randomization scales these 7
FINGER_DYNAMICS = {"restitution": 0.8, "jointDamping": 0.0, "lateralFriction": 0.1, "spinningFriction": 0.1,
                   "rollingFriction": 0.1, "linearDamping": 0.5, "angularDamping": 0.5}

# world (TriFingerPlatform)
SIM_DT = 0.001  # s: one simulator step (1 kHz)
STEP_SIZE = 50  # simulator steps per agent step (20 Hz control)
GRAVITY = (0, 0, -9.81)
TABLE_HALF_EXTENTS = (0.38, 0.38, 0.005)
TABLE_RGBA = (53.0 / 255.0, 58.0 / 255.0, 50.0 / 255.0, 1.0)
CONTAINMENT_RGBA = tuple(((0x8F8D95 >> s) & 0xFF) / 0xFF for s in (16, 8, 0)) + (1.0,)
CAMERA_INTERVAL = 100  # substeps between camera frames (10 fps at 1 kHz)
IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0])

# cube and goals (move_cube, move_cube_on_trajectory)
CUBE_WIDTH = 0.065  # move_cube._CUBE_WIDTH
CUBE_MASS = 0.094  # cube_v2.urdf
ARENA_RADIUS = 0.195  # move_cube._ARENA_RADIUS (d_r of Eq. 1)
CUBE_3D_RADIUS = CUBE_WIDTH * np.sqrt(3) / 2
GOAL_XY_RADIUS = ARENA_RADIUS - CUBE_3D_RADIUS  # 0.138708 m
MIN_HEIGHT = CUBE_WIDTH / 2  # 0.0325
MAX_HEIGHT = 0.1  # d_h of Eq. 1
RRC_EPISODE_LENGTH = 120_000  # move_cube_on_trajectory.EPISODE_LENGTH
RRC_FIRST_GOAL_DURATION = 30_000
RRC_GOAL_DURATION = 10_000
# The official RRC 2021 start: move_cube_on_trajectory.INITIAL_CUBE_POSITION = (0, 0, 0.0325), a python
# float, as the official scorer replay_action_log.py and gym CubeTrajectoryEnv pass it to
# TriFingerPlatform. (TriFingerPlatform() without a pose uses float32(0.0325), 1.2e-9 m lower, and a
# zero-torque RRC episode then diverges chaotically from the scorer's: test_all.py shows both.)
RRC_INITIAL_CUBE_POSITION = (0.0, 0.0, CUBE_WIDTH / 2)

OBS_DIM = 41  # q, dq, torque (9 each), cube pose (7), its last change (7): authors' code

# training start and domain randomization (authors' code)
START_XY_SD, START_XY_MAX = 0.1, 0.1  # cube xy ~ clip(N(0, 0.1), +-0.1) m; yaw = 2 atan(N(0, 1))
LIFT_HEIGHT = 0.055  # m: a cube centre above this (2.25 cm off the floor) counts as lifted (info['lifted'])
AIRBORNE_CLEARANCE = 0.01  # m: a cube whose lowest corner is this far up is off the floor (info['airborne'])
DR_CUBE_SCALE = (0.95, 1.025)  # cube width factor, per episode
DR_PARAM_SCALE = (0.9, 1.1)  # factor on link masses and FINGER_DYNAMICS, per episode
DR_LINK_MASSES = np.array([0.26, 0.25, 0.021])  # kg: upper, middle, lower link before the factor
DR_CUBE_MASS_SCALE = (0.75, 1.25)  # factor on CUBE_MASS, per episode
DR_TIME_STEP = (0.0009, 0.0012)  # s: simulator step, per agent step
DR_ACTION_NOISE = 0.001  # Nm, uniform, per agent step
DR_JOINT_NOISE = 0.005  # rad and rad/s, uniform, on q and dq of the observation
DR_TORQUE_NOISE = 0.01  # Nm, uniform, on the torque of the observation
DR_CAMERA_POS_NOISE = 0.002  # m, uniform, per camera frame
DR_CAMERA_ORI_NOISE = 0.1  # rad, uniform ZYX Euler angles, per camera frame

# render(): two views side by side above a caption; save_video writes them
VIEW_SIZE = (320, 240)  # px per view
RENDER_VIEWS = {  # camera target (m), distance (m), yaw, pitch, vertical field of view (deg)
    "above": ((0.0, 0.0, 0.03), 0.42, 0.0, -62.0, 50.0),  # over the wall, between the finger links
    "side": ((0.0, 0.0, 0.06), 0.45, 30.0, -8.0, 40.0),  # at table height: how high the cube is
}
CAPTION_HEIGHT = 32  # px: 240 + 32 = 17 x 16, the macro block of imageio's MP4 writer
CAPTION_RGB, POSED_RGB = (235, 235, 235), (120, 240, 120)  # caption text; green while the pose is reached
POSE_REACHED = "POSE REACHED"  # Pro caption: position within 2 cm and orientation within 22 deg
MARKER_EDGE = 0.002  # m: thickness of the goal's wire cube (a solid marker would hide the cube)
MARKER_PATCH = 0.6  # Pro marker: a square of the cube face's colour on each face, this share of its width,
MARKER_PATCH_DEPTH = 0.001  # m thick, just inside the face: a cube at its goal pose covers it
VIDEO_EVERY = 2  # agent steps per video frame
VIDEO_FPS = 1000 // STEP_SIZE // VIDEO_EVERY  # 10 frames per second of episode time (20 Hz control)
VIDEO_SUFFIXES = (".gif", ".mp4", ".png")  # save_video: an animation, or a still of STILL_FRAMES frames
STILL_FRAMES, STILL_COLUMNS = 4, 2


def _check_choice(name, value, choices):
    if value not in choices:
        raise ValueError(f"{name}={value!r} is not supported; use one of {', '.join(map(repr, choices))}.")


# --------------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------------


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
    step_size: int = STEP_SIZE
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
    """Training start: cube xy ~ clip(N(0, 0.1), +-0.1), yaw = 2 atan(N(0, 1)) (authors' code)."""
    start_yaw_walk: bool = False
    """Noisy start yaw as the authors' code draws it: z_k = z_(k-1) + N(0, 1) over this env's resets
    (z_0 = 0), yaw = 2 atan(z_k); it drifts towards +-180 deg, i.e. axis-aligned (README deviations)."""
    reset_mode: str = "exact"
    """'exact': resetSimulation + rebuild, every episode as a fresh env's (fast physics ~10 ms without
    visuals); 'inplace': reset body states (~1 ms), but contact caches carry over between episodes."""
    domain_randomization: bool = False
    """Domain randomization of the authors' code (dynamics per episode, noise per step, policy input only)."""
    pose_every_step: bool = False
    """Read the cube pose at every substep instead of the 10 fps sample-and-hold camera."""
    mode: str = "train"
    """'train' (episode_steps, goal every steps_per_goal) or 'rrc' (RRC 2021 evaluation episode)."""
    physics: str = "official"
    """'official' (bit-identical to TriFingerPlatform) or 'fast' (reduced finger-link hulls and a
    convex containment ring; collision geometry only, for training)."""
    robot: str = "current"
    """'current' (robot_properties_fingers 2.0.2) or 'rrc2021' (its 2021 fingertip inertials, 0.031 kg)."""


def make(task="position", **settings):
    """Create the env: ``make(task="pro", reward="sparse", mode="rrc")``. Settings: EnvSettings."""
    names = {f.name for f in fields(EnvSettings)}
    bad = sorted(set(settings) - names)
    if bad:
        raise ValueError(f"unknown env setting(s) {', '.join(bad)}; valid ones: {', '.join(sorted(names))}.")
    return CubeTrajectoryEnv(EnvSettings(task=task, **settings))


GYM_IDS = {"position": "TriFingerMoveCubeOnTrajectory-v0", "pro": "TriFingerMoveCubeOnTrajectoryPro-v0"}


def gym_make(task, render_mode="rgb_array", **settings):
    """Entry point of ``gymnasium.make(env.GYM_IDS[task], **settings)``: ``make(task, **settings)``,
    plus gymnasium's render_mode argument (None or 'rgb_array', the only frames this env renders)."""
    _check_choice("render_mode", render_mode, (None, *CubeTrajectoryEnv.metadata["render_modes"]))
    e = make(task, **settings)
    e.render_mode = render_mode
    return e


for _task, _gym_id in GYM_IDS.items():
    if _gym_id not in gym.registry:  # a second import (importlib.reload) keeps the first registration
        # max_episode_steps=None: no TimeLimit wrapper. The env truncates itself after episode_steps
        # (2,400 steps in mode 'rrc'); a registered limit would cut RRC episodes and ignore episode_steps.
        gym.register(_gym_id, entry_point=f"{__name__}:gym_make", max_episode_steps=None,
                     kwargs={"task": _task})


# --------------------------------------------------------------------------------------------------
# Goals, rewards (Eq. 3-6) and the RRC cost (Eq. 1, 2), vectorised over any leading shape
# --------------------------------------------------------------------------------------------------


def _unit_pair(q_goal, q_actual):
    """conj(q_goal) and q_actual, both normalised, as (x, y, z, w) component tuples (quaternions xyzw)."""
    g = np.asarray(q_goal, dtype=np.float64)
    a = np.asarray(q_actual, dtype=np.float64)
    g = g / np.sqrt(np.sum(g * g, axis=-1, keepdims=True))
    a = a / np.sqrt(np.sum(a * a, axis=-1, keepdims=True))
    return (-g[..., 0], -g[..., 1], -g[..., 2], g[..., 3]), (a[..., 0], a[..., 1], a[..., 2], a[..., 3])


def _quat_mul(p, q):
    """Hamilton product p (x) q of (x, y, z, w) component tuples."""
    (px, py, pz, pw), (qx, qy, qz, qw) = p, q
    return (pw * qx + qw * px + py * qz - pz * qy, pw * qy + qw * py + pz * qx - px * qz,
            pw * qz + qw * pz + px * qy - py * qx, pw * qw - px * qx - py * qy - pz * qz)


def quat_angle(q_goal, q_actual):
    """Angle (rad, in [0, pi]) of the relative rotation q_goal^-1 * q_actual (quaternions xyzw).

    angle = 2 atan2(||v||, |w|) with (v, w) = conj(q_goal) (x) q_actual, both normalised; this is
    scipy's ``(R.from_quat(g).inv() * R.from_quat(a)).magnitude()`` and is sign-invariant.
    """
    vx, vy, vz, w = _quat_mul(*_unit_pair(q_goal, q_actual))
    return 2.0 * np.arctan2(np.sqrt(vx * vx + vy * vy + vz * vz), np.abs(w))


def tilt_angle(q_goal, q_actual):
    """The part of quat_angle(q_goal, q_actual) that no turn of the cube about the vertical axis
    removes ("tilt"): min over psi of the angle of R_g^-1 R_z(psi) R_a (rad, in [0, pi]).

    The angle of R_g^-1 R_z(psi) R_a equals that of R_z(psi) R_a R_g^-1 (a conjugate), so take
    (x, y, z, w) = q_actual (x) conj(q_goal), the relative rotation in the world frame: turning by psi
    maps w to w cos(psi/2) - z sin(psi/2) and keeps x^2 + y^2, so the best turn leaves
        tilt = 2 atan2(sqrt(x^2 + y^2), sqrt(z^2 + w^2)).
    quat_angle - tilt is the part that a turn about the vertical axis alone removes ("yaw").
    """
    g_conj, a = _unit_pair(q_goal, q_actual)
    x, y, z, w = _quat_mul(a, g_conj)
    return 2.0 * np.arctan2(np.sqrt(x * x + y * y), np.sqrt(z * z + w * w))


def lowest_corner_height(pos, quat, width=CUBE_WIDTH):
    """Height (m) of a cube's lowest corner: z - (width / 2) (|R_zx| + |R_zy| + |R_zz|), where R_zx, R_zy,
    R_zz is the bottom row of the rotation matrix of quat (xyzw). A cube resting on a face is at 0, and
    so is one tipped onto an edge or a corner (its centre then up to width sqrt(3) / 2 = 5.63 cm high)."""
    x, y, z, w = (np.asarray(quat, dtype=np.float64)[..., i] for i in range(4))
    n = x * x + y * y + z * z + w * w
    row = np.abs(2 * (x * z - w * y)) + np.abs(2 * (y * z + w * x)) + np.abs(n - 2 * (x * x + y * y))
    return np.asarray(pos, dtype=np.float64)[..., 2] - width / 2 * row / n


def goal_reward(achieved_goal, desired_goal, settings):
    """Learning reward of achieved goal(s) vs goal(s) of ``settings.task``; any leading shape.

    paper / xyz_z: r_xy (Eq. 3) + r_z (Eq. 4); sparse: -[||e_xyz|| > success_threshold];
    dis: r_dis (Eq. 6); the pro task adds r_ori (Eq. 5). Returns an array of the batch shape.
    """
    s = settings
    ag = np.asarray(achieved_goal, dtype=np.float64)
    g = np.asarray(desired_goal, dtype=np.float64)
    d = ag[..., :3] - g[..., :3]
    if s.reward in ("paper", "xyz_z"):
        r = position_reward(ag, g, s)
    elif s.reward == "sparse":
        r = -(np.linalg.norm(d, axis=-1) > s.success_threshold).astype(np.float64)
    else:
        r = -np.linalg.norm(d, axis=-1)
    if s.task == "pro":
        r = r + orientation_reward(ag, g, s)
    return r


def position_reward(ag, g, s):
    """The paper's position terms r_xy (Eq. 3) + r_z (Eq. 4):
    r_xy = -[||ag_xy - g_xy|| > xy_threshold], r_z = -a|dz| if dz = g_z - ag_z > 0 else -(a/2)|dz|."""
    r_xy = -(np.linalg.norm(ag[..., :2] - g[..., :2], axis=-1) > s.xy_threshold).astype(np.float64)
    dz = g[..., 2] - ag[..., 2]
    r_z = np.where(dz > 0, -s.z_scale * np.abs(dz), -(s.z_scale / 2) * np.abs(dz))
    return r_xy + r_z


def orientation_reward(ag, g, s):
    """r_ori (Eq. 5) = -[angle(q_goal^-1 q) > ori_threshold], goals xyz + quaternion xyzw."""
    return -(quat_angle(g[..., 3:7], ag[..., 3:7]) > s.ori_threshold).astype(np.float64)


def reward_bounds(settings):
    """(low, high) of goal_reward over the goal space (the critic's target clamp in ddpg.py)."""
    s = settings
    n_ori = 1.0 if s.task == "pro" else 0.0
    if s.reward in ("paper", "xyz_z"):
        low = -1.0 - s.z_scale * (MAX_HEIGHT - MIN_HEIGHT)
    elif s.reward == "sparse":
        low = -1.0
    else:
        low = -float(np.hypot(2 * ARENA_RADIUS, MAX_HEIGHT))
    return (low - n_ori, 0.0)


def relabel_mask(settings):
    """Goal components HER may relabel: all but z for reward "paper" (paper, "Rewards and HER": the
    position task relabels xy only; pro relabels xy and the quaternion), else all."""
    mask = np.ones(3 if settings.task == "position" else 7, dtype=bool)
    if settings.reward == "paper":
        mask[2] = False
    return mask


def rrc_position_cost(goal_pos, actual_pos):
    """RRC 2021 cost (Eq. 1): (||e_xy|| / (2 d_r) + |e_z| / d_h) / 2, d_r = 0.195, d_h = 0.1."""
    d = np.asarray(goal_pos, dtype=np.float64) - np.asarray(actual_pos, dtype=np.float64)
    xy = np.linalg.norm(d[..., :2], axis=-1)
    z = np.abs(d[..., 2])
    return (xy / (ARENA_RADIUS * 2) + z / MAX_HEIGHT) / 2


def rrc_scores(goals, poses, counts):
    """Scores of runs of substeps with constant (goal, held camera pose): goals and poses (k, G) and
    (k, 7), counts (k,) substeps per run. rrc_score = -sum c (Eq. 1, per 1 kHz step, as
    ``move_cube_on_trajectory.evaluate_state``); for 7-D goals also rrc2020_score = -sum (c + angle/pi)/2
    (``move_cube.evaluate_state`` difficulty 4), pos_dev = sum ||e_xyz||, ori_dev = sum angle,
    tilt_dev = sum tilt_angle."""
    cost = rrc_position_cost(goals[:, :3], poses[:, :3])
    scores = {"rrc_score": -float(np.sum(cost * counts))}
    if goals.shape[1] == 7:
        angle = quat_angle(goals[:, 3:], poses[:, 3:])
        dist = np.linalg.norm(goals[:, :3] - poses[:, :3], axis=-1)
        scores["rrc2020_score"] = -float(np.sum((cost + angle / np.pi) / 2 * counts))
        scores["pos_dev"] = float(np.sum(dist * counts))
        scores["ori_dev"] = float(np.sum(angle * counts))
        scores["tilt_dev"] = float(np.sum(tilt_angle(goals[:, 3:], poses[:, 3:]) * counts))
    return scores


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
    _check_choice("task", task, TASKS)
    if goal_duration is not None and not 0 < int(goal_duration) <= RRC_EPISODE_LENGTH:
        raise ValueError(f"goal_duration must be in 1..{RRC_EPISODE_LENGTH} simulator steps, "
                         f"got {goal_duration}.")
    times = ([0] + list(range(RRC_FIRST_GOAL_DURATION, RRC_EPISODE_LENGTH, RRC_GOAL_DURATION))
             if goal_duration is None else list(range(0, RRC_EPISODE_LENGTH, int(goal_duration))))
    return [(t, sample_goal(task, rng)) for t in times]


def rrc_trajectories(task, n, seed, goal_duration=None):
    """The first n RRC goal trajectories of seed ``seed`` (sample_rrc_trajectory, one numpy Generator
    in sequence): the same seed gives the same list, and a longer list extends it."""
    rng = np.random.default_rng(seed)
    return [sample_rrc_trajectory(task, rng, goal_duration) for _ in range(n)]


# --------------------------------------------------------------------------------------------------
# The environment
# --------------------------------------------------------------------------------------------------


class CubeTrajectoryEnv(gym.Env):
    """Goal-conditioned TriFingerPro cube env (gymnasium API, Dict observation).

    observation (41,): joint q (9), dq (9), applied torque (9), cube position (3), quaternion (4),
    change of the cube position (3) and of the raw quaternion (4) since the last camera update
    (authors' code). achieved_goal: clean held cube pose (G,). desired_goal: the goal the next action
    is chosen for (G,). For HER: ``compute_reward``, ``relabel_mask``, ``goal_window`` and the
    per-step ``reward_bounds``.
    """

    metadata: typing.ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}  # agent steps/s

    def __init__(self, settings=None, render_mode="rgb_array"):
        s = settings if settings is not None else EnvSettings()
        _check_choice("task", s.task, TASKS)
        _check_choice("reward", s.reward, REWARDS)
        _check_choice("reset_mode", s.reset_mode, ("inplace", "exact"))
        _check_choice("mode", s.mode, ("train", "rrc"))
        self._urdf = robot_urdf(s.physics, s.robot)  # checks physics and robot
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
        self.relabel_mask = relabel_mask(s)
        self.reward_bounds = reward_bounds(s)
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
        self.start_yaw_z = 0.0  # z_k of the start-yaw random walk (start_yaw_walk)
        self.trajectory = None

    # ------------------------------------------------------------------------------- gym methods
    def reset(self, *, seed=None, options=None):
        """Start an episode: new goals, cube start, world reset, one zero-torque substep (t = 0).

        With reset_mode 'exact' (the default) the world is rebuilt, so the episode equals, bit for bit,
        the one a fresh env gives for the same seed, options and actions, whatever ran before (with
        start_yaw_walk, the walk's z carries over by its definition).

        options: ``{"trajectory": [(t, goal), ...]}`` (goals for the episode; required first t = 0),
        ``{"cube_pose": (position (3,), quaternion (4,))}`` (start pose of the cube).
        """
        super().reset(seed=seed)
        s, rng = self.settings, self.np_random
        options = options or {}
        if s.domain_randomization:
            self._cube_scale = float(rng.uniform(*DR_CUBE_SCALE))
        self.trajectory = self._episode_goals(options.get("trajectory"))  # [(t, goal)], 1 kHz indices
        self._goal_times = [t for t, _ in self.trajectory]
        self._goals = np.stack([g for _, g in self.trajectory])
        cube_pos, cube_orn = self._start_pose(options.get("cube_pose"))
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
        self._advance(np.zeros(9, dtype=np.float32), 1)
        self._step_count = 0
        self._held = np.array(self._cam_pose[-1])
        self._cam_t, self._cam_pose = [self._cam_t[-1]], [self._cam_pose[-1]]
        self._obs_pose = self._noisy_pose(self._held) if s.domain_randomization else self._held
        self._prev_obs_pose = self._obs_pose
        self._vel = np.zeros(7)
        self._score = 0.0  # sum of info["rrc_score"] over the episode's steps (render's caption)
        return self._observation(), {"time_index": self._t}

    def step(self, action):
        """Apply one torque action for step_size substeps; returns (obs, r, terminated, truncated, info).

        The reward and the info errors compare the achieved goal after the action with the goal the
        action was chosen for. info: rrc_score (pro also rrc2020_score, pos_dev, ori_dev, tilt_dev)
        summed over the substeps, is_success, pos_error / pos_success, xy_error / xy_success (what r_xy
        rewards), ori_success (pro also ori_error and tilt_error, its tilt_angle part), lifted (cube
        centre above LIFT_HEIGHT), airborne (its lowest corner above AIRBORNE_CLEARANCE: off the floor,
        not tipped onto an edge), r_pos (r_xy + r_z, Eq. 3-4, whatever the training reward; pro also
        r_ori, Eq. 5), time_index. Episodes never terminate; they
        are truncated after max_steps.
        """
        a = self._checked_action(action)
        s = self.settings
        goal = self._active_goal(self._t)  # the goal this action is chosen for
        t0 = self._t
        if s.domain_randomization:
            rng = self.np_random
            p.setTimeStep(rng.uniform(*DR_TIME_STEP), physicsClientId=self._cid)
            a = np.clip(a + rng.uniform(-DR_ACTION_NOISE, DR_ACTION_NOISE, 9), -ACTION_MAX, ACTION_MAX)
            a = a.astype(np.float32)
        self._advance(np.clip(a, -MAX_MOTOR_TORQUE, MAX_MOTOR_TORQUE), s.step_size)
        self._step_count += 1
        info = self._substep_scores(t0)
        self._score += info["rrc_score"]
        self._update_held_pose(new_frame=self._cam_t[-1] > t0)
        obs = self._observation()
        ag = obs["achieved_goal"]
        reward = float(self.compute_reward(ag, goal, None))
        info.update(self._goal_info(ag, goal), time_index=self._t)
        truncated = self._step_count >= self.max_steps
        return obs, reward, False, truncated, info

    def compute_reward(self, achieved_goal, desired_goal, info=None):
        """Learning reward for achieved goal(s) after the action vs goal(s); any leading shape.

        paper: r_xy (Eq. 3) + r_z (Eq. 4) [+ r_ori (Eq. 5) for pro]; xyz_z: the same formula;
        sparse: -[||e_xyz|| > success_threshold] [+ r_ori]; dis: r_dis (Eq. 6) [+ r_ori].
        ``info`` is ignored. Returns a float for a single goal, else an array of the batch shape.
        """
        r = goal_reward(achieved_goal, desired_goal, self.settings)
        return float(r) if np.ndim(r) == 0 else r

    def render(self, width=VIEW_SIZE[0], height=VIEW_SIZE[1]):
        """RGB frame (height + CAPTION_HEIGHT, 2 width, 3) uint8: the arena from above and low from
        the side (RENDER_VIEWS; the side view leaves the containment wall out, which would hide the
        cube) from pybullet's CPU renderer, the active goal as a green wire cube (Pro: with each face's
        colour, _goal_marker), and a caption (caption(): time, cube-to-goal distance, Pro also the
        orientation error, the episode's score so far, the sum of info['rrc_score']). The marker is a
        visual-only body and the wall's colour is visual only, so the physics is unchanged."""
        if not self._built:
            raise RuntimeError("Call reset() before render().")
        if not self._visuals:
            raise RuntimeError("This episode's world has no visual shapes (render_mode None); make the env "
                               "with render_mode='rgb_array' (the default of env.make) to render it.")
        cid, t = self._cid, max(self._t, 0)
        goal = self._active_goal(t)
        if self._marker is None:
            self._marker = _goal_marker(cid, faces=self.goal_dim == 7)
        p.resetBasePositionAndOrientation(self._marker, goal[:3], goal[3:7] if self.goal_dim == 7 else
                                          (0, 0, 0, 1), physicsClientId=cid)
        views = []
        for name, (target, distance, yaw, pitch, fov) in RENDER_VIEWS.items():
            p.changeVisualShape(self._wall, -1, rgbaColor=CONTAINMENT_RGBA[:3] + (float(name != "side"),),
                                physicsClientId=cid)
            view = p.computeViewMatrixFromYawPitchRoll(target, distance, yaw, pitch, 0.0, 2,
                                                       physicsClientId=cid)
            proj = p.computeProjectionMatrixFOV(fov, width / height, 0.01, 2.0, physicsClientId=cid)
            img = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                                   physicsClientId=cid)[2]
            views.append(np.asarray(img, dtype=np.uint8).reshape(height, width, 4)[:, :, :3])
        p.changeVisualShape(self._wall, -1, rgbaColor=CONTAINMENT_RGBA, physicsClientId=cid)
        text, posed = self.caption()
        return _captioned(np.concatenate(views, axis=1), text, POSED_RGB if posed else CAPTION_RGB)

    def caption(self):
        """render()'s caption and whether the goal is reached: time, goal k of n, the cube's distance
        to the active goal (Pro: and its orientation error in degrees), the score so far; Pro adds
        POSE_REACHED when both are within their thresholds (info['is_success']). The errors are the
        env's own (_goal_info, on the observed pose): they equal the last step's info['pos_error'] and
        info['ori_error'], except after a step at which the goal changed (info then compares with the
        goal the action was chosen for, the caption with the new one)."""
        t = max(self._t, 0)
        goal, k = self._active_goal(t), bisect.bisect_right(self._goal_times, t)
        err = self._goal_info(self._held[: self.goal_dim], goal)
        to_goal = f"cube to goal {err['pos_error'] * 100:5.1f} cm"
        if self.goal_dim == 3:
            return (f"t = {t / 1000:6.2f} s   goal {k} of {len(self._goal_times)}   {to_goal}   "
                    f"score so far {self._score:,.0f}"), False
        posed = bool(err["is_success"])
        return (f"t = {t / 1000:6.2f} s  goal {k} of {len(self._goal_times)}  {to_goal}, "
                f"{math.degrees(err['ori_error']):5.1f} deg  score {self._score:,.0f}"
                f"{'  ' + POSE_REACHED if posed else ''}"), posed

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

    # ------------------------------------------------------------------ episode start and goals
    def _episode_goals(self, trajectory):
        """The episode's goal trajectory: the given one, the RRC schedule, or a training goal every
        steps_per_goal agent steps."""
        s = self.settings
        if trajectory is not None:
            return self._check_trajectory(trajectory)
        if s.mode == "rrc":
            return sample_rrc_trajectory(s.task, self.np_random)
        n_goals = -(-s.episode_steps // s.steps_per_goal)
        dt = s.steps_per_goal * s.step_size
        return [(i * dt, sample_goal(s.task, self.np_random)) for i in range(n_goals)]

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

    def _start_pose(self, cube_pose):
        """Cube start (position, quaternion): the given one, the official RRC start, or the noisy
        training start of the authors' code (xy ~ clip(N(0, 0.1), +-0.1), yaw = 2 atan(N(0, 1)), or
        with start_yaw_walk yaw = 2 atan(z_k), z_k = z_(k-1) + N(0, 1))."""
        s, rng = self.settings, self.np_random
        if cube_pose is not None:
            return tuple(tuple(float(v) for v in x) for x in cube_pose)
        if s.mode == "rrc" or not s.noisy_reset:
            if self._cube_scale != 1.0:
                return (0.0, 0.0, CUBE_WIDTH * self._cube_scale / 2), (0.0, 0.0, 0.0, 1.0)
            return RRC_INITIAL_CUBE_POSITION, (0.0, 0.0, 0.0, 1.0)
        x, y = np.clip(rng.normal(0, START_XY_SD, 2), -START_XY_MAX, START_XY_MAX)
        if s.start_yaw_walk:
            self.start_yaw_z += rng.normal()
            yaw = 2 * math.atan(self.start_yaw_z)
        else:
            yaw = 2 * math.atan(rng.normal())
        quat = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
        return (float(x), float(y), CUBE_WIDTH * self._cube_scale / 2), quat

    def _active_goal(self, t):
        return self._goals[bisect.bisect_right(self._goal_times, t) - 1]

    # --------------------------------------------------------------------- observation and info
    def _checked_action(self, action):
        """The action as float32 (9,), or a one-sentence error."""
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
                             f"clip it (np.clip(a, -{ACTION_MAX}, {ACTION_MAX})).")
        return a

    def _update_held_pose(self, new_frame):
        """Hold the last camera frame; on a new frame, refresh the policy's (DR: noisy) pose; the
        velocity features keep the last non-zero change of that pose (authors' code)."""
        self._held = np.array(self._cam_pose[-1])
        self._cam_t, self._cam_pose = [self._cam_t[-1]], [self._cam_pose[-1]]
        if new_frame and self.settings.domain_randomization:
            self._obs_pose = self._noisy_pose(self._held)
        elif new_frame:
            self._obs_pose = self._held
        diff = self._obs_pose - self._prev_obs_pose
        if np.any(diff != 0):
            self._vel = diff
        self._prev_obs_pose = self._obs_pose

    def _noisy_pose(self, pose):
        """Camera noise of the authors' code: position + U(+-2 mm), orientation q (x) R_zyx(U(+-0.1 rad))."""
        rng = self.np_random
        pos = pose[:3] + rng.uniform(-DR_CAMERA_POS_NOISE, DR_CAMERA_POS_NOISE, 3)
        euler = rng.uniform(-DR_CAMERA_ORI_NOISE, DR_CAMERA_ORI_NOISE, 3)
        orn = (Rotation.from_quat(pose[3:]) * Rotation.from_euler("ZYX", euler)).as_quat()
        if np.dot(orn, pose[3:]) < 0:  # keep the sign of the clean quaternion (raw-difference features)
            orn = -orn
        return np.concatenate([pos, orn])

    def _observation(self):
        s = self.settings
        q, dq, tau = self._q, self._dq, np.asarray(self._tau, dtype=np.float64)
        if s.domain_randomization:
            rng = self.np_random
            q = np.clip(q + rng.uniform(-DR_JOINT_NOISE, DR_JOINT_NOISE, 9), Q_LOW, Q_HIGH)
            dq = np.clip(dq + rng.uniform(-DR_JOINT_NOISE, DR_JOINT_NOISE, 9), -MAX_VELOCITY, MAX_VELOCITY)
            tau = np.clip(tau + rng.uniform(-DR_TORQUE_NOISE, DR_TORQUE_NOISE, 9), -ACTION_MAX, ACTION_MAX)
        obs = np.concatenate([q, dq, tau, self._obs_pose, self._vel])
        ag = self._held[: self.goal_dim].copy()
        return {"observation": obs, "achieved_goal": ag, "desired_goal": self._active_goal(self._t).copy()}

    def _goal_info(self, ag, goal):
        """Errors and successes of achieved goal ag vs goal. ori_success of the position task compares
        the cube's rotation with the identity; ori_error and tilt_error are reported for pro only."""
        s = self.settings
        pos_err = float(np.linalg.norm(ag[:3] - goal[:3]))
        xy_err = float(np.linalg.norm(ag[:2] - goal[:2]))
        ori_err = float(quat_angle(goal[3:] if self.goal_dim == 7 else IDENTITY_QUAT, self._held[3:]))
        pos_ok, ori_ok = pos_err <= s.success_threshold, ori_err <= s.ori_threshold
        info = {"is_success": float(pos_ok and (ori_ok or self.goal_dim == 3)), "pos_error": pos_err,
                "xy_error": xy_err, "xy_success": float(xy_err <= s.xy_threshold),  # what r_xy rewards
                "lifted": float(ag[2] > LIFT_HEIGHT), "r_pos": float(position_reward(ag, goal, s)),
                "airborne": float(lowest_corner_height(self._held[:3], self._held[3:],
                                                       CUBE_WIDTH * self._cube_scale) > AIRBORNE_CLEARANCE)}
        if self.goal_dim == 7:
            info.update(ori_error=ori_err, tilt_error=float(tilt_angle(goal[3:], self._held[3:])),
                        r_ori=float(orientation_reward(ag, goal, s)))
        info.update(pos_success=float(pos_ok), ori_success=float(ori_ok))
        return info

    def _substep_scores(self, t0):
        """rrc_scores of substeps t0+1 .. t0+n, over segments of constant (held pose, goal): the goal
        active at index t and the camera pose held at t, as ``move_cube_on_trajectory.evaluate_state``."""
        n = self.settings.step_size
        # segment starts: the first substep, new camera frames, goal switches (few per step)
        starts = sorted({t0 + 1, *(c for c in self._cam_t if c > t0 + 1),
                         *(g for g in self._goal_times if t0 + 1 < g <= t0 + n)})
        counts = np.diff(np.array(starts + [t0 + n + 1]))
        seg_pose = np.array([self._cam_pose[bisect.bisect_right(self._cam_t, t) - 1] for t in starts])
        seg_goal = self._goals[[bisect.bisect_right(self._goal_times, t) - 1 for t in starts]]
        return rrc_scores(seg_goal, seg_pose, counts)

    # ---------------------------------------------------------------------------- world building
    def _build(self, cube_pos, cube_orn):
        """(Re)build the world with the official calls in the official order (TriFingerPlatform,
        SimFinger): plane, fingers, table, containment, joint motors off, joint start, cube.

        With render_mode None no visual shapes are loaded (most of a rebuild's time on the fast
        physics); the bodies, their order and the physics are the same."""
        cid = self._cid
        self._visuals = self.render_mode is not None
        no_visuals = 0 if self._visuals else p.URDF_IGNORE_VISUAL_SHAPES
        if self._built:
            p.resetSimulation(physicsClientId=cid)
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
        p.setGravity(*GRAVITY, physicsClientId=cid)
        p.setTimeStep(SIM_DT, physicsClientId=cid)
        p.loadURDF("plane_transparent.urdf", [0, 0, -0.01], flags=no_visuals, physicsClientId=cid)
        fid = p.loadURDF(
            fileName=self._urdf,
            basePosition=(0, 0, 0),
            baseOrientation=(0, 0, 0, 1),
            useFixedBase=1,
            flags=p.URDF_USE_INERTIA_FROM_FILE | p.URDF_USE_SELF_COLLISION | no_visuals,
            physicsClientId=cid,
        )
        for link in JOINTS:
            # one call per link with exactly these arguments: pybullet applies the per-link values
            # of a call that sets maxJointVelocity to the base (quirk kept, as SimFinger)
            p.changeDynamics(bodyUniqueId=fid, linkIndex=link, maxJointVelocity=10, **FINGER_DYNAMICS,
                             contactStiffness=0.1, contactDamping=0.05, physicsClientId=cid)
        self._build_table()
        if self.settings.physics == "fast":
            self._build_ring()
        else:
            col = p.createCollisionShape(shapeType=p.GEOM_MESH, fileName=CONTAINMENT_STL,
                                         flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid)
            box = p.createMultiBody(baseCollisionShapeIndex=col, baseVisualShapeIndex=-1,
                                    basePosition=[0, 0, 0], baseOrientation=[0, 0, 0, 1],
                                    physicsClientId=cid)
            if self._visuals:
                p.changeVisualShape(box, -1, rgbaColor=CONTAINMENT_RGBA, physicsClientId=cid)
            self._wall = box  # its colour: render's side view leaves it out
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

    def _build_table(self):
        cid = self._cid
        half = TABLE_HALF_EXTENTS
        col = p.createCollisionShape(shapeType=p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(shapeType=p.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_RGBA,
                                  physicsClientId=cid) if self._visuals else -1
        table = p.createMultiBody(baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                  basePosition=(0, 0, -half[2]), baseOrientation=(0, 0, 0, 1),
                                  baseMass=0, physicsClientId=cid)
        p.changeDynamics(bodyUniqueId=table, linkIndex=-1, lateralFriction=1, spinningFriction=0.001,
                         restitution=0, physicsClientId=cid)

    def _build_ring(self):
        """"fast" containment: FAST_RING_BODIES static bodies, each a compound of the convex ring
        pieces of neighbouring sectors (default contact parameters, as the official containment
        body; an arc's bounding box overlaps few links, which keeps the pair count low), and the
        official mesh as a visual-only body."""
        cid = self._cid
        for obj in ring_files():
            col = p.createCollisionShape(shapeType=p.GEOM_MESH, fileName=obj, physicsClientId=cid)
            piece = p.createMultiBody(baseCollisionShapeIndex=col, baseVisualShapeIndex=-1,
                                      useMaximalCoordinates=1, physicsClientId=cid)
            if self._visuals:
                p.changeVisualShape(piece, -1, rgbaColor=(0, 0, 0, 0), physicsClientId=cid)  # not drawn
        vis = p.createVisualShape(shapeType=p.GEOM_MESH, fileName=CONTAINMENT_STL, rgbaColor=CONTAINMENT_RGBA,
                                  physicsClientId=cid) if self._visuals else -1
        self._wall = p.createMultiBody(baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                                       useMaximalCoordinates=1, physicsClientId=cid)

    def _load_cube(self, pos, orn):
        kwargs = {"globalScaling": self._cube_scale} if self._cube_scale != 1.0 else {}
        flags = 0 if self._visuals else p.URDF_IGNORE_VISUAL_SHAPES
        return p.loadURDF(fileName=CUBE_URDF, basePosition=pos, baseOrientation=orn, flags=flags,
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
        p.setTimeStep(SIM_DT, physicsClientId=cid)

    def _randomize_dynamics(self, rng):
        """Per-episode dynamics of the authors' code: U(0.9 p, 1.1 p) for the finger links, cube mass."""
        cid, fid = self._cid, self._fid
        masses = rng.uniform(*DR_PARAM_SCALE, 3) * DR_LINK_MASSES
        scale = rng.uniform(*DR_PARAM_SCALE, len(FINGER_DYNAMICS))
        dynamics = dict(zip(FINGER_DYNAMICS, scale * np.array(list(FINGER_DYNAMICS.values()))))
        for i, link in enumerate(JOINTS):
            p.changeDynamics(fid, link, mass=masses[i % 3], **dynamics, physicsClientId=cid)
        cube_mass = rng.uniform(*DR_CUBE_MASS_SCALE) * CUBE_MASS
        p.changeDynamics(self._cube, -1, mass=cube_mass, physicsClientId=cid)

    # ----------------------------------------------------------------------------------- stepping
    def _capture(self, t):
        """Emulated camera frame at substep t: exact pose before the substep's physics step."""
        pos, orn = p.getBasePositionAndOrientation(self._cube, physicsClientId=self._cid)
        self._cam_t.append(t)
        self._cam_pose.append(pos + orn)

    def _advance(self, tau0, n):
        """n 1 kHz substeps with the desired float32 torque tau0 (already clipped to +-0.396).

        Per substep, as ``SimFinger.append_desired_action``: read joint velocities, damp in place
        (tau -= k_d dq, stored in tau0's dtype: float32), clip, set TORQUE_CONTROL, stepSimulation.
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
            # = tau0.copy(); tau -= kd * vel (computed in float64, stored in float32);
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


# --------------------------------------------------------------------------------------------------
# Robot model files: the "fast" collision geometry (reduced finger hulls, containment ring) and the
# "rrc2021" fingertips; robot_urdf() is what the env loads
# --------------------------------------------------------------------------------------------------

# "fast" physics: per finger link, the collision mesh of the URDF, the vertex budget of its reduced
# convex hull and the largest allowed shrink (m) of that hull vs the official one (the Hausdorff
# distance; the reduced hull lies inside the official one). Tips and lower links touch the cube.
FAST_HULLS = {
    "upper": ("prox-sim.stl", 24, 0.003),
    "middle": ("int_sim.stl", 32, 0.003),
    "lower": ("tip_link_sim.stl", 32, 0.002),
    "tip": ("tip_sim.stl", 24, 0.002),
}
# "fast" physics: the concave containment trimesh becomes a ring of convex pieces. Its profile
# (radius, height) is split into the wall with its foot and the slope above it; each of the
# FAST_RING_SECTORS sectors holds the convex hull of each part between the sector's two angles.
FAST_RING_SECTORS = 72
FAST_RING_BODIES = 12  # static bodies the pieces are grouped into (neighbouring sectors together)
RING_WALL_MAX_R, RING_FOOT_MAX_Z = 0.2010, 0.0065  # wall: r < 0.201 m (up to its top) or the foot
RING_SLOPE_MIN_R, RING_SLOPE_MIN_Z = 0.2005, 0.028  # slope: from the wall top outwards and up
# robot "rrc2021": robot_properties_fingers before April 2024 (the trifingerpro.urdf of RRC 2021)
# gave each fingertip link a first inertial block xacro add_inertia(0.01 m box, com 0, 0.031 kg);
# pybullet reads the first block. Today's model (2.0.2) has one block of 0.0092 kg.
RRC2021_TIP_MASS = 0.031
RRC2021_TIP_INERTIA = RRC2021_TIP_MASS / 12.0 * (0.01**2 + 0.01**2)
CACHE_DIR = pathlib.Path(tempfile.gettempdir()) / "trifinger_env_cache"


# --------------------------------------------------------------------------------------------------
# Rendering: the goal marker, the caption, videos
# --------------------------------------------------------------------------------------------------


def _goal_marker(cid, faces=False):
    """A visual-only green wire cube of the cube's width (its 12 edges), no collision shape. With
    `faces` (the Pro task) each face also carries a thin square patch of the colour of the cube face
    that belongs there (cube_face_colours), MARKER_PATCH of its width and just inside it, so that a
    cube at the goal pose covers the patches and shows its own matching faces."""
    half, edges, frames = CUBE_WIDTH / 2, [], []
    for axis in range(3):
        for a, b in itertools.product((-half, half), repeat=2):
            extent = [MARKER_EDGE / 2] * 3
            extent[axis] = half + MARKER_EDGE / 2
            centre = [a, b]
            centre.insert(axis, 0.0)
            edges.append(extent)
            frames.append(centre)
    vis = p.createVisualShapeArray(shapeTypes=[p.GEOM_BOX] * 12, halfExtents=edges,
                                   visualFramePositions=frames, physicsClientId=cid)
    patches, centres = [], []
    for normal, rgb in (cube_face_colours().items() if faces else ()):
        extent = [half * MARKER_PATCH if n == 0 else MARKER_PATCH_DEPTH / 2 for n in normal]
        patches.append(p.createVisualShape(p.GEOM_BOX, halfExtents=extent, physicsClientId=cid,
                                           rgbaColor=[c / 255 for c in rgb] + [1.0]))
        centres.append([n * (half - MARKER_PATCH_DEPTH) for n in normal])
    k = len(patches)  # the patches are fixed links of the marker body
    marker = p.createMultiBody(baseVisualShapeIndex=vis, linkMasses=[0.0] * k,
                               linkCollisionShapeIndices=[-1] * k, linkVisualShapeIndices=patches,
                               linkPositions=centres, linkOrientations=[(0, 0, 0, 1)] * k,
                               linkInertialFramePositions=[(0, 0, 0)] * k,
                               linkInertialFrameOrientations=[(0, 0, 0, 1)] * k, linkParentIndices=[0] * k,
                               linkJointTypes=[p.JOINT_FIXED] * k, linkJointAxis=[(0, 0, 1)] * k,
                               physicsClientId=cid)
    p.changeVisualShape(marker, -1, rgbaColor=(0.1, 0.9, 0.1, 1.0), physicsClientId=cid)
    return marker


@functools.cache
def cube_face_colours():
    """{outward face normal in the cube's frame, e.g. (0, 0, 1): (R, G, B) 0-255} of the official cube
    (trifinger-simulation's cube_v2): the colour of cube_v2_texture.png at the centre of each face's
    texture coordinates in cube_v2.obj (OBJ's v counts up from the image's bottom row)."""
    from PIL import Image  # Pillow: a dependency of matplotlib

    folder = pathlib.Path(CUBE_URDF).parent
    texture = np.asarray(Image.open(folder / "cube_v2_texture.png").convert("RGB"))
    uvs, normals, colours = [], [], {}
    for words in (line.split() for line in (folder / "cube_v2.obj").read_text().splitlines()):
        if words[:1] == ["vt"]:
            uvs.append([float(x) for x in words[1:3]])
        elif words[:1] == ["vn"]:
            normals.append(tuple(round(float(x)) for x in words[1:4]))
        elif words[:1] == ["f"]:
            corners = [[int(i) - 1 for i in corner.split("/")] for corner in words[1:]]  # v/vt/vn
            u, v = np.mean([uvs[c[1]] for c in corners], axis=0)
            row, col = int((1 - v) * texture.shape[0]), int(u * texture.shape[1])
            colours[normals[corners[0][2]]] = tuple(int(x) for x in texture[row, col])
    return colours


def _captioned(image, text, rgb=CAPTION_RGB):
    """image (H, W, 3) with a CAPTION_HEIGHT px dark bar below it holding `text` in colour `rgb`."""
    from PIL import Image, ImageDraw, ImageFont  # Pillow: a dependency of matplotlib

    bar = Image.new("RGB", (image.shape[1], CAPTION_HEIGHT), (20, 20, 20))
    ImageDraw.Draw(bar).text((8, 8), text, fill=rgb, font=ImageFont.load_default(size=14))
    return np.concatenate([image, np.asarray(bar)], axis=0)


def save_video(frames, path, fps=VIDEO_FPS):
    """Write render() frames taken at ``fps`` to ``path``: a looping .gif, an .mp4, or a .png still of
    STILL_FRAMES of them spread evenly over the recording (the last at its end), STILL_COLUMNS a row.
    Returns what it wrote, in words."""
    import imageio.v2 as imageio

    pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
    suffix = pathlib.Path(path).suffix.lower()
    if suffix == ".png":
        picks = [max(0, len(frames) * (i + 1) // STILL_FRAMES - 1) for i in range(STILL_FRAMES)]
        rows = [np.concatenate([frames[i] for i in picks[j:j + STILL_COLUMNS]], axis=1)
                for j in range(0, len(picks), STILL_COLUMNS)]
        imageio.imwrite(path, np.concatenate(rows, axis=0))
        return "a still at " + ", ".join(f"{i / fps:g}" for i in picks) + " s"
    timing = {"duration": 1000 / fps, "loop": 0} if suffix == ".gif" else {"fps": fps}
    imageio.mimsave(path, frames, **timing)
    return f"{len(frames) / fps:g} s"


def _tip_inertial_2021():
    i = RRC2021_TIP_INERTIA
    return (f'<inertial>\n      <origin rpy="0 0 0" xyz="0 0 0"/>\n      <mass value="{RRC2021_TIP_MASS}"/>\n'
            f'      <inertia ixx="{i!r}" iyy="{i!r}" izz="{i!r}" ixy="0" ixz="0" iyz="0"/>\n'
            '    </inertial>\n    ')


def robot_urdf(physics="official", robot="current"):
    """Path of the finger URDF to load: the official trifingerpro.urdf for ("official", "current"),
    else a rewritten copy in CACHE_DIR (mesh paths made absolute; "fast": each finger link's
    <collision> mesh is the OBJ of its reduced hull; "rrc2021": the 2021 fingertip inertial block
    is put first). Inertial blocks are otherwise copied unchanged."""
    _check_choice("physics", physics, PHYSICS_CHOICES)
    _check_choice("robot", robot, ROBOT_CHOICES)
    if physics == "official" and robot == "current":
        return FINGER_URDF
    text = pathlib.Path(FINGER_URDF).read_text()
    text = text.replace("package://robot_properties_fingers/", f"{_RPF_DIR}/")
    if robot == "rrc2021":
        text = re.sub(r'(<link name="finger_tip_link_\d+">.*?)(<inertial>)',
                      lambda m: m.group(1) + _tip_inertial_2021() + m.group(2), text, flags=re.DOTALL)
    if physics == "fast":
        for h in fast_hulls().values():
            path = _cached_file(f"{h['mesh'][:-4]}_hull.obj", _obj_text([h["vertices"]]))
            mesh = re.escape(h["mesh"])
            text = re.sub(rf'(<collision>\s*<origin[^>]*>\s*<geometry>\s*<mesh filename=")[^"]*{mesh}"',
                          lambda m, pth=path: m.group(1) + f'{pth}"', text)
    return str(_cached_file(f"trifingerpro_{physics}_{robot}.urdf", text))


def _read_stl(path):
    """Triangle vertices (3 n, 3) of a binary or ASCII STL file."""
    data = pathlib.Path(path).read_bytes()
    n = int(np.frombuffer(data[80:84], dtype="<u4")[0]) if len(data) >= 84 else -1
    if 84 + 50 * n == len(data):
        rows = np.frombuffer(data[84:], dtype=np.dtype([("n", "<3f4"), ("v", "<9f4"), ("a", "<u2")]))
        return rows["v"].reshape(-1, 3).astype(np.float64)
    return np.array(re.findall(rb"vertex\s+(\S+)\s+(\S+)\s+(\S+)", data), dtype=np.float64)


@functools.lru_cache(maxsize=1)
def official_link_hulls():
    """{link: (n, 3) vertices (link frame) of the convex hull of the link's official collision mesh}.

    pybullet collides a URDF mesh as the convex hull of its vertices (``getMeshData`` reports 212,
    577, 299 and 570 hull vertices; qhull finds 212, 582, 303 and 570 on the same STL files).
    """
    meshes = _RPF_DIR / "meshes" / "pro"
    out = {}
    for name, (mesh, _, _) in FAST_HULLS.items():
        v = _read_stl(meshes / mesh)
        out[name] = v[ConvexHull(v).vertices]
    return out


def reduce_hull(points, n_vertices):
    """Greedy farthest-point hull: the n vertices of `points` that bound its convex hull best.

    Starts from the 6 axis-extreme points and repeatedly adds the point farthest outside the current
    hull (largest signed distance to its facet planes), so the hull grows where it is shrunk most.
    Returns the chosen points (n, 3); their hull lies inside the hull of `points`.
    """
    pts = np.asarray(points, dtype=np.float64)
    chosen = list(dict.fromkeys(int(i) for i in np.r_[pts.argmin(0), pts.argmax(0)]))
    while len(chosen) < min(n_vertices, len(pts)):
        eq = ConvexHull(pts[chosen]).equations
        outside = (pts @ eq[:, :3].T + eq[:, 3]).max(1)
        outside[chosen] = -np.inf
        chosen.append(int(outside.argmax()))
    return pts[chosen]


def hull_shrink(official, reduced):
    """Largest distance (m) from a vertex of the official hull to the reduced hull: the Hausdorff
    distance when the reduced hull lies inside (the distance to a convex set is largest at a vertex).
    Each distance is a non-negative least-squares fit of convex weights (sum-to-one row weighted)."""
    weight = 1e3
    a = np.vstack([np.asarray(reduced, dtype=np.float64).T, np.full(len(reduced), weight)])
    return max(nnls(a, np.r_[v, weight])[1] for v in np.asarray(official, dtype=np.float64))


@functools.lru_cache(maxsize=1)
def fast_hulls():
    """{link: {"mesh", "vertices" (k, 3), "official_vertices", "max_shrink_m"}} of the fast physics."""
    out = {}
    for name, (mesh, budget, _) in FAST_HULLS.items():
        official = official_link_hulls()[name]
        reduced = reduce_hull(official, budget)
        out[name] = {"mesh": mesh, "vertices": reduced, "official_vertices": len(official),
                     "max_shrink_m": float(hull_shrink(official, reduced))}
    return out


def hull_report():
    """Per finger link: vertex budget, official and fast hull vertex counts, largest shrink (mm)."""
    return {name: {"official_vertices": h["official_vertices"], "fast_vertices": len(h["vertices"]),
                   "budget": FAST_HULLS[name][1], "max_shrink_mm": round(1e3 * h["max_shrink_m"], 3),
                   "tolerance_mm": 1e3 * FAST_HULLS[name][2]}
            for name, h in fast_hulls().items()}


def _obj_text(pieces):
    """Wavefront OBJ with one object per convex piece (its hull triangles). pybullet collides an
    OBJ mesh as the convex hulls of its objects (one hull; several: a compound of hulls)."""
    lines, base = [], 1
    for k, vertices in enumerate(pieces):
        lines += [f"o piece{k}"] + ["v {!r} {!r} {!r}".format(*map(float, v)) for v in vertices]
        lines += ["f {} {} {}".format(*(i + base for i in tri)) for tri in ConvexHull(vertices).simplices]
        base += len(vertices)
    return "\n".join(lines) + "\n"


def _cached_file(name, text):
    """Path of a file with this text in CACHE_DIR (content-addressed, written once, atomically)."""
    folder = CACHE_DIR / hashlib.sha1(text.encode()).hexdigest()[:16]
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    if not path.exists():
        tmp = path.with_name(f"{name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
    return path


@functools.lru_cache(maxsize=1)
def ring_files():
    """The "fast" containment's OBJ files, one per static body (neighbouring sectors together)."""
    pieces = ring_pieces()
    groups = np.array_split(np.arange(len(pieces)), FAST_RING_BODIES)
    return [str(_cached_file("containment_ring.obj", _obj_text([pieces[i] for i in g]))) for g in groups]


@functools.lru_cache(maxsize=1)
def ring_pieces():
    """Convex pieces (list of (k, 3) vertex arrays) that replace the containment trimesh in "fast".

    The official object_containment_sim.stl is a surface of revolution; its profile points (r, z)
    are split into the wall (with its foot) and the slope, and each part is swept over
    FAST_RING_SECTORS equal sectors (vertices at the sector's two boundary angles). The inner face
    stays at r = 0.195 m at those angles; chords cut at most 0.195 (1 - cos(2.5 deg)) = 0.19 mm in.
    """
    v = _read_stl(CONTAINMENT_STL)
    profile = np.unique(np.round(np.c_[np.hypot(v[:, 0], v[:, 1]), v[:, 2]], 5), axis=0)
    r, z = profile.T
    parts = [profile[(r < RING_WALL_MAX_R) | (z < RING_FOOT_MAX_Z)],
             profile[(r > RING_SLOPE_MIN_R) & (z > RING_SLOPE_MIN_Z)]]
    angles = np.linspace(0.0, 2 * np.pi, FAST_RING_SECTORS + 1)
    pieces = []
    for a0, a1 in itertools.pairwise(angles):
        for part in parts:
            ang = np.r_[np.full(len(part), a0), np.full(len(part), a1)]
            rr, zz = np.tile(part[:, 0], 2), np.tile(part[:, 1], 2)
            pieces.append(np.c_[rr * np.cos(ang), rr * np.sin(ang), zz])
    return pieces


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


def _run_ours(actions, reset_mode, states=None, physics="official"):
    """Our env from the official start (no noisy reset), resets included, rendering nothing (no visual
    shapes, as train.py's envs); per-step states."""
    e = make("position", noisy_reset=False, reset_mode=reset_mode, episode_steps=actions.shape[1],
             physics=physics)
    e.render_mode = None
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


def _run_reference(actions, states=None, steps_per_action=STEP_SIZE):
    """The reference loop: a new official TriFingerPlatform per episode (camera_delay_steps=0),
    one zero-torque step, then per 1 kHz step append_desired_action + the observation built."""
    import warnings

    with warnings.catch_warnings(), quiet_output():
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
            start = move_cube.Pose(position=RRC_INITIAL_CUBE_POSITION)
            platform = TriFingerPlatform(initial_object_pose=start, camera_delay_steps=0)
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
    """Agent steps per second, resets included, of ours (the default reset, a rebuild; also the
    in-place reset), of the reference loop, and the physics floor (agent steps per second of time
    spent inside stepSimulation), all on the same random-torque trajectories from the official start,
    run interleaved; medians over repeats. ``*_cpu`` values use this process's CPU time instead of
    wall time (less sensitive to other jobs on the machine). bit_identical: ours equals the reference
    loop at every agent step (joint q, dq, applied torque, cube pose). ``fast_*``: our env on the
    "fast" physics, side by side; fast_speedup = fast / ours. ``*_inplace_reset_ratio``: steps/s with
    the rebuild over steps/s with the in-place reset (the rebuild's cost)."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-ACTION_MAX, ACTION_MAX, (episodes, steps, 9)).astype(np.float32)
    n = episodes * steps
    wall = {"ours": [], "fast": [], "ours_inplace": [], "fast_inplace": [], "reference": [], "floor": []}
    cpu = {k: [] for k in wall}
    others, identical = [], True
    for rep in range(repeats):
        ours_states, ref_states = [], []
        runs = {
            "ours": lambda st=ours_states: _run_ours(actions, "exact", st),
            "fast": lambda: _run_ours(actions, "exact", physics="fast"),
            "ours_inplace": lambda: _run_ours(actions, "inplace"),
            "fast_inplace": lambda: _run_ours(actions, "inplace", physics="fast"),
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
        "fast_steps_per_s": round(w["fast"], 1),
        "fast_speedup": round(w["fast"] / w["ours"], 3),
        "fast_steps_per_cpu_s": round(c["fast"], 1),
        "fast_speedup_cpu": round(c["fast"] / c["ours"], 3),
        "fast_hulls": hull_report(),
        "ours_inplace_reset_steps_per_s": round(w["ours_inplace"], 1),
        "fast_inplace_reset_steps_per_s": round(w["fast_inplace"], 1),
        "ours_over_inplace_reset_ratio": round(w["ours"] / w["ours_inplace"], 3),
        "fast_over_inplace_reset_ratio": round(w["fast"] / w["fast_inplace"], 3),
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
    """CLI: ``python env.py --benchmark`` prints one JSON line; without flags, one random-action
    episode of --task (a smoke run). (The fast-vs-official comparison: ``evaluate.py --compare-physics``.)"""
    ap = argparse.ArgumentParser(description="TriFingerPro cube env (official simulator physics).")
    ap.add_argument("--benchmark", action="store_true",
                    help="ours vs reference loop vs physics floor, one JSON line")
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
                      "final_pos_error": round(info["pos_error"], 4),
                      "rrc_score": round(info["rrc_score"], 3),
                      "steps_per_s": round(e.max_steps / (time.perf_counter() - t0), 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
