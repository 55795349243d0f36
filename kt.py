"""Knowledge transfer (KT) from a position-task teacher to a Move Cube on Trajectory Pro student.

Paper section "Knowledge transfer"; the authors' reference code is ddpg_agent_rrc.py of the Pro
repository (``--teach-mode``), and the README's "Deviations from the reference code" table lists
where we differ (rows "KT teacher input size", "KT normalizer", "increase action noise early"). The
teacher is a DDPG + HER agent trained on the position task (goal g = (x, y, z), G = 3); the student
learns the Pro task (goal g = (x, y, z, qx, qy, qz, qw), G = 7) with the same 41-D observation and
9-D action.

Modes (``MODES``):

- ``actor-critic``: student actor and critic (and their targets) start from the teacher's weights.
- ``actor``: the actor (and its target) starts from the teacher; the critic stays freshly initialised.
- ``collect``: both networks fresh; a frozen teacher drives whole exploration episodes with
  probability p_teacher(epoch) (``teacher_probability``); its episodes are stored like any other.
- ``scratch``: nothing is transferred (the baseline).

The teacher can also be ``SCRIPTED`` (``--teacher scripted``): ScriptedTeacher, a hand-written
lift-and-carry controller (section "scripted teacher" below), which drives COLLECT episodes of the
position task itself (``train.py --preset position --kt collect --teacher scripted``).

Widening. The teacher's first layer computes h = W [o_n; g_n(xyz)] + b (actor) or
h = W [o_n; g_n(xyz); a / a_max] + b (critic). The student's first layer gets
W' = [W_o, W_xyz, 0_{256x4}, (W_a)] with the four zero columns at the goal's quaternion inputs, so
W' [o_n; g_n(xyz); q_n; (a)] + b = W [o_n; g_n(xyz); (a)] + b for every quaternion q: a fresh
ACTOR-CRITIC or ACTOR student computes the teacher's function exactly at step 0. (The reference
code instead needs a teacher that already has a 7-D goal input.)

Normalizers. The teacher's full running statistics (sums, sums of squares, per-dimension counts,
mean, std) are carried for the shared inputs: all 41 observation dims and the goal's xyz dims; the
quaternion dims start fresh. ``KTSettings.carry_normalizer=False`` gives the reference behaviour
(only mean/std copied, so the student's first ``recompute_stats`` replaces them).

"Increase action noise early" (paper, no values given; the reference code has no schedule, one of its
commits used 0.3 / 0.4 for teacher episodes): in every KT mode the exploration noise decays linearly
from noise_eps 0.3 / random_eps 0.4 at epoch 0 to the base values (0.2 / 0.3) at epoch 50.
"""

from __future__ import annotations

import argparse
import copy
import itertools
import sys
from dataclasses import dataclass, fields

import numpy as np
import pinocchio
import torch
from scipy.spatial.transform import Rotation

import ddpg
import env

MODES = ("actor-critic", "actor", "collect", "scratch")
TEACHER_TASK = "position"
TEACHER_GOAL_DIM = 3
STUDENT_DIMS = {"obs": 41, "goal": 7, "action": 9}  # the Pro task's observation, goal and action sizes


@dataclass
class KTSettings:
    """Knowledge-transfer settings (COLLECT defaults: the reference ddpg_agent_rrc.py schedule)."""

    carry_normalizer: bool = True
    """carry the teacher's full normalizer state (sums, counts); False = reference: mean/std only"""
    early_noise: bool = True
    """increase action noise early (paper): decay noise from the start values to the base values"""
    noise_eps_start: float = 0.3
    """Gaussian action noise (fraction of max_action) at epoch 0 when early_noise is on"""
    random_eps_start: float = 0.4
    """probability of a uniformly random action at epoch 0 when early_noise is on"""
    noise_decay_epochs: int = 50
    """epochs over which the early noise decays linearly to the base noise_eps / random_eps"""
    teacher_p_high: float = 0.9
    """COLLECT: p_teacher before decay_start (reference 0.9)"""
    teacher_p_low: float = 0.1
    """COLLECT: p_teacher between decay_end and teacher_stop (reference 0.1)"""
    teacher_decay_start: int = 50
    """COLLECT: first epoch of the linear decay of p_teacher (reference 50)"""
    teacher_decay_end: int = 100
    """COLLECT: epoch at which p_teacher reaches teacher_p_low (reference 100)"""
    teacher_stop: int = 200
    """COLLECT: from this epoch on the teacher never drives (reference 200)"""
    teacher_deterministic_p: float = 0.05
    """COLLECT: probability that a teacher episode is acted without exploration noise (reference)"""


def settings_from(cfg) -> KTSettings:
    """KTSettings from a run config: each field f is read from `cfg.kt_<f>` when cfg has it."""
    return KTSettings(**{f.name: getattr(cfg, "kt_" + f.name) for f in fields(KTSettings)
                         if hasattr(cfg, "kt_" + f.name)})


# ----------------------------------------------------------------------------------- schedules
def teacher_probability(epoch, s: KTSettings | None = None):
    """COLLECT: probability that the teacher drives an exploration episode (reference schedule).

    p(e) = 0.9 for e < 50;  0.9 - (e - 50) * 0.8 / 50 for 50 <= e < 100;  0.1 for 100 <= e < 200;
    0 for e >= 200 (epochs counted from 0). Works on a scalar (returns float) or an array.
    """
    s = s or KTSettings()
    e = np.asarray(epoch, dtype=np.float64)
    if np.any(e < 0):
        raise ValueError(f"epoch must be >= 0 for the teacher schedule, got {epoch}.")
    span = max(s.teacher_decay_end - s.teacher_decay_start, 1)
    slope = (s.teacher_p_high - s.teacher_p_low) / span
    p = np.select(
        [e < s.teacher_decay_start, e < s.teacher_decay_end, e < s.teacher_stop],
        [s.teacher_p_high, s.teacher_p_high - (e - s.teacher_decay_start) * slope, s.teacher_p_low],
        0.0,
    )
    return float(p) if p.ndim == 0 else p


def exploration_noise(epoch, cfg=None, s: KTSettings | None = None) -> tuple[float, float]:
    """(noise_eps, random_eps) for the exploration episodes of `epoch` in a KT run ("increase noise early").

    With f = min(epoch / noise_decay_epochs, 1):
    noise_eps(e) = 0.3 + f (base_noise - 0.3),  random_eps(e) = 0.4 + f (base_random - 0.4),
    where the base values are `cfg.noise_eps` / `cfg.random_eps` (DDPGConfig: 0.2 / 0.3). Returns the
    base values when `s.early_noise` is off or `cfg.kt` exists and is empty (not a KT run).
    s defaults to `settings_from(cfg)`.
    """
    s = s or settings_from(cfg)
    base_noise = float(getattr(cfg, "noise_eps", ddpg.DDPGConfig.noise_eps))
    base_random = float(getattr(cfg, "random_eps", ddpg.DDPGConfig.random_eps))
    is_kt = getattr(cfg, "kt", "scratch") not in (None, "", "none")
    if not s.early_noise or not is_kt:
        return base_noise, base_random
    if epoch < 0:
        raise ValueError(f"epoch must be >= 0 for the noise schedule, got {epoch}.")
    f = min(epoch / max(s.noise_decay_epochs, 1), 1.0)
    return (s.noise_eps_start + f * (base_noise - s.noise_eps_start),
            s.random_eps_start + f * (base_random - s.random_eps_start))


def teacher_episodes(epoch, n: int, rng: np.random.Generator, s: KTSettings | None = None):
    """COLLECT: which of `n` exploration episodes the teacher drives, and which of those greedily.

    Per episode draw u ~ U(0, 1): the teacher drives it iff u < p_teacher(epoch); a teacher episode
    is deterministic (no exploration noise) with probability 0.05 (as the reference code).
    Returns (teacher bool[n], deterministic bool[n]); deterministic implies teacher.
    """
    s = s or KTSettings()
    teacher = rng.random(n) < teacher_probability(epoch, s)
    deterministic = teacher & (rng.random(n) < s.teacher_deterministic_p)
    return teacher, deterministic


# ----------------------------------------------------------------------------------- widening
def widen_first_layer(linear_state: dict, insert_at: int, n_new: int) -> dict:
    """Insert `n_new` zero input columns into an nn.Linear state dict before input `insert_at`.

    W [out, in] -> W' [out, in + n_new] = [W[:, :insert_at], 0, W[:, insert_at:]]; the bias is kept,
    so W' x' + b = W x + b whenever x' is x with any values inserted at the new positions.
    """
    w = torch.as_tensor(linear_state["weight"])
    if not 0 <= insert_at <= w.shape[1]:
        raise ValueError(f"cannot insert inputs at {insert_at} into a layer with {w.shape[1]} inputs.")
    zeros = torch.zeros(w.shape[0], n_new, dtype=w.dtype)
    out = dict(linear_state)
    out["weight"] = torch.cat([w[:, :insert_at], zeros, w[:, insert_at:]], dim=1)
    return out


def widen_network(state: dict, insert_at: int, n_new: int, prefix: str = "net.0.") -> dict:
    """A copy of an Actor/Critic state dict whose first layer (`net.0`) is widened (zero columns)."""
    first = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    wide = widen_first_layer(first, insert_at, n_new)
    out = {k: v.clone() if torch.is_tensor(v) else copy.deepcopy(v) for k, v in state.items()}
    out.update({prefix + k: v for k, v in wide.items()})
    return out


def transfer_normalizer(norm: ddpg.Normalizer, teacher_state: dict, n_shared: int,
                        carry_full: bool = True) -> None:
    """Give the student normalizer `norm` the teacher's statistics for its first `n_shared` dims.

    carry_full (our default): total sum, sum of squares and per-dimension count of dims [:n_shared]
    come from the teacher, so mean = sum / count and std = sqrt(max(eps^2, sumsq / count - mean^2))
    equal the teacher's and later updates continue the teacher's running averages.
    Otherwise (reference behaviour, ddpg_agent_rrc.py): only mean and std are overwritten; the sums stay
    fresh (count 1), so the student's first recompute_stats() replaces them with its own data.
    Dimensions >= n_shared keep the student's fresh state (mean 0, std 1).
    """
    if carry_full:
        state = norm.state_dict()
        for k in ("sum", "sumsq", "count"):  # sizes checked by ddpg.load_checkpoint
            src = np.asarray(teacher_state[k], dtype=np.float64).reshape(-1)
            state[k] = np.array(state[k], dtype=np.float64)
            state[k][:n_shared] = src[:n_shared]
        norm.load_state_dict(state)
        return
    mean, std = norm.mean.copy(), norm.std.copy()
    mean[:n_shared] = np.asarray(teacher_state["mean"], dtype=np.float64).reshape(-1)[:n_shared]
    std[:n_shared] = np.asarray(teacher_state["std"], dtype=np.float64).reshape(-1)[:n_shared]
    norm.mean, norm.std = mean, std
    # ddpg.Normalizer.normalize() reads float32 copies of mean / std
    norm._mean32, norm._std32 = mean.astype(np.float32), std.astype(np.float32)


# ----------------------------------------------------------------------------------- teachers
def load_teacher(path_or_ckpt, student_dims: dict | None = None, student_max_action: float | None = None,
                 what: str = "teacher") -> dict:
    """Load a teacher checkpoint (path or dict) and refuse it (ddpg.UsageError) if it cannot teach.

    The teacher must be a checkpoint of the position task (3-D goal) whose observation and action
    sizes (and max_action) equal the student's (41 and 9 for the Pro task); `what` names it in messages.
    SCRIPTED has no checkpoint to load (build_student makes it a COLLECT teacher) and is refused here.
    """
    if isinstance(path_or_ckpt, str) and path_or_ckpt == SCRIPTED:
        raise ddpg.UsageError(SCRIPTED_COLLECT_ONLY)
    sd = student_dims or STUDENT_DIMS
    return ddpg.load_checkpoint(path_or_ckpt, what=what, task=TEACHER_TASK, max_action=student_max_action,
                                dims={"obs": sd["obs"], "goal": TEACHER_GOAL_DIM, "action": sd["action"]})


class Teacher:
    """Frozen position-task teacher acting in the Pro task: a = pi_T(o, g[..., :3]).

    Uses its own fixed normalizers (never updated). `act` mirrors ``ddpg.DDPG.act``: with exploration,
    a = clip(pi_T + noise_eps a_max N(0, I), +-a_max), replaced by U(-a_max, a_max)^9 with probability
    random_eps (reference _select_actions); so train.py can let either the teacher or the student drive.
    """

    def __init__(self, ckpt: dict):
        self.policy = ddpg.Policy.from_checkpoint(ckpt)
        self.max_action = float(ckpt["max_action"])
        self.goal_dim = TEACHER_GOAL_DIM

    def deterministic(self, obs: np.ndarray, g: np.ndarray) -> np.ndarray:
        """pi_T(o, g[:3]) for a batch [B, 41], [B, 7] (or single) of Pro states."""
        return self.policy.act(obs, np.asarray(g)[..., :TEACHER_GOAL_DIM])

    def act(self, obs, g, explore=False, noise_eps=None, random_eps=None, rng=None) -> np.ndarray:
        """Teacher action for Pro states; Gaussian + random-action exploration when `explore`."""
        a = self.deterministic(obs, g)
        if not explore:
            return a
        rng = rng if rng is not None else np.random.default_rng()
        noise_eps = ddpg.DDPGConfig.noise_eps if noise_eps is None else noise_eps
        random_eps = ddpg.DDPGConfig.random_eps if random_eps is None else random_eps
        m = self.max_action
        a = np.clip(a + noise_eps * m * rng.standard_normal(a.shape), -m, m)
        rand = rng.uniform(-m, m, size=a.shape)
        use_rand = rng.random(a.shape[:-1] + (1,)) < random_eps
        return np.where(use_rand, rand, a).astype(np.float32)

    def __call__(self, obs_dict: dict) -> np.ndarray:
        """Deterministic teacher action for one Pro env observation dict."""
        return self.deterministic(obs_dict["observation"], obs_dict["desired_goal"])


# ----------------------------------------------------------------------------------- scripted teacher
# A hand-written lift-and-carry controller for the position task (issue 31), with the interface of a
# trained policy: evaluate.py --policy scripted, and train.py --kt collect --teacher scripted (COLLECT
# on the position task). Per fingertip i a Cartesian impedance (Jacobian-transpose control)
#     F_i = K_i clip(x*_i - x_i, MAX_ERROR) + f_i,   tau = clip(sum_i J_i(q)^T F_i + g(q), +-a_max),
# on the robot model the env loads (pinocchio), x_i from the observation's fresh joint state, the cube
# from its 10 fps pose. No velocity term: the env's 1 kHz joint damping (SimFinger's safety_kd,
# env.SAFETY_KD) makes a free fingertip move at about M F (M = J Kd^-1 J^T, its mobility) within a
# 50 ms action, so a free fingertip gets K_i = APPROACH_RATE / (dt M) (it covers that share of its
# error per action in every direction; a scalar K above about 1 / (dt max eig M) = 15-20 N/m
# oscillates at 20 Hz), and a fingertip holding the cube the scalar STIFFNESS. The phase is read from
# the observation alone (grasp_plan): no memory, no reset between episodes, a dropped cube is grasped
# again. Deviation from a grasp at cube-centre height: the grip points lie GRASP_HEIGHT above it, so
# that the cube hangs below the two fingers on opposite faces and the wide lower links clear its top.
SCRIPTED = "scripted"
"""--teacher scripted: the COLLECT teacher is ScriptedTeacher instead of a checkpoint (position task)."""
SCRIPTED_COLLECT_ONLY = ("the scripted teacher (--teacher scripted) has no networks to transfer and drives "
                         "COLLECT episodes of the position task only; use --kt collect --task position.")
POSITION_ONLY = ("the scripted controller controls the cube position only, so it cannot act on a Pro-task "
                 "goal (7-D); use it on the position task (--task position).")
OBS_Q, OBS_CUBE_POS, OBS_CUBE_QUAT = slice(0, 9), slice(27, 30), slice(30, 34)
"""Parts of the 41-D observation (env.CubeTrajectoryEnv._observation): q, cube position, quaternion."""
TIP_FRAMES = ("finger_tip_link_0", "finger_tip_link_120", "finger_tip_link_240")
ELBOW_JOINTS = ("finger_middle_to_lower_joint_0", "finger_middle_to_lower_joint_120",
                "finger_middle_to_lower_joint_240")  # their xy at env.Q_INIT: each finger's base direction
APPROACH_RATE = 0.5  # a free fingertip's impedance moves it about this share of its error per action
STIFFNESS = 25.0  # N/m: K of a fingertip that holds the cube
MAX_ERROR = 0.05  # m: the impedance sees at most this position error
CLEARANCE = 0.02  # m: gap between a fingertip at its pre-grasp point and its face
GRASP_HEIGHT = 0.014  # m: the grip points lie this high above the cube centre (the cube hangs below them)
HOVER = 0.02  # m: the fingertips travel over to the pre-grasp points this high above the cube's top
FUNNEL = 0.02  # m: a fingertip descends from the hover height as it comes this close over its point
REACHED = 0.01  # m: a fingertip this close (horizontally) to its pre-grasp point is over it
ALIGNED = 0.004  # m: a fingertip this close to its grip point's line along the face normal is aligned
TOUCH = 0.01  # m: a fingertip on its face whose surface is this close to the face touches it
SQUEEZE_FORCE = 1.5  # N: the two fingers on opposite faces press them this hard
STEADY_FORCE = 0.2  # N: the third finger presses its face this hard (more tips the cube over its far edge)
CARRY_FORCE = 0.25  # N: per finger of the pair, the most force that pulls the held cube toward the goal
CARRY_RANGE = 0.01  # m: the pull grows linearly up to CARRY_FORCE over this distance from the goal
CAMERA_WEIGHT = 0.01  # the camera's cube xy, weighted this little, fills in what the fingertips leave open
FACE_CHOICES = np.array(list(itertools.permutations(range(4), 3)))  # 3 fingers -> 3 distinct side faces


def side_normals(quat) -> np.ndarray:
    """The outward normals (4, 3) of the cube's four side faces: +- its two local axes (rotation of the
    quaternion xyzw) that are closest to horizontal."""
    axes = Rotation.from_quat(quat).as_matrix().T  # rows: the cube's local x, y, z axes in the world
    two = axes[np.argsort(np.abs(axes[:, 2]))[:2]]
    return np.concatenate([two, -two])


def assign_faces(normals, directions) -> np.ndarray:
    """Outward normals (3, 3) of the faces of three fingers pointing along `directions` (3, 3): of the
    24 one-to-one choices among the four `normals`, the one that maximises sum_i directions_i . n_i."""
    scores = np.asarray(directions) @ np.asarray(normals).T  # [finger, face]
    best = FACE_CHOICES[np.argmax(scores[[0, 1, 2], FACE_CHOICES].sum(axis=1))]
    return normals[best]


def finger_faces(tips, cube_pos, cube_quat, bases, reach):
    """Outward normals (3, 3) of the side faces the three fingers hold: a fingertip beside the cube
    (within `reach` horizontally, below its top) points at its own face, the others point from the
    cube toward their fingers' bases (assign_faces)."""
    flat = (tips - cube_pos) * [1.0, 1.0, 0.0]
    beside = (np.linalg.norm(flat, axis=1) < reach) & (tips[:, 2] < cube_pos[2] + env.CUBE_WIDTH / 2)
    dirs = np.where(beside[:, None], flat, (bases - cube_pos) * [1.0, 1.0, 0.0])
    dirs /= np.maximum(np.linalg.norm(dirs, axis=1, keepdims=True), 1e-9)
    return assign_faces(side_normals(cube_quat), dirs)


def approach_targets(tips, pre, hover):
    """Waypoints (3, 3) toward the pre-grasp points `pre`: up to the `hover` height and over, descending
    as a fingertip comes within REACHED + FUNNEL over its point (continuous, so no phase chatter)."""
    far = np.clip((np.linalg.norm((tips - pre)[:, :2], axis=1) - REACHED) / FUNNEL, 0.0, 1.0)
    low = np.clip((hover - tips[:, 2]) / (hover - pre[:, 2]), 0.0, 1.0)  # 1 at the pre-grasp height
    over = np.maximum(1.0 - low, 1.0 - far)  # sideways only once high enough, or when close
    targets = tips + over[:, None] * (pre - tips)
    targets[:, 2] = pre[:, 2] + far * (hover - pre[:, 2])
    return targets


def grasp_plan(tips, cube_pos, cube_quat, goal, bases, tip_radius):
    """The scripted controller's fingertip targets x*_i (3, 3), feed-forward forces f_i (3, 3), phase and
    which fingertips hold the cube (stiffness STIFFNESS; the others move freely).

    Grip points: GRASP_HEIGHT above the cube centre on the faces of finger_faces, a touching fingertip's
    centre h = width / 2 + tip radius out. Two fingers hold opposite faces (the pair), the third a face
    between them. A fingertip is aligned within ALIGNED of the line through its grip point along the
    face normal at most CLEARANCE + REACHED out, and touches when it is on its face within TOUCH.
    Phases: approach (approach_targets to the pre-grasp points CLEARANCE out; aligned fingertips wait),
    squeeze (the pair aligned or touching: targets the grip points, plus the pair pressing
    SQUEEZE_FORCE and the third finger STEADY_FORCE, the pair balancing the third finger's push), carry
    (the pair touching: the same grasp around the grip centre estimated from the touching fingertips,
    plus m_cube g / 2 upward per pair finger and a pull toward the goal of at most CARRY_FORCE; at the
    goal it holds). The third finger joins when it is aligned or touching, else keeps approaching.
    """
    h = env.CUBE_WIDTH / 2 + tip_radius
    grip = cube_pos + [0.0, 0.0, GRASP_HEIGHT]
    normals = finger_faces(tips, grip, cube_quat, bases, h + CLEARANCE + REACHED)
    n = normals * [1.0, 1.0, 0.0]  # the horizontal directions out of the faces, for their positions
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rel = tips - grip
    out = np.sum(rel * n, axis=1)  # fingertip centre's distance out from the grip point along n_i
    side = rel - out[:, None] * n  # offset from the line through the grip point along n_i
    aligned = (np.linalg.norm(side, axis=1) < ALIGNED) & (out < h + CLEARANCE + REACHED)
    on_face = np.all(np.abs(np.c_[np.linalg.norm(side[:, :2], axis=1), side[:, 2] + GRASP_HEIGHT])
                     < env.CUBE_WIDTH / 2, axis=1)
    touching = on_face & (out < h + TOUCH)
    pair = np.any(n @ n.T < -0.5, axis=1)
    ready = aligned | touching
    hover = cube_pos[2] + env.CUBE_WIDTH / 2 + tip_radius + HOVER
    targets = approach_targets(tips, grip + (h + CLEARANCE) * n, hover)
    if not np.all(ready[pair]):
        return targets, np.zeros((3, 3)), "approach", np.zeros(3, dtype=bool)
    press = -(touching * np.where(pair, SQUEEZE_FORCE, STEADY_FORCE))[:, None] * normals
    forces = press - pair[:, None] * press.sum(axis=0) / 2  # the pair balances the third finger
    if not np.all(touching[pair]):
        return np.where(ready[:, None], grip + h * n, targets), forces, "squeeze", np.zeros(3, dtype=bool)
    rows = np.r_[n[touching, :2], CAMERA_WEIGHT * np.eye(2)]
    rhs = np.r_[np.sum(tips * n, axis=1)[touching] - h, CAMERA_WEIGHT * grip[:2]]
    centre = np.r_[np.linalg.lstsq(rows, rhs, rcond=None)[0], tips[touching, 2].mean()]
    pull = (np.asarray(goal, dtype=np.float64) - cube_pos) / CARRY_RANGE  # the camera: no tilt bias
    pull *= CARRY_FORCE / max(np.linalg.norm(pull), 1.0)
    forces += pair[:, None] * (pull + [0.0, 0.0, -env.CUBE_MASS * env.GRAVITY[2] / 2])
    return np.where(touching[:, None], centre + h * n, targets), forces, "carry", touching


class ScriptedTeacher(Teacher):
    """The scripted lift-and-carry controller (grasp_plan) as a position-task policy: `act` and
    `__call__` as Teacher's (the same exploration rule as ddpg.DDPG.act), 9 torques in +-env.ACTION_MAX.

    Kinematics and gravity come from the finger URDF the env loads (env.robot_urdf(physics, robot)):
    pinocchio's framesForwardKinematics, computeFrameJacobian (LOCAL_WORLD_ALIGNED) of the tip frames
    TIP_FRAMES and computeGeneralizedGravity; its 9 joints are the env's, in the env's order.
    """

    def __init__(self, physics: str = "official", robot: str = "current"):
        self.model = pinocchio.buildModelFromUrdf(env.robot_urdf(physics, robot))
        self.data = self.model.createData()
        self.tips = [self.model.getFrameId(name) for name in TIP_FRAMES]
        pinocchio.framesForwardKinematics(self.model, self.data, env.Q_INIT.astype(np.float64))
        self.bases = np.array([self.data.oMi[self.model.getJointId(j)].translation for j in ELBOW_JOINTS])
        self.tip_radius = float(np.abs(env.official_link_hulls()["tip"][:, :2]).max())  # its half-width
        self.max_action = env.ACTION_MAX
        self.goal_dim = TEACHER_GOAL_DIM

    def kinematics(self, q):
        """Fingertip positions (3, 3) and linear Jacobians (3, 3, 9) at joint positions q (9,)."""
        m, d = self.model, self.data
        q = np.asarray(q, dtype=np.float64)
        pinocchio.framesForwardKinematics(m, d, q)
        tips = np.array([d.oMf[f].translation for f in self.tips])
        frame = pinocchio.ReferenceFrame.LOCAL_WORLD_ALIGNED
        jacs = np.array([pinocchio.computeFrameJacobian(m, d, q, f, frame)[:3] for f in self.tips])
        return tips, jacs

    def gravity(self, q) -> np.ndarray:
        """g(q) (9,): the joint torques that hold the fingers still against gravity."""
        return pinocchio.computeGeneralizedGravity(self.model, self.data, np.asarray(q, dtype=np.float64))

    def plan(self, obs, g):
        """grasp_plan of one observation (41,) and 3-D goal: tips, Jacobians, then what grasp_plan returns."""
        obs = np.asarray(obs, dtype=np.float64)
        tips, jacs = self.kinematics(obs[OBS_Q])
        plan = grasp_plan(tips, obs[OBS_CUBE_POS], obs[OBS_CUBE_QUAT], g, self.bases, self.tip_radius)
        return (tips, jacs, *plan)

    def torques(self, obs, g) -> np.ndarray:
        """tau = clip(sum_i J_i^T (K clip(x*_i - x_i, MAX_ERROR) + f_i) + g(q), +-a_max) for one state."""
        tips, jacs, targets, forces, _, held = self.plan(obs, g)
        tau = self.gravity(np.asarray(obs, dtype=np.float64)[OBS_Q])
        for jac, tip, target, force, holds in zip(jacs, tips, targets, forces, held):
            error = target - tip
            error *= min(1.0, MAX_ERROR / max(np.linalg.norm(error), 1e-9))
            stiffness = STIFFNESS * np.eye(3)
            if not holds:  # a free fingertip: K = rate / (dt * its mobility J Kd^-1 J^T)
                mobility = jac @ np.diag(1.0 / env.SAFETY_KD) @ jac.T
                stiffness = APPROACH_RATE / (env.STEP_SIZE * env.SIM_DT) * np.linalg.inv(mobility)
            tau = tau + jac.T @ (stiffness @ error + force)
        return np.clip(tau, -self.max_action, self.max_action).astype(np.float32)

    def deterministic(self, obs, g) -> np.ndarray:
        """Torques for one state (41,), (3,) or a batch [B, 41], [B, 3]; a 7-D goal is refused."""
        obs, g = np.asarray(obs, dtype=np.float64), np.asarray(g, dtype=np.float64)
        if g.shape[-1] != TEACHER_GOAL_DIM:
            raise ddpg.UsageError(POSITION_ONLY)
        if obs.ndim == 1:
            return self.torques(obs, g)
        return np.stack([self.torques(o, gi) for o, gi in zip(obs, g)])


# ----------------------------------------------------------------------------------- students
def build_student(mode: str, teacher_ckpt, agent, s: KTSettings | None = None, robot: str = "current"):
    """Prepare a fresh Pro-task `ddpg.DDPG` student in place for KT `mode`; return the teacher or None.

    teacher_ckpt = SCRIPTED (COLLECT on the position task only): the student (3-D goal) stays fresh and
    the teacher is ScriptedTeacher on the finger model of `robot` (env.ROBOT_CHOICES).

    actor-critic: actor, critic <- widened teacher nets; targets <- copies; normalizers carried.
    actor:        actor <- widened teacher actor; actor target <- copy; critic fresh; normalizers
                  carried.
    collect:      networks and normalizers untouched; returns the frozen `Teacher` that drives whole
                  exploration episodes with probability `teacher_probability(epoch)`.
    scratch:      nothing (teacher_ckpt may be None).
    Optimizers stay fresh (Adam moments zero); parameters are copied in place so they remain valid.
    """
    s = s or KTSettings()
    if mode not in MODES:
        raise ddpg.UsageError(f"unknown KT mode {mode!r}; choose one of {', '.join(MODES)}.")
    if mode == "scratch":
        return None
    if isinstance(teacher_ckpt, str) and teacher_ckpt == SCRIPTED:
        if mode != "collect" or agent.dims["goal"] != TEACHER_GOAL_DIM:
            raise ddpg.UsageError(SCRIPTED_COLLECT_ONLY)
        return ScriptedTeacher(robot=robot)
    if teacher_ckpt is None:
        raise ddpg.UsageError(f"KT mode {mode!r} needs a teacher; pass --teacher CKPT (a position-task "
                              "checkpoint).")
    dims = agent.dims
    if dims["goal"] != STUDENT_DIMS["goal"]:
        raise ddpg.UsageError(f"the student has a {dims['goal']}-D goal but knowledge transfer builds a "
                              f"Pro-task student ({STUDENT_DIMS['goal']}-D goal); "
                              "make the agent with --task pro.")
    ckpt = load_teacher(teacher_ckpt, dims, agent.max_action)
    if mode == "collect":
        return Teacher(ckpt)
    obs, g_t, n_new = dims["obs"], TEACHER_GOAL_DIM, STUDENT_DIMS["goal"] - TEACHER_GOAL_DIM
    nets = [("actor", "actor_target")] + ([("critic", "critic_target")] if mode == "actor-critic"
                                          else [])
    for name, target in nets:
        wide = widen_network(ckpt[name], obs + g_t, n_new)
        try:
            getattr(agent, name).load_state_dict(wide)
        except RuntimeError:
            raise ddpg.UsageError(f"the teacher's {name} has a different architecture (hidden sizes) "
                                  "from the student's; both must be ddpg.py networks of the same "
                                  "size.") from None
        getattr(agent, target).load_state_dict(getattr(agent, name).state_dict())
    transfer_normalizer(agent.o_norm, ckpt["o_norm"], obs, s.carry_normalizer)
    transfer_normalizer(agent.g_norm, ckpt["g_norm"], g_t, s.carry_normalizer)
    return None


# ----------------------------------------------------------------------------------- inspection
def network_origin(agent, teacher_ckpt: dict) -> dict:
    """Which parts of `agent` equal the (widened) teacher's: {name: True if from the teacher}."""
    obs = agent.dims["obs"]
    n_new = STUDENT_DIMS["goal"] - TEACHER_GOAL_DIM
    out = {}
    for name, src in (("actor", "actor"), ("actor_target", "actor"), ("critic", "critic"),
                      ("critic_target", "critic")):
        wide = widen_network(teacher_ckpt[src], obs + TEACHER_GOAL_DIM, n_new)
        mine = getattr(agent, name).state_dict()
        out[name] = all(k in mine and mine[k].shape == v.shape and torch.equal(mine[k], v)
                        for k, v in wide.items())
    for name, n in (("o_norm", obs), ("g_norm", TEACHER_GOAL_DIM)):
        mine, theirs = getattr(agent, name).state_dict(), teacher_ckpt[name]
        out[name] = all(np.array_equal(np.asarray(mine[k], dtype=np.float64)[:n],
                                       np.asarray(theirs[k], dtype=np.float64)[:n])
                        for k in ("mean", "std"))
    return out


def sample_states(n: int, source: str, rng: np.random.Generator, teacher_ckpt: dict | None = None):
    """`n` Pro training states (obs [n, 41], g [n, 7]).

    source 'env': observations and goals of exploration episodes (uniform random actions) in the
    real Pro env (env.make('pro')); 'random': o ~ mean_T + 2 std_T N(0, I) around the teacher's
    normalizer statistics, g_xyz likewise, quaternion uniform on S^3.
    """
    if source == "env":
        import env as env_mod

        e = env_mod.make("pro")
        obs, goals = [], []
        while len(obs) < n:
            o, _ = e.reset(seed=int(rng.integers(2**31)))
            done = False
            while not done and len(obs) < n:
                obs.append(o["observation"])
                goals.append(o["desired_goal"])
                o, _, term, trunc, _ = e.step(e.action_space.sample())
                done = term or trunc
        e.close()
        return np.asarray(obs, dtype=np.float64), np.asarray(goals, dtype=np.float64)
    mean_o = np.asarray(teacher_ckpt["o_norm"]["mean"], dtype=np.float64)
    std_o = np.asarray(teacher_ckpt["o_norm"]["std"], dtype=np.float64)
    mean_g = np.asarray(teacher_ckpt["g_norm"]["mean"], dtype=np.float64)
    std_g = np.asarray(teacher_ckpt["g_norm"]["std"], dtype=np.float64)
    obs = mean_o + 2.0 * std_o * rng.standard_normal((n, mean_o.size))
    xyz = mean_g + 2.0 * std_g * rng.standard_normal((n, TEACHER_GOAL_DIM))
    q = rng.standard_normal((n, 4))
    return obs, np.concatenate([xyz, q / np.linalg.norm(q, axis=1, keepdims=True)], axis=1)


def fresh_student(teacher_ckpt: dict, seed: int = 0):
    """A freshly initialised Pro-task DDPG student (41-D obs, 7-D goal, 9-D action) for inspection."""
    torch.manual_seed(seed)
    dims = teacher_ckpt["dims"]
    return ddpg.DDPG(dims["obs"], STUDENT_DIMS["goal"], dims["action"], float(teacher_ckpt["max_action"]),
                     ddpg.DDPGConfig())  # reward_bounds only clamp updates, never run here


def main(argv=None) -> int:
    """CLI: build a student in each mode; print max |a_student - a_teacher| and network origins."""
    p = argparse.ArgumentParser(description="Build a Pro-task student from a position-task teacher in "
                                "each KT mode and compare its first actions with the teacher's.")
    p.add_argument("teacher", help="position-task teacher checkpoint (train.py --task position)")
    p.add_argument("--states", type=int, default=1000, help="number of sampled training states")
    p.add_argument("--source", choices=("env", "random"), default="env",
                   help="states from Pro env exploration episodes, or random around the teacher's "
                        "normalizer statistics")
    p.add_argument("--seed", type=int, default=0, help="seed for states and student initialisation")
    p.add_argument("--discard-normalizer", action="store_true",
                   help="reference behaviour: copy only the teacher's normalizer mean/std")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    if args.states < 1:
        p.error("--states must be >= 1.")
    try:
        ckpt = load_teacher(args.teacher)
    except ddpg.UsageError as e:
        p.error(str(e))
    rng = np.random.default_rng(args.seed)
    obs, g = sample_states(args.states, args.source, rng, ckpt)
    a_teacher = Teacher(ckpt).deterministic(obs, g)
    s = KTSettings(carry_normalizer=not args.discard_normalizer)
    print(f"teacher {args.teacher} (epoch {ckpt.get('epoch')}), {args.states} {args.source} states")
    for mode in MODES:
        agent = fresh_student(ckpt, args.seed)
        teacher = build_student(mode, ckpt, agent, s)
        a_student = np.asarray(agent.act(obs, g, explore=False), dtype=np.float64)
        diff = float(np.max(np.abs(a_student - a_teacher)))
        origin = network_origin(agent, ckpt)
        parts = " ".join(f"{k}={'teacher' if v else 'fresh'}" for k, v in origin.items())
        extra = " driver=teacher(p=teacher_probability(epoch))" if teacher is not None else ""
        print(f"{mode:13s} max|a_student - a_teacher| = {diff if diff == 0 else f'{diff:.3g}'}  "
              f"{parts}{extra}")
    ps = ", ".join(f"{e}: {teacher_probability(e, s):.3g}" for e in (0, 49, 50, 75, 99, 100, 199, 200))
    ns = ", ".join("{}: {:.3g}/{:.3g}".format(e, *exploration_noise(e, None, s)) for e in (0, 25, 50))
    print(f"schedules: collect p_teacher(epoch) {ps}; KT noise_eps/random_eps(epoch) {ns}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
